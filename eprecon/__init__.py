"""EPRecon: panoptic 3D reconstruction from posed monocular video.

Layers, each importing only those below it: `geometry` (cameras, voxel grids, sparse
tensors, TSDF, meshes) <- `data` <- `model` <- `fusion` / `eval` / `train`. This package
never imports the streaming runtime (`pipeline`), rerun or mcap.
"""

__version__ = "0.1.0"
