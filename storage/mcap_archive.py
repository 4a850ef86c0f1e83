"""MCAP files that open in Foxglove: per-part sensor logs and per-pair result archives.

Topics and schemas (DESIGN.md): `/scanner/points` (foxglove.PointCloud, one message per view, frame
`sensor/<k>`), `/robot/tcp` (foxglove.FrameTransform world -> `tcp/<k>`), `/scanner/calibration`
(FrameTransform `tcp/<k>` -> `sensor/<k>`, so Foxglove places every view in the world frame),
`/registration/{coarse,icp,ndt,fused}` (FrameTransform `target` -> `source/<stage>`: a FrameTransform
is the child's pose in the parent, which is exactly `T_target_source`), `/registration/residuals`
(PointCloud of the aligned source in `target` with a float32 `residual` field, mm),
`/registration/target` (the target cloud), `/registration/result` (JSON with a JSON Schema: the
whole `RegistrationResult.to_json()` plus metrics, timings and pair info).

Points are millimetres, packed little-endian float32 x/y/z (stride 12, or 16 with `residual`).
Every write goes to a temp file renamed into place. Readers stream the whole file (our files are
one part or one pair) and raise `ArchiveError` naming the file when it is truncated or corrupt;
`recover=True` returns what reads up to the damage instead, with the problem in `.damage`.
"""

from __future__ import annotations

import functools
import json
import mimetypes
import os
import subprocess
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from mcap.records import Attachment, Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_protobuf.schema import build_file_descriptor_set

from registration import se3
from registration.results import STAGES, RegistrationResult
from storage.clouds import atomic_path

TOPIC_POINTS = "/scanner/points"
TOPIC_TCP = "/robot/tcp"
TOPIC_CALIBRATION = "/scanner/calibration"
TOPIC_RESIDUALS = "/registration/residuals"
TOPIC_TARGET = "/registration/target"
TOPIC_RESULT = "/registration/result"
STAGE_TOPICS = {stage: f"/registration/{stage}" for stage in STAGES}

WORLD_FRAME = "world"
RESULT_SCHEMA_NAME = "medpnet.RegistrationResult"

_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
_PROTO_TYPES = {cls.DESCRIPTOR.full_name: cls for cls in (PointCloud, FrameTransform)}
# foxglove.PackedElementField.NumericType -> numpy little-endian dtype
_FOXGLOVE_DTYPES = {1: "u1", 2: "i1", 3: "<u2", 4: "<i2", 5: "<u4", 6: "<i4", 7: "<f4", 8: "<f8"}

# JSON Schema of /registration/result, so Foxglove can browse and plot its fields.
_T_SCHEMA = {"type": "array", "items": {"type": "array", "items": {"type": "number"}, "minItems": 4, "maxItems": 4}}
RESULT_JSON_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": RESULT_SCHEMA_NAME,
    "description": "One registered pair: the fused transform, every stage's result, metrics and provenance (mm).",
    "type": "object",
    "properties": {
        "T_target_source": _T_SCHEMA,
        "fitness": {"type": "number"},
        "rmse_mm": {"type": ["number", "null"]},
        "seconds": {"type": "number"},
        "stages": {
            "type": "object",
            "additionalProperties": {
                "type": "object",
                "properties": {
                    "method": {"type": "string"},
                    "T_target_source": _T_SCHEMA,
                    "fitness": {"type": ["number", "null"]},
                    "rmse_mm": {"type": ["number", "null"]},
                    "converged": {"type": "boolean"},
                    "seconds": {"type": ["number", "null"]},
                    "iterations": {"type": "array", "items": {"type": "integer"}},
                    "message": {"type": "string"},
                    "extra": {"type": "object"},
                },
            },
        },
        "fusion_weights": {"type": "object", "additionalProperties": {"type": "number"}},
        "model_versions": {"type": "object", "additionalProperties": {"type": "string"}},
        "config_fingerprint": {"type": "string"},
        "error": {"type": ["string", "null"]},
        "metrics": {"type": "object", "description": "residual statistics and, where ground truth is known, errors"},
        "timings_s": {"type": "object", "additionalProperties": {"type": ["number", "null"]}},
        "pair": {"type": "object", "description": "pair id, part serial, input hashes"},
    },
    "required": ["T_target_source", "fitness", "rmse_mm", "seconds", "stages"],
}


