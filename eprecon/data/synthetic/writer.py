"""Output in ScanNet's exported layout, plus the generator's exact `scene.json`.

    sceneNNNN_00/
        color/{i}.jpg  depth/{i}.png (uint16 mm, 0 = none)  pose/{i}.txt (world_from_cam)
        label/{i}.png (uint16 NYU40)  instance/{i}.png (uint16, 0 = stuff/none)
        intrinsic/intrinsic_color.txt  intrinsic/intrinsic_depth.txt  (4x4)
        sceneNNNN_00_vh_clean_2.ply  sceneNNNN_00_vh_clean_2.labels.ply
        sceneNNNN_00.aggregation.json  sceneNNNN_00_vh_clean_2.0.010000.segs.json
        video.mp4  scene.json
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np
from plyfile import PlyData, PlyElement

from eprecon.data.labels import nyu40_name
from eprecon.data.synthetic.materials import Material
from eprecon.data.synthetic.render import Light
from eprecon.data.synthetic.scene import Mesh, Part, Room, Scene, SceneObject, SurfaceTable
from eprecon.geometry.camera import Intrinsics

JPEG_QUALITY = 90


def scene_name(scene_index: int) -> str:
    return f"scene{scene_index:04d}_00"


def write_matrix(path: Path, m: np.ndarray) -> None:
    """A 4x4 matrix as ScanNet writes it: one row per line, space separated."""
    path.write_text("\n".join(" ".join(f"{v:.9g}" for v in row) for row in m) + "\n")


def intrinsic_matrix(k: Intrinsics) -> np.ndarray:
    out = np.eye(4)
    out[0, 0], out[1, 1], out[0, 2], out[1, 2] = k.fx, k.fy, k.cx, k.cy
    return out


def write_frame(root: Path, i: int, rgb: np.ndarray, depth_m: np.ndarray,
                semantic: np.ndarray, instance: np.ndarray, world_from_cam: np.ndarray) -> None:
    """One frame's files. rgb (H, W, 3) uint8; depth_m (H, W) float32 metres;
    semantic (H, W) uint16; instance (H, W) int32; world_from_cam (4, 4) float64."""
    cv2.imwrite(str(root / "color" / f"{i}.jpg"), rgb[..., ::-1],
                [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    mm = np.where((depth_m > 0) & (depth_m <= 10.0), np.round(depth_m * 1000.0), 0)
    cv2.imwrite(str(root / "depth" / f"{i}.png"), mm.astype(np.uint16))
    cv2.imwrite(str(root / "label" / f"{i}.png"), semantic.astype(np.uint16))
    cv2.imwrite(str(root / "instance" / f"{i}.png"), instance.astype(np.uint16))
    write_matrix(root / "pose" / f"{i}.txt", world_from_cam)


def make_dirs(root: Path) -> None:
    for sub in ("color", "depth", "pose", "label", "instance", "intrinsic"):
        (root / sub).mkdir(parents=True, exist_ok=True)


def write_mesh(root: Path, name: str, mesh: Mesh, table: SurfaceTable, rgba: np.ndarray
               ) -> None:
    """The coloured mesh, its per-vertex NYU40 labels, segments and the aggregation."""
    v = mesh.vertices.astype(np.float32)
    vert = np.empty(len(v), dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1"),
                                   ("green", "u1"), ("blue", "u1"), ("alpha", "u1")])
    vert["x"], vert["y"], vert["z"] = v[:, 0], v[:, 1], v[:, 2]
    vert["red"], vert["green"], vert["blue"], vert["alpha"] = rgba.T
    faces = np.empty(len(mesh.faces), dtype=[("vertex_indices", "i4", (3,))])
    faces["vertex_indices"] = mesh.faces.astype(np.int32)
    face_el = PlyElement.describe(faces, "face")
    PlyData([PlyElement.describe(vert, "vertex"), face_el]).write(
        str(root / f"{name}_vh_clean_2.ply"))
    lab = np.empty(len(v), dtype=[*vert.dtype.descr, ("label", "u2")])
    for f in vert.dtype.names:
        lab[f] = vert[f]
    lab["label"] = table.label[mesh.vertex_surface].astype(np.uint16)
    PlyData([PlyElement.describe(lab, "vertex"), face_el]).write(
        str(root / f"{name}_vh_clean_2.labels.ply"))
    segs = {"sceneId": name, "segIndices": mesh.vertex_segment.tolist()}
    (root / f"{name}_vh_clean_2.0.010000.segs.json").write_text(json.dumps(segs))
    # One segGroup per object id (things first, then walls, floor, ceiling).
    seg_obj = np.zeros(int(mesh.vertex_segment.max()) + 1, dtype=np.int64)
    seg_obj[mesh.vertex_segment] = table.object_id[mesh.vertex_surface]
    seg_lab = np.zeros_like(seg_obj)
    seg_lab[mesh.vertex_segment] = table.label[mesh.vertex_surface]
    groups = []
    for oid in np.unique(seg_obj):
        segments = np.nonzero(seg_obj == oid)[0]
        label = int(seg_lab[segments[0]])
        groups.append({"id": int(oid), "objectId": int(oid), "segments": segments.tolist(),
                       "label": nyu40_name(label)})
    agg = {"sceneId": name, "appId": "eprecon.synthetic", "segGroups": groups,
           "segmentsFile": f"{name}_vh_clean_2.0.010000.segs.json"}
    (root / f"{name}.aggregation.json").write_text(json.dumps(agg))


def write_video(path: Path, frames_rgb: list[np.ndarray] | None, paths: list[Path] | None = None
                ) -> None:
    """video.mp4 (mp4v, 30 fps) of the colour frames (given, or read back from `paths`)."""
    first = frames_rgb[0] if frames_rgb else cv2.imread(str(paths[0]))[..., ::-1]
    h, w = first.shape[:2]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (w, h))
    try:
        items = frames_rgb if frames_rgb is not None else paths
        for it in items:
            img = it[..., ::-1] if isinstance(it, np.ndarray) else cv2.imread(str(it))
            vw.write(np.ascontiguousarray(img))
    finally:
        vw.release()


# ---------------------------------------------------------------------------------------
# scene.json
# ---------------------------------------------------------------------------------------

def scene_to_json(scene: Scene, intrinsics: Intrinsics, frames: int) -> dict:
    """The exact description: room, parts, objects, materials, lights, provenance."""
    extras = {k: v for k, v in scene.extras.items() if k != "blockers"}
    return {
        "generator": "eprecon.data.synthetic",
        "version": scene.version,
        "seed": scene.seed,
        "scene_index": scene.scene_index,
        "preset": scene.preset,
        "frames": frames,
        "units": "metres; z up, floor at z = 0; yaw radians about +z",
        "instance_convention": ("things: instance >= 1, object_id = instance - 1; wall, "
                                "floor, ceiling: instance 0 (stuff) in images"),
        "room": {"polygon": scene.room.polygon.tolist(), "height": scene.room.height,
                 "wall_material": scene.room.wall_material,
                 "floor_material": scene.room.floor_material,
                 "ceiling_material": scene.room.ceiling_material},
        "parts": [asdict(p) for p in scene.parts],
        "objects": [asdict(o) for o in scene.objects],
        "materials": [asdict(m) for m in scene.materials],
        "lights": [asdict(lt) for lt in scene.lights],
        "intrinsics": asdict(intrinsics),
        "extras": extras,
    }


def load_scene(path: str | Path) -> Scene:
    """A `Scene` from a `scene.json` written by the generator (exact round trip)."""
    d = json.loads(Path(path).read_text())
    r = d["room"]
    room = Room(np.array(r["polygon"], dtype=np.float64), float(r["height"]),
                int(r["wall_material"]), int(r["floor_material"]), int(r["ceiling_material"]))
    parts = tuple(Part(p["kind"], tuple(p["center"]), tuple(p["size"]), p["yaw"], p["label"],
                       p["instance"], p["object_id"], p["material"]) for p in d["parts"])
    objects = tuple(SceneObject(**o) for o in d["objects"])
    mats = tuple(Material(m["pattern"], tuple(m["color_a"]), tuple(m["color_b"]), m["scale"],
                          m["angle"], m["contrast"], m["seed"]) for m in d["materials"])
    lights = tuple(Light(tuple(lt["position"]), tuple(lt["color"])) for lt in d["lights"])
    return Scene(room, parts, objects, mats, lights, d["seed"], d["scene_index"], d["preset"],
                 d["version"], dict(d.get("extras", {})))


def finite_json(obj: dict) -> str:
    """JSON text; refuses NaN/inf so files stay standard JSON."""
    return json.dumps(obj, indent=1, allow_nan=False)
