"""The model card of a trained Tokyo Drift model, typed: what it is for, how its inputs are normalised,
what its files are, and where it came from.

``ModelCard`` is written by training (``lowfc.learning.workflow``) and read everywhere through it
(``lowfc.learning.model_dir.load_card``; the TD estimator is built from it). The fields the code
reads are typed and checked, a refused card naming the field; the provenance (``data``,
``training``, ``init``, ``averaged``, ``loop_rounds``, ``command``) is kept as written.

Versions: ``schema_version`` 2 is this one. A card without it (``format`` "lowfc-td-model/1", every
card shipped before) is version 1 and migrated on read: the normalisation's ``soft_floor`` and
``difference_scale`` default to 0 (the oldest cards had neither), a card without
``training.augmentation`` lists no symmetries, and its ``files`` may list the ``model.onnx`` that
directories of that version carried. ``tests/estimators/test_card.py`` reads every format shipped.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from .td_inference import FrameSymmetry, InputNormalisation

__all__ = ["CARD_FORMAT", "CardError", "ModelCard", "SCHEMA_VERSION"]

CARD_FORMAT = "lowfc-td-model/1"
SCHEMA_VERSION = 2


class CardError(ValueError):
    """A model card that cannot be read, naming the field."""


class _Part(BaseModel):
    model_config = ConfigDict(extra="allow")


class CardModes(_Part):
    num_modes: int = Field(ge=1, description="corrected modes")
    first_noll: int = Field(ge=1, description="Noll index of the first")
    basis: str = "zernike-noll"
    units: str = "rad"


class CardFile(_Part):
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    bytes: int = Field(ge=0)


class CardNormalisation(BaseModel):
    """``InputNormalisation``'s fields (the map pixel power -> network input)."""

    model_config = ConfigDict(extra="forbid")
    peak: float = Field(gt=0)
    log_floor: float = Field(1e-7, gt=0)
    actuation_scale_rad: float = Field(1.0, gt=0)
    soft_floor: float = Field(0.0, ge=0)
    difference_scale: float = Field(0.0, ge=0)


class CardSignFlipGroup(_Part):
    modes: list[int] = Field(description="positions among the corrected modes whose common sign no frame shows")

    @field_validator("modes")
    @classmethod
    def _distinct(cls, v: list[int]) -> list[int]:
        if len(set(v)) != len(v) or any(j < 0 for j in v):
            raise ValueError(f"distinct positions among the corrected modes, got {v}")
        return v


class ModelCard(BaseModel):
    """A Tokyo Drift model's card (``card.json`` of its model directory)."""

    model_config = ConfigDict(extra="allow")

    schema_version: int = SCHEMA_VERSION
    format: str = CARD_FORMAT
    name: str
    algorithm: str = "td"
    preset: str = Field(description="the preset (or instrument file's name) it was trained for")
    instrument: dict | None = Field(None, description="the InstrumentConfig it was trained for, as JSON")
    coronagraph: str | None = None
    modes: CardModes
    frame_shape: tuple[int, int]
    normalisation: CardNormalisation
    network: dict = Field(description="lowfc.learning.network.NetworkConfig, as JSON")
    parameters: int | None = None
    files: dict[str, CardFile] = Field(default_factory=dict)
    sign_flip_group: CardSignFlipGroup | None = None
    metrics: dict[str, list[dict]] = Field(default_factory=dict, description="campaign rows, by campaign")
    training: dict = Field(default_factory=dict, description="settings, time, history, augmentation...")
    data: dict = Field(default_factory=dict, description="the datasets it was trained on")
    init: dict | None = Field(None, description="the model it was fine-tuned from, and that one's chain")
    command: str = ""

    @model_validator(mode="after")
    def _fits(self):
        if self.sign_flip_group is not None and any(j >= self.modes.num_modes for j in self.sign_flip_group.modes):
            raise ValueError(f"sign_flip_group.modes {self.sign_flip_group.modes} are not all among the "
                             f"{self.modes.num_modes} corrected modes")
        return self

    @field_validator("format")
    @classmethod
    def _format(cls, v: str) -> str:
        if v != CARD_FORMAT:
            raise ValueError(f"format is {v!r}, expected {CARD_FORMAT!r}")
        return v

    @field_validator("schema_version")
    @classmethod
    def _version(cls, v: int) -> int:
        if not 1 <= v <= SCHEMA_VERSION:
            raise ValueError(f"schema_version {v} is not one this lowfc reads (1 to {SCHEMA_VERSION})")
        return SCHEMA_VERSION

    @classmethod
    def from_dict(cls, data, where: str = "the card") -> "ModelCard":
        """A card from its JSON object, migrated from older versions; CardError naming the field."""
        if not isinstance(data, dict):
            raise CardError(f"{where} is not a JSON object")
        if "format" not in data:
            raise CardError(f"{where}: format is None, expected {CARD_FORMAT!r}")
        try:
            return cls.model_validate({**data, "schema_version": data.get("schema_version", 1)})
        except ValidationError as e:
            err = e.errors()[0]
            msg = err["msg"].removeprefix("Value error, ")
            field = ".".join(str(p) for p in err["loc"])
            raise CardError(f"{where}: {field}: {msg}" if field else f"{where}: {msg}") from None

    def to_dict(self) -> dict:
        """The card as JSON (what ``card.json`` holds)."""
        return self.model_dump(mode="json", exclude_none=True)

    # -- what the estimator and training read --------------------------------------------------
    @property
    def num_modes(self) -> int:
        return self.modes.num_modes

    def input_normalisation(self) -> InputNormalisation:
        return InputNormalisation(**self.normalisation.model_dump())

    def symmetries(self) -> list[FrameSymmetry]:
        """The frame symmetries it was trained with (``training.augmentation``); none for a card without them."""
        return [FrameSymmetry.from_dict(d) for d in self.training.get("augmentation") or []]

    def flip_group(self) -> np.ndarray:
        """The positions of its ``sign_flip_group`` (empty without one)."""
        return np.asarray([] if self.sign_flip_group is None else self.sign_flip_group.modes, dtype=int)

    def file_sha256(self, name: str) -> str | None:
        entry = self.files.get(name)
        return None if entry is None else entry.sha256
