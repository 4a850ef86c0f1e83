"""Pairs of scans as the flows see them: small references (paths + content hashes) and their loaded arrays.

Two places hold scans, and the flows read both:
- the inbox (written by `medpnet synth --inbox`): inbox/YYYY-MM-DD/<part-serial>/view-<k>.ply and
  view-<k>.pose.json, optional truth.json;
- the sensor logs (written by `medpnet ingest`): ARCHIVE/sensor/YYYY-MM-DD/<part-serial>.mcap, the views with
  their robot poses. A part still in the inbox is read from there; its sensor log is the same scans.
A pair is two consecutive views of one part: target = view k, source = view k+1, with the robot-pose prior
  prior_T_target_source = inv(T_world_tcp_k @ T_tcp_sensor) @ (T_world_tcp_k1 @ T_tcp_sensor).
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass
from datetime import date
from pathlib import Path

import numpy as np
from pydantic import BaseModel

from registration import se3
from registration.preprocess import Prepared
from storage import clouds

_VIEW = re.compile(r"^view-(\d+)\.ply$")


class PairRef(BaseModel):
    """One pair by reference: what a Prefect parameter or a Ray argument may carry (no arrays)."""

    pair_id: str  # "<date>/<part-serial>/<k>-<k+1>"
    date: date
    part_serial: str
    family: str = ""
    station: str = ""
    source_path: str
    target_path: str
    source_hash: str
    target_hash: str
    prior_T_target_source: list[list[float]] | None = None
    gt_T_target_source: list[list[float]] | None = None
    # [k_target, k_source] in the sensor log at source_path (= target_path); None: two scan files.
    sensor_views: list[int] | None = None

    def names(self) -> tuple[str, str]:
        """(source, target) as an error message names them: the file, and the view for a sensor log."""
        if self.sensor_views is None:
            return self.source_path, self.target_path
        k_target, k_source = self.sensor_views
        return f"{self.source_path} (view {k_source})", f"{self.target_path} (view {k_target})"


def _writable(obj):
    """obj with every read-only array inside (dicts, lists, tuples) replaced by a writable copy."""
    if isinstance(obj, np.ndarray):
        return obj if obj.flags.writeable else obj.copy()
    if isinstance(obj, dict):
        return {k: _writable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return type(obj)(_writable(v) for v in obj)
    return obj


@dataclass
class PairData:
    """A loaded pair: (N, 3) float64 clouds in mm, with the prior and ground truth as 4x4 arrays.

    `prepared` is the pair checked and prepared once (stray returns dropped, scale, voxel levels) for the coarse
    stage and both fine channels; it travels with the pair through Ray's object store (its Open3D caches do not).
    """

    ref: PairRef
    source: np.ndarray
    target: np.ndarray
    prior_T_target_source: np.ndarray | None
    gt_T_target_source: np.ndarray | None
    prepared: Prepared | None = None

    def __setstate__(self, state: dict) -> None:
        # Ray hands arrays out of its object store read-only (zero-copy); Open3D needs writable ones.
        prepared = state.get("prepared")
        if prepared is not None:
            prepared.__dict__.update(_writable(prepared.__dict__))
        self.__dict__.update(_writable(state))


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise clouds.InputError(path, f"not a readable JSON file ({e})") from None


def _sensor_pose(pose: dict, path: Path) -> np.ndarray:
    try:
        return se3.from_list(pose["T_world_tcp"]) @ se3.from_list(pose["T_tcp_sensor"])
    except (KeyError, ValueError, TypeError) as e:
        raise clouds.InputError(path, f"pose file lacks a valid T_world_tcp / T_tcp_sensor ({e})") from None


def _hash_or_empty(path: Path) -> str:
    # An unreadable scan still becomes a pair: loading it fails that pair alone, with the file named.
    try:
        return clouds.content_hash(path)
    except OSError:
        return ""


def _part_pairs(day: date, part_dir: Path) -> list[PairRef]:
    views = sorted((int(m.group(1)), p) for p in part_dir.iterdir() if (m := _VIEW.match(p.name)))
    if len(views) < 2:
        return []
    poses = {}
    for k, p in views:
        pose_path = p.with_name(f"view-{k}.pose.json")
        poses[k] = (_read_json(pose_path), pose_path) if pose_path.is_file() else None
    truth_path = part_dir / "truth.json"
    truth = _read_json(truth_path).get("T_world_sensor") if truth_path.is_file() else None
    meta = next((pose for pose, _ in filter(None, poses.values())), {})
    refs = []
    for (k, target), (k1, source) in zip(views, views[1:], strict=False):
        if k1 != k + 1:
            continue  # a missing view breaks the chain; the views around it are not consecutive
        prior = None
        if poses[k] and poses[k1]:
            prior = se3.invert(_sensor_pose(*poses[k])) @ _sensor_pose(*poses[k1])
        gt = None
        if truth is not None and k1 < len(truth):
            gt = se3.invert(se3.from_list(truth[k])) @ se3.from_list(truth[k1])
        refs.append(
            PairRef(
                pair_id=f"{day.isoformat()}/{part_dir.name}/{k}-{k1}",
                date=day,
                part_serial=str(meta.get("part_serial", part_dir.name)),
                family=str(meta.get("family", "")),
                station=str(meta.get("station", "")),
                source_path=str(source.resolve()),
                target_path=str(target.resolve()),
                source_hash=_hash_or_empty(source),
                target_hash=_hash_or_empty(target),
                prior_T_target_source=None if prior is None else se3.as_list(prior),
                gt_T_target_source=None if gt is None else se3.as_list(gt),
            )
        )
    return refs


def _days(root: Path, date_from: date, date_to: date) -> list[tuple[date, Path]]:
    """The YYYY-MM-DD folders under root within the window, in date order."""
    out = []
    for day_dir in sorted(p for p in root.iterdir() if p.is_dir()):
        try:
            day = date.fromisoformat(day_dir.name)
        except ValueError:
            continue  # not a YYYY-MM-DD folder
        if date_from <= day <= date_to:
            out.append((day, day_dir))
    return out


def _wanted(ref: PairRef, part_serials: list[str] | None, families: list[str] | None) -> bool:
    return not (part_serials and ref.part_serial not in part_serials) and not (families and ref.family not in families)


def discover_pairs(
    inbox: str | Path,
    date_from: date,
    date_to: date,
    part_serials: list[str] | None = None,
    families: list[str] | None = None,
) -> list[PairRef]:
    """Every consecutive-view pair in the inbox scanned between date_from and date_to (inclusive), filtered."""
    inbox = Path(inbox)
    if not inbox.is_dir():
        raise clouds.InputError(inbox, "no such inbox folder")
    refs = []
    for day, day_dir in _days(inbox, date_from, date_to):
        for part_dir in sorted(p for p in day_dir.iterdir() if p.is_dir()):
            refs += [ref for ref in _part_pairs(day, part_dir) if _wanted(ref, part_serials, families)]
    return refs


def _log_view_hashes(path: Path, n_views: int, view_hashes: list[str]) -> list[str]:
    """The catalog hash of each view of a sensor log: the sha256 of the view's source file that ingest recorded
    (so a part keeps its key whether it is read from the inbox or its log); else one from the log's bytes."""
    if len(view_hashes) == n_views and all(view_hashes):
        return list(view_hashes)
    whole = clouds.content_hash(path)
    return [hashlib.sha256(f"{whole}:{k}".encode()).hexdigest() for k in range(n_views)]


