"""Ray casting (embreex) of a scene mesh into RGB, z-depth, semantic and instance images.

Primary rays are cast with directions whose camera-frame z component is 1, so the hit
distance embree returns is the z-depth along the optical axis directly (not ray length).
Shading: procedural albedo x (ambient + Lambertian point lights with inverse-square
falloff), hard shadows for the first light, then a camera model: auto exposure, gamma,
vignetting, slight blur (optics and demosaicing) and Gaussian sensor noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from eprecon.data.synthetic.materials import albedo, random_material, surface_uv
from eprecon.data.synthetic.scene import Mesh, Scene, SurfaceTable, points_in_polygon
from eprecon.geometry.camera import Intrinsics

MAX_DEPTH_M = 10.0


@dataclass(frozen=True)
class Light:
    """A point light. position: (3,) metres; color: linear RGB intensity (at 1 m)."""

    position: tuple[float, float, float]
    color: tuple[float, float, float]


@dataclass(frozen=True)
class RenderConfig:
    """Image formation. Each (low, high) pair is a range: a scene draws its value
    uniformly from it (`draw_camera_look`), and every view of the scene uses that value.

    Attributes:
        ambient: ambient light level, a factor of the albedo.
        shadows: cast hard shadows from the first light (one extra ray per pixel).
        noise_sigma: standard deviation of the Gaussian sensor noise, in 8-bit levels.
        vignetting: brightness loss at the image corners, a fraction 0..1.
        blur_sigma_px: standard deviation of the Gaussian blur of the rendered image,
            pixels.
        exposure_target: mean brightness (0..1) auto exposure aims for.
    """

    ambient: tuple[float, float] = (0.15, 0.4)
    shadows: bool = True
    noise_sigma: tuple[float, float] = (1.0, 4.0)
    vignetting: tuple[float, float] = (0.1, 0.35)
    blur_sigma_px: tuple[float, float] = (0.4, 0.9)
    exposure_target: tuple[float, float] = (0.35, 0.5)


@dataclass(frozen=True)
class Rendered:
    """One rendered view.

    Attributes:
        rgb: (H, W, 3) uint8. depth_m: (H, W) float32 z-depth, metres, 0 = no hit.
        semantic: (H, W) uint16 NYU40. instance: (H, W) int32 (0 = stuff / none).
        surface: (H, W) int64 surface index (-1 = no hit).
    """

    rgb: np.ndarray
    depth_m: np.ndarray
    semantic: np.ndarray
    instance: np.ndarray
    surface: np.ndarray


def random_lights(scene: Scene, rng: np.random.Generator) -> tuple[Light, ...]:
    """2-4 point lights below the ceiling inside the room, warm to cool tints."""
    poly = scene.room.polygon
    lo, hi = poly.min(0), poly.max(0)
    area = float(np.prod(hi - lo))
    n = int(np.clip(rng.integers(2, 5), 1, 2 + area // 10))
    lights = []
    while len(lights) < n:
        xy = rng.uniform(lo + 0.3, hi - 0.3)
        if not points_in_polygon(xy[None], poly)[0]:
            continue
        z = scene.room.height - rng.uniform(0.15, 0.6)
        temp = rng.uniform(-1, 1)
        tint = np.array([1.0 + 0.15 * temp, 1.0, 1.0 - 0.2 * temp])
        power = rng.uniform(1.5, 4.0) * (1.6 if not lights else 1.0)
        lights.append(Light((float(xy[0]), float(xy[1]), float(z)),
                            tuple(float(v) for v in tint * power)))
    return tuple(lights)


class Renderer:
    """Casts rays into one scene's mesh; build once per scene, render many views."""

    def __init__(self, scene: Scene, mesh: Mesh, table: SurfaceTable, cfg: RenderConfig
                 ) -> None:
        from embreex import rtcore_scene as rtcs
        from embreex.mesh_construction import TriangleMesh

        self.scene = scene
        self.mesh = mesh
        self.table = table
        self.cfg = cfg
        self.materials = list(scene.materials) or [random_material(np.random.default_rng(0))]
        tri = mesh.vertices[mesh.faces]  # (F, 3, 3)
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        self.face_normal = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        self._embree = rtcs.EmbreeScene()
        TriangleMesh(self._embree, mesh.vertices.astype(np.float32),
                     mesh.faces.astype(np.int32))

    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Closest hits. origins, dirs: (N, 3). Returns prim (N,) int64 (-1 = miss) and
        t (N,) float64 in units of |dir|."""
        res = self._embree.run(np.ascontiguousarray(origins, np.float32),
                               np.ascontiguousarray(dirs, np.float32), output=1)
        return res["primID"].astype(np.int64), res["tfar"].astype(np.float64)

    def shade(self, points: np.ndarray, normals: np.ndarray, surfaces: np.ndarray,
              view_dirs: np.ndarray | None, lights: tuple[Light, ...], ambient: float,
              shadow: np.ndarray | None = None) -> np.ndarray:
        """Linear radiance (N, 3) of surface points (N, 3) with normals (N, 3) (unit).

        Normals are flipped to face the viewer when `view_dirs` (N, 3) is given.
        `shadow`: (N,) bool, True where the first light is blocked.
        """
        if view_dirs is not None:
            flip = (normals * view_dirs).sum(1) > 0
            normals = np.where(flip[:, None], -normals, normals)
        tab = self.table
        uv = surface_uv(points, normals, tab.origin[surfaces], tab.yaw[surfaces])
        mats = tab.material[surfaces]
        alb = np.empty((len(points), 3))
        for m in np.unique(mats):
            sel = mats == m
            alb[sel] = albedo(self.materials[int(m)], uv[sel])
        light = np.full((len(points), 3), ambient)
        for k, lt in enumerate(lights):
            d = np.asarray(lt.position) - points
            r2 = (d * d).sum(1)
            cos = np.clip((normals * d).sum(1) / np.sqrt(np.maximum(r2, 1e-12)), 0, None)
            contrib = cos / (1.0 + r2)
            if k == 0 and shadow is not None:
                contrib = np.where(shadow, 0.0, contrib)
            light += contrib[:, None] * np.asarray(lt.color)[None]
        return alb * light

    def render(self, world_from_cam: np.ndarray, k: Intrinsics, rng: np.random.Generator,
               exposure: float | None = None) -> tuple[Rendered, float]:
        """Render one view.

        Args:
            world_from_cam: (4, 4) float64 pose. k: intrinsics (sets the image size).
            rng: draws this frame's sensor noise.
            exposure: the previous frame's exposure (auto exposure adapts smoothly);
                None for the first frame.
        Returns:
            the `Rendered` view and this frame's exposure.
        """
        h, w = k.height, k.width
        v, u = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64),
                           indexing="ij")
        d_cam = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(u)], -1)
        d_cam = d_cam.reshape(-1, 3)
        rot = world_from_cam[:3, :3]
        eye = world_from_cam[:3, 3]
        dirs = d_cam @ rot.T
        origins = np.broadcast_to(eye, dirs.shape)
        prim, t = self.cast(origins, dirs)
        hit = (prim >= 0) & (t > 0) & (t <= MAX_DEPTH_M)
        depth = np.where(hit, t, 0.0).astype(np.float32)
        surface = np.full(len(prim), -1, dtype=np.int64)
        surface[hit] = self.mesh.face_surface[prim[hit]]
        semantic = np.zeros(len(prim), np.uint16)
        instance = np.zeros(len(prim), np.int32)
        semantic[hit] = self.table.label[surface[hit]]
        instance[hit] = self.table.instance[surface[hit]]

        idx = np.nonzero(hit)[0]
        pts = eye + dirs[idx] * t[idx, None]
        nrm = self.face_normal[prim[idx]]
        vd = dirs[idx]
        flip = (nrm * vd).sum(1) > 0
        nrm = np.where(flip[:, None], -nrm, nrm)
        lights = self.scene.lights
        shadow = None
        if self.cfg.shadows and lights:
            start = pts + nrm * 2e-3
            to_light = np.asarray(lights[0].position) - start
            sp, st = self.cast(start, to_light)
            shadow = (sp >= 0) & (st < 0.999)
        amb = float(self.scene.extras.get("ambient", 0.25))
        rad = self.shade(pts, nrm, surface[idx], None, lights, amb, shadow)
        img = np.zeros((len(prim), 3))
        img[idx] = rad
        img = img.reshape(h, w, 3)

        lum = float(img.mean()) + 1e-6
        target = float(self.scene.extras.get("exposure_target", 0.42))
        want = target / lum
        exp_now = want if exposure is None else exposure * (want / exposure) ** 0.3
        img = img * exp_now
        # Soft highlight roll-off instead of hard clipping, then display gamma.
        img = 1.0 - np.exp(-img * 1.1)
        img = np.clip(img, 0, 1) ** (1 / 2.2)
        vig = float(self.scene.extras.get("vignetting", 0.2))
        r2 = ((u - k.cx) / (w / 2)) ** 2 + ((v - k.cy) / (h / 2)) ** 2
        img = img * (1.0 - vig * r2 / 2.0)[..., None]
        blur = float(self.scene.extras.get("blur_sigma_px", 0.6))
        if blur > 0:
            img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), blur)
        sigma = float(self.scene.extras.get("noise_sigma", 2.0))
        img = img * 255.0 + rng.normal(0.0, sigma, img.shape)
        rgb = np.clip(np.round(img), 0, 255).astype(np.uint8)
        return Rendered(rgb, depth.reshape(h, w), semantic.reshape(h, w),
                        instance.reshape(h, w), surface.reshape(h, w)), float(exp_now)


def draw_camera_look(scene: Scene, rng: np.random.Generator, cfg: RenderConfig) -> dict:
    """Per-scene camera/lighting look (stored in `scene.extras`): ambient, exposure
    target, vignetting, blur and noise levels drawn from the config's ranges."""
    return {
        "ambient": float(rng.uniform(*cfg.ambient)),
        "exposure_target": float(rng.uniform(*cfg.exposure_target)),
        "vignetting": float(rng.uniform(*cfg.vignetting)),
        "blur_sigma_px": float(rng.uniform(*cfg.blur_sigma_px)),
        "noise_sigma": float(rng.uniform(*cfg.noise_sigma)),
    }


def vertex_colors(renderer: Renderer) -> np.ndarray:
    """(V, 4) uint8 RGBA vertex colours of the mesh: albedo lit by the scene's lights
    (no shadows), with the same tone curve as the images, as a scanned mesh bakes in."""
    mesh = renderer.mesh
    vn = np.zeros_like(mesh.vertices)
    fn = renderer.face_normal
    for j in range(3):
        np.add.at(vn, mesh.faces[:, j], fn)
    vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)
    amb = float(renderer.scene.extras.get("ambient", 0.25))
    rad = renderer.shade(mesh.vertices, vn, mesh.vertex_surface, None, renderer.scene.lights,
                         amb)
    lum = float(rad.mean()) + 1e-6
    img = 1.0 - np.exp(-rad * (0.42 / lum) * 1.1)
    img = np.clip(img, 0, 1) ** (1 / 2.2)
    out = np.full((len(rad), 4), 255, np.uint8)
    out[:, :3] = np.clip(np.round(img * 255), 0, 255).astype(np.uint8)
    return out

