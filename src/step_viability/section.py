"""The base of every params.yaml section (``*Params``): an unknown key is an error naming it,
and a validated section is frozen, so a stage cannot change its parameters after the check."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class ParamsSection(BaseModel):
    """A section of params.yaml, or a part of one: unknown keys rejected, values frozen."""

    model_config = ConfigDict(extra="forbid", frozen=True)
