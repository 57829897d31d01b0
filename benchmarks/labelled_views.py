"""A picture of a run's labelled mesh: two rendered viewpoints, coloured by class, beside
two of the input frames, with a legend of the classes it holds.

    python benchmarks/labelled_views.py out/real/folder \
        ../shared/data/7scenes_redkitchen/scene0951_00 --no-frames --out docs/kitchen.jpg

The viewpoints are two of the input's own cameras (a third and two thirds of the way
through), pulled 1.5 m back along their optical axes and raised 0.5 m so that more of the
room is in view; the frames shown are those cameras' images. `--no-frames` leaves the
frames out, for inputs whose images may not be redistributed (7-Scenes).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

SIZE = (480, 360)  # (width, height) of each panel


def render_labels(mesh, k: np.ndarray, world_from_cam: np.ndarray, size: tuple[int, int]
                  ) -> np.ndarray:
    """(H, W, 3) uint8 RGB: the mesh's faces seen from a camera, each in its class colour
    (the majority of its vertices' labels), shaded by the angle to the view; white where
    nothing is hit."""
    from eprecon.eval.raycast import MeshRaycaster, camera_rays
    from pipeline.record.rerun_sink import label_colors

    w, h = size
    origins, dirs = camera_rays(k, world_from_cam, h, w)
    face, _ = MeshRaycaster(mesh).cast(origins, dirs)
    out = np.full((h * w, 3), 255, np.uint8)
    hit = face >= 0
    tri = mesh.faces[face[hit]]
    labels = mesh.labels.astype(np.int64)[tri]
    # A face's class: two or three vertices agreeing, else its first vertex's.
    lab = np.where(labels[:, 1] == labels[:, 2], labels[:, 1], labels[:, 0])
    v = mesh.vertices.astype(np.float64)[tri]
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    d = dirs[hit] / np.linalg.norm(dirs[hit], axis=1, keepdims=True)
    shade = 0.45 + 0.55 * np.abs((n * d).sum(1))
    out[hit] = (label_colors(lab) * shade[:, None]).clip(0, 255).astype(np.uint8)
    return out.reshape(h, w, 3)


def legend(labels: np.ndarray, width: int) -> np.ndarray:
    """A strip naming each class on more than 1 % of the vertices, in its colour, with
    its share of the vertices."""
    from eprecon.data.labels import nyu40_name
    from pipeline.record.rerun_sink import label_colors

    ids, counts = np.unique(labels.astype(np.int64), return_counts=True)
    share = counts / counts.sum()
    items = [(int(i), s) for i, s in sorted(zip(ids, share), key=lambda x: -x[1]) if s > 0.01]
    rows = (len(items) + 3) // 4
    strip = np.full((24 * rows + 8, width, 3), 255, np.uint8)
    for j, (cls, s) in enumerate(items):
        x, y = 10 + (j % 4) * (width // 4), 8 + 24 * (j // 4)
        color = tuple(int(c) for c in label_colors(np.array([cls]))[0])
        cv2.rectangle(strip, (x, y), (x + 16, y + 16), color, -1)
        name = "none" if cls == 0 else nyu40_name(cls)
        cv2.putText(strip, f"{name} {100 * s:.0f}%", (x + 22, y + 14),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return strip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="an eprecon run folder (mesh.ply)")
    parser.add_argument("input", type=Path, help="the dataset folder the run read")
    parser.add_argument("--out", type=Path, default=Path("out/labelled_views.jpg"))
    parser.add_argument("--no-frames", action="store_true",
                        help="the rendered views only, without the input's frames")
    args = parser.parse_args(argv)

    from eprecon.data.readers import open_sequence
    from eprecon.geometry.ply import read_ply

    mesh = read_ply(args.run / "mesh.ply")
    frames = [f for f in open_sequence(args.input, load_depth=False)
              if f.world_from_cam is not None]
    w, h = SIZE
    panels = []
    for frac in (1 / 3, 2 / 3):
        f = frames[int(frac * (len(frames) - 1))]
        pose = np.asarray(f.world_from_cam, np.float64).copy()
        pose[:3, 3] -= 1.5 * pose[:3, 2]  # back along the optical axis
        pose[2, 3] += 0.5
        k = f.intrinsics.resized(w, h).matrix().numpy().astype(np.float64)
        view = render_labels(mesh, k, pose, SIZE)
        if args.no_frames:
            panels.append(view)
        else:
            image = cv2.resize(f.image, SIZE, interpolation=cv2.INTER_AREA)
            panels.append(np.concatenate([image, view], 1))
    if args.no_frames:
        panels = [np.concatenate(panels, 1)]
    picture = np.concatenate([*panels, legend(mesh.labels, panels[0].shape[1])], 0)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), np.ascontiguousarray(picture[..., ::-1]),
                [cv2.IMWRITE_JPEG_QUALITY, 85])
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
