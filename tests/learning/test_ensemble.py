"""An ensemble of TD models: the mean of their estimates, from several model directories."""

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from lowfc.cli import app
from lowfc.estimators import FrameError
from lowfc.estimators.tokyo_drift import TokyoDriftEnsemble
from lowfc.learning.model_dir import ModelDirectoryError, load_td, load_td_estimator, td_model_list
from lowfc.learning.train import TrainSettings
from lowfc.optics.instrument import Instrument

from .conftest import TINY_NET

SHIPPED = str(Path(__file__).resolve().parents[2] / "models" / "nirc2-vortex-20")


@pytest.fixture(scope="module")
def second_model(tmp_path_factory, tiny_dataset):
    """Another tiny model on the same data, trained from another seed: it errs otherwise."""
    from lowfc.learning.workflow import train_model

    out = tmp_path_factory.mktemp("models") / "tiny-vortex-b"
    settings = TrainSettings(epochs=2, batch_size=50, learning_rate=3e-3, seed=1, patience=5)
    train_model(tiny_dataset, out, None, settings, TINY_NET, command=["lowfc", "train", "..."])
    return out


def _pairs(instrument, n=3, seed=4):
    rng = np.random.default_rng(seed)
    frames = [instrument.images(rng.normal(0, 0.2, (1, 20)))[0].astype(np.float64) for _ in range(n + 1)]
    return frames, [rng.normal(0, 0.1, 20) for _ in range(n)]


def test_the_ensemble_estimates_the_mean_of_its_models(tiny_model, second_model, tiny_instrument):
    ens = load_td(f"{tiny_model},{second_model}", tiny_instrument)
    assert isinstance(ens, TokyoDriftEnsemble) and ens.model_name == "tiny-vortex+tiny-vortex-b"
    a, b = (load_td_estimator(d, tiny_instrument) for d in (tiny_model, second_model))
    frames, changes = _pairs(tiny_instrument)
    first = ens.estimate(frames[0])  # no previous frame: the members' probe
    np.testing.assert_allclose(first.probe_rad, a.estimate(frames[0]).probe_rad)
    b.estimate(frames[0])
    differ = 0.0
    for k, d in enumerate(changes):
        e, ea, eb = ens.estimate(frames[k + 1], frames[k], d), a.estimate(frames[k + 1], frames[k], d), \
            b.estimate(frames[k + 1], frames[k], d)
        np.testing.assert_allclose(e.coefficients_rad, (ea.coefficients_rad + eb.coefficients_rad) / 2, atol=1e-9)
        assert e.quality == pytest.approx((ea.quality + eb.quality) / 2) and e.probe_rad is None
        differ = max(differ, float(np.abs(ea.coefficients_rad - eb.coefficients_rad).max()))
    assert differ > 1e-3  # the two models do err apart: the mean is not either one
    c, p = ens.predict(np.stack(frames[1:]), np.stack(frames[:-1]), np.stack(changes))
    ca, pa = a.predict(np.stack(frames[1:]), np.stack(frames[:-1]), np.stack(changes))
    cb, pb = b.predict(np.stack(frames[1:]), np.stack(frames[:-1]), np.stack(changes))
    np.testing.assert_allclose(c, (ca + cb) / 2, atol=1e-9)
    np.testing.assert_allclose(p, (pa + pb) / 2, atol=1e-9)
    # one directory is the model itself, not an ensemble of one
    assert not isinstance(load_td(str(tiny_model), tiny_instrument), TokyoDriftEnsemble)


def test_a_bad_frame_is_refused_and_the_ensemble_pairs_the_next_with_the_last_good_one(tiny_model, second_model,
                                                                                        tiny_instrument):
    ens, ref = (load_td([tiny_model, second_model], tiny_instrument) for _ in range(2))
    frames, changes = _pairs(tiny_instrument, n=2)
    for e in (ens, ref):
        e.estimate(frames[0])
        e.estimate(frames[1], frames[0], changes[0])
    with pytest.raises(FrameError, match="shape"):
        ens.estimate(np.zeros((5, 5)), frames[1], changes[1])
    with pytest.raises(FrameError):
        ens.estimate(np.full_like(frames[2], np.nan), frames[1], changes[1])
    np.testing.assert_allclose(ens.estimate(frames[2], frames[1], changes[1]).coefficients_rad,
                               ref.estimate(frames[2], frames[1], changes[1]).coefficients_rad, atol=1e-9)


def test_models_that_do_not_fit_the_instrument_or_each_other_are_refused(tiny_model, tiny_instrument):
    with pytest.raises(ModelDirectoryError, match="frame_shape"):  # the shipped model reads 64 x 64 frames
        load_td([tiny_model, SHIPPED], tiny_instrument)
    tiny = load_td_estimator(tiny_model, tiny_instrument)
    from lowfc.learning.model_dir import load_card, trained_instrument

    shipped = load_td_estimator(SHIPPED, Instrument(trained_instrument(load_card(SHIPPED)), seed=0))
    with pytest.raises(ValueError, match="share them"):
        TokyoDriftEnsemble([tiny, shipped])
    with pytest.raises(ValueError, match="at least two"):
        TokyoDriftEnsemble([tiny])
    with pytest.raises(ValueError, match="no model directory"):
        td_model_list(f"{tiny_model},")


def test_the_command_line_refuses_to_record_an_ensemble_in_a_card(tiny_model, second_model):
    res = CliRunner().invoke(app, ["evaluate", "td", "--model", f"{tiny_model},{second_model}", "--record"])
    assert res.exit_code != 0 and "ensemble" in res.output
