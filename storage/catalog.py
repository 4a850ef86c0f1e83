"""The results catalog: one SQLite row per pair, keyed by what determines the answer.

The key is (source content hash, target content hash, config fingerprint, model versions), so a
reprocess skips pairs already done with the same inputs, config and models, and a changed model or
config makes new rows instead of overwriting history.

Concurrency: WAL journal, a busy timeout, every write in `BEGIN IMMEDIATE` (the write lock is taken
up front, so two workers never both read "pending" and both claim), and a retry loop around
"database is locked" for the rare case the busy timeout runs out. A `Catalog` opens one connection
per process and thread on first use and pickles as its path only, so it can be handed to Ray
workers or multiprocessing children. WAL needs a local filesystem (not NFS): on a cluster, put the
catalog on the head node or use one writer.
"""

from __future__ import annotations

import json
import os
import sqlite3
import threading
import time
from dataclasses import dataclass
from datetime import UTC, date, datetime, timedelta
from pathlib import Path

STATUSES = ("pending", "running", "done", "failed")
_KEY_WHERE = "source_hash=? AND target_hash=? AND config_fingerprint=? AND model_versions=?"

_SCHEMA = """
CREATE TABLE IF NOT EXISTS pairs (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    source_hash TEXT NOT NULL,
    target_hash TEXT NOT NULL,
    config_fingerprint TEXT NOT NULL,
    model_versions TEXT NOT NULL,
    pair_id TEXT NOT NULL,
    part_serial TEXT,
    family TEXT,
    scan_date TEXT,
    status TEXT NOT NULL CHECK (status IN ('pending', 'running', 'done', 'failed')),
    error TEXT,
    metrics TEXT,
    archive_path TEXT,
    attempts INTEGER NOT NULL DEFAULT 0,
    worker TEXT,
    created_at TEXT NOT NULL,
    updated_at TEXT NOT NULL,
    UNIQUE (source_hash, target_hash, config_fingerprint, model_versions)
);
CREATE INDEX IF NOT EXISTS pairs_date ON pairs (scan_date);
CREATE INDEX IF NOT EXISTS pairs_part ON pairs (part_serial);
CREATE INDEX IF NOT EXISTS pairs_status ON pairs (status);
PRAGMA user_version = 1;
"""


_INHERITED: list[sqlite3.Connection] = []


class CatalogError(RuntimeError):
    """A catalog that cannot be opened or a call that names a pair the catalog does not hold."""


def canonical_versions(model_versions: dict | str | None) -> str:
    """Model versions as canonical JSON (sorted keys): equal dicts give equal keys."""
    if model_versions is None:
        return "{}"
    if isinstance(model_versions, str):
        model_versions = json.loads(model_versions) if model_versions.strip() else {}
    return json.dumps({str(k): str(v) for k, v in model_versions.items()}, sort_keys=True, separators=(",", ":"))


@dataclass(frozen=True)
class PairKey:
    """What makes a result reusable: both inputs' content hashes, the config and the models."""

    source_hash: str
    target_hash: str
    config_fingerprint: str
    model_versions: str = "{}"  # canonical JSON; build with PairKey.make to canonicalise a dict

    @classmethod
    def make(
        cls, source_hash: str, target_hash: str, config_fingerprint: str, model_versions: dict | str | None = None
    ) -> PairKey:
        return cls(source_hash, target_hash, config_fingerprint, canonical_versions(model_versions))

    def as_tuple(self) -> tuple[str, str, str, str]:
        return (self.source_hash, self.target_hash, self.config_fingerprint, self.model_versions)


@dataclass
class CatalogRow:
    """One pair's row."""

    id: int
    key: PairKey
    pair_id: str
    part_serial: str | None
    family: str | None
    scan_date: str | None
    status: str
    error: str | None
    metrics: dict
    archive_path: str | None
    attempts: int
    worker: str | None
    created_at: str
    updated_at: str

    def to_json(self) -> dict:
        d = {k: v for k, v in self.__dict__.items() if k != "key"}
        d.update(
            source_hash=self.key.source_hash,
            target_hash=self.key.target_hash,
            config_fingerprint=self.key.config_fingerprint,
            model_versions=json.loads(self.key.model_versions),
        )
        return d


def _now() -> datetime:
    return datetime.now(UTC)


def _iso(t: datetime) -> str:
    # Fixed width so that text comparison in SQL orders timestamps correctly.
    return t.strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def _date_text(d: date | str | None) -> str | None:
    if d is None:
        return None
    if isinstance(d, datetime):
        return d.date().isoformat()
    if isinstance(d, date):
        return d.isoformat()
    return date.fromisoformat(str(d)).isoformat()  # validates YYYY-MM-DD


def _json_default(o):
    # numpy scalars and arrays in metrics from the pipeline
    if hasattr(o, "tolist"):
        return o.tolist()
    return str(o)


def _worker_name() -> str:
    return f"{os.uname().nodename}:{os.getpid()}"


