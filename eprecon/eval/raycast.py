"""Depth maps of a triangle mesh seen by pinhole cameras (ray casting).

One ray per pixel centre (OpenCV convention: pixel (u, v) has its centre at (u, v)),
cast from the camera centre in the direction R K^-1 (u, v, 1): its camera-frame z
component is 1, so the hit parameter is the z-depth along the optical axis directly,
which is what depth sensors and `eprecon.geometry.camera.project_points` report.

Backends: embree (embreex; ~50 ms for a 640x480 view of a room) and, where embreex is
not installed, trimesh's ray-triangle test (needs trimesh and rtree; correct but orders
of magnitude slower: only for small images). Without either, `RaycastUnavailable` says
what to install. `MeshRaycaster.backend` says which one is in use.
"""

from __future__ import annotations

import numpy as np

from eprecon.geometry.mesh import Mesh


class RaycastUnavailable(RuntimeError):
    """No ray casting backend can be imported (embreex, or trimesh with rtree)."""


def pixel_directions(k: np.ndarray, height: int, width: int) -> np.ndarray:
    """(H * W, 3) float64 camera-frame directions (x, y, 1) through the pixel centres."""
    k = np.asarray(k, dtype=np.float64)
    v, u = np.meshgrid(np.arange(height, dtype=np.float64),
                       np.arange(width, dtype=np.float64), indexing="ij")
    return np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u)],
                    axis=-1).reshape(-1, 3)


def camera_rays(k: np.ndarray, world_from_cam: np.ndarray, height: int, width: int,
                d_cam: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Ray origins and directions through every pixel centre, row-major.

    Args:
        k: (3, 3) camera matrix of an image of `height` x `width` pixels.
        world_from_cam: (4, 4) pose, OpenCV axes.
        d_cam: `pixel_directions(k, height, width)`, when already computed.
    Returns:
        origin (3,) float64 (the camera centre) and dirs (H * W, 3) float64 whose
        camera-frame z is 1 (so a hit at parameter t has z-depth t).
    """
    k = np.asarray(k, dtype=np.float64)
    pose = np.asarray(world_from_cam, dtype=np.float64)
    if k.shape != (3, 3) or pose.shape != (4, 4):
        raise ValueError(f"k must be (3, 3) and world_from_cam (4, 4), got {k.shape}, "
                         f"{pose.shape}")
    if d_cam is None:
        d_cam = pixel_directions(k, height, width)
    r = pose[:3, :3]
    # Written out rather than d_cam @ r.T: a (N, 3) x (3, 3) BLAS product is no faster and
    # turns erratic (10x slower) when BLAS threads compete for busy cores.
    dirs = d_cam[:, 0:1] * r[:, 0] + d_cam[:, 1:2] * r[:, 1] + d_cam[:, 2:3] * r[:, 2]
    return pose[:3, 3].copy(), dirs


class MeshRaycaster:
    """Closest-hit ray casting into one mesh; build once, render many views.

    Args:
        mesh: the mesh (world metres). A mesh without faces renders as all misses.
        backend: "auto" (embree if importable, else trimesh), "embree" or "trimesh".
    Raises:
        RaycastUnavailable: the requested backend (or, for "auto", both) cannot be
            imported.
    """

    def __init__(self, mesh: Mesh, backend: str = "auto") -> None:
        if backend not in ("auto", "embree", "trimesh"):
            raise ValueError(f"backend must be auto, embree or trimesh, got {backend!r}")
        self.mesh = mesh
        self._embree = None
        self._trimesh = None
        self._dirs: tuple[bytes, np.ndarray] | None = None
        self.backend = ""
        if mesh.num_faces == 0:
            self.backend = "none"
            return
        if backend in ("auto", "embree"):
            try:
                # The ray backends are optional (embreex has x86_64 wheels only, trimesh
                # with rtree is the fallback): each is imported when it is chosen.
                from embreex import rtcore_scene
                from embreex.mesh_construction import TriangleMesh
            except ImportError as err:
                if backend == "embree":
                    raise RaycastUnavailable(f"embreex is not installed: {err}") from None
            else:
                self._embree = rtcore_scene.EmbreeScene()
                TriangleMesh(self._embree, np.ascontiguousarray(mesh.vertices, np.float32),
                             np.ascontiguousarray(mesh.faces, np.int32))
                self.backend = "embree"
                return
        try:
            import rtree  # noqa: F401  (trimesh's ray test builds an rtree of the faces)
            import trimesh
            from trimesh.ray.ray_triangle import RayMeshIntersector
        except ImportError as err:
            raise RaycastUnavailable(
                "rendering meshes to depth needs embreex (pip install embreex), or trimesh "
                f"and rtree; they cannot be imported ({err})") from None
        tm = trimesh.Trimesh(mesh.vertices.astype(np.float64), mesh.faces, process=False)
        self._trimesh = RayMeshIntersector(tm)
        self.backend = "trimesh"

    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Closest hits of rays.

        Args:
            origins: (N, 3) or (3,) float. dirs: (N, 3) float, any length.
        Returns:
            face (N,) int64 (-1 = miss) and t (N,) float64 in units of |dir| (inf = miss).
        """
        dirs = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
        n = dirs.shape[0]
        origins = np.broadcast_to(np.asarray(origins, dtype=np.float64), (n, 3))
        face = np.full(n, -1, dtype=np.int64)
        t = np.full(n, np.inf)
        if n == 0 or self.backend == "none":
            return face, t
        if self._embree is not None:
            res = self._embree.run(np.ascontiguousarray(origins, np.float32),
                                   np.ascontiguousarray(dirs, np.float32), output=1)
            face = res["primID"].astype(np.int64)
            hit = face >= 0
            t[hit] = res["tfar"][hit].astype(np.float64)
            face[~hit] = -1
            return face, t
        tri, ray, loc = self._trimesh.intersects_id(
            np.ascontiguousarray(origins), dirs, multiple_hits=False, return_locations=True)
        if len(ray):
            # t along the (unnormalised) direction: the hit's offset projected on it.
            off = loc - origins[ray]
            t_hit = (off * dirs[ray]).sum(1) / (dirs[ray] ** 2).sum(1)
            # multiple_hits=False keeps one hit per ray, but keep the nearest to be safe.
            order = np.lexsort((t_hit, ray))
            ray, tri, t_hit = ray[order], tri[order], t_hit[order]
            first = np.ones(len(ray), dtype=bool)
            first[1:] = ray[1:] != ray[:-1]
            face[ray[first]] = tri[first]
            t[ray[first]] = t_hit[first]
        return face, t

    def render_depth(self, k: np.ndarray, world_from_cam: np.ndarray, height: int,
                     width: int, max_depth_m: float = np.inf) -> np.ndarray:
        """(H, W) float32 z-depth, metres; 0 where no face is hit within `max_depth_m`."""
        k = np.asarray(k, dtype=np.float64)
        key = k.tobytes() + np.array([height, width]).tobytes()
        if self._dirs is None or self._dirs[0] != key:
            # Sequences share one camera: the pixel directions are computed once.
            self._dirs = (key, pixel_directions(k, height, width))
        origin, dirs = camera_rays(k, world_from_cam, height, width, self._dirs[1])
        face, t = self.cast(origin, dirs)
        ok = (face >= 0) & (t > 0) & (t <= max_depth_m)
        return np.where(ok, t, 0.0).astype(np.float32).reshape(height, width)
