import json
import multiprocessing as mp
import os
import time

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from registration import se3
from registration.results import RegistrationResult, StageResult
from storage.mcap_archive import (
    RESULT_SCHEMA_NAME,
    STAGE_TOPICS,
    TOPIC_RESIDUALS,
    TOPIC_RESULT,
    TOPIC_TARGET,
    ArchiveError,
    read_result_archive,
    write_result_archive,
)


def _T(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return se3.make_T(se3.random_rotation_uniform(rng), rng.uniform(-150, 150, 3))


def _result() -> RegistrationResult:
    stages = {
        name: StageResult(
            method=name,
            T_target_source=_T(i),
            fitness=0.9 + 0.01 * i,
            rmse_mm=0.05 * (i + 1),
            converged=True,
            seconds=0.1 * (i + 1),
            iterations=[10, 5, 3],
            message="ok",
            extra={"hypotheses": [0.5, 0.7]} if name == "coarse" else {},
        )
        for i, name in enumerate(("coarse", "icp", "ndt", "fused"))
    }
    stages["ndt"].rmse_mm = float("inf")  # a channel that did not converge
    stages["ndt"].converged = False
    return RegistrationResult(
        T_target_source=stages["fused"].T_target_source,
        fitness=0.93,
        rmse_mm=0.2,
        seconds=1.25,
        stages=stages,
        fusion_weights={"icp": 0.7, "ndt": 0.3, "epsilon": 0.01},
        model_versions={"coarse": "edcp-v3", "fusion": "mlp-v2"},
        config_fingerprint="0123456789abcdef",
        error=None,
    )


@pytest.fixture
def clouds():
    rng = np.random.default_rng(1)
    return rng.uniform(-200, 200, (3000, 3)), rng.uniform(-200, 200, (2500, 3))


def test_result_archive_round_trip(tmp_path, clouds):
    source, target = clouds
    result = _result()
    residuals = np.random.default_rng(2).uniform(0, 0.5, len(source))
    path = write_result_archive(
        tmp_path / "pair.mcap",
        result,
        source,
        target,
        {"icp": {"voxel_mm": 2.0}},
        residuals=residuals,
        attachments={"calibration.json": {"T_tcp_sensor": se3.as_list(np.eye(4))}, "note.txt": "hello"},
        metrics={"rot_err_deg": 0.01, "trans_err_mm": 0.02},
        pair={"pair_id": "SN1:0-1", "part_serial": "SN1"},
        metadata={"family": "housing"},
    )
    back, aligned, res, metadata, attachments = read_result_archive(path)
    # the result, exactly
    assert back.to_json() == result.to_json()
    assert np.array_equal(back.T_target_source, result.T_target_source)
    assert back.stages["ndt"].rmse_mm == float("inf") and back.stages["coarse"].extra["hypotheses"] == [0.5, 0.7]
    # points: float32 values of the aligned source, residuals float32
    expected = se3.apply(result.T_target_source, source)
    assert aligned.dtype == np.float64 and np.array_equal(aligned, aligned.astype(np.float32))  # float32 values
    assert np.abs(aligned - expected).max() <= 3e-5  # float32 rounding at 200-400 mm
    assert np.array_equal(res, residuals.astype(np.float32).astype(np.float64))
    full = read_result_archive(path)
    assert np.array_equal(full.target, target.astype(np.float32).astype(np.float64))
    # every stage transform on its FrameTransform topic (quaternion round trip: 1e-12)
    for stage, T in full.stage_transforms.items():
        assert np.allclose(T, result.stages[stage].T_target_source, atol=1e-12, rtol=0)
    assert set(full.stage_transforms) == {"coarse", "icp", "ndt", "fused"}
    # metrics, provenance, attachments
    assert full.message["metrics"]["rot_err_deg"] == 0.01
    assert full.message["metrics"]["n_points"] == len(source)
    assert full.message["timings_s"]["icp"] == pytest.approx(0.2)
    assert full.message["pair"] == {"pair_id": "SN1:0-1", "part_serial": "SN1", "family": "housing"}
    assert metadata["pair"] == {"pair_id": "SN1:0-1", "part_serial": "SN1", "family": "housing"}
    assert json.loads(metadata["config"]["json"]) == {"icp": {"voxel_mm": 2.0}}
    assert metadata["config"]["fingerprint"] == "0123456789abcdef"
    assert metadata["model_versions"] == {"coarse": "edcp-v3", "fusion": "mlp-v2"}
    assert metadata["medpnet"]["code_version"] and metadata["medpnet"]["kind"] == "result_archive"
    assert json.loads(attachments["calibration.json"]) == {"T_tcp_sensor": se3.as_list(np.eye(4))}
    assert attachments["note.txt"] == b"hello"
    with open(path, "rb") as f:
        media = {a.name: a.media_type for a in make_reader(f).get_summary().attachment_indexes}
    assert media == {"calibration.json": "application/json", "note.txt": "text/plain"}
    assert full.damage is None


def test_residuals_default_to_nearest_target_distance(tmp_path, clouds):
    source, _ = clouds
    result = _result()
    target = se3.apply(result.T_target_source, source)  # a perfect alignment
    out = read_result_archive(write_result_archive(tmp_path / "p.mcap", result, source, target, {}))
    assert out.residuals.shape == (len(source),) and out.residuals.max() < 1e-3
    assert out.message["metrics"]["residual_rmse_mm"] < 1e-3


def test_schemas_are_foxglove_and_plain_mcap_reads_it(tmp_path, clouds):
    """What Foxglove sees: exact schema names, packed little-endian float32 fields, a JSON-schema channel."""
    source, target = clouds
    path = write_result_archive(tmp_path / "p.mcap", _result(), source, target, {})
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        topics = {ch.topic: summary.schemas[ch.schema_id] for ch in summary.channels.values()}
        assert {t: s.name for t, s in topics.items()} == {
            **{t: "foxglove.FrameTransform" for t in STAGE_TOPICS.values()},
            TOPIC_RESIDUALS: "foxglove.PointCloud",
            TOPIC_TARGET: "foxglove.PointCloud",
            TOPIC_RESULT: RESULT_SCHEMA_NAME,
        }
        assert topics[TOPIC_RESULT].encoding == "jsonschema"
        assert json.loads(topics[TOPIC_RESULT].data)["type"] == "object"
        assert all(c.compression == "zstd" for c in summary.chunk_indexes)
    with open(path, "rb") as f:
        for *_, decoded in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
            topics=[TOPIC_RESIDUALS]
        ):
            assert [(fl.name, fl.offset, fl.type) for fl in decoded.fields] == [
                ("x", 0, 7),
                ("y", 4, 7),
                ("z", 8, 7),
                ("residual", 12, 7),
            ]
            assert decoded.point_stride == 16 and len(decoded.data) == 16 * len(source)
            assert decoded.frame_id == "target" and decoded.pose.orientation.w == 1.0
            first = np.frombuffer(decoded.data[:16], dtype="<f4")
            assert np.allclose(first[:3], se3.apply(_result().T_target_source, source[:1])[0], atol=1e-3)


