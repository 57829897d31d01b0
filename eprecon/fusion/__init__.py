"""The global scene built fragment by fragment: sparse TSDF with semantic and instance ids
(`scene`), and its mesh, extracted incrementally block by block or all at once (`mesh`).

State is explicit: `fuse(state, fragment) -> (state, delta)`,
`update_mesh(cache, state, delta.dirty_blocks) -> cache`; nothing is kept on a module.
"""

from eprecon.fusion.mesh import (
    MeshCache,
    empty_mesh_cache,
    extract_scene_mesh,
    scene_blocks,
    scene_mesh,
    update_mesh,
)
from eprecon.fusion.scene import (
    FragmentResult,
    InstanceInfo,
    InstanceMerges,
    InstanceTable,
    SceneConfig,
    SceneDelta,
    SceneState,
    block_of_keys,
    empty_scene,
    fuse,
)

__all__ = [
    "FragmentResult",
    "InstanceInfo",
    "InstanceMerges",
    "InstanceTable",
    "MeshCache",
    "SceneConfig",
    "SceneDelta",
    "SceneState",
    "block_of_keys",
    "empty_mesh_cache",
    "empty_scene",
    "extract_scene_mesh",
    "fuse",
    "scene_blocks",
    "scene_mesh",
    "update_mesh",
]
