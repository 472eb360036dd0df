"""The typed model card: every card format lowfc has shipped reads, migrates and round-trips; a bad
card is refused naming its field."""

import copy
import json
from pathlib import Path

import numpy as np
import pytest

from lowfc.estimators.card import SCHEMA_VERSION, CardError, ModelCard

ROOT = Path(__file__).resolve().parents[2]
# tests/data/cards: the shipped model's card at each format it was committed in (metrics and history cut)
CARDS = sorted((ROOT / "tests" / "data" / "cards").glob("*.json")) + sorted((ROOT / "models").glob("*/card.json"))


def _read(path: Path) -> dict:
    return json.loads(path.read_text())


def test_there_are_historical_and_shipped_cards_to_read():
    assert len(CARDS) >= 7 and any(p.parent.name != "cards" for p in CARDS)


@pytest.mark.parametrize("path", CARDS, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_every_card_format_reads_migrates_and_round_trips(path):
    data = _read(path)
    card = ModelCard.from_dict(data, path.name)
    assert card.schema_version == SCHEMA_VERSION
    assert card.num_modes == data["modes"]["num_modes"] and list(card.frame_shape) == data["frame_shape"]
    norm = card.input_normalisation()
    assert norm.peak == data["normalisation"]["peak"]
    # the oldest cards had neither the soft floor nor the difference channel: both 0
    assert norm.soft_floor == data["normalisation"].get("soft_floor", 0.0)
    assert norm.difference_scale == data["normalisation"].get("difference_scale", 0.0)
    assert len(card.symmetries()) == len(data.get("training", {}).get("augmentation") or [])
    assert card.file_sha256("weights.safetensors") == data["files"]["weights.safetensors"]["sha256"]
    again = ModelCard.from_dict(json.loads(json.dumps(card.to_dict())), "again")
    assert again == card
    # what the card says and the code does not type is kept as written
    for key in set(data) - set(ModelCard.model_fields):
        assert card.to_dict()[key] == data[key]


def test_a_card_without_a_sign_flip_group_has_an_empty_one_and_a_group_is_read():
    data = _read(CARDS[0])
    assert ModelCard.from_dict(data).flip_group().size == 0
    card = ModelCard.from_dict({**data, "sign_flip_group": {"modes": [0, 3, 7], "noll": [4, 7, 11]}})
    np.testing.assert_array_equal(card.flip_group(), [0, 3, 7])
    assert card.to_dict()["sign_flip_group"]["noll"] == [4, 7, 11]


def _broken(edit):
    data = copy.deepcopy(_read(CARDS[-1]))
    edit(data)
    return data


@pytest.mark.parametrize("edit,field", [
    (lambda d: d.pop("modes"), "modes"),
    (lambda d: d["modes"].update(num_modes=0), "modes.num_modes"),
    (lambda d: d["normalisation"].update(peak=-1.0), "normalisation.peak"),
    (lambda d: d["normalisation"].update(gamma=2.0), "normalisation.gamma"),
    (lambda d: d.update(frame_shape=[64]), "frame_shape"),
    (lambda d: d["files"]["weights.safetensors"].update(sha256="abc"), "files.weights.safetensors.sha256"),
    (lambda d: d.update(format="something-else/0"), "format"),
    (lambda d: d.update(schema_version=99), "schema_version"),
    (lambda d: d.update(sign_flip_group={"modes": [1, 1]}), "sign_flip_group.modes"),
    (lambda d: d.update(sign_flip_group={"modes": [0, 99]}), "sign_flip_group.modes"),
], ids=lambda v: v if isinstance(v, str) else "")
def test_a_bad_card_is_refused_naming_the_field(edit, field):
    with pytest.raises(CardError) as err:
        ModelCard.from_dict(_broken(edit), "card.json")
    assert str(err.value).startswith(f"card.json: {field}") or f"{field} " in str(err.value), str(err.value)


@pytest.mark.parametrize("data", [[1, 2], "card", {"name": "no format"}])
def test_what_is_not_a_card_is_refused(data):
    with pytest.raises(CardError, match="not a JSON object|format"):
        ModelCard.from_dict(data)


def test_the_shipped_card_lists_only_files_its_directory_holds():
    for path in (ROOT / "models").glob("*/card.json"):
        card = ModelCard.from_dict(_read(path), str(path))
        assert card.schema_version == SCHEMA_VERSION and _read(path)["schema_version"] == SCHEMA_VERSION
        for name in card.files:
            assert (path.parent / name).is_file(), f"{path} lists {name}, which is not in its directory"
