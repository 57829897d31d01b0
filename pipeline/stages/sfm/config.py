"""The options of structure from motion (`pipeline.stages.sfm`)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class SfmConfig:
    """Incremental structure from motion.

    Attributes:
        bootstrap_frames: frames gathered before the first map is tried.
        bootstrap_retry_every: frames between further tries while there is no map.
        max_bootstrap_frames: frames held while there is no map; beyond, the oldest go
            out without a pose (the map then starts later in the video).
        min_bootstrap_registered: frames a first map must hold.
        align_frames: registered frames the map holds before gravity, floor and scale
            are fixed (frames are held until then: a bigger map, a better floor).
        floor_wait_frames: frames held, beyond `align_frames`, while the map has no floor
            plane (a walk that starts facing a wall): the floor gives the scale (the
            camera height above it), and the lowest map points, the fallback, may be a
            metre above it. floor_check_every: frames between looks for the floor;
            floor_min_points: map points a floor plane needs to end the wait.
        adjust_every: registered frames between local bundle adjustments (0: none);
            adjust_window: the most recent registered frames one refines (those not
            emitted yet); adjust_fixed_frames: the frames before them, held fixed (they
            keep the map's gauge and scale where the emitted poses put it);
            adjust_loss_px: the adjustment's Cauchy loss scale, pixels.
        emit_lag: frames a registered frame waits before it goes out, so that local
            adjustments refine it first (latency: this many frames of video).
        settle: how the first frames are re-adjusted before the world is fixed:
            "remap" (pycolmap's mapper from scratch on them, which also registers
            frames that streaming registration lost) or "bundle" (one bundle adjustment
            of everything so far: faster by tens of seconds, keeps what was lost).
        refine_every: registered frames between refinements (re-mapping the recent
            window with pycolmap's mapper; 0: only after failures).
        refine_window: frames re-mapped by a refinement (the most recent).
        max_dead_reckoned: tracked frames in a row that may be posed by their turn and
            the last velocity when registration fails (a look-around outruns the map).
        relocalize_after: failed registrations in a row that trigger a refinement.
        match_offsets: earlier frames (by distance) each frame is matched against.
        features: "klt" (tracked corners), "sift" (matched descriptors) or "auto":
            corners are tracked through the first `auto_frames` frames, and the run
            tracks when they moved at most `klt_max_motion_px` a frame (median) and at
            least `klt_min_survival` of them survived each frame, else matches SIFT
            (frames far apart: a subsampled sequence, a fast pan).
        klt_max_corners: tracked corners per frame; klt_min_distance_px: between new
            corners; klt_quality: corner strength relative to the frame's best;
            klt_fb_max_px: forward-backward disagreement a track survives.
            klt_long_offsets: further earlier frames a tracked frame is linked to through
                its tracks, for registration and triangulation only (not verified, not
                given to the mapper): a turning camera sees new surface with too little
                parallax to triangulate it from its near neighbours.
        max_features: SIFT features per frame; peak_threshold: SIFT's (lower finds more
            on weak texture); max_image_size: longer side features are computed at;
            upsample: detect on a 2x upsampled first octave too (finer, 4x slower);
            upsample_bootstrap: do so for the frames of the first map only.
        fast_mapping: fewer and shorter bundle adjustments in the mapper.
        min_inliers: 2D-3D inliers for a registration.
        max_error_px: RANSAC threshold of registration, pixels.
        max_reproj_px: triangulated points must reproject this well in both views.
        min_tri_angle_deg: triangulation angle of a new point.
        thin_inliers: a registration with fewer inliers means the map is thinning out
            ahead of the camera: refine early (at least 5 frames after the last).
        floor_inlier_frac: plane distance threshold, as a fraction of the median
            camera-to-point distance.
        num_threads: pycolmap threads (the mapper's, and the two-view checks' of a frame's
            links); seed: its random seed.
        quiet: keep pycolmap's own log lines (glog, on stderr) off the terminal.
    """

    bootstrap_frames: int = 12
    bootstrap_retry_every: int = 4
    max_bootstrap_frames: int = 48
    min_bootstrap_registered: int = 5
    align_frames: int = 24
    floor_wait_frames: int = 120
    floor_check_every: int = 5
    floor_min_points: int = 150
    adjust_every: int = 4
    adjust_window: int = 10
    adjust_fixed_frames: int = 8
    adjust_loss_px: float = 2.0
    emit_lag: int = 6
    settle: str = "remap"
    refine_every: int = 0
    refine_window: int = 60
    max_dead_reckoned: int = 30
    relocalize_after: int = 8
    match_offsets: tuple[int, ...] = (1, 2, 3, 4, 6, 9)
    features: str = "auto"
    auto_frames: int = 6
    klt_max_motion_px: float = 20.0
    klt_min_survival: float = 0.8
    klt_max_corners: int = 1500
    klt_min_distance_px: int = 8
    klt_quality: float = 0.003
    klt_fb_max_px: float = 2.0
    klt_long_offsets: tuple[int, ...] = (13, 18, 25)
    max_features: int = 2048
    peak_threshold: float = 0.002
    max_image_size: int = 1024
    upsample: bool = False
    upsample_bootstrap: bool = False
    fast_mapping: bool = True
    min_inliers: int = 25
    max_error_px: float = 4.0
    max_reproj_px: float = 3.0
    min_tri_angle_deg: float = 1.5
    thin_inliers: int = 120
    floor_inlier_frac: float = 0.015
    num_threads: int = 2
    seed: int = 0
    quiet: bool = True
