"""Turn what the scanner cells deliver into sensor logs: ARCHIVE/sensor/YYYY-MM-DD/<serial>.mcap.

Two inputs:
- the inbox layout: inbox/YYYY-MM-DD/<serial>/view-<k>.ply + view-<k>.pose.json (+ truth.json);
- MCAP recordings from a cell: ROS 2 (`sensor_msgs/msg/PointCloud2` + `tf2_msgs/msg/TFMessage`,
  CDR) or protobuf with `foxglove.PointCloud` + `foxglove.FrameTransform`. Each cloud is one view;
  its robot pose is looked up in the recording's transforms at the cloud's stamp: the sensor frame's
  parent is the TCP (that transform is the hand-eye calibration) and the chain above it is the
  robot's TCP pose in the world. ROS and Foxglove use metres: recordings are scaled to mm unless
  their metadata says `units: mm`.
One bad part fails alone, with the file named; the rest of the inbox goes on.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, date, datetime
from pathlib import Path

import numpy as np

from registration import se3
from storage import clouds
from storage.clouds import InputError
from storage.mcap_archive import (
    ArchiveError,
    SensorLog,
    SensorView,
    T_from_frame_transform,
    _scan,
    points_from_point_cloud,
    read_sensor_log,
    robot_prior,
    write_sensor_log,
)

_VIEW = re.compile(r"^view-(\d+)\.ply$")
# sensor_msgs/PointField datatypes (not the same numbering as Foxglove's)
_ROS_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


def sensor_log_path(archive_root: str | os.PathLike, scan_date: str | date, part_serial: str) -> Path:
    """Where a part's sensor log lives in the archive."""
    return Path(archive_root) / "sensor" / str(scan_date) / f"{part_serial}.mcap"


# --- the inbox layout ------------------------------------------------------------------------


def _read_json(path: Path) -> dict:
    try:
        d = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise InputError(path, f"not a readable JSON file ({e})") from None
    if not isinstance(d, dict):
        raise InputError(path, "expected a JSON object")
    return d


def _matrix(d: dict, key: str, path: Path) -> np.ndarray:
    try:
        T = se3.from_list(d[key])
    except KeyError:
        raise InputError(path, f"missing '{key}'") from None
    except (ValueError, TypeError) as e:
        raise InputError(path, f"'{key}' is not a 4x4 matrix ({e})") from None
    if not se3.is_rigid(T, atol=1e-5):
        raise InputError(path, f"'{key}' is not a rigid transform")
    return T


def prior_matrix(value, where: str | os.PathLike) -> np.ndarray:
    """A robot-pose prior T_target_source from parsed JSON: the 4x4 list itself, or an object with
    "T_target_source" (what `medpnet register --out` writes); InputError names `where` (its file, or a pairs entry)."""
    return _matrix(value if isinstance(value, dict) else {"T_target_source": value}, "T_target_source", Path(where))


