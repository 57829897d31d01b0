"""Local bundle adjustment of the streaming map (pycolmap's Ceres bundle adjuster).

The running map is the SfM's own arrays (a pose per frame, a point per id, each
keypoint's point id); a local adjustment copies the recent part of it into a pycolmap
`Reconstruction`, refines the poses of the frames still to be emitted and every point
they see, with the poses of frames already emitted held fixed, and copies the result
back. Fixed frames hold the gauge (and with it the scale) where the emitted poses put
it, so the map does not drift against what later stages have already used.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from eprecon.geometry.alignment import to_4x4


@dataclass(frozen=True)
class BundleResult:
    """What a local adjustment changed.

    Attributes:
        cam_from_world: frame -> (4, 4) float64 refined pose (the variable frames).
        point_ids: (P,) int64 the points adjusted; xyz: (P, 3) float64 their positions.
        outliers: frame -> (K,) int64 keypoint indices whose observation now reprojects
            worse than the threshold (to unlink).
        initial_px / final_px: RMS reprojection error before / after, pixels.
    """

    cam_from_world: dict[int, np.ndarray]
    point_ids: np.ndarray
    xyz: np.ndarray
    outliers: dict[int, np.ndarray]
    initial_px: float
    final_px: float


def _reprojection_px(cam_from_world: np.ndarray, xyz: np.ndarray, uv: np.ndarray,
                     k: np.ndarray) -> np.ndarray:
    """(N,) pixel error of points (N, 3) seen at uv (N, 2) by one camera; inf behind it."""
    x = xyz @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    z = x[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        proj = x[:, :2] / z[:, None] * np.diag(k)[:2] + k[:2, 2]
    err = np.linalg.norm(proj - uv, axis=1)
    err[~(z > 1e-9)] = np.inf
    return err


def local_bundle_adjust(camera, frames: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]],
                        constant: set[int], xyz: np.ndarray, *, loss_px: float = 2.0,
                        max_iterations: int = 20, outlier_px: float = 4.0,
                        min_constant: int = 2, refine_focal: bool = False
                        ) -> BundleResult | None:
    """Refine the variable frames' poses and the points they see.

    Args:
        camera: pycolmap.Camera (PINHOLE), pixel origin at the image corner; its
            parameters are updated in place when `refine_focal`.
        frames: frame -> (cam_from_world (4, 4) float64, keypoints (N, 2) float64 in
            the camera's pixels, point_ids (N,) int64, -1 for none).
        constant: frames whose pose stays as it is (they hold the gauge and scale).
        xyz: (M, 3) float64 every map point, indexed by point id.
        loss_px: scale of the Cauchy loss, pixels (tracks that slid pull little).
        max_iterations: Ceres iterations.
        outlier_px: observations that reproject worse than this afterwards are outliers.
        min_constant: constant frames needed: else None. With none (0 and `constant`
            empty) the gauge is fixed by two of the cameras (an adjustment of everything).
        refine_focal: refine the focal length too (one for all frames).

    Returns:
        The refined state, or None when there is nothing to adjust or the adjustment
        made the reprojection error worse.
    """
    import pycolmap as pc

    variable = [i for i in frames if i not in constant]
    fixed = [i for i in frames if i in constant]
    if not variable or len(fixed) < min_constant:
        return None
    # Points seen by a variable frame; fixed frames contribute their observations of them.
    seen = np.unique(np.concatenate([frames[i][2] for i in variable]))
    seen = seen[seen >= 0]
    if len(seen) < 10:
        return None
    k = np.asarray(camera.calibration_matrix())
    rec = pc.Reconstruction()
    cam = pc.Camera(model=camera.model, width=camera.width, height=camera.height,
                    params=np.asarray(camera.params))
    cam.camera_id = 1
    rec.add_camera_with_trivial_rig(cam)
    is_seen = np.zeros(len(xyz), dtype=bool)
    is_seen[seen] = True
    image_of: dict[int, int] = {}
    obs_frame, obs_pid, obs_idx = [], [], []
    sq_before = []
    for n, i in enumerate(frames, start=1):
        cfw, kp, pid = frames[i]
        sel = np.flatnonzero((pid >= 0) & is_seen[np.maximum(pid, 0)])
        if not len(sel):
            continue
        image = pc.Image(name=str(i), keypoints=kp[sel], camera_id=1, image_id=n)
        rec.add_image_with_trivial_frame(image, pc.Rigid3d(cfw[:3]))
        image_of[i] = n
        obs_frame.append(np.full(len(sel), n))
        obs_pid.append(pid[sel])
        obs_idx.append(np.arange(len(sel)))
        sq_before.append(_reprojection_px(cfw, xyz[pid[sel]], kp[sel], k) ** 2)
    if not obs_frame or not any(i in image_of for i in variable):
        return None
    o_img = np.concatenate(obs_frame)
    o_pid = np.concatenate(obs_pid)
    o_idx = np.concatenate(obs_idx)
    order = np.argsort(o_pid, kind="stable")
    o_img, o_pid, o_idx = o_img[order], o_pid[order], o_idx[order]
    starts = np.flatnonzero(np.r_[True, o_pid[1:] != o_pid[:-1]])
    ends = np.r_[starts[1:], len(o_pid)]
    colmap_id = {}
    for a, b in zip(starts.tolist(), ends.tolist(), strict=True):
        if b - a < 2:
            continue  # one view does not constrain a point
        track = pc.Track()
        for n, j in zip(o_img[a:b].tolist(), o_idx[a:b].tolist(), strict=True):
            track.add_element(n, j)
        p = int(o_pid[a])
        colmap_id[p] = rec.add_point3D(xyz[p], track)
    if len(colmap_id) < 10:
        return None
    config = pc.BundleAdjustmentConfig()
    for i, n in image_of.items():
        config.add_image(n)
        if i in constant:
            config.set_constant_rig_from_world_pose(rec.image(n).frame_id)
    if not fixed:
        config.fix_gauge(pc.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    opts = pc.BundleAdjustmentOptions()
    opts.refine_focal_length = bool(refine_focal)
    opts.refine_principal_point = False
    opts.refine_extra_params = False
    opts.print_summary = False
    opts.ceres.loss_function_type = pc.LossFunctionType.CAUCHY
    opts.ceres.loss_function_scale = float(loss_px)
    opts.ceres.solver_options.max_num_iterations = int(max_iterations)
    opts.ceres.solver_options.num_threads = 1
    pc.create_default_bundle_adjuster(opts, config, rec).solve()

    if refine_focal:
        k = np.asarray(rec.camera(1).calibration_matrix())
    poses = {i: to_4x4(np.asarray(rec.image(image_of[i]).cam_from_world().matrix()))
             for i in variable if i in image_of}
    ids = np.array(sorted(colmap_id), dtype=np.int64)
    new_xyz = np.stack([rec.point3D(colmap_id[p]).xyz for p in ids.tolist()]) \
        if len(ids) else np.zeros((0, 3))
    updated = xyz.copy()
    updated[ids] = new_xyz
    outliers, sq_after = {}, []
    for i in image_of:
        cfw, kp, pid = frames[i]
        cfw = poses.get(i, cfw)
        sel = np.flatnonzero((pid >= 0) & is_seen[np.maximum(pid, 0)])
        err = _reprojection_px(cfw, updated[pid[sel]], kp[sel], k)
        sq_after.append(err ** 2)
        bad = sel[~(err <= outlier_px)]
        if len(bad):
            outliers[i] = bad
    before, after = _rms(sq_before), _rms(sq_after)
    if not after <= before:
        return None  # diverged (a point went behind a camera): keep the map as it was
    if refine_focal:
        camera.params = np.asarray(rec.camera(1).params)
    return BundleResult(poses, ids, new_xyz, outliers, before, after)


def _rms(squares: list[np.ndarray]) -> float:
    # A point behind a camera counts as 1000 px, not inf.
    return float(np.sqrt(np.mean(np.minimum(np.concatenate(squares), 1e6))))

