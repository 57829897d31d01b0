"""MCAP recording of a run: Foxglove well-known schemas plus exact tensors of every stage.

Viewers (Foxglove, `rerun mcap`) see the camera (`foxglove.CompressedImage`,
`foxglove.CameraCalibration`, `foxglove.FrameTransform` world -> camera), voxel sets
(`foxglove.PointCloud`) and the mesh, FBV and instance boxes (`foxglove.SceneUpdate`).

Exact tensors: every stage output is one `eprecon.TensorSet` message on the stage's topic
(`paths.tensor_topic`): {index, kind ("frame" / "fragment"), timestamp_s, repeated
Tensor {name, dtype (numpy's dtype.str, little-endian, e.g. "<f4"), shape, data (C-order
bytes), sha256 (hex of data)}}. The protobuf schema is built at runtime with
`descriptor_pb2` and stored in the file, so any protobuf reader decodes it;
`pipeline.record.mcap_read.read_tensors` verifies every checksum.

Durability: the file is chunked (zstd) and indexed; `flush()` (called once per fragment
by the recorder) closes the open chunk and writes it out, so a killed run leaves a file
whose every chunk up to the last flush is complete. Such a file has no summary;
`read_tensors` then scans it linearly and stops at the cut.

Message log times are capture times (timestamp_s in ns), not wall-clock times, so a
recording replays in capture time and two runs write the same messages.
"""

from __future__ import annotations

import errno
import hashlib
import logging
import os
import threading
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.CubePrimitive_pb2 import CubePrimitive
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.TriangleListPrimitive_pb2 import TriangleListPrimitive
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import register_schema

from eprecon.data.labels import class_colors
from eprecon.geometry.mesh import Mesh
from eprecon.geometry.volume import VoxelGrid
from pipeline.messages import FrameMsg
from pipeline.record import paths

_FD = descriptor_pb2.FieldDescriptorProto


def build_tensor_messages() -> tuple[type, type]:
    """The (Tensor, TensorSet) protobuf classes, built from a descriptor at runtime.

    Each call builds them in a fresh descriptor pool (no process-wide registration).
    """
    fdp = descriptor_pb2.FileDescriptorProto(name="eprecon/tensor.proto",
                                             package=paths.TENSOR_PACKAGE, syntax="proto3")
    tensor = fdp.message_type.add(name="Tensor")
    for number, (name, kind, label) in enumerate((
            ("name", _FD.TYPE_STRING, _FD.LABEL_OPTIONAL),
            ("dtype", _FD.TYPE_STRING, _FD.LABEL_OPTIONAL),
            ("shape", _FD.TYPE_INT64, _FD.LABEL_REPEATED),
            ("data", _FD.TYPE_BYTES, _FD.LABEL_OPTIONAL),
            ("sha256", _FD.TYPE_STRING, _FD.LABEL_OPTIONAL)), start=1):
        tensor.field.add(name=name, number=number, type=kind, label=label)
    tensor_set = fdp.message_type.add(name="TensorSet")
    for number, (name, kind, label) in enumerate((
            ("index", _FD.TYPE_INT64, _FD.LABEL_OPTIONAL),
            ("kind", _FD.TYPE_STRING, _FD.LABEL_OPTIONAL),
            ("timestamp_s", _FD.TYPE_DOUBLE, _FD.LABEL_OPTIONAL)), start=1):
        tensor_set.field.add(name=name, number=number, type=kind, label=label)
    tensor_set.field.add(name="tensors", number=4, type=_FD.TYPE_MESSAGE,
                         label=_FD.LABEL_REPEATED, type_name=f".{paths.TENSOR_MESSAGE}")
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fdp)
    classes = message_factory.GetMessageClassesForFiles([fdp.name], pool)
    return classes[paths.TENSOR_MESSAGE], classes[paths.TENSOR_SET_MESSAGE]


def _timestamp(seconds: float) -> Timestamp:
    ts = Timestamp()
    ts.FromNanoseconds(_ns(seconds))
    return ts


def _ns(seconds: float) -> int:
    return max(0, round(float(seconds) * 1e9))


