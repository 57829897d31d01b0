"""Tiny on-disk datasets in each supported layout, written by the tests into tmp_path."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from eprecon.geometry.camera import look_at

W, H = 64, 48  # colour
DW, DH = 32, 24  # depth (ScanNet-style: depth smaller than colour)


def frame_color(i: int) -> tuple[int, int, int]:
    """A flat RGB colour that identifies frame i (survives JPEG to within a few levels)."""
    return (20 + 10 * i) % 256, (200 - 9 * i) % 256, (60 + 5 * i) % 256


def write_rgb(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def flat_image(i: int, w: int = W, h: int = H) -> np.ndarray:
    return np.full((h, w, 3), frame_color(i), dtype=np.uint8)


def depth_mm(i: int, w: int = DW, h: int = DH) -> np.ndarray:
    """(h, w) uint16 mm: 1000 + 10 i mm, with a row of zeros (no measurement)."""
    d = np.full((h, w), 1000 + 10 * i, dtype=np.uint16)
    d[0] = 0
    return d


def write_png16(path: Path, values: np.ndarray) -> None:
    """A single-channel png (uint16 or uint8), creating its folder."""
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), values)


def pose(i: int) -> np.ndarray:
    """(4, 4) float64 world_from_cam of frame i: a camera sliding along x, looking at +y."""
    return look_at([0.1 * i, -2.0, 1.5], [0.1 * i, 0.0, 1.0]).numpy()


def write_matrix(path: Path, m: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(" ".join(f"{v:.9g}" for v in row) for row in m) + "\n")


def k4(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0, cx, 0], [0, fy, cy, 0], [0, 0, 1, 0], [0, 0, 0, 1]], float)


# --------------------------------------------------------------------------- ScanNet


SCANNET_K = (60.0, 61.0, 31.5, 23.5)
SCANNET_DK = (30.0, 30.5, 15.5, 11.5)
TSV_HEADER = "id\traw_category\tcategory\tcount\tnyu40id\teigen13id\tnyuClass\tnyu40class"
TSV_ROWS = ["1\twall\twall\t8277\t1\t12\twall\twall",
            "2\tchair\tchair\t4646\t5\t4\tchair\tchair",
            "22\ttv\ttv\t10\t25\t11\ttelevision\ttelevision"]


def make_scannet(root: Path, n: int = 12, layout: str = "folders", labels: bool = False,
                 color_ext: str = "jpg") -> Path:
    """A ScanNet scene with n frames numbered 0..n-1 (not zero-padded)."""
    scene = root / "scene0000_00"
    scene.mkdir(parents=True)
    names = {
        "folders": lambda role, i, ext: f"{role}/{i}.{ext}",
        "flat": lambda role, i, ext: f"frame-{i:06d}.{role}.{ext}",
        "underscore": lambda role, i, ext: f"{role}_{i}.{ext}",
    }[layout]
    for i in range(n):
        write_rgb(scene / names("color", i, color_ext), flat_image(i))
        write_png16(scene / names("depth", i, "png"), depth_mm(i))
        write_matrix(scene / names("pose", i, "txt"), pose(i))
    kdir = scene / "intrinsic" if layout == "folders" else scene
    write_matrix(kdir / "intrinsic_color.txt", k4(*SCANNET_K))
    write_matrix(kdir / "intrinsic_depth.txt", k4(*SCANNET_DK))
    if labels:
        for i in range(n):
            sem = np.zeros((DH * 2, DW * 2), np.uint16)  # label images at 2x depth size
            sem[:, : DW] = 2  # ScanNet id 2 = chair -> NYU40 5
            sem[:, DW:] = 1  # wall -> 1
            sem[0, 0] = 999  # not in the table -> 0
            write_png16(scene / "label-filt" / f"{i}.png", sem)
            inst = np.zeros((DH, DW), np.uint8)
            inst[:, : DW // 2] = i + 1
            write_png16(scene / "instance-filt" / f"{i}.png", inst)
        (root / "scannetv2-labels.combined.tsv").write_text(
            "\n".join([TSV_HEADER, *TSV_ROWS]) + "\n")
    return scene


# --------------------------------------------------------------------------- Redwood


REDWOOD_K = (50.0, 52.0, 31.0, 22.5)


def write_log(path: Path, poses: list[np.ndarray]) -> None:
    lines = []
    for i, m in enumerate(poses):
        lines.append(f"{i} {i} {i + 1}")
        lines += [" ".join(f"{v:.12g}" for v in row) for row in m]
    path.write_text("\n".join(lines) + "\n")


def write_open3d_json(path: Path, fx: float, fy: float, cx: float, cy: float, w: int, h: int
                      ) -> None:
    # Open3D stores the 3x3 matrix column-major.
    k = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], float)
    path.write_text(json.dumps({"width": w, "height": h,
                                "intrinsic_matrix": k.T.reshape(-1).tolist()}))


def make_redwood(root: Path, n: int = 6, camera_json: bool = True) -> Path:
    seq = root / "livingroom"
    for i in range(n):
        write_rgb(seq / "color" / f"{i:05d}.jpg", flat_image(i))
        write_png16(seq / "depth" / f"{i:05d}.png", depth_mm(i, W, H))
    write_log(seq / "traj.log", [pose(i) for i in range(n)])
    if camera_json:
        write_open3d_json(seq / "camera.json", *REDWOOD_K, W, H)
    return seq


# --------------------------------------------------------------------------- TUM


T0 = 1305031102.0


def tum_motion(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Analytic ground truth: position (N, 3) linear in time, rotation about z at 0.5 rad/s.

    Returns positions and (N, 4) quaternions x, y, z, w.
    """
    s = t - T0
    pos = np.stack([0.3 * s, -0.2 * s, 1.0 + 0.1 * s], axis=1)
    half = 0.25 * s
    quat = np.stack([np.zeros_like(s), np.zeros_like(s), np.sin(half), np.cos(half)], axis=1)
    return pos, quat


