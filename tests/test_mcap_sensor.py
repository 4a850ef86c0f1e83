import json

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from registration import se3
from storage import clouds
from storage.mcap_archive import (
    TOPIC_CALIBRATION,
    TOPIC_POINTS,
    TOPIC_TCP,
    ArchiveError,
    SensorLog,
    SensorView,
    _Out,
    frame_transform_msg,
    point_cloud_msg,
    read_sensor_log,
    write_sensor_log,
)
from storage.mcap_ingest import ingest, read_inbox_part, read_recording, sensor_log_path


def _T(rng, t_max=300.0):
    return se3.make_T(se3.random_rotation_uniform(rng), rng.uniform(-t_max, t_max, 3))


T_TCP_SENSOR = se3.make_T(se3.rot_x(90.0), [0.0, 35.0, 120.0])


def _views(n=3, seed=0):
    rng = np.random.default_rng(seed)
    t0 = 1_765_600_000_000_000_000
    return [
        SensorView(rng.uniform(-100, 100, (1500 + 100 * k, 3)), _T(rng), T_TCP_SENSOR, t0 + k * 2_000_000_000)
        for k in range(n)
    ]


def test_sensor_log_round_trip(tmp_path):
    views = _views()
    truth = [v.T_world_tcp @ v.T_tcp_sensor for v in views]
    log = SensorLog(
        "SN-0042",
        "cell-3",
        views,
        metadata={"operator": "night shift"},
        family="housing",
        scan_date="2026-12-13",
        view_hashes=["a", "b", "c"],
        truth_T_world_sensor=truth,
    )
    path = write_sensor_log(tmp_path / "s.mcap", log)
    back = read_sensor_log(path)
    assert (back.part_serial, back.station, back.family, back.scan_date) == (
        "SN-0042",
        "cell-3",
        "housing",
        "2026-12-13",
    )
    assert back.metadata == {"operator": "night shift"} and back.view_hashes == ["a", "b", "c"]
    assert len(back.views) == 3 and back.damage is None
    for v, w in zip(views, back.views, strict=True):
        assert np.array_equal(w.points, v.points.astype(np.float32).astype(np.float64))
        assert np.allclose(w.T_world_tcp, v.T_world_tcp, atol=1e-12, rtol=0)
        assert np.allclose(w.T_tcp_sensor, v.T_tcp_sensor, atol=1e-12, rtol=0)
        assert w.stamp_ns == v.stamp_ns
    assert all(np.array_equal(a, b) for a, b in zip(back.truth_T_world_sensor, truth, strict=True))
    # the pose prior of a pair (target = view 0, source = view 1) is the truth here (no robot noise)
    assert np.allclose(back.prior_T_target_source(0, 1), back.truth_T_target_source(0, 1), atol=1e-9)

    # what Foxglove sees: exact schema names, one cloud per view in sensor/<k>, log time = stamp
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert {ch.topic: summary.schemas[ch.schema_id].name for ch in summary.channels.values()} == {
            TOPIC_POINTS: "foxglove.PointCloud",
            TOPIC_TCP: "foxglove.FrameTransform",
            TOPIC_CALIBRATION: "foxglove.FrameTransform",
        }
        assert {a.name for a in summary.attachment_indexes} == {"calibration.json", "truth.json"}
    with open(path, "rb") as f:
        msgs = list(make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(topics=[TOPIC_POINTS]))
    assert [m.decoded_message.frame_id for m in msgs] == ["sensor/0", "sensor/1", "sensor/2"]
    assert [m.message.log_time for m in msgs] == [v.stamp_ns for v in views]
    assert all(m.decoded_message.point_stride == 12 for m in msgs)


def test_truncated_sensor_log_recovers_whole_views(tmp_path):
    path = write_sensor_log(tmp_path / "cut.mcap", SensorLog("SN1", "c1", _views(4)))
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * 0.7)])
    with pytest.raises(ArchiveError, match="cut.mcap.*recover=True"):
        read_sensor_log(path)
    partial = read_sensor_log(path, recover=True)
    assert partial.damage and 1 <= len(partial.views) < 4
    for v, w in zip(_views(4), partial.views, strict=False):
        assert np.array_equal(w.points, v.points.astype(np.float32).astype(np.float64))


