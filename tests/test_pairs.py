"""Pair discovery and loading for the flows: the inbox and the sensor logs (real MCAP files from the real writers)."""

from __future__ import annotations

import pickle
from datetime import date

import numpy as np
import pytest

from storage.clouds import InputError
from storage.datasets import write_inbox_day
from storage.mcap_ingest import ingest, sensor_log_path
from tasks.pairs import PairData, discover_all, discover_pairs, discover_sensor_pairs, load_pair

DAY = date(2026, 12, 5)


@pytest.fixture
def day(tmp_path):
    """Two parts of three views in an inbox, and their sensor logs ingested into an archive."""
    inbox, archive = tmp_path / "inbox", tmp_path / "archive"
    serials = write_inbox_day(inbox, DAY, 2, 3, 5, 3000)
    report = ingest(inbox, archive)
    assert not report.failed and len(report.written) == 2
    return inbox, archive, serials


def test_sensor_log_pairs_are_the_inbox_pairs(day):
    inbox, archive, serials = day
    from_inbox = {r.pair_id: r for r in discover_pairs(inbox, DAY, DAY)}
    from_logs = {r.pair_id: r for r in discover_sensor_pairs(archive, DAY, DAY)}
    assert len(from_inbox) == 4 and from_logs.keys() == from_inbox.keys()
    for pair_id, log_ref in from_logs.items():
        ref = from_inbox[pair_id]
        # The same catalog key either way (ingest records each view's file hash), so a pair is done once.
        assert (log_ref.source_hash, log_ref.target_hash) == (ref.source_hash, ref.target_hash)
        assert (log_ref.part_serial, log_ref.family, log_ref.station) == (ref.part_serial, ref.family, ref.station)
        a, b = load_pair(ref), load_pair(log_ref)
        assert np.allclose(a.source, b.source, atol=1e-3) and np.allclose(a.target, b.target, atol=1e-3)
        assert np.allclose(a.prior_T_target_source, b.prior_T_target_source, atol=1e-9)
        assert np.allclose(a.gt_T_target_source, b.gt_T_target_source, atol=1e-9)
    assert discover_sensor_pairs(archive, DAY, DAY, part_serials=[serials[1]]) == [
        r for r in from_logs.values() if r.part_serial == serials[1]
    ]
    assert discover_sensor_pairs(archive, date(2026, 12, 6), date(2026, 12, 9)) == []


def test_discover_all_reads_a_part_from_the_inbox_else_from_its_log(day):
    import shutil

    inbox, archive, serials = day
    both = discover_all(inbox, archive, DAY, DAY)
    assert len(both) == 4 and all(r.sensor_views is None for r in both)
    shutil.rmtree(inbox / DAY.isoformat() / serials[0])  # the inbox cleaned after ingest
    refs = discover_all(inbox, archive, DAY, DAY)
    assert sorted(r.pair_id for r in refs) == sorted(r.pair_id for r in both)
    assert {r.part_serial for r in refs if r.sensor_views is not None} == {serials[0]}
    assert discover_all(None, archive, DAY, DAY) == discover_sensor_pairs(archive, DAY, DAY)


def test_a_corrupt_sensor_log_fails_only_its_pairs_at_load(day):
    _, archive, serials = day
    cut = sensor_log_path(archive, DAY, serials[0])
    cut.write_bytes(cut.read_bytes()[: cut.stat().st_size // 2])  # cut off mid-copy
    junk = sensor_log_path(archive, DAY, "SN-JUNK")
    junk.write_bytes(np.random.default_rng(0).bytes(5000))
    refs = {r.pair_id: r for r in discover_sensor_pairs(archive, DAY, DAY)}
    # The cut log still names its two pairs (its scan record comes first); the junk file is one pair.
    assert sorted(refs) == sorted([f"{DAY}/{serials[0]}/0-1", f"{DAY}/{serials[0]}/1-2", f"{DAY}/SN-JUNK/0-1",
                                   f"{DAY}/{serials[1]}/0-1", f"{DAY}/{serials[1]}/1-2"])  # fmt: skip
    keys = {(r.source_hash, r.target_hash) for r in refs.values()}
    assert len(keys) == len(refs) and all(all(k) for k in keys), "every pair has its own, non-empty key"
    for pair_id, ref in refs.items():
        if serials[1] in pair_id:
            assert load_pair(ref).source.shape[1] == 3
            continue
        with pytest.raises(InputError) as err:
            load_pair(ref)
        assert str(cut if serials[0] in pair_id else junk) in str(err.value)


def test_a_changed_sensor_log_is_refused(day):
    from storage.mcap_archive import read_sensor_log, write_sensor_log

    _, archive, serials = day
    ref = discover_sensor_pairs(archive, DAY, DAY, part_serials=[serials[1]])[0]
    path = sensor_log_path(archive, DAY, serials[1])
    log = read_sensor_log(path)
    log.view_hashes = [h[::-1] for h in log.view_hashes]  # re-ingested from other files
    write_sensor_log(path, log)
    with pytest.raises(InputError, match="changed after it was discovered"):
        load_pair(ref)


def test_a_pair_with_its_preparation_comes_out_of_an_object_store_writable(day):
    from registration.icp import ICPConfig, align_prepared
    from registration.preprocess import prepare

    inbox, _, _ = day
    pair = load_pair(discover_pairs(inbox, DAY, DAY)[0])
    pair.prepared = prepare(pair.source, pair.target, None)
    pair.prepared.build([4.0, 8.0])
    # What Ray does: protocol 5 with the arrays out of band, handed back as read-only buffers (zero-copy).
    buffers = []
    blob = pickle.dumps(pair, protocol=5, buffer_callback=buffers.append)
    back: PairData = pickle.loads(blob, buffers=[memoryview(b.raw()).toreadonly() for b in buffers])
    assert buffers, "the arrays went out of band"
    assert back.source.flags.writeable and back.prepared.source.flags.writeable
    assert all(a.flags.writeable for level in back.prepared._levels.values() for a in level)
    result = align_prepared(back.prepared.with_init(pair.prior_T_target_source), ICPConfig())
    assert np.isfinite(result.T_target_source).all()
