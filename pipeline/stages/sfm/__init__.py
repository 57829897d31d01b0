"""Incremental structure from motion (`IncrementalSfm`, pycolmap), streaming: every
frame in, the frames whose pose is decided out:

1. features of each frame, linked to a few earlier frames, in a COLMAP database in a
   work folder. Either corners tracked from frame to frame (`CornerTracker`: pyramidal
   Lucas-Kanade with a forward-backward check, new corners where tracks are thin), a
   frame's links being the tracks it shares with each earlier frame; or SIFT
   descriptors matched (mutual nearest neighbours + ratio test). Tracking holds on weak
   and repetitive texture (a tiled floor, a plain wall) where descriptor matching
   confuses look-alike corners, as long as frames move little (video); SIFT copes with
   frames far apart (a subsampled sequence). By default (`features="auto"`) the first
   frames' corner motion decides. Links are checked by pycolmap's two-view
   verification when the mapper may need them: SIFT links, and every link until the
   world is fixed (the settle step re-maps those frames), as they come; tracked links
   after that only for a re-mapping (each check costs ~35 ms; a frame's checks run on
   `num_threads` threads, written to the database in order);
2. bootstrap: once `bootstrap_frames` (12) frames are in, pycolmap's incremental mapper
   builds a first map from them (retried as frames arrive);
3. register: each new frame's pose from 2D-3D matches against the map
   (`estimate_and_refine_absolute_pose`), then new points are triangulated against
   earlier frames, so the map grows with the camera. A tracked frame that fails (a fast
   turn outruns the triangulated map) is posed by its turn against the last registered
   frame and the velocity before it, up to `max_dead_reckoned` frames in a row;
4. adjust: every `adjust_every` registered frames a local bundle adjustment
   (`pipeline.stages.sfm.bundle`, pycolmap's Ceres adjuster) refines the last frames
   not yet emitted and the points they see, the frames before them held fixed; a
   frame goes out `emit_lag` frames after it came in, so it is adjusted first;
5. settle: when `align_frames` (24) frames are registered and the map holds a floor
   plane (or `floor_wait_frames` have waited for one), all of them are re-mapped with
   bundle adjustment (and the focal length, when the intrinsics were a guess), and the
   world is fixed (below); only then do the first frames go out;
6. re-map: after a run of failed registrations, when registrations get thin, or every
   `refine_every` frames if set, the mapper re-maps the last `refine_window` frames and
   the new map is aligned onto the running one (a similarity: the rotation from the
   shared cameras' orientations, scale and shift from their centres).
Monocular SfM has neither scale nor gravity. Gravity (`eprecon.geometry.floor.fit_floor`):
the direction the cameras' x axes are perpendicular to (little roll), walls are parallel
to and floors and tables are perpendicular to (planes found by sequential RANSAC). The
floor is the lowest horizontal plane with nothing under it, else the lowest map points.
+z becomes up, z = 0 the floor, and the scale puts the cameras' median height at
`camera_height_m` (1.5 m), unless `scale` (metres per SfM unit) is given. That
similarity is fixed for the rest of the run, so poses already sent downstream stay
consistent. `scale_from`, `up_from` and `notes` record which of these was used.

Poses are emitted once and never revised (later stages have already used them); local
adjustments and re-maps only improve the poses of frames still to come. Cost on 2 CPU
cores, 640x480 (2026-12-24, AMD EPYC): 0.15-0.25 s a frame once the world is fixed
(corner tracking ~65 ms, registration ~16 ms, a local adjustment 0.1-0.45 s every 4th
frame), plus the settle step's re-map (seconds to a minute, once) and any re-maps after
failures; the work database grows by ~0.1-0.3 MB per frame (features), in a temporary
folder removed by `close()`.
"""

from pipeline.stages.sfm.config import SfmConfig
from pipeline.stages.sfm.incremental import IncrementalSfm

__all__ = ["IncrementalSfm", "SfmConfig"]