def read_pose_file(path: str | os.PathLike) -> np.ndarray:
    """T_world_sensor (4x4, mm) of one view from its inbox pose file (`view-<k>.pose.json`: the robot's T_world_tcp
    and the hand-eye T_tcp_sensor); InputError names the file."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such pose file")
    pose = _read_json(path)
    return _matrix(pose, "T_world_tcp", path) @ _matrix(pose, "T_tcp_sensor", path)


def read_prior_file(path: str | os.PathLike) -> np.ndarray:
    """A robot-pose prior T_target_source (4x4, mm) from JSON: the matrix itself, or an object with
    "T_target_source" (what `medpnet register --out` writes, so an earlier result can seed a rerun)."""
    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(path, "no such prior file") from None
    except (OSError, ValueError) as e:
        raise InputError(path, f"not a readable JSON file ({e})") from None
    return prior_matrix(d, path)


def read_pose_prior(source_pose: str | os.PathLike, target_pose: str | os.PathLike) -> np.ndarray:
    """The robot-pose prior T_target_source of a view pair from the two views' inbox pose files, as the nightly flow
    builds it from their sensor log (`SensorLog.prior_T_target_source`)."""
    return robot_prior(read_pose_file(target_pose), read_pose_file(source_pose))


def read_inbox_part(part_dir: str | os.PathLike) -> SensorLog:
    """One part's folder of the inbox (views + pose files) as a SensorLog; InputError names any bad file."""
    part_dir = Path(part_dir)
    views = sorted((int(m.group(1)), p) for p in part_dir.iterdir() if (m := _VIEW.match(p.name)))
    if not views:
        raise InputError(part_dir, "no view-<k>.ply files")
    out, hashes, meta = [], [], {}
    for k, ply in views:
        pose_path = ply.with_name(f"view-{k}.pose.json")
        if not pose_path.is_file():
            raise InputError(pose_path, "no such file (every view needs its robot pose)")
        pose = _read_json(pose_path)
        try:
            stamp = int(pose["stamp_ns"])
        except (KeyError, ValueError, TypeError):
            raise InputError(pose_path, "missing or non-integer 'stamp_ns'") from None
        meta = meta or pose
        out.append(
            SensorView(
                clouds.read_points(ply),
                _matrix(pose, "T_world_tcp", pose_path),
                _matrix(pose, "T_tcp_sensor", pose_path),
                stamp,
            )
        )
        hashes.append(clouds.content_hash(ply))
    truth = None
    truth_path = part_dir / "truth.json"
    if truth_path.is_file():
        rows = _read_json(truth_path).get("T_world_sensor")
        try:
            truth = [se3.from_list(T) for T in rows]
        except (ValueError, TypeError) as e:
            raise InputError(truth_path, f"'T_world_sensor' is not a list of 4x4 matrices ({e})") from None
    try:
        scan_date = date.fromisoformat(part_dir.parent.name).isoformat()
    except ValueError:
        scan_date = datetime.fromtimestamp(out[0].stamp_ns / 1e9, UTC).date().isoformat()
    return SensorLog(
        part_serial=str(meta.get("part_serial", part_dir.name)),
        station=str(meta.get("station", "")),
        views=out,
        metadata={"source": "inbox", "inbox_dir": str(part_dir)},
        family=meta.get("family") or None,
        scan_date=scan_date,
        view_hashes=hashes,
        truth_T_world_sensor=truth,
    )


# --- recordings (ROS 2 or Foxglove protobuf) -------------------------------------------------


@dataclass
class _Tf:
    """Time-stamped parent <- child transforms, looked up at a stamp as tf2 does.

    Between two samples of the same edge the pose is interpolated on SE(3) (a robot moving while it
    scans); before the first or after the last sample the nearest one holds (static transforms).
    """

    edges: dict[str, list[tuple[int, str, np.ndarray]]] = field(default_factory=dict)

    def add(self, stamp: int, parent: str, child: str, T: np.ndarray) -> None:
        self.edges.setdefault(child.lstrip("/"), []).append((stamp, parent.lstrip("/"), T))

    def parent(self, frame: str, stamp: int) -> tuple[str, np.ndarray] | None:
        options = self.edges.get(frame)
        if not options:
            return None
        before = [o for o in options if o[0] <= stamp]
        after = [o for o in options if o[0] > stamp]
        if not before:
            return min(after, key=lambda o: o[0])[1:]
        t0, parent, T0 = max(before, key=lambda o: o[0])
        if t0 == stamp or not after:
            return parent, T0
        t1, parent1, T1 = min(after, key=lambda o: o[0])
        if parent1 != parent:  # the tree was re-parented between samples: no interpolation across it
            return parent, T0
        return parent, se3.interpolate(T0, T1, (stamp - t0) / (t1 - t0))

    def chain(self, frame: str, stamp: int) -> list[tuple[str, np.ndarray]]:
        """[(parent, T_parent_frame), (grandparent, T_grandparent_parent), ...] up to the root."""
        out, seen = [], {frame}
        while (step := self.parent(frame, stamp)) is not None and step[0] not in seen:
            out.append(step)
            frame = step[0]
            seen.add(frame)
        return out


def _ros_cloud(msg, path: Path) -> np.ndarray:
    fields = {f.name: f for f in msg.fields}
    if not {"x", "y", "z"} <= set(fields):
        raise ArchiveError(path, f"PointCloud2 without x/y/z fields (has {sorted(fields)})")
    order = ">" if msg.is_bigendian else "<"
    names, formats, offsets = [], [], []
    for n in ("x", "y", "z"):
        f = fields[n]
        if f.datatype not in _ROS_DTYPES:
            raise ArchiveError(path, f"PointCloud2 field '{n}' has unknown datatype {f.datatype}")
        names.append(n)
        formats.append(order + _ROS_DTYPES[f.datatype])
        offsets.append(f.offset)
    step, width, height = int(msg.point_step), int(msg.width), int(msg.height)
    data = bytes(msg.data)
    row_step = int(msg.row_step) or step * width
    if len(data) < row_step * (height - 1) + step * width:
        raise ArchiveError(path, f"PointCloud2 data has {len(data)} bytes for {height}x{width} points")
    rows = [data[r * row_step : r * row_step + step * width] for r in range(height)]
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": step})
    rec = np.frombuffer(b"".join(rows), dtype=dtype, count=width * height)
    pts = np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float64)
    return pts[np.isfinite(pts).all(axis=1)]  # organised clouds mark missing returns with NaN