def tum_matrix(t: float) -> np.ndarray:
    pos, _ = tum_motion(np.array([t]))
    a = 0.5 * (t - T0)
    m = np.eye(4)
    m[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    m[:3, 3] = pos[0]
    return m


def make_tum(root: Path, n: int = 10, name: str = "rgbd_dataset_freiburg1_xyz") -> Path:
    """n colour frames at 30 Hz; depth 3 ms later except frame 4 (60 ms: no match);
    ground truth at 100 Hz with a hole around frame 7 (for n large enough)."""
    seq = root / name
    rgb_t = T0 + 0.1 + np.arange(n) / 30.0
    depth_t = rgb_t + 0.003
    if n > 4:
        depth_t[4] += 0.06
    rgb_lines, depth_lines = ["# color images", "# file: 'x.bag'", "# timestamp filename"], []
    for i in range(n):
        rn, dn = f"rgb/{rgb_t[i]:.6f}.png", f"depth/{depth_t[i]:.6f}.png"
        write_rgb(seq / rn, flat_image(i))
        write_png16(seq / dn, np.full((H, W), 5000 + 100 * i, np.uint16))
        rgb_lines.append(f"{rgb_t[i]:.6f} {rn}")
        depth_lines.append(f"{depth_t[i]:.6f} {dn}")
    (seq / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (seq / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    gt_t = T0 + np.arange(0, int((n / 30.0 + 0.3) * 100)) / 100.0
    hole = np.abs(gt_t - rgb_t[7]) < 0.035 if n > 7 else np.zeros(len(gt_t), bool)
    gt_t = gt_t[~hole]
    pos, quat = tum_motion(gt_t)
    lines = ["# ground truth trajectory", "# timestamp tx ty tz qx qy qz qw"]
    lines += [f"{t:.4f} " + " ".join(f"{v:.9f}" for v in (*p, *q))
              for t, p, q in zip(gt_t, pos, quat)]
    (seq / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    return seq


# --------------------------------------------------------------------------- 7-Scenes


def make_seven_scenes(root: Path, seqs: tuple[str, ...] = ("seq-01",), n: int = 4) -> Path:
    scene = root / "chess"
    for s, seq in enumerate(seqs):
        for i in range(n):
            base = scene / seq / f"frame-{i:06d}"
            write_rgb(Path(f"{base}.color.png"), flat_image(i + 10 * s))
            d = depth_mm(i, W, H)
            d[1] = 65535
            write_png16(Path(f"{base}.depth.png"), d)
            write_matrix(Path(f"{base}.pose.txt"), pose(i + 10 * s))
    return scene


# --------------------------------------------------------------------------- video


def make_video(path: Path, n: int = 8, fps: float = 10.0) -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (W, H))
    assert writer.isOpened()
    for i in range(n):
        writer.write(cv2.cvtColor(flat_image(i), cv2.COLOR_RGB2BGR))
    writer.release()
    return path