def _write_inbox_part(root, day, serial, views, family="bracket", truth=None):
    part = root / day / serial
    part.mkdir(parents=True)
    for k, v in enumerate(views):
        clouds.write_points(part / f"view-{k}.ply", v.points)
        pose = {
            "part_serial": serial,
            "station": "cell-1",
            "family": family,
            "view": k,
            "stamp_ns": v.stamp_ns,
            "T_world_tcp": se3.as_list(v.T_world_tcp),
            "T_tcp_sensor": se3.as_list(v.T_tcp_sensor),
        }
        (part / f"view-{k}.pose.json").write_text(json.dumps(pose))
    if truth is not None:
        (part / "truth.json").write_text(json.dumps({"T_world_sensor": [se3.as_list(T) for T in truth]}))
    return part


def test_ingest_inbox(tmp_path):
    inbox, archive = tmp_path / "inbox", tmp_path / "archive"
    views = _views(3)
    truth = [v.T_world_tcp @ v.T_tcp_sensor for v in views]
    part = _write_inbox_part(inbox, "2026-12-12", "SN7", views, truth=truth)
    _write_inbox_part(inbox, "2026-12-13", "SN8", _views(2, seed=1))
    bad = _write_inbox_part(inbox, "2026-12-13", "SN9", _views(2, seed=2))
    (bad / "view-1.ply").write_bytes((bad / "view-1.ply").read_bytes()[:300])  # a cut scan

    report = ingest(inbox, archive)
    assert sorted(p.relative_to(archive).as_posix() for p in report.written) == [
        "sensor/2026-12-12/SN7.mcap",
        "sensor/2026-12-13/SN8.mcap",
    ]
    assert len(report.failed) == 1 and "view-1.ply" in report.failed[0][1] and "truncated" in report.failed[0][1]
    assert report.views == 5

    log = read_sensor_log(sensor_log_path(archive, "2026-12-12", "SN7"))
    assert (log.part_serial, log.station, log.family, log.scan_date) == ("SN7", "cell-1", "bracket", "2026-12-12")
    assert log.view_hashes == [clouds.content_hash(part / f"view-{k}.ply") for k in range(3)]
    for v, w in zip(views, log.views, strict=True):
        assert np.array_equal(w.points, v.points.astype(np.float32).astype(np.float64))
        assert np.allclose(w.T_world_tcp, v.T_world_tcp, atol=1e-12)
    assert np.allclose(log.truth_T_target_source(1, 2), se3.invert(truth[1]) @ truth[2], atol=1e-12)
    # the inbox reader itself keeps float64 points
    assert np.array_equal(read_inbox_part(part).views[0].points, views[0].points)

    again = ingest(inbox, archive)  # idempotent: done parts are skipped
    assert again.written == [] and len(again.skipped) == 2


def test_missing_pose_file_is_named(tmp_path):
    part = _write_inbox_part(tmp_path / "inbox", "2026-12-13", "SN1", _views(2))
    (part / "view-1.pose.json").unlink()
    with pytest.raises(clouds.InputError, match="view-1.pose.json"):
        read_inbox_part(part)


_HEADER = """================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""
POINTCLOUD2 = (
    """std_msgs/Header header
uint32 height
uint32 width
PointField[] fields
bool is_bigendian
uint32 point_step
uint32 row_step
uint8[] data
bool is_dense
"""
    + _HEADER
    + """================================================================================
MSG: sensor_msgs/PointField
uint8 INT8=1
uint8 UINT8=2
uint8 INT16=3
uint8 UINT16=4
uint8 INT32=5
uint8 UINT32=6
uint8 FLOAT32=7
uint8 FLOAT64=8
string name
uint32 offset
uint8 datatype
uint32 count
"""
)
TFMESSAGE = (
    """geometry_msgs/TransformStamped[] transforms
================================================================================
MSG: geometry_msgs/TransformStamped
std_msgs/Header header
string child_frame_id
Transform transform
"""
    + _HEADER
    + """================================================================================