class ArchiveError(RuntimeError):
    """An MCAP file that cannot be read or does not hold what it should, naming the file and the problem."""

    def __init__(self, path: str | os.PathLike, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


# --- messages --------------------------------------------------------------------------------


def _set_time(stamp, ns: int) -> None:
    stamp.seconds, stamp.nanos = divmod(int(ns), 1_000_000_000)


def point_cloud_msg(
    points: np.ndarray, frame_id: str, stamp_ns: int, fields: dict[str, np.ndarray] | None = None
) -> PointCloud:
    """A foxglove.PointCloud of (N, 3) points as packed little-endian float32, plus float32 per-point fields."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got shape {points.shape}")
    names = ["x", "y", "z", *(fields or {})]
    packed = np.empty((len(points), len(names)), dtype="<f4")
    packed[:, :3] = points
    for j, (name, values) in enumerate((fields or {}).items(), start=3):
        values = np.asarray(values).reshape(-1)
        if len(values) != len(points):
            raise ValueError(f"field '{name}' has {len(values)} values for {len(points)} points")
        packed[:, j] = values
    msg = PointCloud(
        frame_id=frame_id,
        point_stride=4 * len(names),
        fields=[PackedElementField(name=n, offset=4 * j, type=PackedElementField.FLOAT32) for j, n in enumerate(names)],
        data=packed.tobytes(),
    )
    _set_time(msg.timestamp, stamp_ns)
    msg.pose.orientation.w = 1.0  # an unset pose is a zero quaternion, which viewers may refuse to draw
    return msg


def points_from_point_cloud(msg: PointCloud) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """(N, 3) float64 points in the message's frame (its `pose` applied) and the other fields as float64."""
    stride = int(msg.point_stride)
    data = msg.data
    if stride <= 0 or len(data) % stride:
        raise ValueError(f"data length {len(data)} is not a multiple of point_stride {stride}")
    names, formats, offsets = [], [], []
    for f in msg.fields:
        if f.type not in _FOXGLOVE_DTYPES:
            raise ValueError(f"field '{f.name}' has unknown numeric type {f.type}")
        names.append(f.name)
        formats.append(_FOXGLOVE_DTYPES[f.type])
        offsets.append(f.offset)
    if not {"x", "y", "z"} <= set(names):
        raise ValueError(f"a point cloud needs x, y and z fields, got {names}")
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": stride})
    rec = np.frombuffer(data, dtype=dtype, count=len(data) // stride)
    points = np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float64)
    T = _pose_T(msg.pose) if msg.HasField("pose") else np.eye(4)
    if not np.array_equal(T, np.eye(4)):
        points = _apply(T, points)
    return points, {n: rec[n].astype(np.float64) for n in names if n not in ("x", "y", "z")}


def _pose_T(pose) -> np.ndarray:
    q = np.array([pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w])
    R = np.eye(3) if not q.any() else se3.quaternion_to_matrix(q)
    return se3.make_T(R, [pose.position.x, pose.position.y, pose.position.z])


def frame_transform_msg(T_parent_child: np.ndarray, parent: str, child: str, stamp_ns: int) -> FrameTransform:
    """A foxglove.FrameTransform: the child frame's pose in the parent frame (T maps child points to parent)."""
    T = np.asarray(T_parent_child, dtype=np.float64)
    if not se3.is_rigid(T, atol=1e-6):
        raise ValueError(f"transform {parent} <- {child} is not a rigid 4x4 transform")
    msg = FrameTransform(parent_frame_id=parent, child_frame_id=child)
    _set_time(msg.timestamp, stamp_ns)
    msg.translation.x, msg.translation.y, msg.translation.z = (float(v) for v in T[:3, 3])
    qx, qy, qz, qw = se3.matrix_to_quaternion(T[:3, :3])
    msg.rotation.x, msg.rotation.y, msg.rotation.z, msg.rotation.w = float(qx), float(qy), float(qz), float(qw)
    return msg


def T_from_frame_transform(msg) -> np.ndarray:
    """4x4 T_parent_child of a foxglove.FrameTransform or a ROS geometry_msgs/Transform-like message."""
    t, q = msg.translation, msg.rotation
    return se3.make_T(se3.quaternion_to_matrix(np.array([q.x, q.y, q.z, q.w])), [t.x, t.y, t.z])


def _apply(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    # se3.apply goes through a threaded BLAS matmul, about 7x slower for (N, 3) here (1M points: 1.5 s vs 0.2 s)
    return np.einsum("ij,nj->ni", T[:3, :3], points) + T[:3, 3]


def _ns(stamp) -> int:
    return int(stamp.seconds) * 1_000_000_000 + int(stamp.nanos)


def _to_jsonable(o: Any) -> Any:
    """Plain JSON (numpy to lists, non-finite floats to null) so Foxglove and any JSON parser read it."""
    if isinstance(o, dict):
        return {str(k): _to_jsonable(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_to_jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return _to_jsonable(o.tolist())
    if isinstance(o, np.generic):
        o = o.item()
    if isinstance(o, float) and not np.isfinite(o):
        return None
    if isinstance(o, Path):
        return str(o)
    return o


def _json_bytes(o: Any) -> bytes:
    return json.dumps(_to_jsonable(o), sort_keys=True, allow_nan=False).encode()


# --- provenance ------------------------------------------------------------------------------


@functools.cache
def _git_commit() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=5,
        )
        return out.stdout.strip() if out.returncode == 0 else ""
    except (OSError, subprocess.SubprocessError):
        return ""


def code_version() -> dict[str, str]:
    """medpnet's version and the git commit of this checkout (empty when not a git checkout)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        v = version("medpnet")
    except PackageNotFoundError:
        v = "unknown"
    return {"code_version": v, "git_commit": _git_commit()}


# --- writing ---------------------------------------------------------------------------------


class _Out:
    """An MCAP writer over a temp file that replaces `path` only when everything was written."""

    def __init__(self, path: str | os.PathLike, profile: str, compression: str = "zstd", chunk_size: int = 1 << 20):
        if compression not in _COMPRESSION:
            raise ValueError(f"compression must be one of {sorted(_COMPRESSION)}, got {compression!r}")
        self.path = Path(path)
        self._atomic = atomic_path(self.path)
        self._compression = _COMPRESSION[compression]
        self._chunk_size = chunk_size
        self._profile = profile
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}

    def __enter__(self) -> _Out:
        tmp = self._atomic.__enter__()
        try:
            tmp.chmod(0o644)  # mkstemp makes it private; archives are read by other users and workers
            self._file = open(tmp, "wb")
            # Data-section CRC too: metadata and attachments sit outside the chunks, which carry their own CRCs.
            self._w = McapWriter(
                self._file, chunk_size=self._chunk_size, compression=self._compression, enable_data_crcs=True
            )
            self._w.start(profile=self._profile, library=f"medpnet {code_version()['code_version']}")
        except BaseException as e:
            if hasattr(self, "_file"):
                self._file.close()
            self._atomic.__exit__(type(e), e, e.__traceback__)
            raise
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is None:
            try:
                self._w.finish()
                self._file.flush()
                os.fsync(self._file.fileno())  # the rename must not land before the bytes
            except BaseException as e:
                self._file.close()
                self._atomic.__exit__(type(e), e, e.__traceback__)  # removes the temp file
                raise
        self._file.close()
        return bool(self._atomic.__exit__(exc_type, exc, tb))

    def _channel(self, topic: str, schema_name: str, encoding: str, schema_data: bytes, message_encoding: str) -> int:
        if topic not in self._channels:
            if schema_name not in self._schemas:
                self._schemas[schema_name] = self._w.register_schema(schema_name, encoding, schema_data)
            self._channels[topic] = self._w.register_channel(topic, message_encoding, self._schemas[schema_name])
        return self._channels[topic]

    def proto(self, topic: str, msg, log_time_ns: int) -> None:
        name = type(msg).DESCRIPTOR.full_name
        data = build_file_descriptor_set(type(msg)).SerializeToString() if name not in self._schemas else b""
        ch = self._channel(topic, name, "protobuf", data, "protobuf")
        self._w.add_message(ch, log_time=log_time_ns, data=msg.SerializeToString(), publish_time=log_time_ns)

    def json(self, topic: str, schema_name: str, schema: dict, obj: Any, log_time_ns: int) -> None:
        ch = self._channel(topic, schema_name, "jsonschema", json.dumps(schema).encode(), "json")
        self._w.add_message(ch, log_time=log_time_ns, data=_json_bytes(obj), publish_time=log_time_ns)

    def metadata(self, name: str, data: dict[str, Any]) -> None:
        # MCAP metadata is a string -> string map; structured values go in as JSON.
        self._w.add_metadata(
            name, {k: v if isinstance(v, str) else json.dumps(_to_jsonable(v)) for k, v in data.items()}
        )

    def attachment(self, name: str, data: bytes | str | dict, log_time_ns: int, media_type: str | None = None) -> None:
        if isinstance(data, dict | list):
            data, media_type = _json_bytes(data), media_type or "application/json"
        elif isinstance(data, str):
            data, media_type = data.encode(), media_type or "text/plain"
        # From the name otherwise: a preview.png shows as an image in Foxglove's attachment list.
        media_type = media_type or mimetypes.guess_type(name)[0] or "application/octet-stream"
        self._w.add_attachment(log_time_ns, log_time_ns, name, media_type, bytes(data))

    def flush(self) -> None:
        """Close the chunk in progress, so a file cut later still holds everything written so far."""
        if hasattr(self._w, "flush"):
            self._w.flush()


# --- reading ---------------------------------------------------------------------------------


@dataclass
class _Contents:
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: list[Message] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, Attachment] = field(default_factory=dict)
    damage: str | None = None

    def topic_messages(self, topic: str) -> Iterator[tuple[Schema | None, Channel, Message]]:
        for m in self.messages:
            ch = self.channels[m.channel_id]
            if ch.topic == topic:
                yield self.schemas.get(ch.schema_id), ch, m

    def decode_proto(self, topic: str, path: Path) -> list[tuple[int, Any]]:
        out = []
        for schema, ch, m in self.topic_messages(topic):
            if schema is None or schema.name not in _PROTO_TYPES or ch.message_encoding != "protobuf":
                raise ArchiveError(path, f"topic {topic} has schema {getattr(schema, 'name', None)!r}, not Foxglove's")
            out.append((m.log_time, _PROTO_TYPES[schema.name].FromString(m.data)))
        return out


def _scan(path: str | os.PathLike, recover: bool) -> _Contents:
    """Read every record in file order; on damage raise ArchiveError, or with `recover` keep what read."""
    path = Path(path)
    if not path.is_file():
        raise ArchiveError(path, "no such file")
    if path.stat().st_size == 0:
        raise ArchiveError(path, "the file is empty (0 bytes)")
    c = _Contents()
    footer = False
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f, validate_crcs=True, record_size_limit=1 << 32).records:
                # The summary repeats schemas and channels without a CRC: keep the data section's (first) copy.
                if isinstance(rec, Schema):
                    c.schemas.setdefault(rec.id, rec)
                elif isinstance(rec, Channel):
                    c.channels.setdefault(rec.id, rec)
                elif isinstance(rec, Message):
                    if rec.channel_id in c.channels:
                        c.messages.append(rec)
                elif isinstance(rec, Metadata):
                    c.metadata[rec.name] = dict(rec.metadata)
                elif isinstance(rec, Attachment):
                    c.attachments[rec.name] = rec
                elif isinstance(rec, Footer):
                    footer = True
        except Exception as e:  # the mcap reader raises many types (struct.error, EndOfFile, CRC, zstd) on damage
            problem = f"truncated or corrupt MCAP at byte {f.tell()} of {path.stat().st_size} ({type(e).__name__}: {e})"
            if not recover:
                raise ArchiveError(path, problem + "; pass recover=True to read what survives") from None
            c.damage = problem
            return c
    if not footer:
        problem = "truncated MCAP: the file ends without its footer"
        if not recover:
            raise ArchiveError(path, problem + "; pass recover=True to read what survives")
        c.damage = problem
    return c


# --- sensor logs -----------------------------------------------------------------------------


class SensorView(NamedTuple):
    """One raw scan: points in the sensor frame (mm), the robot's TCP pose, the hand-eye calibration, the time."""

    points: np.ndarray  # (N, 3) float64 (float32 values when read back from MCAP)
    T_world_tcp: np.ndarray
    T_tcp_sensor: np.ndarray
    stamp_ns: int


def robot_prior(T_world_sensor_target: np.ndarray, T_world_sensor_source: np.ndarray) -> np.ndarray:
    """The robot-pose prior T_target_source of a view pair: inv(T_world_sensor_target) T_world_sensor_source."""
    return se3.invert(T_world_sensor_target) @ T_world_sensor_source


@dataclass
class SensorLog:
    """One scanned part: its views with robot poses, and where it came from."""

    part_serial: str
    station: str
    views: list[SensorView]
    metadata: dict[str, Any] = field(default_factory=dict)
    family: str | None = None
    scan_date: str | None = None  # YYYY-MM-DD
    view_hashes: list[str] = field(default_factory=list)  # sha256 of each view's source file (the catalog key)
    truth_T_world_sensor: list[np.ndarray] | None = None  # synthetic data only
    damage: str | None = None  # set by read_sensor_log(recover=True) when the file was cut or corrupt

    def prior_T_target_source(self, k_target: int, k_source: int) -> np.ndarray:
        """The robot-pose prior of a view pair: inv(T_world_tcp_t T_tcp_sensor_t) (T_world_tcp_s T_tcp_sensor_s)."""
        t, s = self.views[k_target], self.views[k_source]
        return robot_prior(t.T_world_tcp @ t.T_tcp_sensor, s.T_world_tcp @ s.T_tcp_sensor)

    def truth_T_target_source(self, k_target: int, k_source: int) -> np.ndarray | None:
        """Ground truth of a view pair from the true sensor poses, where known."""
        if self.truth_T_world_sensor is None:
            return None
        return se3.invert(self.truth_T_world_sensor[k_target]) @ self.truth_T_world_sensor[k_source]


def write_sensor_log(
    path: str | os.PathLike, log: SensorLog, compression: str = "zstd", chunk_size: int = 1 << 20
) -> Path:
    """Write one part's scan session as an MCAP (atomic); every view is flushed so a cut file keeps whole views."""
    path = Path(path)
    if not log.views:
        raise ValueError(f"{path}: a sensor log needs at least one view")
    t0 = min(v.stamp_ns for v in log.views)
    calibration = {
        "T_tcp_sensor": se3.as_list(log.views[0].T_tcp_sensor),
        "per_view": [se3.as_list(v.T_tcp_sensor) for v in log.views],
        "units": "mm",
    }
    with _Out(path, profile="", compression=compression, chunk_size=chunk_size) as out:
        out.metadata("medpnet", {"kind": "sensor_log", "units": "mm", **code_version()})
        scan = {
            "part_serial": log.part_serial,
            "station": log.station,
            "family": log.family or "",
            "scan_date": log.scan_date or "",
            "n_views": str(len(log.views)),
            "view_hashes": log.view_hashes,
        }
        out.metadata("scan", {**{k: v for k, v in log.metadata.items() if k not in scan}, **scan})
        out.attachment("calibration.json", calibration, t0)
        if log.truth_T_world_sensor is not None:
            out.attachment("truth.json", {"T_world_sensor": [se3.as_list(T) for T in log.truth_T_world_sensor]}, t0)
        for k, v in enumerate(log.views):
            stamp = int(v.stamp_ns)
            out.proto(TOPIC_TCP, frame_transform_msg(v.T_world_tcp, WORLD_FRAME, f"tcp/{k}", stamp), stamp)
            out.proto(TOPIC_CALIBRATION, frame_transform_msg(v.T_tcp_sensor, f"tcp/{k}", f"sensor/{k}", stamp), stamp)
            out.proto(TOPIC_POINTS, point_cloud_msg(v.points, f"sensor/{k}", stamp), stamp)
            out.flush()
    return path


def _view_index(frame_id: str, path: Path) -> int:
    head, _, k = frame_id.rpartition("/")
    if not k.isdigit():
        raise ArchiveError(path, f"frame_id {frame_id!r} is not 'sensor/<k>': not a medpnet sensor log")
    return int(k)


def read_sensor_log(path: str | os.PathLike, recover: bool = False) -> SensorLog:
    """Read a sensor log written by `write_sensor_log`: views in order with their poses."""
    path = Path(path)
    c = _scan(path, recover)
    scan = c.metadata.get("scan")
    if scan is None:
        if c.damage:
            raise ArchiveError(path, f"nothing usable survives ({c.damage})")
        raise ArchiveError(path, "no 'scan' metadata: not a medpnet sensor log (use `medpnet ingest` on recordings)")
    try:
        clouds = {_view_index(m.frame_id, path): (t, m) for t, m in c.decode_proto(TOPIC_POINTS, path)}
        tcp = {
            _view_index(m.child_frame_id, path): T_from_frame_transform(m) for _, m in c.decode_proto(TOPIC_TCP, path)
        }
        cal = {
            _view_index(m.child_frame_id, path): T_from_frame_transform(m)
            for _, m in c.decode_proto(TOPIC_CALIBRATION, path)
        }
        views = []
        for k in sorted(clouds):
            if k not in tcp or k not in cal:
                break  # a cut file: the pose of the last view did not make it
            t, msg = clouds[k]
            points, _ = points_from_point_cloud(msg)
            views.append(SensorView(points, tcp[k], cal[k], _ns(msg.timestamp)))
    except ValueError as e:
        raise ArchiveError(path, f"bad message: {e}") from None
    truth = None
    if "truth.json" in c.attachments:
        truth = [se3.from_list(T) for T in json.loads(c.attachments["truth.json"].data)["T_world_sensor"]]
    known = {"part_serial", "station", "family", "scan_date", "n_views", "view_hashes"}
    n_views = int(scan.get("n_views", len(views)))
    if len(views) != n_views and not c.damage:
        raise ArchiveError(path, f"the log declares {n_views} views but holds {len(views)}")
    return SensorLog(
        part_serial=scan["part_serial"],
        station=scan["station"],
        views=views,
        metadata={k: v for k, v in scan.items() if k not in known},
        family=scan.get("family") or None,
        scan_date=scan.get("scan_date") or None,
        view_hashes=json.loads(scan.get("view_hashes", "[]")),
        truth_T_world_sensor=truth,
        damage=c.damage,
    )


def read_sensor_log_scan(path: str | os.PathLike) -> dict[str, Any]:
    """A sensor log's 'scan' record (part_serial, station, family, scan_date, n_views, view_hashes), points unread.

    Reads the summary's metadata index; a file cut before its summary is read from the start as far as it goes.
    ArchiveError when the record cannot be found or is malformed.
    """
    from mcap.reader import make_reader

    path = Path(path)
    scan = None
    try:
        with open(path, "rb") as f:
            scan = next((dict(m.metadata) for m in make_reader(f).iter_metadata() if m.name == "scan"), None)
    except Exception:  # no summary, a cut file, not an MCAP at all: the record-by-record read below says which
        scan = None
    if scan is None:
        c = _scan(path, recover=True)
        scan = c.metadata.get("scan")
        if scan is None:
            why = c.damage or "no 'scan' metadata: not a medpnet sensor log"
            raise ArchiveError(path, f"cannot read the log's scan record ({why})")
    try:
        n_views = int(scan.get("n_views", "0"))
        hashes = json.loads(scan.get("view_hashes", "[]"))
    except ValueError as e:
        raise ArchiveError(path, f"malformed scan record ({e})") from None
    return {**scan, "n_views": n_views, "view_hashes": [str(h) for h in hashes] if isinstance(hashes, list) else []}


# --- result archives -------------------------------------------------------------------------


@dataclass
class ResultArchive:
    """What `read_result_archive` returns; unpacks as (result, aligned_source, residuals, metadata, attachments)."""

    result: RegistrationResult | None  # None only when a damaged file lost the result message
    aligned_source: np.ndarray | None  # (N, 3) source points in the target frame (float32 values)
    residuals: np.ndarray | None  # (N,) mm
    metadata: dict[str, dict[str, str]]
    attachments: dict[str, bytes]
    target: np.ndarray | None = None
    stage_transforms: dict[str, np.ndarray] = field(default_factory=dict)  # from the FrameTransform topics
    message: dict = field(default_factory=dict)  # the whole /registration/result JSON (metrics, timings, pair)
    damage: str | None = None

    def __iter__(self) -> Iterator:
        return iter((self.result, self.aligned_source, self.residuals, self.metadata, self.attachments))


def write_result_archive(
    path: str | os.PathLike,
    result: RegistrationResult,
    source_points: np.ndarray,
    target_points: np.ndarray | None,
    config_json: dict,
    residuals: np.ndarray | None = None,
    attachments: dict[str, bytes | str | dict] | None = None,
    metrics: dict | None = None,
    pair: dict | None = None,
    metadata: dict | None = None,
    stamp_ns: int | None = None,
    include_target: bool = True,
    compression: str = "zstd",
) -> Path:
    """Write one registered pair as an MCAP (atomic).

    `source_points` are the raw source (source frame, mm); the archive stores them aligned by the
    result's `T_target_source`, each with its residual: `residuals` if given, else the distance to
    the nearest target point. `metrics` (e.g. ground-truth errors) and `pair` (pair id, part
    serial, input hashes) go into the result message and the "pair" metadata record, as does
    `metadata` (the same thing under the name the flows use); `config_json` into the metadata.
    """
    path = Path(path)
    pair = {**(metadata or {}), **(pair or {})}
    stamp = time.time_ns() if stamp_ns is None else int(stamp_ns)
    source_points = np.asarray(source_points, dtype=np.float64)
    aligned = _apply(result.T_target_source, source_points)
    if residuals is None:
        if target_points is not None and len(target_points):
            from registration.metrics import nearest_distances_mm

            residuals = nearest_distances_mm(aligned, np.asarray(target_points, dtype=np.float64))
        else:
            residuals = np.full(len(aligned), np.nan)
    residuals = np.asarray(residuals, dtype=np.float64).reshape(-1)
    if len(residuals) != len(aligned):
        raise ValueError(f"{path}: {len(residuals)} residuals for {len(aligned)} source points")
    finite = residuals[np.isfinite(residuals)]
    median, p95 = np.percentile(finite, [50, 95]) if len(finite) else (None, None)
    residual_stats = {
        "n_points": int(len(aligned)),
        "residual_rmse_mm": float(np.sqrt(np.dot(finite, finite) / len(finite))) if len(finite) else None,
        "residual_median_mm": None if median is None else float(median),
        "residual_p95_mm": None if p95 is None else float(p95),
    }
    message = result.to_json()
    message["metrics"] = {**residual_stats, **(metrics or {})}
    message["timings_s"] = {"total": result.seconds, **{k: s.seconds for k, s in result.stages.items()}}
    message["pair"] = dict(pair or {})

    with _Out(path, profile="", compression=compression) as out:
        out.metadata("medpnet", {"kind": "result_archive", "units": "mm", **code_version()})
        out.metadata(
            "config",
            {"json": json.dumps(_to_jsonable(config_json), sort_keys=True), "fingerprint": result.config_fingerprint},
        )
        out.metadata("model_versions", {str(k): str(v) for k, v in result.model_versions.items()})
        if pair:
            out.metadata(
                "pair", {str(k): v if isinstance(v, str) else json.dumps(_to_jsonable(v)) for k, v in pair.items()}
            )
        for name, data in (attachments or {}).items():
            out.attachment(name, data, stamp)
        # The small messages first, each group flushed: a cut file still holds the answer.
        out.json(TOPIC_RESULT, RESULT_SCHEMA_NAME, RESULT_JSON_SCHEMA, message, stamp)
        for stage, s in result.stages.items():
            topic = STAGE_TOPICS.get(stage, f"/registration/{stage}")
            if se3.is_rigid(s.T_target_source):  # a failed stage may carry a non-rigid placeholder
                out.proto(topic, frame_transform_msg(s.T_target_source, "target", f"source/{stage}", stamp), stamp)
        out.flush()
        if include_target and target_points is not None:
            out.proto(TOPIC_TARGET, point_cloud_msg(np.asarray(target_points), "target", stamp), stamp)
            out.flush()
        out.proto(TOPIC_RESIDUALS, point_cloud_msg(aligned, "target", stamp, {"residual": residuals}), stamp)
    return path


def read_result_archive(path: str | os.PathLike, recover: bool = False) -> ResultArchive:
    """Read a result archive: `result, aligned_source, residuals, metadata, attachments = read_result_archive(p)`."""
    path = Path(path)
    c = _scan(path, recover)
    result, message = None, {}
    for _, _, m in c.topic_messages(TOPIC_RESULT):
        try:
            message = json.loads(m.data)
            result = RegistrationResult.from_json(message)
        except (ValueError, KeyError, TypeError) as e:
            raise ArchiveError(path, f"bad {TOPIC_RESULT} message ({type(e).__name__}: {e})") from None
    if result is None and not c.damage:
        raise ArchiveError(path, f"no {TOPIC_RESULT} message: not a medpnet result archive")
    try:
        stage_T = {}
        for stage, topic in STAGE_TOPICS.items():
            for _, msg in c.decode_proto(topic, path):
                stage_T[stage] = T_from_frame_transform(msg)
        aligned = residuals = target = None
        for _, msg in c.decode_proto(TOPIC_RESIDUALS, path):
            aligned, fields = points_from_point_cloud(msg)
            residuals = fields.get("residual")
        for _, msg in c.decode_proto(TOPIC_TARGET, path):
            target, _ = points_from_point_cloud(msg)
    except ValueError as e:
        raise ArchiveError(path, f"bad message: {e}") from None
    return ResultArchive(
        result=result,
        aligned_source=aligned,
        residuals=residuals,
        metadata=c.metadata,
        attachments={name: a.data for name, a in c.attachments.items()},
        target=target,
        stage_transforms=stage_T,
        message=message,
        damage=c.damage,
    )


def iter_archives(paths: Iterable[str | os.PathLike]) -> Iterator[tuple[Path, ResultArchive | ArchiveError]]:
    """Each path with its archive, or the ArchiveError it raised: one bad file does not stop a report."""
    for p in paths:
        try:
            yield Path(p), read_result_archive(p)
        except ArchiveError as e:
            yield Path(p), e