def quaternion_xyzw(rotation: np.ndarray) -> np.ndarray:
    """(4,) float64 unit quaternion (x, y, z, w), w >= 0, of a (3, 3) rotation matrix."""
    r = np.asarray(rotation, dtype=np.float64)
    # Shepperd's method: branch on the largest of the four squared components, which
    # keeps the division well conditioned for every rotation.
    t = np.trace(r)
    cands = np.array([t, r[0, 0], r[1, 1], r[2, 2]])
    i = int(np.argmax(cands))
    if i == 0:
        w = np.sqrt(1.0 + t) / 2.0
        q = np.array([(r[2, 1] - r[1, 2]) / (4 * w), (r[0, 2] - r[2, 0]) / (4 * w),
                      (r[1, 0] - r[0, 1]) / (4 * w), w])
    elif i == 1:
        x = np.sqrt(1.0 + 2 * r[0, 0] - t) / 2.0
        q = np.array([x, (r[0, 1] + r[1, 0]) / (4 * x), (r[0, 2] + r[2, 0]) / (4 * x),
                      (r[2, 1] - r[1, 2]) / (4 * x)])
    elif i == 2:
        y = np.sqrt(1.0 + 2 * r[1, 1] - t) / 2.0
        q = np.array([(r[0, 1] + r[1, 0]) / (4 * y), y, (r[1, 2] + r[2, 1]) / (4 * y),
                      (r[0, 2] - r[2, 0]) / (4 * y)])
    else:
        z = np.sqrt(1.0 + 2 * r[2, 2] - t) / 2.0
        q = np.array([(r[0, 2] + r[2, 0]) / (4 * z), (r[1, 2] + r[2, 1]) / (4 * z), z,
                      (r[1, 0] - r[0, 1]) / (4 * z)])
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _field(number: int, payload: bytes) -> bytes:
    """One length-delimited protobuf field (wire type 2)."""
    return _varint((number << 3) | 2) + _varint(len(payload)) + payload


def _repeated_doubles(number: int, values: np.ndarray) -> bytes:
    """A repeated message field whose messages hold only double fields 1..k (foxglove
    Point3 / Color), all written, from (N, k) values; built with numpy, not per object."""
    n, k = values.shape
    body = 9 * k  # per double: tag byte + 8 bytes
    dt = np.dtype([("tag", "u1"), ("len", "u1"),
                   *[item for j in range(k) for item in ((f"k{j}", "u1"), (f"v{j}", "<f8"))]])
    assert body < 128 and number < 16  # one-byte tags and lengths
    rec = np.empty(n, dtype=dt)
    rec["tag"] = (number << 3) | 2
    rec["len"] = body
    for j in range(k):
        rec[f"k{j}"] = ((j + 1) << 3) | 1
        rec[f"v{j}"] = values[:, j]
    return rec.tobytes()


def encode_mesh_update(entity: Any, vertices: np.ndarray, rgb: np.ndarray,
                       faces: np.ndarray) -> bytes:
    """Serialized `foxglove.SceneUpdate` with `entity` holding one triangle list.

    Equal, once parsed, to building the TriangleListPrimitive from Point3 / Color objects,
    but encoded with numpy: a 340k-vertex mesh takes ~0.1 s instead of ~2.5 s of Python
    object construction while holding the GIL (which stalls the other stages).

    Args:
        entity: a SceneEntity without triangles (timestamp, frame_id, id set).
        vertices: (N, 3) float, metres; rgb: (N, 3) uint8; faces: (F, 3) integer.
    """
    tri = TriangleListPrimitive.DESCRIPTOR.fields_by_name
    ent = SceneEntity.DESCRIPTOR.fields_by_name
    upd = SceneUpdate.DESCRIPTOR.fields_by_name
    head = TriangleListPrimitive(pose=_identity_pose()).SerializeToString()
    points = _repeated_doubles(tri["points"].number, np.asarray(vertices, np.float64))
    rgba = np.concatenate([np.asarray(rgb, np.float64) / 255.0,
                           np.ones((len(rgb), 1))], axis=1)
    colors = _repeated_doubles(tri["colors"].number, rgba)
    idx = np.ascontiguousarray(np.asarray(faces).reshape(-1), dtype="<u4").tobytes()
    prim = head + points + colors + (_field(tri["indices"].number, idx) if idx else b"")
    entity_bytes = entity.SerializeToString() + _field(ent["triangles"].number, prim)
    return _field(upd["entities"].number, entity_bytes)


