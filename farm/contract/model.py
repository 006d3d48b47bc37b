"""The base of every contract model: frozen, and strict about unknown fields.

A spec or result with a field this version does not know is refused rather than
silently dropped, so two machines on different versions cannot disagree quietly.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class FrozenModel(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
