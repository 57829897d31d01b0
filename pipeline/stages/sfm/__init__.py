"""Incremental structure from motion (`IncrementalSfm`, pycolmap), streaming: every
frame in, the frames whose pose is decided out:

1. features of each frame, linked to a few earlier frames and checked by pycolmap's
   two-view verification, stored in a COLMAP database in a work folder. Either corners
   tracked from frame to frame (`CornerTracker`: pyramidal Lucas-Kanade with a
   forward-backward check, new corners where tracks are thin), a frame's links being
   the tracks it shares with each earlier frame; or SIFT descriptors matched (mutual
   nearest neighbours + ratio test). Tracking holds on weak and repetitive texture (a
   tiled floor, a plain wall) where descriptor matching confuses look-alike corners,
   as long as frames move little (video); SIFT copes with frames far apart (a
   subsampled sequence). By default (`features="auto"`) the first frames' corner
   motion decides;
2. bootstrap: once `bootstrap_frames` (12) frames are in, pycolmap's incremental mapper
   builds a first map from them (retried as frames arrive);
3. register: each new frame's pose from 2D-3D matches against the map
   (`estimate_and_refine_absolute_pose`), then new points are triangulated against
   earlier frames, so the map grows with the camera;
4. settle: when `align_frames` (24) frames are registered and the map holds a floor
   plane (or `floor_wait_frames` have waited for one), all of them are re-mapped with
   bundle adjustment (and the focal length, when the intrinsics were a guess), and the
   world is fixed (below); only then do the first frames go out;
5. refine: every `refine_every` registered frames, when registrations get thin, or
   after a run of failures, the mapper re-maps the last `refine_window` frames and the
   new map is aligned onto the running one (a similarity: the rotation from the shared
   cameras' orientations, scale and shift from their centres).
Monocular SfM has neither scale nor gravity. Gravity (`eprecon.geometry.floor.fit_floor`):
the direction the cameras' x axes are perpendicular to (little roll), walls are parallel
to and floors and tables are perpendicular to (planes found by sequential RANSAC). The
floor is the lowest horizontal plane with nothing under it, else the lowest map points.
+z becomes up, z = 0 the floor, and the scale puts the cameras' median height at
`camera_height_m` (1.5 m), unless `scale` (metres per SfM unit) is given. That
similarity is fixed for the rest of the run, so poses already sent downstream stay
consistent. `scale_from`, `up_from` and `notes` record which of these was used.

Poses are emitted once and never revised (later stages have already used them);
refinement only improves the poses of frames still to come. Cost on 2 CPU cores: about
0.3-0.45 s per 640x480 frame (tracked corners or SIFT alike) plus a few seconds per
refinement; the work database grows by ~0.1-0.3 MB per frame (features), in a
temporary folder removed by `close()`.
"""

from pipeline.stages.sfm.config import SfmConfig
from pipeline.stages.sfm.incremental import IncrementalSfm

__all__ = ["IncrementalSfm", "SfmConfig"]