def test_truncated_archive_is_reported_and_recovers(tmp_path, clouds):
    source, target = clouds
    path = write_result_archive(tmp_path / "cut.mcap", _result(), source, target, {}, pair={"pair_id": "x"})
    data = path.read_bytes()
    path.write_bytes(data[: len(data) * 2 // 3])
    with pytest.raises(ArchiveError, match="cut.mcap.*(truncated|corrupt).*recover=True"):
        read_result_archive(path)
    partial = read_result_archive(path, recover=True)
    assert partial.damage and "truncated" in partial.damage
    # the result and the stage transforms were flushed first, so they survive the cut
    assert partial.result.to_json() == _result().to_json()
    assert set(partial.stage_transforms) == {"coarse", "icp", "ndt", "fused"}


@pytest.mark.parametrize(
    "content, problem",
    [(b"", "empty"), (b"not an mcap file at all" * 10, "corrupt"), (None, "no such file")],
)
def test_bad_files_name_the_file(tmp_path, content, problem):
    path = tmp_path / "bad.mcap"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(ArchiveError, match=f"bad.mcap.*{problem}"):
        read_result_archive(path)


def test_no_flipped_byte_goes_unnoticed(tmp_path):
    """Flip bytes all over a small archive: each read raises ArchiveError or returns exactly what was written."""
    rng = np.random.default_rng(3)
    source, target = rng.uniform(-100, 100, (300, 3)), rng.uniform(-100, 100, (200, 3))
    path = write_result_archive(
        tmp_path / "flip.mcap", _result(), source, target, {"x": 1}, residuals=np.zeros(300), attachments={"a": "b"}
    )
    good, data = read_result_archive(path), path.read_bytes()
    errors = same = 0
    for i in sorted(rng.choice(len(data), size=250, replace=False)):
        flipped = bytearray(data)
        flipped[i] ^= 0x5A
        path.write_bytes(bytes(flipped))
        try:
            got = read_result_archive(path)
        except ArchiveError as e:
            assert "flip.mcap" in str(e)
            errors += 1
            continue
        # a flip in the summary or index section (which the reader does not use) changes nothing
        assert got.result.to_json() == good.result.to_json() and got.metadata == good.metadata, f"byte {i}"
        assert got.attachments == good.attachments and np.array_equal(got.aligned_source, good.aligned_source)
        assert np.array_equal(got.residuals, good.residuals) and np.array_equal(got.target, good.target)
        same += 1
    assert errors > same > 0


def test_exception_mid_write_leaves_the_old_file(tmp_path, clouds):
    source, target = clouds
    path = write_result_archive(tmp_path / "p.mcap", _result(), source, target, {})
    before = path.read_bytes()
    with pytest.raises(ValueError, match="residuals"):
        write_result_archive(path, _result(), source, target, {}, residuals=np.zeros(3))
    with pytest.raises(TypeError):
        write_result_archive(path, _result(), source, target, {}, attachments={"bad": 3.5})
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.mcap"]  # no temp file left


def _slow_writer(path: str) -> None:
    # A big cloud so the child is still writing when the parent kills it.
    rng = np.random.default_rng(0)
    source = rng.uniform(-200, 200, (400_000, 3))
    for _ in range(100):
        write_result_archive(path, _result(), source, None, {}, residuals=np.zeros(len(source)), compression="none")


def test_killed_writer_leaves_no_half_file(tmp_path):
    path = tmp_path / "killed.mcap"
    proc = mp.get_context("fork").Process(target=_slow_writer, args=(str(path),))
    proc.start()

    def writing() -> bool:  # a temp file with bytes in it: the child is in the middle of a write
        for p in tmp_path.iterdir():
            try:
                if p.name.startswith(".killed.") and p.stat().st_size > 0:
                    return True
            except FileNotFoundError:  # renamed away between listing and stat
                pass
        return False

    deadline = time.time() + 30
    while time.time() < deadline and not (path.exists() and writing()):
        time.sleep(0.001)
    os.kill(proc.pid, 9)  # SIGKILL: no cleanup code runs
    proc.join()
    # It died mid-write of the second archive: the real name holds the first one, complete.
    assert path.exists() and read_result_archive(path).result is not None
    leftovers = [p.name for p in tmp_path.iterdir() if p.name != "killed.mcap"]
    assert leftovers and all(n.startswith(".killed.") for n in leftovers)  # only the hidden temp file
