"""Service settings: one pydantic-settings class, environment prefix LOWFC_.

Every field can be set as ``LOWFC_<FIELD>`` (e.g. ``LOWFC_INSTRUMENT=nirc2``,
``LOWFC_API_PORT=8080``, ``LOWFC_ZENOH_CONNECT=tcp/10.0.0.5:7447``) or passed to the
constructor. Lists are comma-separated in the environment.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict
from typing_extensions import Annotated

from .daemon.zenoh_config import DEFAULT_ENDPOINT

__all__ = ["Settings"]


def _split(v):
    if isinstance(v, str):
        return [s.strip() for s in v.split(",") if s.strip()]
    return v


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="LOWFC_", extra="forbid")

    instrument: str = Field("sim", description="<inst> of the Zenoh key expressions")
    preset: str = Field("keck-nirc2-k", description="instrument preset name or a .yaml/.json instrument file")
    overrides: Annotated[list[str], NoDecode] = Field(default_factory=list, description="field=value overrides")
    zenoh_listen: Annotated[list[str], NoDecode] = Field(default_factory=lambda: [DEFAULT_ENDPOINT])
    zenoh_connect: Annotated[list[str], NoDecode] = Field(default_factory=list)
    zenoh_config: str | None = Field(None, description="a json5 Zenoh config file (routers)")
    api_host: str = "127.0.0.1"
    api_port: int = Field(8000, ge=0, le=65535)
    api_token: str | None = Field(None, description="bearer token required by mutating endpoints")
    models_dir: Path = Path("models")
    state_file: Path = Path("lowfc-state.json")
    algorithm: str | None = None
    model: str | None = Field(None, description="Tokyo Drift model to load at start (a directory in models_dir)")
    td_precision: Literal["fp32", "int8"] = Field(
        "fp32", description="Tokyo Drift's dense layers: fp32 (the exported graph) or int8 (quantised at load, faster)")
    td_views: Literal["group", "half-turn", "single"] = Field(
        "group", description="Tokyo Drift's estimate: averaged over the instrument's frame symmetries (group), over "
                             "the pair and its half turn (half-turn, half the views), or of the pair alone (single)")
    gain: float = Field(0.5, gt=0, le=1)
    leak: float = Field(1.0, gt=0, le=1)

    @field_validator("overrides", "zenoh_listen", "zenoh_connect", mode="before")
    @classmethod
    def _lists(cls, v):
        return _split(v)
