"""Pairs of scans as the flows see them: small references (paths + content hashes) and their loaded arrays.

Inbox layout (written by `medpnet synth --inbox`, read here):
  inbox/YYYY-MM-DD/<part-serial>/view-<k>.ply and view-<k>.pose.json, optional truth.json.
A pair is two consecutive views of one part: target = view k, source = view k+1, with the robot-pose prior
  prior_T_target_source = inv(T_world_tcp_k @ T_tcp_sensor) @ (T_world_tcp_k1 @ T_tcp_sensor).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from datetime import date
from pathlib import Path

import numpy as np
from pydantic import BaseModel

from registration import se3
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


@dataclass
class PairData:
    """A loaded pair: (N, 3) float64 clouds in mm, with the prior and ground truth as 4x4 arrays."""

    ref: PairRef
    source: np.ndarray
    target: np.ndarray
    prior_T_target_source: np.ndarray | None
    gt_T_target_source: np.ndarray | None

    def __setstate__(self, state: dict) -> None:
        # Ray hands arrays out of its object store read-only (zero-copy); Open3D needs writable ones.
        for k, v in state.items():
            if isinstance(v, np.ndarray) and not v.flags.writeable:
                state[k] = v.copy()
        self.__dict__.update(state)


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
    for day_dir in sorted(p for p in inbox.iterdir() if p.is_dir()):
        try:
            day = date.fromisoformat(day_dir.name)
        except ValueError:
            continue  # not a YYYY-MM-DD folder
        if not date_from <= day <= date_to:
            continue
        for part_dir in sorted(p for p in day_dir.iterdir() if p.is_dir()):
            for ref in _part_pairs(day, part_dir):
                if part_serials and ref.part_serial not in part_serials:
                    continue
                if families and ref.family not in families:
                    continue
                refs.append(ref)
    return refs


def load_pair(ref: PairRef) -> PairData:
    """Read both scans (clear InputError naming a bad file) and check they are the bytes that were discovered."""
    source = clouds.read_points(ref.source_path)
    target = clouds.read_points(ref.target_path)
    for path, want in ((ref.source_path, ref.source_hash), (ref.target_path, ref.target_hash)):
        if want and clouds.content_hash(path) != want:
            raise clouds.InputError(path, "the file changed after it was discovered (content hash differs)")
    as_T = lambda rows: None if rows is None else se3.from_list(rows)  # noqa: E731
    return PairData(ref, source, target, as_T(ref.prior_T_target_source), as_T(ref.gt_T_target_source))
