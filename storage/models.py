"""The model registry: versioned weights with metadata, and a champion pointer swapped atomically.

Layout: root/<name>/<version>/{<weights file>, metadata.json} and root/<name>/champion.json.
A version directory is assembled under a hidden temp name and renamed into place, so a reader
never sees half a version, and two trainers registering at once get different versions (the
rename fails for the second, which takes the next number). `champion.json` is replaced with
os.replace: a reader sees the old champion or the new one. Promotions are appended to
history.jsonl. With no champion, `champion(name)` falls back to the weights shipped in
registration/weights/, so a fresh machine runs without a registry.
"""

from __future__ import annotations

import errno
import json
import os
import re
import shutil
import tempfile
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

from storage.clouds import atomic_path, content_hash

SHIPPED_DIR = Path(__file__).resolve().parent.parent / "registration" / "weights"
# Which shipped file stands in for each model name when the registry has no champion.
SHIPPED_WEIGHTS = {"coarse": "edcp-v6.pt", "fusion": "fusion-mlp.pt"}
SHIPPED_VERSION = "shipped"

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
_VERSION = re.compile(r"^v(\d+)$")


class RegistryError(LookupError):
    """A model name or version the registry does not hold, or a registry file that cannot be used."""


@dataclass
class ModelVersion:
    """One registered version: where its weights are and what was recorded about it."""

    name: str
    version: str
    weights: Path
    metadata: dict
    champion: bool = False


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds").replace("+00:00", "Z")


def _jsonable(o):
    # numpy scalars and arrays from training metrics
    return o.tolist() if hasattr(o, "tolist") else str(o)


def _check_name(name: str) -> str:
    if not _NAME.match(name or ""):
        raise ValueError(f"model name {name!r} must be letters, digits, '.', '_' or '-'")
    return name


class ModelRegistry:
    """A registry rooted at `root` (created on first write)."""

    def __init__(self, root: str | os.PathLike, shipped_dir: str | os.PathLike | None = None):
        self.root = Path(root)
        self.shipped_dir = Path(shipped_dir) if shipped_dir is not None else SHIPPED_DIR

    def __repr__(self) -> str:
        return f"ModelRegistry({str(self.root)!r})"

    # --- reading -----------------------------------------------------------------------------

    def names(self) -> list[str]:
        """Model names with at least one version."""
        if not self.root.is_dir():
            return []
        return sorted(p.name for p in self.root.iterdir() if p.is_dir() and self.versions(p.name))

    def versions(self, name: str) -> list[str]:
        """Versions of a model, oldest first."""
        d = self.root / _check_name(name)
        if not d.is_dir():
            return []
        found = [(int(m.group(1)), p.name) for p in d.iterdir() if p.is_dir() and (m := _VERSION.match(p.name))]
        return [v for _, v in sorted(found)]

    def get(self, name: str, version: str) -> ModelVersion:
        """One version's weights and metadata."""
        d = self.root / _check_name(name) / version
        meta_path = d / "metadata.json"
        if not _VERSION.match(version) or not meta_path.is_file():
            known = ", ".join(self.versions(name)) or "none"
            raise RegistryError(f"{self.root}: model '{name}' has no version '{version}' (versions: {known})")
        try:
            meta = json.loads(meta_path.read_text())
        except ValueError as e:
            raise RegistryError(f"{meta_path}: not readable JSON ({e})") from None
        champ = self._champion_record(name)
        return ModelVersion(
            name, version, d / meta["weights_file"], meta, champ is not None and champ["version"] == version
        )

    def _champion_record(self, name: str) -> dict | None:
        path = self.root / name / "champion.json"
        try:
            return json.loads(path.read_text())
        except FileNotFoundError:
            return None
        except ValueError as e:
            raise RegistryError(f"{path}: not readable JSON ({e})") from None

    def champion(self, name: str) -> tuple[str, Path]:
        """(version, weights path) of the champion; the shipped weights ("shipped", path) when none is promoted."""
        record = self._champion_record(_check_name(name))
        if record is not None:
            mv = self.get(name, record["version"])
            return mv.version, mv.weights
        shipped = self.shipped_dir / SHIPPED_WEIGHTS.get(name, f"{name}.pt")
        if shipped.is_file():
            return SHIPPED_VERSION, shipped
        raise RegistryError(f"{self.root}: model '{name}' has no champion and no shipped weights at {shipped}")

    def latest(self, name: str) -> ModelVersion | None:
        """The newest registered version (a challenger before it is promoted), or None."""
        versions = self.versions(name)
        return self.get(name, versions[-1]) if versions else None

    def history(self, name: str) -> list[dict]:
        """Promotions of a model, oldest first."""
        path = self.root / _check_name(name) / "history.jsonl"
        if not path.is_file():
            return []
        return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]

    # --- writing -----------------------------------------------------------------------------

    def register(self, name: str, weights_path: str | os.PathLike, metadata: dict | None = None) -> str:
        """Copy the weights (and a sidecar .json of the same stem, if any) in as the next version; return it.

        metadata.json records what the caller gives (metrics, training data, ...) plus created,
        parent (the champion at registration time, unless given) and the weights' sha256.
        """
        weights_path = Path(weights_path)
        if not weights_path.is_file():
            raise FileNotFoundError(f"{weights_path}: no such weights file")
        model_dir = self.root / _check_name(name)
        model_dir.mkdir(parents=True, exist_ok=True)
        record = self._champion_record(name)
        given = dict(metadata or {})
        if "version" in given:  # the model's own version string (e.g. its weights hash): keep it beside ours
            given["model_version"] = given.pop("version")
        meta = {
            "name": name,
            "created": _now(),
            "parent": record["version"] if record else None,
            "metrics": {},
            "training_data": {},
            **given,
            "weights_file": weights_path.name,
            "weights_sha256": content_hash(weights_path),
            "source_path": str(weights_path.resolve()),
        }
        tmp = Path(tempfile.mkdtemp(prefix=".incoming-", dir=model_dir))
        try:
            tmp.chmod(0o755)  # mkdtemp makes it private; a registry is shared by the workers
            shutil.copy2(weights_path, tmp / weights_path.name)
            sidecar = weights_path.with_suffix(".json")
            if sidecar.is_file() and sidecar.name != "metadata.json":
                shutil.copy2(sidecar, tmp / sidecar.name)
            while True:
                versions = self.versions(name)
                n = int(versions[-1][1:]) + 1 if versions else 1
                version = f"v{n}"
                meta["version"] = version
                (tmp / "metadata.json").write_text(json.dumps(meta, indent=2, sort_keys=True, default=_jsonable))
                try:
                    os.rename(tmp, model_dir / version)  # atomic; fails if another writer took this number
                    return version
                except OSError as e:
                    if e.errno not in (errno.EEXIST, errno.ENOTEMPTY):
                        raise
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise

    def promote(self, name: str, version: str, reason: str = "") -> ModelVersion:
        """Make `version` the champion (one atomic rename); returns it."""
        mv = self.get(name, version)
        previous = self._champion_record(name)
        record = {
            "version": version,
            "promoted": _now(),
            "previous": previous["version"] if previous else None,
            "reason": reason,
        }
        path = self.root / name / "champion.json"
        with atomic_path(path) as tmp:
            tmp.chmod(0o644)
            with open(tmp, "w") as f:
                json.dump(record, f, indent=2)
                f.flush()
                os.fsync(f.fileno())
        with open(self.root / name / "history.jsonl", "a") as f:
            f.write(json.dumps(record) + "\n")
        mv.champion = True
        return mv
