"""Where storage keeps its files: the MCAP archive root, the results catalog, the model registry."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field

from registration.config import Config


class StorageConfig(Config):
    """Storage paths; a relative path is taken under the settings' workdir (see `resolved`)."""

    archive_root: Path = Field(
        Path("archive"), description="MCAP root: sensor/YYYY-MM-DD/<serial>.mcap and results/YYYY-MM-DD/*.mcap"
    )
    catalog_path: Path = Field(Path("catalog.sqlite"), description="the SQLite results catalog (WAL; local disk only)")
    models_root: Path = Field(Path("models"), description="the model registry: <name>/<version>/ and champion.json")
    compression: Literal["zstd", "lz4", "none"] = Field("zstd", description="MCAP chunk compression")
    chunk_size: int = Field(1 << 20, gt=0, description="MCAP chunk size in bytes (uncompressed)")
    lease_s: float = Field(
        3600.0, gt=0, description="a catalog row 'running' for longer than this is taken as a dead worker's"
    )

    def resolved(self, workdir: str | Path) -> StorageConfig:
        """A copy with every relative path placed under `workdir`."""
        workdir = Path(workdir)
        return self.model_copy(
            update={
                name: getattr(self, name) if getattr(self, name).is_absolute() else workdir / getattr(self, name)
                for name in ("archive_root", "catalog_path", "models_root")
            }
        )