MSG: geometry_msgs/Transform
Vector3 translation
Quaternion rotation
================================================================================
MSG: geometry_msgs/Vector3
float64 x
float64 y
float64 z
================================================================================
MSG: geometry_msgs/Quaternion
float64 x
float64 y
float64 z
float64 w
"""
)


def _ros_time(ns):
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


def _ros_tf(ns, parent, child, T_mm):
    q = se3.matrix_to_quaternion(T_mm[:3, :3])
    t = T_mm[:3, 3] / 1000.0
    return {
        "header": {"stamp": _ros_time(ns), "frame_id": parent},
        "child_frame_id": child,
        "transform": {
            "translation": {"x": t[0], "y": t[1], "z": t[2]},
            "rotation": {"x": q[0], "y": q[1], "z": q[2], "w": q[3]},
        },
    }


def _write_ros2_recording(path, views, chunk_size=1 << 20):
    from mcap_ros2.writer import Writer as Ros2Writer

    with open(path, "wb") as f:
        w = Ros2Writer(f, chunk_size=chunk_size)
        w.add_metadata("scan", {"part_serial": "SN-ROS", "station": "cell-7"})
        cloud_schema = w.register_msgdef("sensor_msgs/msg/PointCloud2", POINTCLOUD2)
        tf_schema = w.register_msgdef("tf2_msgs/msg/TFMessage", TFMESSAGE)
        w.write_message("/tf_static", tf_schema, {"transforms": [_ros_tf(0, "tool0", "scanner", T_TCP_SENSOR)]}, 1)
        for v in views:
            # the robot moves (an older pose, which must not be used), then holds still while it scans
            old = {"transforms": [_ros_tf(v.stamp_ns - 10**9, "base_link", "tool0", np.eye(4))]}
            w.write_message("/tf", tf_schema, old, v.stamp_ns - 10**9)
            for dt in (-(10**6), 10**6):
                pose = {"transforms": [_ros_tf(v.stamp_ns + dt, "base_link", "tool0", v.T_world_tcp)]}
                w.write_message("/tf", tf_schema, pose, v.stamp_ns + dt)
            rec = np.zeros(len(v.points) + 1, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("i", "<f4")])
            for j, axis in enumerate("xyz"):
                rec[axis][:-1] = v.points[:, j] / 1000.0
                rec[axis][-1] = np.nan
            fields = [
                {"name": n, "offset": 4 * j, "datatype": 7, "count": 1} for j, n in enumerate(["x", "y", "z", "i"])
            ]
            msg = {
                "header": {"stamp": _ros_time(v.stamp_ns), "frame_id": "scanner"},
                "height": 1,
                "width": len(rec),
                "fields": fields,
                "is_bigendian": False,
                "point_step": 16,
                "row_step": 16 * len(rec),
                "data": rec.tobytes(),
                "is_dense": False,
            }
            w.write_message("/scanner/cloud", cloud_schema, msg, v.stamp_ns)
        w.finish()
    return path


def test_ingest_ros2_recording(tmp_path):
    """A ROS 2 cell's bag: PointCloud2 (metres, x/y/z float32 + intensity, a NaN return) and TF."""
    views = _views(3)
    path = tmp_path / "inbox" / "cell7-run.mcap"
    path.parent.mkdir(parents=True)
    _write_ros2_recording(path, views)

    log = read_recording(path)
    assert (log.part_serial, log.station, len(log.views)) == ("SN-ROS", "cell-7", 3)
    for v, w_ in zip(views, log.views, strict=True):
        assert w_.points.shape == v.points.shape  # the NaN return is dropped
        assert np.allclose(w_.points, v.points, atol=1e-4)  # float32 metres -> mm
        assert np.allclose(w_.T_tcp_sensor, T_TCP_SENSOR, atol=1e-9)
        assert np.allclose(w_.T_world_tcp, v.T_world_tcp, atol=1e-9)
        assert w_.stamp_ns == v.stamp_ns

    report = ingest(tmp_path / "inbox", tmp_path / "archive")
    assert report.failed == [] and len(report.written) == 1
    assert report.written[0].parent.parent.name == "sensor" and report.written[0].name == "SN-ROS.mcap"
    assert len(read_sensor_log(report.written[0]).views) == 3


def test_ingest_foxglove_recording(tmp_path):
    """A recording that already carries foxglove.PointCloud + FrameTransform (metres, fixed frame names)."""
    views = _views(2)
    path = tmp_path / "fox.mcap"
    with _Out(path, profile="") as out:
        out.metadata("cell", {"part_serial": "SN-FOX", "station": "cell-2"})
        for v in views:
            T_m = v.T_world_tcp.copy()
            T_m[:3, 3] /= 1000.0
            out.proto("/tf", frame_transform_msg(T_m, "map", "flange", v.stamp_ns), v.stamp_ns)
            cal = T_TCP_SENSOR.copy()
            cal[:3, 3] /= 1000.0
            out.proto("/tf", frame_transform_msg(cal, "flange", "laser", v.stamp_ns), v.stamp_ns)
            out.proto("/laser/points", point_cloud_msg(v.points / 1000.0, "laser", v.stamp_ns), v.stamp_ns)
    log = read_recording(path, world_frame="map", tcp_frame="flange")
    assert log.part_serial == "SN-FOX" and len(log.views) == 2
    for v, w in zip(views, log.views, strict=True):
        assert np.allclose(w.points, v.points, atol=1e-4)
        assert np.allclose(w.T_world_tcp, v.T_world_tcp, atol=1e-9)
        assert np.allclose(w.T_tcp_sensor, T_TCP_SENSOR, atol=1e-9)
    with pytest.raises(ArchiveError, match="fox.mcap.*'tool0'"):
        read_recording(path, tcp_frame="tool0")