class Catalog:
    """The results catalog in one SQLite file (created on first use)."""

    def __init__(
        self, path: str | os.PathLike, lease_s: float = 3600.0, busy_timeout_s: float = 30.0, retries: int = 8
    ):
        self.path = Path(path)
        self.lease_s = float(lease_s)
        self.busy_timeout_s = float(busy_timeout_s)
        self.retries = int(retries)
        self._local = threading.local()
        self._conn()  # fail here, naming the file, rather than at the first claim

    # Pickle as configuration only: each process opens its own connection.
    def __getstate__(self) -> dict:
        return {
            "path": self.path,
            "lease_s": self.lease_s,
            "busy_timeout_s": self.busy_timeout_s,
            "retries": self.retries,
        }

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._local = threading.local()

    def __repr__(self) -> str:
        return f"Catalog({str(self.path)!r})"

    def _conn(self) -> sqlite3.Connection:
        conn = getattr(self._local, "conn", None)
        if conn is not None and self._local.pid == os.getpid():
            return conn
        if conn is not None:
            # Inherited across fork: SQLite forbids using it in the child, and closing it here could
            # disturb the parent's locks, so it is kept open and unused.
            _INHERITED.append(conn)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            # isolation_level=None: we issue BEGIN IMMEDIATE / COMMIT ourselves.
            conn = sqlite3.connect(self.path, timeout=self.busy_timeout_s, isolation_level=None)
            conn.row_factory = sqlite3.Row
            conn.execute(f"PRAGMA busy_timeout = {int(self.busy_timeout_s * 1000)}")
            mode = self._retry(lambda: conn.execute("PRAGMA journal_mode = WAL").fetchone()[0])
            if mode.lower() != "wal":
                raise CatalogError(f"{self.path}: SQLite refused WAL mode (got '{mode}'); use a local filesystem")
            # NORMAL with WAL: a power cut may lose the last commits, never corrupts the file.
            conn.execute("PRAGMA synchronous = NORMAL")
            self._retry(lambda: conn.executescript(_SCHEMA))
        except sqlite3.DatabaseError as e:
            raise CatalogError(f"{self.path}: cannot open the results catalog ({e})") from None
        self._local.conn, self._local.pid = conn, os.getpid()
        return conn

    def close(self) -> None:
        """Close this thread's connection (a later call reopens it)."""
        conn = getattr(self._local, "conn", None)
        if conn is not None:
            conn.close()
            self._local.conn = None

    def _retry(self, fn):
        delay = 0.01
        for attempt in range(self.retries + 1):
            try:
                return fn()
            except sqlite3.OperationalError as e:
                msg = str(e).lower()
                if attempt == self.retries or ("locked" not in msg and "busy" not in msg):
                    raise CatalogError(f"{self.path}: {e}") from None
                time.sleep(delay)
                delay = min(delay * 2, 1.0)

    def _write(self, fn):
        """Run fn(conn) inside BEGIN IMMEDIATE ... COMMIT, retrying when the database is busy."""

        def attempt():
            conn = self._conn()
            conn.execute("BEGIN IMMEDIATE")
            try:
                out = fn(conn)
            except BaseException:
                conn.execute("ROLLBACK")
                raise
            conn.execute("COMMIT")
            return out

        return self._retry(attempt)

    # --- writers -----------------------------------------------------------------------------

    def claim(
        self,
        key: PairKey,
        pair_id: str,
        part: str | None = None,
        date: date | str | None = None,
        family: str | None = None,
        force: bool = False,
        worker: str | None = None,
    ) -> bool:
        """Take the pair for this worker: True if it is now ours ('running'), False if done or running elsewhere.

        A new pair is inserted; a pending or failed one is taken over, as is a running one whose
        lease (`lease_s` since its last update) ran out. `force` takes even a done or running pair.
        """
        scan_date = _date_text(date)
        worker = worker or _worker_name()

        def fn(conn: sqlite3.Connection) -> bool:
            now = _now()
            row = conn.execute(
                "SELECT status, updated_at FROM pairs WHERE source_hash=? AND target_hash=? "
                "AND config_fingerprint=? AND model_versions=?",
                key.as_tuple(),
            ).fetchone()
            if row is None:
                conn.execute(
                    "INSERT INTO pairs (source_hash, target_hash, config_fingerprint, model_versions, pair_id, "
                    "part_serial, family, scan_date, status, attempts, worker, created_at, updated_at) "
                    "VALUES (?, ?, ?, ?, ?, ?, ?, ?, 'running', 1, ?, ?, ?)",
                    (*key.as_tuple(), pair_id, part, family, scan_date, worker, _iso(now), _iso(now)),
                )
                return True
            if not force:
                if row["status"] == "done":
                    return False
                fresh = row["updated_at"] > _iso(now - timedelta(seconds=self.lease_s))
                if row["status"] == "running" and fresh:
                    return False
            conn.execute(
                "UPDATE pairs SET status='running', error=NULL, attempts=attempts+1, worker=?, updated_at=?, "
                "pair_id=?, part_serial=COALESCE(?, part_serial), family=COALESCE(?, family), "
                "scan_date=COALESCE(?, scan_date) WHERE source_hash=? AND target_hash=? "
                "AND config_fingerprint=? AND model_versions=?",
                (worker, _iso(now), pair_id, part, family, scan_date, *key.as_tuple()),
            )
            return True

        return self._write(fn)

    def add_pending(
        self,
        key: PairKey,
        pair_id: str,
        part: str | None = None,
        date: date | str | None = None,
        family: str | None = None,
    ) -> bool:
        """Record a pair as pending (a planned batch); True if it was new, False if the key was already there."""

        def fn(conn: sqlite3.Connection) -> bool:
            now = _iso(_now())
            cur = conn.execute(
                "INSERT OR IGNORE INTO pairs (source_hash, target_hash, config_fingerprint, model_versions, pair_id, "
                "part_serial, family, scan_date, status, created_at, updated_at) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?, 'pending', ?, ?)",
                (*key.as_tuple(), pair_id, part, family, _date_text(date), now, now),
            )
            return cur.rowcount == 1

        return self._write(fn)

    def _update(self, key: PairKey, sql: str, params: tuple) -> None:
        def fn(conn: sqlite3.Connection) -> None:
            cur = conn.execute(
                f"UPDATE pairs SET {sql}, updated_at=? WHERE source_hash=? AND target_hash=? "
                "AND config_fingerprint=? AND model_versions=?",
                (*params, _iso(_now()), *key.as_tuple()),
            )
            if cur.rowcount != 1:
                raise CatalogError(f"{self.path}: no row for pair key {key} (claim it first)")

        self._write(fn)

    def mark_done(self, key: PairKey, metrics: dict | None = None, archive: str | os.PathLike | None = None) -> None:
        """The pair finished: store its metrics (JSON) and the result archive's path."""
        blob = json.dumps(metrics or {}, sort_keys=True, default=_json_default, allow_nan=False)
        self._update(
            key,
            "status='done', error=NULL, metrics=?, archive_path=?",
            (blob, None if archive is None else str(archive)),
        )

    def mark_failed(self, key: PairKey, error: str) -> None:
        """The pair failed with this error; a later claim may retry it."""
        self._update(key, "status='failed', error=?", (str(error),))

    def heartbeat(self, key: PairKey) -> None:
        """Renew a running pair's lease (for pairs that take longer than `lease_s`)."""
        self._update(key, "status=status", ())

    # --- readers -----------------------------------------------------------------------------

    def get(self, key: PairKey) -> CatalogRow | None:
        """The pair's row, or None."""
        row = self._retry(
            lambda: (
                self._conn()
                .execute(
                    "SELECT * FROM pairs WHERE " + _KEY_WHERE,
                    key.as_tuple(),
                )
                .fetchone()
            )
        )
        return None if row is None else _row(row)

    def is_done(self, key: PairKey) -> bool:
        """True if the pair has a done row under this exact key."""
        row = self.get(key)
        return row is not None and row.status == "done"

    def query(
        self,
        date_from: date | str | None = None,
        date_to: date | str | None = None,
        part: str | None = None,
        status: str | None = None,
    ) -> list[CatalogRow]:
        """Rows with scan_date in [date_from, date_to] (inclusive, either open), by part and status, oldest first."""
        if status is not None and status not in STATUSES:
            raise ValueError(f"status must be one of {STATUSES}, got {status!r}")
        where, params = [], []
        if date_from is not None:
            where.append("scan_date >= ?")
            params.append(_date_text(date_from))
        if date_to is not None:
            where.append("scan_date <= ?")
            params.append(_date_text(date_to))
        if part is not None:
            where.append("part_serial = ?")
            params.append(part)
        if status is not None:
            where.append("status = ?")
            params.append(status)
        sql = "SELECT * FROM pairs" + (" WHERE " + " AND ".join(where) if where else "") + " ORDER BY id"
        rows = self._retry(lambda: self._conn().execute(sql, params).fetchall())
        return [_row(r) for r in rows]

    def counts(self) -> dict[str, int]:
        """Number of rows per status."""
        rows = self._retry(
            lambda: self._conn().execute("SELECT status, COUNT(*) FROM pairs GROUP BY status").fetchall()
        )
        out = dict.fromkeys(STATUSES, 0)
        out.update({r[0]: r[1] for r in rows})
        return out


def _row(r: sqlite3.Row) -> CatalogRow:
    return CatalogRow(
        id=r["id"],
        key=PairKey(r["source_hash"], r["target_hash"], r["config_fingerprint"], r["model_versions"]),
        pair_id=r["pair_id"],
        part_serial=r["part_serial"],
        family=r["family"],
        scan_date=r["scan_date"],
        status=r["status"],
        error=r["error"],
        metrics=json.loads(r["metrics"]) if r["metrics"] else {},
        archive_path=r["archive_path"],
        attempts=r["attempts"],
        worker=r["worker"],
        created_at=r["created_at"],
        updated_at=r["updated_at"],
    )
