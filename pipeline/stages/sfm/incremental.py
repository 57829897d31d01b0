"""Streaming structure from motion: `IncrementalSfm` (see `pipeline.stages.sfm`)."""

from __future__ import annotations

import contextlib
import shutil
import tempfile
import weakref
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np
import torch

from eprecon.data.frames import DataError
from eprecon.geometry.alignment import align_sim3_poses, invert_pose, to_4x4
from eprecon.geometry.camera import Intrinsics
from eprecon.geometry.floor import fit_floor
from eprecon.geometry.tracking import CornerTracker
from eprecon.geometry.two_view import (
    mutual_matches,
    normalise_pixels,
    rotation_from_bearings,
    triangulate,
    triangulation_ok,
)
from pipeline.messages import FrameMsg
from pipeline.stages.sfm.bundle import local_bundle_adjust
from pipeline.stages.sfm.config import SfmConfig
from pipeline.stages.sfm.state import (
    FrameFeatures,
    check_links,
    incremental_map,
    load_model,
    quiet_colmap,
)
from pipeline.stages.sfm.world import fix_world, window_similarity


class IncrementalSfm:
    """Streaming pycolmap SfM (see the module docstring). Not thread-safe: one stage.

    Args:
        config: the options.
        camera_height_m: the cameras' median height above the floor, for the scale.
        scale: metres per SfM unit instead (the floor still gives gravity).
        refine_focal: let the bootstrap and the settle step refine the focal length
            (for guessed intrinsics); it is fixed afterwards and emitted frames carry it.
        work_dir: folder for the COLMAP database (default: a temporary one, removed by
            `close()`).
    """

    def __init__(self, config: SfmConfig | None = None, *, camera_height_m: float = 1.5,
                 scale: float | None = None, refine_focal: bool = False,
                 work_dir: str | Path | None = None) -> None:
        import pycolmap

        self._pc = pycolmap
        self.config = config or SfmConfig()
        if not (np.isfinite(camera_height_m) and camera_height_m > 0):
            raise ValueError(f"camera_height_m must be positive, got {camera_height_m}")
        if scale is not None and not (np.isfinite(scale) and scale > 0):
            raise ValueError(f"scale must be positive, got {scale}")
        self.camera_height_m = float(camera_height_m)
        self.user_scale = scale
        self.refine_focal = refine_focal
        self._own_dir = work_dir is None
        self.work_dir = Path(tempfile.mkdtemp(prefix="eprecon-sfm-")) if work_dir is None \
            else Path(work_dir)
        self.work_dir.mkdir(parents=True, exist_ok=True)
        # A temporary folder goes away with the object even if close() is never called.
        self._cleanup = weakref.finalize(self, shutil.rmtree, str(self.work_dir), True) \
            if self._own_dir else None
        self.db_path = self.work_dir / "database.db"
        if self.db_path.exists():
            self.db_path.unlink()
        pycolmap.set_random_seed(self.config.seed)
        self._extractor = self._make_extractor(self.config.upsample)
        # The first map decides the accuracy of everything after it: its frames may get
        # finer (2x upsampled, 4x dearer) features than later frames; descriptors of both
        # kinds match each other.
        self._bootstrap_extractor = self._make_extractor(
            self.config.upsample or self.config.upsample_bootstrap)
        if self.config.features not in ("auto", "klt", "sift"):
            raise ValueError(f"SfmConfig.features must be 'auto', 'klt' or 'sift', got "
                             f"{self.config.features!r}")
        # "klt" or "sift" once decided; frames wait in `_undecided` until then.
        self.features: str | None = None if self.config.features == "auto" \
            else self.config.features
        self._undecided: list[FrameMsg] = []
        self._motion: list[tuple[float, float]] = []  # (median px, survival) a frame
        self._watched: tuple[np.ndarray, np.ndarray] | None = None  # the last watched
        self._tracker = self._new_tracker()
        self._db = pycolmap.Database.open(self.db_path)
        self._pool: ThreadPoolExecutor | None = None  # two-view checks, made when needed
        self._camera = None  # pycolmap.Camera, set by the first frame
        self._intrinsics: Intrinsics | None = None
        self._feats: dict[int, FrameFeatures] = {}
        self._verified: set[tuple[int, int]] = set()  # frame pairs checked by `_verify`
        self._order: list[int] = []
        self._xyz = np.zeros((0, 3))
        self._buffer: list[FrameMsg] = []  # frames before the first map
        self._held: list[FrameMsg] = []  # frames after it, until the world is fixed
        self.bootstrapped = False
        self.aligned = False
        self._since_refine = 0
        self._since_adjust = 0
        self._fail_streak = 0
        self._last_inliers = 0
        self._floor_checks = 0
        # world_from_sfm similarity, fixed by the settle step (`_release`).
        self._sim_s = 1.0
        self._sim_r = np.eye(3)
        self._sim_t = np.zeros(3)
        self.scale_from = ""
        self.up_from = ""
        self.notes: list[str] = []
        self.refinements = 0
        self.rejected_refinements = 0
        self.adjustments = 0
        self.dead_reckoned = 0  # frames posed by `_dead_reckon`
        self._reckoned = 0  # ... in a row
        self.focal_px: float | None = None  # the refined focal length, when refined
        self.unposed: Counter = Counter()
        self.posed = 0

    # -- camera and features

    def _make_extractor(self, upsample: bool):
        pc = self._pc
        opts = pc.FeatureExtractionOptions(num_threads=self.config.num_threads,
                                           max_image_size=self.config.max_image_size)
        opts.sift.max_num_features = self.config.max_features
        opts.sift.peak_threshold = self.config.peak_threshold
        # No upsampled first octave unless asked (4x the work); one orientation per
        # keypoint.
        opts.sift.first_octave = -1 if upsample else 0
        opts.sift.max_num_orientations = 1
        # "Creating SIFT CPU feature extractor" on the terminal, unless asked for.
        with quiet_colmap(self.config.quiet):
            return pc.FeatureExtractor.create(opts, device=pc.Device.cpu)

    def _set_camera(self, k: Intrinsics) -> None:
        # COLMAP's pixel origin is the image corner, eprecon's the first pixel's centre.
        cam = self._pc.Camera(model="PINHOLE", width=k.width, height=k.height,
                              params=[k.fx, k.fy, k.cx + 0.5, k.cy + 0.5])
        # Without a prior the mapper treats the focal length as a guess and changes it.
        cam.has_prior_focal_length = True
        cam.camera_id = self._db.write_camera(cam)
        self._camera = cam
        self._intrinsics = k

    def _output_intrinsics(self) -> Intrinsics:
        assert self._camera is not None and self._intrinsics is not None
        p = np.asarray(self._camera.params, dtype=np.float64)
        k = self._intrinsics
        return Intrinsics(float(p[0]), float(p[1]), float(p[2]) - 0.5, float(p[3]) - 0.5,
                          k.width, k.height)

    def _add_features(self, frame: FrameMsg) -> FrameFeatures:
        gray = cv2.cvtColor(frame.image, cv2.COLOR_RGB2GRAY)
        image = self._pc.Image(name=f"{frame.index:08d}", camera_id=self._camera.camera_id)
        image_id = self._db.write_image(image)
        if self.features == "klt":
            points, track_ids = self._tracker.track(gray)
            # COLMAP's pixel origin is the image corner.
            kpm = (points + 0.5).astype(np.float32)
            self._db.write_keypoints(image_id, kpm)
            feats = FrameFeatures(frame.index, image_id, kpm.astype(np.float64), None,
                              np.full(len(kpm), -1, dtype=np.int64), track_ids=track_ids)
        else:
            extractor = self._extractor if self.bootstrapped else self._bootstrap_extractor
            kp, desc = extractor.extract_from_uint8_array(gray)
            kpm = self._pc.keypoints_to_matrix(kp)
            self._db.write_keypoints(image_id, kpm)
            self._db.write_descriptors(image_id, desc)
            d = torch.from_numpy(np.asarray(desc.data).astype(np.float32))
            d = d / d.norm(dim=1, keepdim=True).clamp_min(1e-12)
            feats = FrameFeatures(frame.index, image_id, kpm[:, :2].astype(np.float64), d,
                              np.full(len(kpm), -1, dtype=np.int64))
        self._feats[frame.index] = feats
        self._order.append(frame.index)
        self._match_previous(feats)
        # Frames further back than every match offset are never matched again, and
        # frames before the refinement window are never used again once the world is
        # fixed (until then every frame may still be emitted): memory stays bounded.
        far = len(self._order) - 1 - max(self._link_offsets)
        if far >= 0:
            self._feats[self._order[far]].unit = None
            self._feats[self._order[far]].track_ids = None
        if self.aligned:
            keep = max(self.config.refine_window, max(self._link_offsets)) + 1
            while len(self._order) > keep:
                del self._feats[self._order.pop(0)]
        return feats

    def _match_previous(self, feats: FrameFeatures) -> None:
        n = len(self._order) - 1
        verify = set(self.config.match_offsets)
        checks = []
        for off in self._link_offsets:
            if off > n:
                break
            other = self._feats[self._order[n - off]]
            if feats.track_ids is not None:
                if other.track_ids is None:
                    continue
                _, ia, ib = np.intersect1d(other.track_ids, feats.track_ids,
                                           assume_unique=True, return_indices=True)
                m = np.stack([ia, ib], 1).astype(np.int64)
            elif other.unit is None:
                continue
            else:
                m = mutual_matches(other.unit, feats.unit)
            if len(m) < 15:
                continue
            if off not in verify or (self.aligned and feats.track_ids is not None):
                # A track's link: RANSAC in registration and the reprojection checks of
                # triangulation and adjustment reject what drifted. Until the world is
                # fixed every frame is re-mapped (the settle step), so its links are
                # checked now; after that a tracked link is checked only if a re-map
                # needs it (`_verify_links`): each check costs ~35 ms.
                feats.matches[other.index] = m
                continue
            checks.append((other, feats, m))
        for (other, _, _m), verified in zip(checks, self._verify(checks), strict=True):
            if verified is not None:
                feats.matches[other.index] = verified

    def _verify(self, links: list[tuple[FrameFeatures, FrameFeatures, np.ndarray]]
                ) -> list[np.ndarray | None]:
        """`check_links` on `num_threads` threads, the links remembered as checked."""
        for a, b, _ in links:
            self._verified.add((a.index, b.index))
        if self._pool is None and self.config.num_threads > 1 and len(links) > 1:
            self._pool = ThreadPoolExecutor(self.config.num_threads - 1,
                                            thread_name_prefix="sfm-check")
        return check_links(self._db, self._camera, links, self.config.seed, self._pool,
                           self.config.num_threads)

    def _verify_links(self, frames: list[int]) -> None:
        """Verify the links at `match_offsets` among `frames` not yet checked (tracked
        links after the first map), so that the mapper sees them."""
        position = {i: n for n, i in enumerate(self._order)}
        todo = [(self._feats[j], self._feats[i], m) for i in frames
                for j, m in self._feats[i].matches.items()
                if j in self._feats and (j, i) not in self._verified
                and position.get(i, 0) - position.get(j, 0) in self.config.match_offsets]
        for (a, b, _), verified in zip(todo, self._verify(todo), strict=True):
            if verified is None:
                del b.matches[a.index]
            else:
                b.matches[a.index] = verified

    # -- map building with pycolmap's mapper

    def _map(self, indices: list[int], refine_focal: bool):
        """Run the incremental mapper on some frames; the largest model, or None."""
        # The mapper reads the database itself: make this connection's writes visible.
        self._db.close()
        try:
            with quiet_colmap(self.config.quiet):
                return incremental_map(self.db_path, self.work_dir, indices,
                                       refine_focal=refine_focal, config=self.config)
        finally:
            self._db = self._pc.Database.open(self.db_path)

    def _load_model(self, rec, frames: list[int], drop_missing: bool = False
                    ) -> dict[int, np.ndarray]:
        """Replace the map by a model (`load_model`); frame -> its cam_from_world."""
        self._xyz, poses = load_model(rec, self._feats, frames, drop_missing)
        return poses

    def _bootstrap(self) -> bool:
        """Try to build the first map from the buffered frames; they move to `_held`."""
        indices = [f.index for f in self._buffer]
        rec = self._map(indices, self.refine_focal)
        if rec is None or rec.num_reg_images() < min(self.config.min_bootstrap_registered,
                                                     len(indices)):
            return False
        if self.refine_focal:
            self._adopt_camera(rec)
        self._load_model(rec, indices)
        self.bootstrapped = True
        for frame in self._buffer:
            f = self._feats[frame.index]
            if f.cam_from_world is None and self._register(f):
                self._grow(f)
        self._held = self._buffer
        self._buffer = []
        self._since_refine = 0
        return True

    def _release(self, force: bool = False) -> list[FrameMsg]:
        """The held frames, once the world is fixed: that waits for `align_frames`
        registered frames (a bigger map gives a better floor), or for `force`."""
        if not self.bootstrapped:
            return []
        if not self.aligned:
            registered = [i for i in self._order if self._feats[i].cam_from_world is not None]
            # Also when registration keeps failing: frames are not held without bound.
            waiting = len(self._held) >= 2 * self.config.align_frames
            if len(registered) < self.config.align_frames and not (force or waiting):
                return []
            if not force and len(self._held) < self.config.floor_wait_frames \
                    and self.user_scale is None and not self._floor_in_view(registered):
                return []
            before = {i: invert_pose(self._feats[i].cam_from_world) for i in registered}
            points_before = self._xyz
            self._settle()
            registered = [i for i in self._order if self._feats[i].cam_from_world is not None]
            # The mapper keeps fewer points than tracking made, and may drop the newest
            # (the floor first seen by the last frames): the tracked points, moved into
            # the settled map's gauge, count for the floor too.
            common = [i for i in registered if i in before]
            extra = np.zeros((0, 3))
            if len(common) >= 3 and self._xyz is not points_before:
                s, r, t = align_sim3_poses(
                    np.stack([before[i] for i in common]),
                    np.stack([invert_pose(self._feats[i].cam_from_world) for i in common]))
                extra = s * points_before @ r.T + t
            self._set_world(registered, extra)
            self.aligned = True
        n = len(self._held) if force else max(len(self._held) - self.config.emit_lag, 0)
        out = [self._emit(f) for f in self._held[:n]]
        self._held = self._held[n:]
        return out

    def _floor_in_view(self, registered: list[int]) -> bool:
        """Whether the map so far has a floor plane (looked for every
        `floor_check_every` calls; False in between)."""
        self._floor_checks += 1
        if (self._floor_checks - 1) % self.config.floor_check_every:
            return False
        world_from_cam = np.stack([invert_pose(self._feats[i].cam_from_world)
                                   for i in registered])
        floor = fit_floor(self._xyz, world_from_cam, inlier_frac=self.config.floor_inlier_frac,
                          seed=self.config.seed)
        # A floor first seen at the bottom of the view is a thin strip of points: wait
        # for one that a re-mapped map will hold too.
        return floor.floor_inliers >= max(self.config.floor_min_points,
                                          0.05 * len(self._xyz))

    def _settle(self) -> None:
        """Before anything is emitted: re-map every frame so far (at most
        `max_bootstrap_frames` + `align_frames` or so) with bundle adjustment, and the
        focal length when it is a guess; the model replaces the running map outright
        (its gauge does not matter yet). Kept only if it registers most of the frames
        the running map has."""
        indices = list(self._order)
        registered = [i for i in indices if self._feats[i].cam_from_world is not None]
        if self.config.settle == "bundle":
            self._adjust(registered, [], refine_focal=self.refine_focal)
            if self.refine_focal:
                self._db.update_camera(self._camera)
                self.focal_px = float(self._output_intrinsics().fx)
            return
        self._verify_links(indices)
        rec = self._map(indices, self.refine_focal)
        before = len(registered)
        if rec is None or rec.num_reg_images() < 0.8 * before:
            return
        if self.refine_focal:
            self._adopt_camera(rec)
        self._load_model(rec, indices, drop_missing=True)

    def _adopt_camera(self, rec) -> None:
        """Take the model's (refined) camera as the running one."""
        cam = rec.cameras[self._camera.camera_id]
        self._camera.params = np.asarray(cam.params)
        self._db.update_camera(self._camera)
        self.focal_px = float(self._output_intrinsics().fx)

    def _set_world(self, registered: list[int], extra_points: np.ndarray | None = None
                   ) -> None:
        """Fix world_from_sfm (`fix_world`) from the map and `extra_points` ((M, 3), same
        gauge)."""
        world_from_cam = np.stack([invert_pose(self._feats[i].cam_from_world) for i in registered])
        parts = [self._xyz] if extra_points is None else [self._xyz, extra_points]
        world = fix_world(np.concatenate(parts), world_from_cam,
                          camera_height_m=self.camera_height_m, user_scale=self.user_scale,
                          inlier_frac=self.config.floor_inlier_frac, seed=self.config.seed)
        self.up_from, self.scale_from = world.up_from, world.scale_from
        self.notes += world.notes
        self._sim_s, self._sim_r, self._sim_t = world.scale, world.rotation, world.shift

    def _metric_pose(self, cam_from_world: np.ndarray) -> np.ndarray:
        wfc = invert_pose(cam_from_world)
        out = np.eye(4)
        out[:3, :3] = self._sim_r @ wfc[:3, :3]
        out[:3, 3] = self._sim_s * (self._sim_r @ wfc[:3, 3]) + self._sim_t
        return out

    def _emit(self, frame: FrameMsg) -> FrameMsg:
        f = self._feats.get(frame.index)
        k = self._output_intrinsics()
        if f is None or f.cam_from_world is None:
            reason = "not registered" if self.bootstrapped else "before the map was built"
            self.unposed[reason] += 1
            return FrameMsg(frame.index, frame.timestamp_s, frame.image, k, None,
                            frame.source, frame.source_id)
        self.posed += 1
        return FrameMsg(frame.index, frame.timestamp_s, frame.image, k,
                        self._metric_pose(f.cam_from_world), frame.source, frame.source_id)

    # -- registration and triangulation

    def _register(self, f: FrameFeatures) -> bool:
        kis, pids = [], []
        for j, m in f.matches.items():
            other = self._feats.get(j)
            if other is None or other.cam_from_world is None:
                continue
            p = other.point_ids[m[:, 0]]
            keep = p >= 0
            kis.append(m[keep, 1])
            pids.append(p[keep])
        if not kis:
            return False
        ki = np.concatenate(kis)
        pid = np.concatenate(pids)
        # One 3D point per keypoint and one keypoint per 3D point.
        _, first = np.unique(ki, return_index=True)
        ki, pid = ki[first], pid[first]
        _, first = np.unique(pid, return_index=True)
        ki, pid = ki[first], pid[first]
        if len(ki) < self.config.min_inliers:
            return False
        est = self._pc.AbsolutePoseEstimationOptions()
        est.ransac.max_error = self.config.max_error_px
        est.ransac.random_seed = self.config.seed
        result = self._pc.estimate_and_refine_absolute_pose(
            f.keypoints[ki], self._xyz[pid], self._camera, est)
        if result is None:
            return False
        mask = np.asarray(result["inlier_mask"], dtype=bool)
        n = int(result["num_inliers"])
        if n < self.config.min_inliers or n < 0.25 * len(ki):
            return False
        f.cam_from_world = to_4x4(np.asarray(result["cam_from_world"].matrix()))
        f.point_ids[ki[mask]] = pid[mask]
        self._last_inliers = n
        return True

    def _dead_reckon(self, f: FrameFeatures) -> bool:
        """A pose for a tracked frame that registration lost (a fast turn outruns the
        triangulated map): the turn from the tracks it shares with the last registered
        frame (`rotation_from_bearings`), the centre carried on at the velocity of the
        frames before; at most `max_dead_reckoned` frames in a row. The points
        triangulated from it let later frames register again, and the local adjustments
        refine it before it goes out."""
        links = [j for j in f.matches if j in self._feats
                 and self._feats[j].cam_from_world is not None]
        if self.features != "klt" or not links or \
                self._reckoned >= self.config.max_dead_reckoned:
            return False
        last = self._feats[max(links)]
        m = f.matches[last.index]
        kinv = np.linalg.inv(np.asarray(self._camera.calibration_matrix()))
        r, inl = rotation_from_bearings(normalise_pixels(last.keypoints[m[:, 0]], kinv),
                                        normalise_pixels(f.keypoints[m[:, 1]], kinv))
        if inl.sum() < self.config.min_inliers or inl.mean() < 0.5:
            return False
        c = invert_pose(last.cam_from_world)[:3, 3]
        before = [i for i in self._order if i <= last.index - 5
                  and self._feats[i].cam_from_world is not None]
        if before:
            v = (c - invert_pose(self._feats[before[-1]].cam_from_world)[:3, 3]) / \
                (last.index - before[-1])
            c = c + v * (f.index - last.index)
        pose = np.eye(4)
        pose[:3, :3] = r @ last.cam_from_world[:3, :3]
        pose[:3, 3] = -pose[:3, :3] @ c
        f.cam_from_world = pose
        self._reckoned += 1
        self.dead_reckoned += 1
        return True

    def _grow(self, f: FrameFeatures) -> None:
        """Triangulate new points between a registered frame and its registered matches,
        widest baseline first."""
        assert f.cam_from_world is not None
        k = np.asarray(self._camera.calibration_matrix())
        kinv = np.linalg.inv(k)
        center = invert_pose(f.cam_from_world)[:3, 3]
        partners = [j for j in f.matches
                    if j in self._feats and self._feats[j].cam_from_world is not None]
        partners.sort(key=lambda j: -np.linalg.norm(
            invert_pose(self._feats[j].cam_from_world)[:3, 3] - center))
        new_points = []
        for j in partners:
            other = self._feats[j]
            m = f.matches[j]
            free = (other.point_ids[m[:, 0]] < 0) & (f.point_ids[m[:, 1]] < 0)
            m = m[free]
            if len(m) == 0:
                continue
            xj = normalise_pixels(other.keypoints[m[:, 0]], kinv)
            xi = normalise_pixels(f.keypoints[m[:, 1]], kinv)
            pj, pi = other.cam_from_world[:3], f.cam_from_world[:3]
            x = triangulate(pj, pi, xj, xi)
            ok = triangulation_ok(x, k, (pj, other.keypoints[m[:, 0]]),
                                  (pi, f.keypoints[m[:, 1]]),
                                  max_reproj_px=self.config.max_reproj_px,
                                  min_angle_deg=self.config.min_tri_angle_deg)
            if not ok.any():
                continue
            start = len(self._xyz) + sum(len(p) for p in new_points)
            new_points.append(x[ok])
            ids = np.arange(start, start + int(ok.sum()))
            other.point_ids[m[ok, 0]] = ids
            f.point_ids[m[ok, 1]] = ids
        if new_points:
            self._xyz = np.concatenate([self._xyz, *new_points])

    # -- refinement

    def _adjust(self, variable: list[int] | None = None, fixed: list[int] | None = None,
                refine_focal: bool = False) -> None:
        """Bundle adjustment of the `variable` frames' poses and the points they see,
        the `fixed` frames held; by default (local) the last `adjust_window` registered
        frames not yet emitted, the `adjust_fixed_frames` before them fixed."""
        self._since_adjust = 0
        if variable is None:
            held = {fr.index for fr in self._held}
            registered = [i for i in self._order if self._feats[i].cam_from_world is not None]
            n = len(registered)
            first = max(n - self.config.adjust_window, 0)
            while first < n and registered[first] not in held:
                first += 1
            variable = registered[first:]
            fixed = registered[max(first - self.config.adjust_fixed_frames, 0):first]
        fixed = fixed or []
        frames = {i: (self._feats[i].cam_from_world, self._feats[i].keypoints,
                      self._feats[i].point_ids) for i in fixed + variable}
        result = local_bundle_adjust(self._camera, frames, set(fixed), self._xyz,
                                     loss_px=self.config.adjust_loss_px,
                                     outlier_px=self.config.max_error_px,
                                     min_constant=2 if fixed else 0,
                                     refine_focal=refine_focal,
                                     max_iterations=50 if not fixed else 20)
        if result is None:
            return
        self._xyz = self._xyz.copy()
        self._xyz[result.point_ids] = result.xyz
        for i, pose in result.cam_from_world.items():
            self._feats[i].cam_from_world = pose
        for i, bad in result.outliers.items():
            self._feats[i].point_ids[bad] = -1
        self.adjustments += 1

    def _refine(self) -> None:
        window = self._order[-self.config.refine_window:]
        self._verify_links(window)
        rec = self._map(window, False)
        self._since_refine = 0
        self._fail_streak = 0
        if rec is None:
            if "a refinement found no model" not in self.notes:
                self.notes.append("a refinement found no model")
            return
        by_name = {im.name: im for im in rec.images.values() if im.has_pose}
        src, dst = [], []
        for i in window:
            im = by_name.get(f"{i:08d}")
            f = self._feats[i]
            if im is None or f.cam_from_world is None:
                continue
            src.append(invert_pose(to_4x4(np.asarray(im.cam_from_world().matrix()))))
            dst.append(invert_pose(f.cam_from_world))
        if len(src) < 4:
            return
        sim = window_similarity(np.stack(src), np.stack(dst))
        if sim is None:
            self.rejected_refinements += 1
            return  # the new model disagrees with the running one: keep the running one
        s, r, t = sim
        m = np.eye(4)
        m[:3, :3] = s * r
        m[:3, 3] = t
        rec.transform(self._pc.Sim3d(m[:3]))
        self._load_model(rec, window)
        self.refinements += 1

    # -- the stream

    def _new_tracker(self) -> CornerTracker:
        c = self.config
        return CornerTracker(c.klt_max_corners, c.klt_min_distance_px, c.klt_quality,
                             c.klt_fb_max_px)

    @property
    def _link_offsets(self) -> tuple[int, ...]:
        long = self.config.klt_long_offsets if self.features == "klt" else ()
        return tuple(sorted(set(self.config.match_offsets) | set(long)))

    def _watch(self, frame: FrameMsg) -> None:
        """Track corners on an undecided frame: how far they move, how many survive."""
        gray = cv2.cvtColor(frame.image, cv2.COLOR_RGB2GRAY)
        last = self._watched
        points, ids = self._tracker.track(gray)
        self._watched = (points, ids)
        if last is not None and len(last[1]):
            _, a, b = np.intersect1d(last[1], ids, assume_unique=True, return_indices=True)
            moved = float(np.median(np.linalg.norm(points[b] - last[0][a], axis=1))) \
                if len(a) else float("inf")
            self._motion.append((moved, len(a) / len(last[1])))

    def _decide(self) -> list[FrameMsg]:
        """Choose the features from the watched frames; feed the frames waiting."""
        motion = np.array(self._motion) if self._motion else np.array([[np.inf, 0.0]])
        moved, survived = float(np.median(motion[:, 0])), float(np.median(motion[:, 1]))
        track = moved <= self.config.klt_max_motion_px and \
            survived >= self.config.klt_min_survival
        self.features = "klt" if track else "sift"
        self.notes.append(
            f"features: {'tracked corners' if track else 'SIFT matches'} (corners moved "
            f"{moved:.1f} px a frame, {100 * survived:.0f} % survived a frame)")
        self._tracker = self._new_tracker()
        waiting, self._undecided = self._undecided, []
        out: list[FrameMsg] = []
        for frame in waiting:
            out += self._add(frame)
        return out

    def add(self, frame: FrameMsg) -> list[FrameMsg]:
        """Feed one frame; returns the frames whose pose is now decided (in order)."""
        if self._camera is None:
            self._set_camera(frame.intrinsics)
        elif frame.intrinsics != self._intrinsics:
            raise DataError(frame.source or f"frame {frame.index}",
                            "structure from motion needs one camera, but the intrinsics "
                            "changed")
        if self.features is None:
            self._undecided.append(frame)
            self._watch(frame)
            if len(self._undecided) < self.config.auto_frames:
                return []
            return self._decide()
        return self._add(frame)

    def _add(self, frame: FrameMsg) -> list[FrameMsg]:
        with quiet_colmap(self.config.quiet):
            f = self._add_features(frame)
        if not self.bootstrapped:
            self._buffer.append(frame)
            n = len(self._buffer)
            out: list[FrameMsg] = []
            if n >= self.config.bootstrap_frames and \
                    (n - self.config.bootstrap_frames) % self.config.bootstrap_retry_every == 0:
                self._bootstrap()
            if not self.bootstrapped and len(self._buffer) > self.config.max_bootstrap_frames:
                out.append(self._emit(self._buffer.pop(0)))
            return out + self._release()
        with quiet_colmap(self.config.quiet):
            registered = self._register(f)
            if registered:
                self._reckoned = 0
            if registered or self._dead_reckon(f):
                self._grow(f)
                self._fail_streak = 0
                self._since_refine += 1
                self._since_adjust += 1
            else:
                self._fail_streak += 1
            self._held.append(frame)
            thin = self._last_inliers < self.config.thin_inliers and self._since_refine >= 5
            # Before the world is fixed the settle step re-maps everything anyway.
            every = self.config.refine_every
            if self.aligned and ((every and self._since_refine >= every) or thin
                                 or self._fail_streak >= self.config.relocalize_after):
                self._refine()
            elif self.config.adjust_every and self._since_adjust >= self.config.adjust_every:
                self._adjust()
        return self._release()

    def finish(self) -> list[FrameMsg]:
        """End of stream: a last bootstrap try on what is buffered; everything goes out."""
        early = self._decide() if self.features is None else []
        if not self.bootstrapped and len(self._buffer) >= 3:
            self._bootstrap()
        if not self.bootstrapped:
            out = [self._emit(f) for f in self._buffer]
            self._buffer = []
            self.notes.append("structure from motion never built a map")
            return early + out
        return early + self._release(force=True)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
        with contextlib.suppress(Exception):
            self._db.close()
        if self._cleanup is not None:
            self._cleanup()
