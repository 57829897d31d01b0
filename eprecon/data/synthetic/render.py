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
        photometric: a real camera's and room's looks on top (`Photometric`), None: off
            (the images as the presets without it have always been).
    """

    ambient: tuple[float, float] = (0.15, 0.4)
    shadows: bool = True
    noise_sigma: tuple[float, float] = (1.0, 4.0)
    vignetting: tuple[float, float] = (0.1, 0.35)
    blur_sigma_px: tuple[float, float] = (0.4, 0.9)
    exposure_target: tuple[float, float] = (0.35, 0.5)
    photometric: Photometric | None = None


@dataclass(frozen=True)
class Photometric:
    """What a phone or a webcam in a real room adds to the image, randomised per scene
    (ranges) or per frame (drifts, blur, compression), so that a model trained on the
    generator does not learn one camera's look.

    Attributes:
        white_balance: per-scene gains of the red and blue channels (green 1), drawn from
            1 +- this: a camera's white balance set for another light.
        white_balance_drift: per-frame random-walk step of those gains (auto white
            balance that hunts).
        gamma: the display gamma's range (sRGB ~2.2; cameras' tone curves differ).
        specular: the range of a per-scene specular strength (Blinn-Phong highlights of
            every light on every surface, shininess `shininess`): glossy floors, tables
            and cabinet fronts.
        shininess: the Blinn-Phong exponent.
        motion_blur_px: per frame, a linear blur of up to this many pixels in a random
            direction (a hand-held camera's shake during the exposure).
        jpeg_quality: per frame, JPEG compression at a quality drawn from this range.
    """

    white_balance: float = 0.12
    white_balance_drift: float = 0.004
    gamma: tuple[float, float] = (1.8, 2.6)
    specular: tuple[float, float] = (0.0, 0.5)
    shininess: float = 40.0
    motion_blur_px: float = 4.0
    jpeg_quality: tuple[int, int] = (55, 95)

    def __post_init__(self) -> None:
        if not (0 <= self.white_balance < 1 and self.white_balance_drift >= 0
                and 0 < self.gamma[0] <= self.gamma[1] and 0 <= self.specular[0]
                <= self.specular[1] and self.shininess > 0 and self.motion_blur_px >= 0
                and 1 <= self.jpeg_quality[0] <= self.jpeg_quality[1] <= 100):
            raise ValueError(f"Photometric: a value out of range in {self}")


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
        # embreex has x86_64 wheels only: imported where a renderer is built.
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
               exposure: float | None = None, gains: np.ndarray | None = None
               ) -> tuple[Rendered, float]:
        """Render one view.

        Args:
            world_from_cam: (4, 4) float64 pose. k: intrinsics (sets the image size).
            rng: draws this frame's sensor noise.
            exposure: the previous frame's exposure (auto exposure adapts smoothly);
                None for the first frame.
            gains: (3,) this frame's white-balance gains (`Photometric`; None: none).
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
        spec = float(self.scene.extras.get("specular", 0.0))
        if spec > 0 and self.cfg.photometric is not None:
            rad = rad + spec * self.highlights(pts, nrm, -vd, lights, shadow,
                                               self.cfg.photometric.shininess)
        img = np.zeros((len(prim), 3))
        img[idx] = rad
        img = img.reshape(h, w, 3)

        lum = float(img.mean()) + 1e-6
        target = float(self.scene.extras.get("exposure_target", 0.42))
        want = target / lum
        exp_now = want if exposure is None else exposure * (want / exposure) ** 0.3
        img = img * exp_now
        if gains is not None:
            img = img * np.asarray(gains, np.float64)[None, None]
        # Soft highlight roll-off instead of hard clipping, then display gamma.
        img = 1.0 - np.exp(-img * 1.1)
        img = np.clip(img, 0, 1) ** (1 / float(self.scene.extras.get("gamma", 2.2)))
        vig = float(self.scene.extras.get("vignetting", 0.2))
        r2 = ((u - k.cx) / (w / 2)) ** 2 + ((v - k.cy) / (h / 2)) ** 2
        img = img * (1.0 - vig * r2 / 2.0)[..., None]
        blur = float(self.scene.extras.get("blur_sigma_px", 0.6))
        if blur > 0:
            img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), blur)
        sigma = float(self.scene.extras.get("noise_sigma", 2.0))
        noise = rng.normal(0.0, sigma, img.shape)
        photo = self.cfg.photometric
        if photo is not None:
            # Drawn after the noise, so that the noise is the same as without the effects.
            img = motion_blur(img, float(rng.uniform(0.0, photo.motion_blur_px)),
                              float(rng.uniform(0.0, np.pi)))
        rgb = np.clip(np.round(img * 255.0 + noise), 0, 255).astype(np.uint8)
        if photo is not None:
            rgb = jpeg(rgb, int(rng.integers(photo.jpeg_quality[0], photo.jpeg_quality[1] + 1)))
        return Rendered(rgb, depth.reshape(h, w), semantic.reshape(h, w),
                        instance.reshape(h, w), surface.reshape(h, w)), float(exp_now)


    def highlights(self, points: np.ndarray, normals: np.ndarray, to_eye: np.ndarray,
                   lights: tuple[Light, ...], shadow: np.ndarray | None,
                   shininess: float) -> np.ndarray:
        """(N, 3) Blinn-Phong specular radiance of unit `normals` (N, 3) at `points`
        (N, 3), seen along `to_eye` (N, 3, any length), the first light's shadowed."""
        eye = to_eye / np.maximum(np.linalg.norm(to_eye, axis=1, keepdims=True), 1e-12)
        out = np.zeros((len(points), 3))
        for k, lt in enumerate(lights):
            d = np.asarray(lt.position) - points
            r2 = (d * d).sum(1)
            half = d / np.sqrt(r2)[:, None] + eye
            half /= np.maximum(np.linalg.norm(half, axis=1, keepdims=True), 1e-12)
            term = np.clip((normals * half).sum(1), 0.0, 1.0) ** shininess / (1.0 + r2)
            if k == 0 and shadow is not None:
                term = np.where(shadow, 0.0, term)
            out += term[:, None] * np.asarray(lt.color)[None]
        return out


