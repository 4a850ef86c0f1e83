import multiprocessing as mp
import pickle
import sqlite3
import time

import pytest

from storage.catalog import Catalog, CatalogError, PairKey


def _key(i: int, fp: str = "cfg0", models: dict | None = None) -> PairKey:
    return PairKey.make(f"src{i:04d}", f"tgt{i:04d}", fp, models if models is not None else {"coarse": "v1"})


def test_claim_done_and_query(tmp_path):
    cat = Catalog(tmp_path / "c.sqlite")
    k = _key(1)
    assert cat.claim(k, "p1", part="SN1", date="2026-12-01", family="housing")
    assert not cat.claim(k, "p1")  # running and fresh: another worker must not take it
    assert not cat.is_done(k)
    cat.mark_done(k, {"fitness": 0.9, "rmse_mm": 0.05, "rot_err_deg": 0.01}, archive="a/p1.mcap")
    assert cat.is_done(k)
    assert not cat.claim(k, "p1")  # done: skipped
    row = cat.get(k)
    assert row.status == "done" and row.metrics["rmse_mm"] == 0.05 and row.archive_path == "a/p1.mcap"
    assert row.part_serial == "SN1" and row.scan_date == "2026-12-01" and row.family == "housing"
    assert cat.claim(k, "p1", force=True)  # force redoes it
    assert cat.get(k).attempts == 2

    # a different model version or config is a different row, not an overwrite
    k2 = _key(1, models={"coarse": "v2"})
    assert cat.claim(k2, "p1", part="SN1", date="2026-12-02")
    cat.mark_failed(k2, "InputError: view-1.ply: truncated")
    assert cat.get(k2).status == "failed" and "truncated" in cat.get(k2).error
    assert cat.claim(k2, "p1")  # a failed pair is retried
    assert [r.scan_date for r in cat.query(date_from="2026-12-02")] == ["2026-12-02"]
    assert len(cat.query(date_from="2026-12-01", date_to="2026-12-01", part="SN1")) == 1
    assert cat.query(part="nope") == []
    assert cat.counts()["running"] == 2
    with pytest.raises(ValueError, match="status"):
        cat.query(status="finished")
    with pytest.raises(CatalogError, match="claim it first"):
        cat.mark_done(_key(99), {})


def test_model_versions_key_is_canonical(tmp_path):
    cat = Catalog(tmp_path / "c.sqlite")
    a = PairKey.make("s", "t", "f", {"fusion": "v3", "coarse": "v1"})
    b = PairKey.make("s", "t", "f", {"coarse": "v1", "fusion": "v3"})
    assert a == b
    assert cat.claim(a, "p")
    assert not cat.claim(b, "p")


def test_stale_running_row_is_taken_over(tmp_path):
    cat = Catalog(tmp_path / "c.sqlite", lease_s=0.2)
    k = _key(3)
    assert cat.claim(k, "p3", worker="dead-worker")
    assert not cat.claim(k, "p3")
    time.sleep(0.3)
    assert cat.claim(k, "p3", worker="w2")
    assert cat.get(k).worker == "w2"


def test_pending_rows(tmp_path):
    cat = Catalog(tmp_path / "c.sqlite")
    assert cat.add_pending(_key(5), "p5", date="2026-12-05")
    assert not cat.add_pending(_key(5), "p5")
    assert cat.query(status="pending")[0].pair_id == "p5"
    assert cat.claim(_key(5), "p5")
    assert cat.get(_key(5)).scan_date == "2026-12-05"  # claim keeps what pending recorded


def test_pickles_as_path_only(tmp_path):
    cat = Catalog(tmp_path / "c.sqlite")
    cat.claim(_key(7), "p7")
    clone = pickle.loads(pickle.dumps(cat))
    assert clone.get(_key(7)).status == "running"


def _claim_in_child(cat: Catalog, out) -> None:
    out.put(cat.claim(_key(9), "p9"))


def test_forked_child_opens_its_own_connection(tmp_path):
    cat = Catalog(tmp_path / "c.sqlite")
    assert cat.claim(_key(8), "p8")  # the parent's connection is open when it forks
    ctx = mp.get_context("fork")
    out = ctx.Queue()
    p = ctx.Process(target=_claim_in_child, args=(cat, out))
    p.start()
    assert out.get(timeout=30) is True
    p.join()
    assert p.exitcode == 0
    assert cat.get(_key(9)).status == "running" and cat.get(_key(8)).status == "running"


def test_bad_file_is_named(tmp_path):
    bad = tmp_path / "not-a-db.sqlite"
    bad.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(CatalogError, match="not-a-db.sqlite"):
        Catalog(bad)


N_PAIRS = 60
N_WORKERS = 4


def _worker(path: str, wid: int, out: mp.Queue) -> None:
    cat = Catalog(path, busy_timeout_s=30)
    won, failed = [], []
    for i in range(N_PAIRS):
        k = _key(i)
        if cat.claim(k, f"p{i}", part=f"SN{i % 7}", date=f"2026-12-{1 + i % 28:02d}", worker=f"w{wid}"):
            if i % 5 == 0 and i not in failed and cat.get(k).attempts == 1:
                cat.mark_failed(k, f"transient error in w{wid}")  # a failed pair goes back to the pool
                failed.append(i)
                continue
            won.append(i)
            cat.mark_done(k, {"worker": wid, "i": i}, archive=f"results/p{i}.mcap")
    # a second pass, as the next run does: only the failed pairs are claimable again
    for i in range(N_PAIRS):
        k = _key(i)
        if cat.claim(k, f"p{i}", worker=f"w{wid}"):
            won.append(i)
            cat.mark_done(k, {"worker": wid, "i": i}, archive=f"results/p{i}.mcap")
    out.put((wid, won))


def test_concurrent_processes_lose_nothing_and_duplicate_nothing(tmp_path):
    path = str(tmp_path / "c.sqlite")
    Catalog(path)  # create the schema once, as the flow's driver does
    ctx = mp.get_context("fork")
    out = ctx.Queue()
    procs = [ctx.Process(target=_worker, args=(path, w, out)) for w in range(N_WORKERS)]
    for p in procs:
        p.start()
    results = dict(out.get(timeout=120) for _ in procs)
    for p in procs:
        p.join(timeout=60)
        assert p.exitcode == 0
    claimed = sorted(i for won in results.values() for i in won)
    assert claimed == list(range(N_PAIRS)), "every pair claimed exactly once"
    rows = Catalog(path).query()
    assert len(rows) == N_PAIRS and all(r.status == "done" for r in rows)
    assert all(r.metrics["i"] == int(r.pair_id[1:]) for r in rows)
    # each row was done by the worker that won its claim
    owner = {i: w for w, won in results.items() for i in won}
    assert all(r.metrics["worker"] == owner[int(r.pair_id[1:])] for r in rows)
    assert {int(r.pair_id[1:]) for r in rows if r.attempts == 2} == set(range(0, N_PAIRS, 5))
    assert all(r.attempts == 1 for r in rows if int(r.pair_id[1:]) % 5) and all(r.error is None for r in rows)
    with sqlite3.connect(path) as conn:
        assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        assert conn.execute("SELECT COUNT(*) FROM pairs").fetchone()[0] == N_PAIRS
