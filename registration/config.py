"""Base for every config section: pydantic with defaults, unknown keys rejected, a stable fingerprint."""

from __future__ import annotations

import hashlib
import json

from pydantic import BaseModel, ConfigDict


class Config(BaseModel):
    """A config section. Subclass it with defaults that are good for the common case."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    def fingerprint(self) -> str:
        """16 hex chars of sha256 over the canonical JSON: equal configs give equal keys across runs."""
        blob = json.dumps(self.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(blob.encode()).hexdigest()[:16]