def motion_blur(img: np.ndarray, length_px: float, angle_rad: float) -> np.ndarray:
    """(H, W, 3) float image blurred along a line of `length_px` at `angle_rad` (a box
    kernel; under 1 px: unchanged)."""
    if length_px < 1.0:
        return img
    size = int(np.ceil(length_px)) | 1
    kernel = np.zeros((size, size), np.float32)
    c = size // 2
    for t in np.linspace(-length_px / 2, length_px / 2, 4 * size):
        x = round(float(c + t * np.cos(angle_rad)))
        y = round(float(c + t * np.sin(angle_rad)))
        kernel[np.clip(y, 0, size - 1), np.clip(x, 0, size - 1)] += 1.0
    kernel /= kernel.sum()
    return cv2.filter2D(img.astype(np.float32), -1, kernel, borderType=cv2.BORDER_REFLECT)


def jpeg(rgb: np.ndarray, quality: int) -> np.ndarray:
    """(H, W, 3) uint8 RGB through JPEG compression at `quality` (1-100) and back."""
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]),
                           [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1].copy()


def draw_photometric(rng: np.random.Generator, photo: Photometric) -> dict:
    """Per-scene values of `Photometric` (stored in `scene.extras`): white-balance gains
    (red, blue), gamma, specular strength."""
    return {
        "white_balance": [float(rng.uniform(1 - photo.white_balance, 1 + photo.white_balance)),
                          float(rng.uniform(1 - photo.white_balance, 1 + photo.white_balance))],
        "gamma": float(rng.uniform(*photo.gamma)),
        "specular": float(rng.uniform(*photo.specular)),
    }


def white_balance_gains(scene: Scene, photo: Photometric | None, rng: np.random.Generator,
                        previous: np.ndarray | None) -> np.ndarray | None:
    """(3,) this frame's white-balance gains: the scene's, drifting by a random walk from
    the previous frame's; None without `photo`."""
    if photo is None or "white_balance" not in scene.extras:
        return None
    r, b = scene.extras["white_balance"]
    base = np.array([r, 1.0, b])
    if previous is None:
        return base
    step = rng.normal(0.0, photo.white_balance_drift, 3) * np.array([1.0, 0.0, 1.0])
    # The walk is pulled back towards the scene's gains, so that it does not wander off.
    return previous + step + 0.05 * (base - previous)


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

