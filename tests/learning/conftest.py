"""A small vortex instrument (64-px pupil, 32-px frames) and a tiny model trained on it, in seconds."""

import pytest

from lowfc.files import apply_overrides
from lowfc.learning.dataset import DatasetSpec, generate
from lowfc.learning.network import NetworkConfig
from lowfc.estimators.td_inference import InputNormalisation
from lowfc.learning.recipe import DataRecipe
from lowfc.learning.train import TrainSettings
from lowfc.optics.instrument import Instrument
from lowfc.optics.presets import get_preset

TINY_NET = {"channels": (4, 8), "dense": (32,)}


def tiny_config():
    return apply_overrides(get_preset("keck-nirc2-lp-vortex"), ["pupil_px=64", "detector.num_px=32"])


@pytest.fixture(scope="session")
def tiny_instrument():
    return Instrument(tiny_config(), seed=0)


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """Three shards of 200 randomised pairs."""
    d = tmp_path_factory.mktemp("td-data")
    spec = DatasetSpec(tiny_config(), DataRecipe.randomised(bandwidth_wavelengths=2), seed=7, shard_size=200,
                       num_shards=3)
    generate(d, spec)
    return d


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory, tiny_dataset):
    """A model directory (card, safetensors weights; its ONNX export in the cache) trained for two epochs."""
    from lowfc.learning.workflow import train_model

    models = tmp_path_factory.mktemp("models")
    settings = TrainSettings(epochs=2, batch_size=50, learning_rate=3e-3, seed=0, patience=5)
    train_model(tiny_dataset, models / "tiny-vortex", None, settings, TINY_NET, command=["lowfc", "train", "..."])
    return models / "tiny-vortex"


def tiny_net_config(instrument):
    return NetworkConfig(frame_shape=tuple(instrument.frame_shape), num_modes=instrument.num_modes, **TINY_NET)


def tiny_norm(instrument, recipe=None):
    return InputNormalisation(peak=instrument.unocculted_peak, log_floor=(recipe or DataRecipe()).log_floor)