def _log_pairs(day: date, log: Path) -> list[PairRef]:
    from storage.mcap_archive import ArchiveError, read_sensor_log_scan

    path = str(log.resolve())
    common = dict(date=day, source_path=path, target_path=path)
    try:
        scan = read_sensor_log_scan(log)
        hashes = _log_view_hashes(log, scan["n_views"], scan["view_hashes"])
    except (ArchiveError, OSError):
        # An unreadable log still becomes a pair: loading it fails that pair alone, with the file named.
        try:
            hashes = _log_view_hashes(log, 2, [])
        except OSError:
            hashes = ["", ""]
        return [PairRef(pair_id=f"{day.isoformat()}/{log.stem}/0-1", part_serial=log.stem, source_hash=hashes[1],
                        target_hash=hashes[0], sensor_views=[0, 1], **common)]  # fmt: skip
    return [
        PairRef(
            pair_id=f"{day.isoformat()}/{log.stem}/{k}-{k + 1}",
            part_serial=str(scan.get("part_serial") or log.stem),
            family=str(scan.get("family", "")),
            station=str(scan.get("station", "")),
            source_hash=hashes[k + 1],
            target_hash=hashes[k],
            sensor_views=[k, k + 1],
            **common,
        )
        for k in range(scan["n_views"] - 1)
    ]


