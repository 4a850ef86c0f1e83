"""The root settings: every config section under one BaseSettings, YAML file and MEDPNET_* env overrides.

Each section is defined next to the code it configures (registration/, storage/, flows/);
this module only composes them, so `medpnet config dump` shows everything a user can set.
Precedence: MEDPNET_* environment variables (nested with `__`), then the YAML file, then defaults.
"""

from __future__ import annotations

from pathlib import Path

import yaml
from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from flows.config import FlowsConfig
from registration.pipeline import PipelineConfig
from registration.synthetic.config import SynthConfig
from storage.config import StorageConfig


class MedpnetSettings(BaseSettings):
    """All of medpnet's settings with their defaults."""

    model_config = SettingsConfigDict(env_prefix="MEDPNET_", env_nested_delimiter="__", extra="forbid")

    workdir: Path = Field(Path("medpnet-demo"), description="where the demo and local runs keep their data")
    seed: int = Field(0, description="seed for everything random that a command does not seed itself")
    storage: StorageConfig = Field(default_factory=StorageConfig, description="MCAP archive, catalog, model registry")
    flows: FlowsConfig = Field(default_factory=FlowsConfig, description="Prefect + Ray: nightly, backfill, retraining")
    synth: SynthConfig = Field(default_factory=SynthConfig, description="medpnet synth: parts, scanner, robot")
    pipeline: PipelineConfig = Field(default_factory=PipelineConfig, description="register: coarse, ICP, NDT, fusion")

    @classmethod
    def settings_customise_sources(
        cls, settings_cls, init_settings, env_settings, dotenv_settings, file_secret_settings
    ):
        # The environment beats the YAML file (passed as init kwargs): ops override a shipped config.
        return env_settings, init_settings


def load_settings(path: str | Path | None = None) -> MedpnetSettings:
    """Defaults, overridden by a YAML file (if given), overridden by MEDPNET_* environment variables."""
    data = {}
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such config file")
        data = yaml.safe_load(path.read_text()) or {}
        if not isinstance(data, dict):
            raise ValueError(f"{path}: a config file must be a YAML mapping, got {type(data).__name__}")
    return MedpnetSettings(**data)


def dump_yaml(settings: MedpnetSettings) -> str:
    """The settings as YAML, loadable again by `load_settings`."""
    return yaml.safe_dump(settings.model_dump(mode="json"), sort_keys=False)