def _ros_stamp(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def read_recording(
    path: str | os.PathLike,
    part_serial: str | None = None,
    station: str | None = None,
    units: str = "auto",
    world_frame: str | None = None,
    tcp_frame: str | None = None,
    recover: bool = False,
) -> SensorLog:
    """A cell's MCAP recording (ROS 2 PointCloud2 + TF, or foxglove.PointCloud + FrameTransform) as a SensorLog.

    `units` is "m", "mm" or "auto" (the recording's metadata `units`, else metres). The TCP frame is
    `tcp_frame` or the sensor frame's parent; the world is `world_frame` or the root of the tree.
    A damaged recording raises ArchiveError; `recover=True` keeps the views that read before the damage.
    """
    from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory

    path = Path(path)
    c = _scan(path, recover=recover)
    meta = {k: v for record in c.metadata.values() for k, v in record.items()}
    if units == "auto":
        units = meta.get("units", "m")
    if units not in ("m", "mm"):
        raise ValueError(f"units must be 'm', 'mm' or 'auto', got {units!r}")
    scale = 1000.0 if units == "m" else 1.0
    ros2 = Ros2DecoderFactory()
    tf, scans = _Tf(), []  # scans: (stamp, frame, points)
    for m in c.messages:
        ch = c.channels[m.channel_id]
        schema = c.schemas.get(ch.schema_id)
        name = getattr(schema, "name", "")
        try:
            if ch.message_encoding == "cdr" and name in ("sensor_msgs/msg/PointCloud2", "tf2_msgs/msg/TFMessage"):
                msg = ros2.decoder_for(ch.message_encoding, schema)(m.data)
                if name == "sensor_msgs/msg/PointCloud2":
                    scans.append((_ros_stamp(msg.header), msg.header.frame_id.lstrip("/"), _ros_cloud(msg, path)))
                else:
                    for t in msg.transforms:
                        tf.add(
                            _ros_stamp(t.header),
                            t.header.frame_id,
                            t.child_frame_id,
                            T_from_frame_transform(t.transform),
                        )
            elif ch.message_encoding == "protobuf" and name == "foxglove.PointCloud":
                from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud

                msg = PointCloud.FromString(m.data)
                stamp = msg.timestamp.seconds * 1_000_000_000 + msg.timestamp.nanos or m.log_time
                scans.append((stamp, msg.frame_id.lstrip("/"), points_from_point_cloud(msg)[0]))
            elif ch.message_encoding == "protobuf" and name == "foxglove.FrameTransform":
                from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform

                msg = FrameTransform.FromString(m.data)
                stamp = msg.timestamp.seconds * 1_000_000_000 + msg.timestamp.nanos or m.log_time
                tf.add(stamp, msg.parent_frame_id, msg.child_frame_id, T_from_frame_transform(msg))
        except ArchiveError:
            raise
        except Exception as e:  # a message the schema does not decode
            raise ArchiveError(
                path, f"cannot decode a {name} message on {ch.topic} ({type(e).__name__}: {e})"
            ) from None
    if not scans:
        raise ArchiveError(
            path, "no point clouds (sensor_msgs/msg/PointCloud2 or foxglove.PointCloud) in the recording"
        )
    scans.sort(key=lambda s: s[0])
    views, notes = [], []
    for stamp, frame, pts in scans:
        chain = tf.chain(frame, stamp)
        if tcp_frame is not None:
            names = [p for p, _ in chain]
            if tcp_frame not in names:
                raise ArchiveError(path, f"no transform chain from '{frame}' to the TCP frame '{tcp_frame}'")
            cut = names.index(tcp_frame) + 1
        else:
            cut = 1 if chain else 0
        below, above = chain[:cut], chain[cut:]
        if world_frame is not None:
            names = [p for p, _ in above]
            if world_frame in names:
                above = above[: names.index(world_frame) + 1]
            elif not (below and below[-1][0] == world_frame):
                raise ArchiveError(path, f"no transform chain from '{frame}' to the world frame '{world_frame}'")
        if not chain:
            notes.append(f"no transform for frame '{frame}': pose taken as identity")
        T_tcp_sensor = se3.compose(*[T for _, T in reversed(below)]) if below else np.eye(4)
        T_world_tcp = se3.compose(*[T for _, T in reversed(above)]) if above else np.eye(4)
        for T in (T_tcp_sensor, T_world_tcp):
            T[:3, 3] *= scale
        views.append(SensorView(pts * scale, T_world_tcp, T_tcp_sensor, int(stamp)))
    serial = part_serial or meta.get("part_serial") or path.stem
    scan_date = datetime.fromtimestamp(views[0].stamp_ns / 1e9, UTC).date().isoformat()
    hashes = [_points_hash(v.points) for v in views]
    extra = {"source": "recording", "recording": str(path), "units_in": units}
    if notes:
        extra["notes"] = "; ".join(sorted(set(notes)))
    if c.damage:
        extra["damage"] = c.damage
    return SensorLog(
        part_serial=str(serial),
        station=str(station or meta.get("station", "")),
        views=views,
        metadata=extra,
        family=meta.get("family") or None,
        scan_date=meta.get("scan_date") or scan_date,
        view_hashes=hashes,
        damage=c.damage,
    )


def _points_hash(points: np.ndarray) -> str:
    import hashlib

    return hashlib.sha256(np.ascontiguousarray(points, dtype="<f4").tobytes()).hexdigest()


# --- the command's core ----------------------------------------------------------------------


@dataclass
class IngestReport:
    """What `ingest` did: logs written, inputs skipped (already ingested), inputs that failed and why."""

    written: list[Path] = field(default_factory=list)
    skipped: list[Path] = field(default_factory=list)
    failed: list[tuple[Path, str]] = field(default_factory=list)
    recovered: list[tuple[Path, str]] = field(default_factory=list)  # (recording, its damage): partly written
    views: int = 0
    points: int = 0


def find_inputs(inbox: str | os.PathLike) -> list[Path]:
    """Part folders (YYYY-MM-DD/<serial>/ with views) and *.mcap recordings under the inbox, sorted."""
    inbox = Path(inbox)
    if inbox.is_file():
        return [inbox]
    if not inbox.is_dir():
        raise InputError(inbox, "no such inbox folder or recording")
    found = {p.parent for p in inbox.glob("*/*/view-*.ply")}
    found |= {p for p in inbox.rglob("*.mcap") if not p.name.startswith(".")}
    return sorted(found)


def ingest(
    inbox: str | os.PathLike,
    archive_root: str | os.PathLike,
    force: bool = False,
    units: str = "auto",
    station: str | None = None,
    compression: str = "zstd",
    progress: Callable[[int], None] | None = None,
    world_frame: str | None = None,
    tcp_frame: str | None = None,
    recover: bool = False,
) -> IngestReport:
    """Write a sensor log for every part in the inbox (and every recording); skip those already in the archive.

    A damaged recording fails (reported in `failed`) unless `recover`, which writes the views that read
    and lists the recording in `recovered` as well.
    """
    report = IngestReport()
    for item in find_inputs(inbox):
        try:
            if item.is_dir():
                day, serial = item.parent.name, item.name
                target = sensor_log_path(archive_root, day, serial)
                if target.exists() and not force:
                    report.skipped.append(item)
                    continue
                log = read_inbox_part(item)
            else:
                log = read_recording(
                    item, units=units, station=station, world_frame=world_frame, tcp_frame=tcp_frame, recover=recover
                )
                target = sensor_log_path(archive_root, log.scan_date, log.part_serial)
                if target.exists() and not force:
                    report.skipped.append(item)
                    continue
            write_sensor_log(target, log, compression=compression)
            report.written.append(target)
            if log.damage:
                report.recovered.append((item, log.damage))
            report.views += len(log.views)
            report.points += sum(len(v.points) for v in log.views)
        except (InputError, ArchiveError, ValueError) as e:
            report.failed.append((item, str(e)))
        finally:
            if progress is not None:
                progress(1)
    return report


__all__ = [
    "IngestReport",
    "find_inputs",
    "ingest",
    "read_inbox_part",
    "read_recording",
    "read_sensor_log",
    "sensor_log_path",
]