def _identity_pose() -> Pose:
    return Pose(position=Vector3(x=0.0, y=0.0, z=0.0),
                orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))


def _color(rgb: tuple[int, int, int] | np.ndarray, alpha: float = 1.0) -> Color:
    return Color(r=float(rgb[0]) / 255.0, g=float(rgb[1]) / 255.0, b=float(rgb[2]) / 255.0,
                 a=float(alpha))


def encode_jpeg(image: np.ndarray, quality: int) -> bytes:
    """JPEG bytes of an (H, W, 3) uint8 RGB image (OpenCV's encoder; one encode serves
    both recordings)."""
    ok, jpeg = cv2.imencode(".jpg", np.ascontiguousarray(image[..., ::-1]),
                            [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError(f"cannot encode an image of shape {image.shape} as JPEG")
    return jpeg.tobytes()


# The layout of our recordings (topics, tensor messages, metadata records). A reader
# refuses a recording of a later format, which it cannot know how to read; a recording
# without the record predates it and is format 1.
RECORDING_FORMAT = 1
FORMAT_RECORD = "eprecon_recording"
# What a recording holds (`--record`): "full", every stage's exact tensors (replay's
# input); "review", what a person looks at, the tensors as hashes only.
RECORD_LEVELS = ("full", "review")


def recording_level(metadata: dict[str, dict[str, str]]) -> str:
    """The `--record` level of a recording from its metadata: "full" without one (the
    level is written only when it is not)."""
    return metadata.get(FORMAT_RECORD, {}).get("level", "full")


def recording_format(metadata: dict[str, dict[str, str]]) -> int:
    """The format of a recording from its metadata (`read_metadata`); 1 without one.

    Raises:
        ValueError: a format that is not a positive integer.
    """
    raw = metadata.get(FORMAT_RECORD, {}).get("format", "1")
    try:
        value = int(raw)
    except ValueError:
        raise ValueError(f"recording format {raw!r} is not a number") from None
    if value < 1:
        raise ValueError(f"recording format {value} is not a positive number")
    return value


log = logging.getLogger(__name__)

# Write errors that say the disk is full (or the user's quota, or the largest file the
# file system takes): the recording stops there and the run goes on without it.
_DISK_FULL = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)


class McapSink:
    """Writes a run to an MCAP file (thread-safe).

    When the disk fills up, the sink stops writing (`stopped` says why) and every later
    call is a no-op: the file then holds every chunk written before, which the readers
    take as a cut recording (it replays up to there), and the run goes on.

    With `max_bytes`, the file stays within it: from `THIN_AT` of it on, the exact
    tensors (`paths.TOPIC_TENSORS`, what replay reads: it covers the run up to there)
    are no longer written, only what a person reviews (images, poses, meshes, boxes;
    `thinned_at_s` says from when), and at `max_bytes` the recording stops as on a full
    disk.

    Args:
        path: the `.mcap` file (created / overwritten).
        chunk_size: bytes after which a chunk is closed even without a flush.
        image_jpeg_quality: quality of the Foxglove camera images (the exact frames are
            in the capture stage's tensor topic).
        max_bytes: the most the file may take (within a chunk); None: no limit.
        level: `RECORD_LEVELS`; written to the file's metadata (`recording_level`).
    """

    # The share of `max_bytes` from which only the review topics are written.
    THIN_AT = 0.8

    def __init__(self, path: str | Path, *, chunk_size: int = 4 << 20,
                 image_jpeg_quality: int = 85, max_bytes: int | None = None,
                 level: str = "full") -> None:
        if max_bytes is not None and max_bytes <= 0:
            raise ValueError(f"max_bytes must be positive, got {max_bytes}")
        if level not in RECORD_LEVELS:
            raise ValueError(f"level must be one of {RECORD_LEVELS}, got {level!r}")
        self.level = level
        self.max_bytes = max_bytes
        self.thinned_at_s: float | None = None
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.image_jpeg_quality = int(image_jpeg_quality)
        self._tensor_cls, self._tensor_set_cls = build_tensor_messages()
        self._lock = threading.Lock()
        self._file = open(self.path, "wb")  # closed by close()
        self._writer = Writer(self._file, chunk_size=int(chunk_size),
                              compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="eprecon")
        # The level only when not "full", so that full recordings stay as they were.
        self._writer.add_metadata(FORMAT_RECORD, {"format": str(RECORDING_FORMAT),
                                                  **({} if level == "full" else
                                                     {"level": level})})
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, tuple[int, str]] = {}
        self._sequence: dict[str, int] = {}
        self._closed = False
        self.stopped: str | None = None
        self.stopped_at_s: float | None = None

    # -- writing

    def _guarded(self, write: Any, *args: Any, at_s: float | None = None, **kw: Any) -> None:
        """`write(*args, **kw)` unless the recording has stopped; a full disk stops it.
        The caller holds the lock."""
        if self.stopped is not None:
            return
        try:
            write(*args, **kw)
        except OSError as err:
            if err.errno not in _DISK_FULL:
                raise
            self.stopped, self.stopped_at_s = os.strerror(err.errno).lower(), at_s
            log.warning("%s: %s; recording stops here (the file keeps what was written "
                        "before) and the run goes on", self.path, self.stopped)

    def _write(self, topic: str, message: Any, timestamp_s: float,
               data: bytes | None = None) -> None:
        """Write one protobuf message; the caller holds the lock. `message` is a message,
        or its class when `data` holds its serialized bytes already."""
        if self._closed:
            raise RuntimeError(f"{self.path}: the MCAP recording is closed")
        if self.max_bytes is not None and self.stopped is None:
            size = self._file.tell()
            if size >= self.max_bytes:
                self.stopped = f"the {self.max_bytes / 1e9:g} GB limit"
                self.stopped_at_s = timestamp_s
                return
            if size >= self.THIN_AT * self.max_bytes:
                if self.thinned_at_s is None:
                    self.thinned_at_s = timestamp_s
                if topic.startswith(paths.TOPIC_TENSORS + "/"):
                    return
        self._guarded(self._write_message, topic, message, timestamp_s, data,
                      at_s=timestamp_s)

    def _write_message(self, topic: str, message: Any, timestamp_s: float,
                       data: bytes | None) -> None:
        cls = message if isinstance(message, type) else type(message)
        name = cls.DESCRIPTOR.full_name
        if topic not in self._channels:
            if name not in self._schemas:
                self._schemas[name] = register_schema(self._writer, cls)
            channel = self._writer.register_channel(topic=topic, message_encoding="protobuf",
                                                    schema_id=self._schemas[name])
            self._channels[topic] = (channel, name)
            self._sequence[topic] = 0
        channel, expected = self._channels[topic]
        if name != expected:
            raise TypeError(f"topic {topic} carries {expected}, not {name}")
        t = _ns(timestamp_s)
        self._writer.add_message(channel_id=channel, log_time=t, publish_time=t,
                                 data=message.SerializeToString() if data is None else data,
                                 sequence=self._sequence[topic])
        self._sequence[topic] += 1

    def log_tensors(self, topic: str, index: int, tensors: dict[str, np.ndarray], *,
                    timestamp_s: float = 0.0, kind: str = "fragment",
                    hashes_only: bool = False) -> None:
        """One `eprecon.TensorSet` of exact tensors on `topic`.

        Args:
            index: the frame or fragment the tensors belong to.
            tensors: name -> array (any numeric/bool dtype; stored C-order little-endian).
            kind: "frame" or "fragment": what `index` counts.
            hashes_only: each tensor's name, dtype, shape and SHA-256 without its data
                (a review recording's `paths.hash_topic`).
        """
        msg = self._tensor_set_cls(index=int(index), kind=str(kind),
                                   timestamp_s=float(timestamp_s))
        for name, value in tensors.items():
            arr = np.asarray(value)
            if arr.dtype.kind not in "biufc":
                raise TypeError(f"tensor {name!r} has dtype {arr.dtype}; only numeric and "
                                f"bool arrays are recorded")
            if arr.dtype.byteorder == ">":
                arr = arr.astype(arr.dtype.newbyteorder("<"))
            if not arr.flags.c_contiguous:  # (ascontiguousarray would make 0-d 1-d)
                arr = np.ascontiguousarray(arr)
            # The hash reads the array's buffer: no copy where only the hash is kept.
            digest = hashlib.sha256(arr.reshape(-1).view(np.uint8)).hexdigest()
            msg.tensors.add(name=str(name), dtype=arr.dtype.str, shape=list(arr.shape),
                            data=b"" if hashes_only else arr.tobytes(), sha256=digest)
        with self._lock:
            self._write(topic, msg, timestamp_s)

    def log_frame(self, frame: FrameMsg, jpeg: bytes | None = None) -> None:
        """Camera image (jpeg), calibration, and world -> camera transform when posed.

        jpeg: the image already encoded (`encode_jpeg`); None: encoded here."""
        k = frame.intrinsics
        if jpeg is None:
            jpeg = encode_jpeg(frame.image, self.image_jpeg_quality)
        ts = _timestamp(frame.timestamp_s)
        image = CompressedImage(timestamp=ts, frame_id=paths.FOXGLOVE_CAMERA_FRAME,
                                data=jpeg, format="jpeg")
        # Foxglove's (ROS's) pixel convention is OpenCV's, as eprecon's: no shift.
        kmat = [k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0]
        calib = CameraCalibration(
            timestamp=ts, frame_id=paths.FOXGLOVE_CAMERA_FRAME, width=k.width,
            height=k.height, distortion_model="plumb_bob", D=[0.0] * 5, K=kmat,
            R=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            P=[k.fx, 0.0, k.cx, 0.0, 0.0, k.fy, k.cy, 0.0, 0.0, 0.0, 1.0, 0.0])
        transform = None
        if frame.world_from_cam is not None:
            pose = frame.world_from_cam
            q = quaternion_xyzw(pose[:3, :3])
            transform = FrameTransform(
                timestamp=ts, parent_frame_id=paths.FOXGLOVE_WORLD_FRAME,
                child_frame_id=paths.FOXGLOVE_CAMERA_FRAME,
                translation=Vector3(x=pose[0, 3], y=pose[1, 3], z=pose[2, 3]),
                rotation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]))
        with self._lock:
            self._write(paths.TOPIC_IMAGE, image, frame.timestamp_s)
            self._write(paths.TOPIC_CALIBRATION, calib, frame.timestamp_s)
            if transform is not None:
                self._write(paths.TOPIC_TF, transform, frame.timestamp_s)

    def log_voxels(self, fragment: int, name: str, coords_world: np.ndarray,
                   values: np.ndarray | None = None, class_ids: np.ndarray | None = None,
                   timestamp_s: float = 0.0) -> None:
        """A named voxel set as a `foxglove.PointCloud` in the world frame.

        Fields: x, y, z float32 metres; `value` float32 when `values` is given;
        `class_id` uint32 (NYU40) when `class_ids` is given; red, green, blue, alpha uint8
        (the class colour, else grey) so that Foxglove can colour by "rgba".
        """
        pts = np.asarray(coords_world, dtype=np.float32).reshape(-1, 3)
        n = len(pts)
        dtype = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
        if values is not None:
            dtype.append(("value", "<f4"))
        if class_ids is not None:
            dtype.append(("class_id", "<u4"))
        dtype += [("red", "u1"), ("green", "u1"), ("blue", "u1"), ("alpha", "u1")]
        rec = np.zeros(n, dtype=dtype)
        rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
        rgb = np.full((n, 3), 160, dtype=np.uint8)
        if values is not None:
            rec["value"] = np.asarray(values, dtype=np.float32).reshape(-1)
        if class_ids is not None:
            ids = np.asarray(class_ids, dtype=np.int64).reshape(-1)
            rec["class_id"] = ids
            lut = np.full((65536, 3), 128, dtype=np.uint8)
            for i, c in class_colors().items():
                lut[i] = c
            rgb = lut[ids.clip(0, 65535)]
        rec["red"], rec["green"], rec["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
        rec["alpha"] = 255
        numeric = {"f4": PackedElementField.FLOAT32, "u4": PackedElementField.UINT32,
                   "u1": PackedElementField.UINT8}
        fields = [PackedElementField(name=f, offset=rec.dtype.fields[f][1],
                                     type=numeric[rec.dtype.fields[f][0].str[1:]])
                  for f in rec.dtype.names]
        cloud = PointCloud(timestamp=_timestamp(timestamp_s),
                           frame_id=paths.FOXGLOVE_WORLD_FRAME, pose=_identity_pose(),
                           point_stride=rec.dtype.itemsize, fields=fields,
                           data=rec.tobytes())
        with self._lock:
            self._write(paths.voxel_topic(name), cloud, timestamp_s)

    def log_mesh(self, mesh: Mesh, fragment: int, timestamp_s: float = 0.0) -> None:
        """The scene mesh as one `foxglove.SceneUpdate` triangle list, coloured by class
        (or by the mesh's colours when it has no labels)."""
        if mesh.labels is not None:
            lut = np.full((65536, 3), 128, dtype=np.uint8)
            for i, c in class_colors().items():
                lut[i] = c
            rgb = lut[mesh.labels.astype(np.int64)]
        elif mesh.colors is not None:
            rgb = mesh.colors
        else:
            rgb = np.full((mesh.num_vertices, 3), 180, dtype=np.uint8)
        entity = SceneEntity(timestamp=_timestamp(timestamp_s),
                             frame_id=paths.FOXGLOVE_WORLD_FRAME, id="mesh")
        data = encode_mesh_update(entity, mesh.vertices, rgb, mesh.faces)
        with self._lock:
            self._write(paths.TOPIC_MESH, SceneUpdate, timestamp_s, data=data)

    def log_fbv(self, fragment: int, grid: VoxelGrid, timestamp_s: float = 0.0) -> None:
        """The fragment bounding volume as a translucent cube."""
        lo = np.array(grid.origin_m)
        size = np.array(grid.extent_m)
        c = lo + size / 2
        cube = CubePrimitive(pose=Pose(position=Vector3(x=c[0], y=c[1], z=c[2]),
                                       orientation=Quaternion(w=1.0)),
                             size=Vector3(x=size[0], y=size[1], z=size[2]),
                             color=_color((255, 200, 0), 0.15))
        entity = SceneEntity(timestamp=_timestamp(timestamp_s),
                             frame_id=paths.FOXGLOVE_WORLD_FRAME, id="fbv", cubes=[cube])
        with self._lock:
            self._write(paths.TOPIC_FBV, SceneUpdate(entities=[entity]), timestamp_s)

    def log_boxes(self, fragment: int, centers: np.ndarray, half_sizes: np.ndarray,
                  class_ids: np.ndarray | None = None, timestamp_s: float = 0.0) -> None:
        """Instance boxes as cubes, coloured by class."""
        c = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
        h = np.asarray(half_sizes, dtype=np.float64).reshape(-1, 3)
        colors = class_colors()
        ids = (np.zeros(len(c), dtype=np.int64) if class_ids is None
               else np.asarray(class_ids, dtype=np.int64).reshape(-1))
        cubes = [CubePrimitive(pose=Pose(position=Vector3(x=p[0], y=p[1], z=p[2]),
                                         orientation=Quaternion(w=1.0)),
                               size=Vector3(x=2 * s[0], y=2 * s[1], z=2 * s[2]),
                               color=_color(colors.get(int(i), (128, 128, 128)), 0.4))
                 for p, s, i in zip(c.tolist(), h.tolist(), ids.tolist())]
        entity = SceneEntity(timestamp=_timestamp(timestamp_s),
                             frame_id=paths.FOXGLOVE_WORLD_FRAME, id="instances", cubes=cubes)
        with self._lock:
            self._write(paths.TOPIC_BOXES, SceneUpdate(entities=[entity]), timestamp_s)

    def log_summary(self, name: str, data: dict[str, object]) -> None:
        """A key/value summary as an MCAP metadata record."""
        with self._lock:
            self._guarded(self._writer.add_metadata, str(name),
                          {str(k): str(v) for k, v in data.items()})

    # -- lifetime

    def flush(self) -> None:
        """Close the open chunk and write it out: everything so far survives a kill."""
        with self._lock:
            if not self._closed:
                self._guarded(self._writer.flush)

    def close(self) -> None:
        """Write the index and footer and close the file (idempotent)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                # A stopped recording gets no index or footer: it ends where the disk
                # did, and reads as a cut recording.
                self._guarded(self._writer.finish)
            finally:
                try:
                    self._file.close()
                except OSError as err:
                    if err.errno not in _DISK_FULL:
                        raise