def test_recording_without_clouds_is_named(tmp_path):
    path = tmp_path / "empty.mcap"
    with _Out(path, profile="") as out:
        out.metadata("x", {"a": "b"})
    with pytest.raises(ArchiveError, match="empty.mcap.*no point clouds"):
        read_recording(path)


def test_ingest_command(tmp_path):
    from typer.testing import CliRunner

    from medpnet.cli import app

    inbox = tmp_path / "inbox"
    _write_inbox_part(inbox, "2026-12-13", "SN1", _views(2))
    bad = _write_inbox_part(inbox, "2026-12-13", "SN2", _views(2, seed=3))
    (bad / "view-0.pose.json").write_text("{not json")
    res = CliRunner().invoke(app, ["ingest", str(inbox), "--out", str(tmp_path / "archive"), "--json", "--quiet"])
    assert res.exit_code == 1, res.output  # one part failed: a non-zero exit, the good part still written
    doc = json.loads(res.stdout)
    assert doc["written"] == [str(tmp_path / "archive" / "sensor" / "2026-12-13" / "SN1.mcap")]
    assert len(doc["failed"]) == 1 and "view-0.pose.json" in doc["failed"][0]["error"]
    assert len(read_sensor_log(doc["written"][0]).views) == 2


def test_damaged_recording_is_skipped_or_recovered(tmp_path):
    views = _views(4)
    path = tmp_path / "inbox" / "cut.mcap"
    path.parent.mkdir(parents=True)
    _write_ros2_recording(path, views, chunk_size=1000)  # small chunks: whole views survive a cut
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * 0.6)])
    report = ingest(tmp_path / "inbox", tmp_path / "archive")
    assert report.written == [] and "cut.mcap" in report.failed[0][1] and "recover=True" in report.failed[0][1]
    report = ingest(tmp_path / "inbox", tmp_path / "archive", recover=True)
    assert len(report.written) == 1 and report.recovered[0][0] == path
    log = read_sensor_log(report.written[0])
    assert 1 <= len(log.views) < 4 and "truncated" in log.metadata["damage"]
    for v, w in zip(views, log.views, strict=False):
        assert np.allclose(w.points, v.points, atol=1e-4) and np.allclose(w.T_world_tcp, v.T_world_tcp, atol=1e-9)


def test_own_sensor_log_reads_as_a_recording(tmp_path):
    """A medpnet sensor log is itself a Foxglove recording (mm, per-view frames): ingest takes it back unchanged."""
    views = _views(2)
    path = write_sensor_log(tmp_path / "s.mcap", SensorLog("SN-SELF", "cell-9", views))
    log = read_recording(path)
    assert (log.part_serial, log.station) == ("SN-SELF", "cell-9")
    for v, w in zip(views, log.views, strict=True):
        assert np.array_equal(w.points, v.points.astype(np.float32).astype(np.float64))  # units mm: no scaling
        assert np.allclose(w.T_world_tcp, v.T_world_tcp, atol=1e-9) and np.allclose(
            w.T_tcp_sensor, T_TCP_SENSOR, atol=1e-9
        )


def test_pose_of_a_moving_robot_is_interpolated_at_the_scan_stamp(tmp_path):
    """TCP samples 10 ms either side of the scan: the pose at the scan is the SE(3) midpoint."""
    rng = np.random.default_rng(5)
    A = _T(rng)
    B = A @ se3.make_T(se3.rot_z(2.0), [5.0, 0.0, 1.0])
    t = 1_765_600_000_000_000_000
    path = tmp_path / "moving.mcap"
    with _Out(path, profile="") as out:
        out.metadata("cell", {"units": "mm", "part_serial": "SN-MOVE"})
        out.proto("/tf", frame_transform_msg(T_TCP_SENSOR, "tool0", "scanner", 0), 0)
        out.proto("/tf", frame_transform_msg(A, "world", "tool0", t - 10**7), t - 10**7)
        out.proto("/tf", frame_transform_msg(B, "world", "tool0", t + 10**7), t + 10**7)
        out.proto("/points", point_cloud_msg(rng.uniform(-50, 50, (100, 3)), "scanner", t), t)
    (view,) = read_recording(path).views
    assert np.allclose(view.T_world_tcp, se3.interpolate(A, B, 0.5), atol=1e-9)
    assert np.allclose(view.T_tcp_sensor, T_TCP_SENSOR, atol=1e-9)  # one static sample holds at any time