def discover_sensor_pairs(
    archive_root: str | Path,
    date_from: date,
    date_to: date,
    part_serials: list[str] | None = None,
    families: list[str] | None = None,
    skip_parts: set[tuple[date, str]] = frozenset(),
) -> list[PairRef]:
    """Every consecutive-view pair in the sensor logs (ARCHIVE/sensor/YYYY-MM-DD/<serial>.mcap) of the window.

    Only the logs' scan records are read here (serial, family, view count, view hashes), never their points;
    `skip_parts` are (date, serial) parts taken from elsewhere (the inbox).
    """
    root = Path(archive_root) / "sensor"
    if not root.is_dir():
        return []
    refs = []
    for day, day_dir in _days(root, date_from, date_to):
        for log in sorted(day_dir.glob("*.mcap")):
            if log.name.startswith(".") or (day, log.stem) in skip_parts:
                continue  # a write in progress (atomic temp file), or a part read from the inbox
            refs += [ref for ref in _log_pairs(day, log) if _wanted(ref, part_serials, families)]
    return refs


def discover_all(
    inbox: str | Path | None,
    archive_root: str | Path | None,
    date_from: date,
    date_to: date,
    part_serials: list[str] | None = None,
    families: list[str] | None = None,
) -> list[PairRef]:
    """Inbox pairs, then sensor-log pairs of parts not in the inbox (None skips a source; a missing folder is empty)."""
    refs = []
    if inbox is not None and Path(inbox).is_dir():
        refs = discover_pairs(inbox, date_from, date_to, part_serials, families)
    if archive_root is not None:
        # A part's folder in the inbox (views or not) is that part: its sensor log is the same scans.
        in_inbox = set()
        if inbox is not None and Path(inbox).is_dir():
            days = _days(Path(inbox), date_from, date_to)
            in_inbox = {(day, p.name) for day, d in days for p in d.iterdir() if p.is_dir()}
        refs += discover_sensor_pairs(archive_root, date_from, date_to, part_serials, families, in_inbox)
    return refs


def _load_sensor_pair(ref: PairRef) -> PairData:
    from storage.mcap_archive import ArchiveError, read_sensor_log

    path = Path(ref.source_path)
    try:
        log = read_sensor_log(path)
    except ArchiveError as e:
        raise clouds.InputError(path, e.problem) from None
    k_target, k_source = ref.sensor_views
    if k_source >= len(log.views):
        raise clouds.InputError(path, f"the log has {len(log.views)} views, no view {k_source}")
    hashes = _log_view_hashes(path, len(log.views), log.view_hashes)
    if (ref.target_hash, ref.source_hash) != (hashes[k_target], hashes[k_source]):
        raise clouds.InputError(path, "the log changed after it was discovered (view hashes differ)")
    return PairData(
        ref,
        np.array(log.views[k_source].points, dtype=np.float64),
        np.array(log.views[k_target].points, dtype=np.float64),
        log.prior_T_target_source(k_target, k_source),
        log.truth_T_target_source(k_target, k_source),
    )


def load_pair(ref: PairRef) -> PairData:
    """Read both scans (clear InputError naming a bad file) and check they are the bytes that were discovered."""
    if ref.sensor_views is not None:
        return _load_sensor_pair(ref)
    source = clouds.read_points(ref.source_path)
    target = clouds.read_points(ref.target_path)
    for path, want in ((ref.source_path, ref.source_hash), (ref.target_path, ref.target_hash)):
        if want and clouds.content_hash(path) != want:
            raise clouds.InputError(path, "the file changed after it was discovered (content hash differs)")
    as_T = lambda rows: None if rows is None else se3.from_list(rows)  # noqa: E731
    return PairData(ref, source, target, as_T(ref.prior_T_target_source), as_T(ref.gt_T_target_source))
