"""The training-data recipe: the paper's statistics, the randomisation ranges, seeded shards."""

import json
import zipfile

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from lowfc.learning.dataset import DatasetSpec, generate, generate_shard, load_arrays, read_shards, shard_path
from lowfc.learning.recipe import DataRecipe, Generator

from .conftest import tiny_config


def test_a_sparse_share_of_the_errors_lies_in_a_few_modes(tiny_instrument):
    """sparse_fraction: that share of the initial errors in 1 to sparse_max_modes modes (a drift of one mode),
    at the rms the others have; without it every error spreads over all the modes."""
    rng = np.random.default_rng(3)
    d = Generator(tiny_instrument, DataRecipe(sparse_fraction=0.5, sparse_max_modes=2)).draw_errors(4000, rng)
    nonzero = np.count_nonzero(d["initial_rad"], axis=1)
    assert set(np.unique(nonzero)) == {1, 2, 20} and abs(np.mean(nonzero <= 2) - 0.5) < 0.03
    assert np.mean(nonzero == 1) == pytest.approx(0.25, abs=0.03)
    dense = Generator(tiny_instrument, DataRecipe()).draw_errors(4000, np.random.default_rng(3))
    assert np.all(np.count_nonzero(dense["initial_rad"], axis=1) == 20)
    # the same rms range either way (the small-error share included)
    for draws in (d, dense):
        assert np.linalg.norm(draws["initial_rad"], axis=1).max() <= DataRecipe().initial_rms_rad[1] + 1e-9
    sparse_rms = np.linalg.norm(d["initial_rad"][nonzero <= 2], axis=1)
    assert np.median(sparse_rms) == pytest.approx(np.median(np.linalg.norm(dense["initial_rad"], axis=1)), rel=0.1)


def test_modal_statistics_follow_the_paper(tiny_instrument):
    r = DataRecipe()
    d = Generator(tiny_instrument, r).draw_errors(40_000, np.random.default_rng(1))
    e1, a, e2, g, probe = d["initial_rad"], d["actuation_rad"], d["target_rad"], d["gain"], d["probe"]
    assert abs(probe.mean() - r.probe_fraction) < 0.01
    corr = ~probe
    assert g[corr].min() >= r.gain_range[0] and g[corr].max() <= r.gain_range[1]
    assert abs(np.mean(g[corr] > 1.0) - 0.5) < 0.02  # over-correction as often as under-correction
    assert abs(np.mean(e2 > 0) - 0.5) < 0.01  # balanced sign targets
    # With the per-mode flips, the actuation sign does not give the target sign away: without
    # them the target sign is -sign(actuation) whenever the gain is below 1 (half of the samples).
    same = np.mean(np.sign(a[corr]) == np.sign(e2[corr]))
    assert 0.6 < same < 0.9
    np.testing.assert_allclose(e1 + a, e2, atol=1e-12)  # no jitter in the ideal recipe
    rms1 = np.linalg.norm(e1, axis=1)
    assert rms1.max() <= r.initial_rms_rad[1] + 1e-9
    assert np.linalg.norm(e2, axis=1).max() <= r.max_current_rms_rad + 1e-9
    assert 0.2 < np.mean(rms1 < 0.5) < 0.4  # the small-error share is there (0.25 + uniform's 0.13 x 0.75)
    flat = Generator(tiny_instrument, DataRecipe(sign_flip_probability=0.0)).draw_errors(20_000, np.random.default_rng(1))
    c = ~flat["probe"]
    same_unflipped = np.mean(np.sign(flat["actuation_rad"][c]) == np.sign(flat["target_rad"][c]))
    assert 0.5 < same_unflipped < same - 0.05  # the flips are applied, and change the statistics


def test_randomisation_ranges_are_drawn(tiny_instrument):
    r = DataRecipe.randomised(bandwidth_wavelengths=2)
    b = Generator(tiny_instrument, r).sample(400, np.random.default_rng(2))
    assert b.log_contrast.shape == (400, 2, 32, 32) and b.log_contrast.dtype == np.float16
    assert b.log_contrast.min() >= np.log10(r.log_floor) - 1e-3 and b.log_contrast.max() <= 0.5
    noisy = b.photons > 0
    assert abs(noisy.mean() - (1 - r.noise_free_fraction)) < 0.08
    assert b.photons[noisy].min() >= r.photons_per_frame[0] and b.photons[noisy].max() <= r.photons_per_frame[1]
    assert b.higher_order_rms_rad.min() >= 0 and b.higher_order_rms_rad.max() <= r.higher_order_rms_rad[1]
    assert b.higher_order_rms_rad.std() > 0.05
    drawn = {round(float(v), 3) for v in np.unique(b.bandwidth)}
    assert drawn <= {round(v, 3) for v in r.bandwidths} and len(drawn) > 1
    assert abs(b.misaligned.mean() - r.misaligned_fraction) < 0.1
    jit = b.target_rad - b.initial_rad - b.actuation_rad  # jitter: tip and tilt only
    assert np.abs(jit[:, 2:]).max() < 1e-5 and np.abs(jit[:, :2]).max() > 1e-3


def test_the_mixed_recipe_keeps_a_share_of_ideal_samples(tiny_instrument):
    """A quarter of the mixed recipe's samples are the nominal instrument: noise-free, monochromatic,
    aligned, no higher orders and no jitter, their frames exactly the instrument's images."""
    from lowfc.learning.workflow import load_recipe

    r = load_recipe("mixed")
    assert r.ideal_fraction == 0.25 and r.model_dump(exclude={"ideal_fraction"}) == DataRecipe.randomised().model_dump(
        exclude={"ideal_fraction"})
    b = Generator(tiny_instrument, r.model_copy(update={"bandwidth_wavelengths": 2})).sample(600, np.random.default_rng(4))
    jit = np.abs(b.target_rad - b.initial_rad - b.actuation_rad).max(axis=1)
    ideal = (b.photons == 0) & (b.higher_order_rms_rad == 0) & (b.bandwidth == 0) & ~b.misaligned & (jit < 1e-6)
    assert 0.18 < ideal.mean() < 0.36  # 0.25 ideal, plus the few the randomisation leaves unperturbed by chance
    plain = Generator(tiny_instrument, DataRecipe.randomised(bandwidth_wavelengths=2)).sample(600, np.random.default_rng(4))
    jit0 = np.abs(plain.target_rad - plain.initial_rad - plain.actuation_rad).max(axis=1)
    assert np.mean((plain.photons == 0) & (plain.higher_order_rms_rad == 0) & (plain.bandwidth == 0)
                   & ~plain.misaligned & (jit0 < 1e-6)) < 0.02
    k = int(np.flatnonzero(ideal)[0])
    img = tiny_instrument.images(b.target_rad[k][None].astype(np.float64), include_extra=False)[0]
    want = np.log10(np.maximum(img / tiny_instrument.unocculted_peak, r.log_floor))
    np.testing.assert_allclose(b.log_contrast[k, 0].astype(np.float64), want, atol=4e-3)
    with pytest.raises(ValueError, match="ideal_fraction needs 0.0"):
        DataRecipe.mixed(bandwidths=(0.1,), bandwidth_probabilities=None)


def test_each_frame_records_the_higher_orders_it_holds(tiny_instrument):
    """``higher_order_rad`` is the current frame's aberration outside the corrected modes: its rms is the
    sample's static rms within the varying part, and the noise-free, aligned, monochromatic frame is
    the image of the corrected modes' error plus those coefficients on the recipe's basis."""
    r = DataRecipe.randomised(bandwidth_wavelengths=2, higher_order_varying_rms_rad=0.02)
    gen = Generator(tiny_instrument, r)
    b = gen.sample(300, np.random.default_rng(9))
    k_modes = r.higher_order_noll[1] - r.higher_order_noll[0] + 1
    assert b.higher_order_rad.shape == (300, k_modes) == (300, gen.num_higher_orders)
    assert b.higher_order_rad.dtype == np.float32
    rms = np.linalg.norm(b.higher_order_rad, axis=1)
    assert np.abs(rms - b.higher_order_rms_rad).max() <= r.higher_order_varying_rms_rad + 1e-6
    assert np.abs(rms - b.higher_order_rms_rad).max() > 1e-4  # the varying part is in it
    plain = np.flatnonzero((b.photons == 0) & (b.bandwidth == 0) & ~b.misaligned & (b.higher_order_rms_rad > 0.1))
    assert plain.size
    k = int(plain[0])
    phase = (tiny_instrument.phases(b.target_rad[k][None].astype(np.float64), include_extra=False)
             + torch.as_tensor(b.higher_order_rad[k][None]) @ gen.higher)
    img = tiny_instrument.propagator.images(phase)[0].numpy()
    want = np.log10(np.maximum(img / tiny_instrument.unocculted_peak, r.log_floor))
    np.testing.assert_allclose(b.log_contrast[k, 0].astype(np.float64), want, atol=4e-3)
    without = np.log10(np.maximum(tiny_instrument.images(b.target_rad[k][None].astype(np.float64),
                                                         include_extra=False)[0] / tiny_instrument.unocculted_peak,
                                  r.log_floor))
    assert np.abs(b.log_contrast[k, 0] - without).max() > 0.1  # and the higher orders do show in the frame
    # A recipe without higher orders records none.
    assert Generator(tiny_instrument, DataRecipe()).sample(5, np.random.default_rng(0)).higher_order_rad.shape == (5, 0)


def test_frames_carry_the_error_and_the_noise(tiny_instrument):
    """Channel 0 is the current frame (target), channel 1 the previous (initial); noise-free is exact."""
    r = DataRecipe()  # ideal: noise-free, aligned, monochromatic
    b = Generator(tiny_instrument, r).sample(8, np.random.default_rng(3))
    for k in range(2):
        for ch, coeffs in ((0, b.target_rad[k]), (1, b.initial_rad[k])):
            img = tiny_instrument.images(coeffs[None].astype(np.float64), include_extra=False)[0]
            want = np.log10(np.maximum(img / tiny_instrument.unocculted_peak, r.log_floor))
            np.testing.assert_allclose(b.log_contrast[k, ch].astype(np.float64), want, atol=4e-3)


def test_shards_are_seeded_and_resumable(tmp_path):
    spec = DatasetSpec(tiny_config(), DataRecipe(), seed=3, shard_size=16, num_shards=3)
    a, b = generate_shard(spec, 1), generate_shard(spec, 1)
    np.testing.assert_array_equal(a["log_contrast"], b["log_contrast"])
    assert not np.array_equal(a["target_rad"], generate_shard(spec, 2)["target_rad"])
    first = generate(tmp_path, spec, shards=[0, 2])
    assert first["shards_made"] == 2 and not shard_path(tmp_path, 1).exists()
    again = generate(tmp_path, spec)
    assert again["shards_made"] == 1  # only the missing one
    np.testing.assert_array_equal(load_arrays(tmp_path, [1])["target_rad"], a["target_rad"])
    other = DatasetSpec(tiny_config(), DataRecipe(probe_fraction=0.5), seed=3, shard_size=16, num_shards=3)
    with pytest.raises(ValueError, match="different recipe"):
        generate(tmp_path, other)


def test_shards_read_straight_into_the_result_as_numpy_reads_them_and_damage_is_refused(tiny_dataset, tmp_path):
    """read_shards gives np.load's arrays, concatenated; a compressed shard is read through np.load; a
    flipped byte, a truncated file, a missing array and shards that disagree are refused, naming what."""
    import shutil

    keys = ("log_contrast", "actuation_rad", "target_rad", "photons", "misaligned")
    paths = [shard_path(tiny_dataset, k) for k in range(3)]
    got = read_shards(paths, keys)
    for name in keys:
        want = []
        for p in paths:
            with np.load(p) as z:
                want.append(z[name])
        np.testing.assert_array_equal(got[name], np.concatenate(want))
        assert got[name].dtype == want[0].dtype and got[name].flags.c_contiguous
    with np.load(paths[0]) as z:
        np.savez_compressed(tmp_path / "compressed.npz", **{k: z[k] for k in z.files})
    mixed = read_shards([tmp_path / "compressed.npz", paths[1]], keys)
    np.testing.assert_array_equal(mixed["log_contrast"], got["log_contrast"][:400])

    damaged = tmp_path / "damaged.npz"
    shutil.copy(paths[0], damaged)
    raw = bytearray(damaged.read_bytes())
    at = raw.index(b"log_contrast.npy") + 400  # inside that array's data
    raw[at] ^= 0xFF
    damaged.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="damaged.npz is damaged: an array fails its CRC"):
        read_shards([damaged], ("log_contrast",))
    truncated = tmp_path / "truncated.npz"  # a shard cut short loses its zip directory
    full = paths[0].read_bytes()
    truncated.write_bytes(full[:len(full) // 2])
    with pytest.raises(zipfile.BadZipFile):
        read_shards([truncated], ("log_contrast",))
    with pytest.raises(KeyError, match="holds no array 'no_such'"):
        read_shards(paths[:1], ("no_such",))
    np.savez(tmp_path / "other.npz", log_contrast=np.zeros((5, 2, 3, 3), np.float16))
    with pytest.raises(ValueError, match="other.npz: log_contrast is float16"):
        read_shards([paths[0], tmp_path / "other.npz"], ("log_contrast",))


@pytest.mark.parametrize("fields,word", [
    ({"gain_range": (1.5, 0.5)}, "gain_range"),
    ({"photons_per_frame": (0, 10)}, "photons_per_frame"),
    ({"bandwidths": (0.0, 0.1), "bandwidth_probabilities": (0.5,)}, "bandwidth_probabilities"),
    ({"sign_flip_probability": 1.5}, "sign_flip_probability"),
])
def test_bad_recipes_are_refused_naming_the_field(fields, word):
    with pytest.raises(ValidationError, match=word):
        DataRecipe(**fields)


def test_higher_orders_must_stay_outside_the_corrected_modes(tiny_instrument):
    with pytest.raises(ValueError, match="inside the corrected modes"):
        Generator(tiny_instrument, DataRecipe(higher_order_rms_rad=(0, 0.1), higher_order_noll=(10, 30)))


def test_a_recipe_file_overrides_a_named_base_and_bad_files_are_refused(tmp_path):
    from lowfc.learning.workflow import load_recipe

    f = tmp_path / "r.json"
    f.write_text(json.dumps({"base": "mixed", "higher_order_noll": [37, 60]}))
    r = load_recipe(str(f))
    assert r.higher_order_noll == (37, 60)
    assert r.model_dump(exclude={"higher_order_noll"}) == DataRecipe.mixed().model_dump(exclude={"higher_order_noll"})
    # The shipped vampires-vvc-35 recipe: the mixed one, its higher orders after the 35 corrected modes.
    shipped = load_recipe("models/recipes/vampires-vvc-35.json")
    assert shipped.higher_order_noll == (37, 60) and shipped.ideal_fraction == 0.25 and shipped.jitter_rms_rad > 0
    plain = tmp_path / "plain.json"
    plain.write_text(json.dumps({"jitter_rms_rad": 0.01}))
    assert load_recipe(str(plain)) == DataRecipe(jitter_rms_rad=0.01)
    for text, msg in (('{"base": "wild"}', "base 'wild' is not one of"), ("[1, 2]", "a JSON object"),
                      ("{nope", "not JSON"), ('{"base": "mixed", "gain_range": [1.5, 0.5]}', "gain_range")):
        f.write_text(text)
        with pytest.raises(ValueError, match=msg):
            load_recipe(str(f))


def test_the_sign_prior_given_the_actuation(tiny_instrument):
    """Where the frames cannot tell a mode's sign (an even mode behind a vector vortex, a faint
    frame), a network falls back on how often the target's sign is the actuation's. The paper's
    recipe (gains to 1.99 and random actuation flips) makes that 78 %: wrong in any loop that
    corrects (gain below 1). No flips and gains to 1.5 make it about even."""
    from lowfc.learning.workflow import load_recipe

    def agreement(recipe):
        d = Generator(tiny_instrument, recipe).draw_errors(20000, np.random.default_rng(0))
        a, t = d["actuation_rad"][~d["probe"]], d["target_rad"][~d["probe"]]
        return np.mean(np.sign(a) == np.sign(t))

    assert 0.74 < agreement(DataRecipe.mixed()) < 0.82
    balanced = load_recipe("models/recipes/vampires-vvc-35.json")
    assert (balanced.sign_flip_probability, balanced.gain_range) == (0.0, (0.01, 1.5))
    assert 0.47 < agreement(balanced.model_copy(update={"higher_order_noll": (22, 45)})) < 0.57


def test_bench_data_times_both_ways_of_loading_the_same_arrays(tiny_dataset, tmp_path):
    """lowfc bench data: np.load + concatenate against read_shards on a dataset's first shards, a table and
    JSON whose sizes are the dataset's; bad counts and a missing dataset are refused."""
    from tests.test_cli import lowfc

    out = tmp_path / "data.json"
    res = lowfc("bench", "data", str(tiny_dataset), "--shards", "2", "--repeats", "1", "--json", str(out))
    assert res.returncode == 0, res.stderr
    doc = json.loads(out.read_text())
    arrays = load_arrays(tiny_dataset, [0, 1])
    assert doc["shards"] == 2 and doc["pairs"] == 400
    assert doc["result_MB"] == pytest.approx(sum(a.nbytes for a in arrays.values()) / 1e6)
    assert [r["method"] for r in doc["rows"]] == ["np.load + concatenate", "read_shards"]
    for r in doc["rows"]:
        assert r["seconds"] > 0 and r["MB_per_s"] == pytest.approx(doc["result_MB"] / r["seconds"])
        assert r["peak_MB"] >= doc["result_MB"] * 0.99  # at least the result itself
    assert "read_shards" in res.stdout
    mapping = doc["input_mapping"]
    assert mapping["soft_floor"] == 1e-4 and mapping["difference_scale"] == 3e-4 and mapping["torch_threads"] >= 1
    assert [r["method"] for r in mapping["rows"]] == ["two passes, chunks of 4096 (before)", "PairData, into new arrays",
                                                      "PairData, in place (lowfc train)"]
    for r in mapping["rows"]:
        assert r["seconds"] > 0 and r["seconds_per_100k_pairs"] == pytest.approx(r["seconds"] * 1e5 / 400)
    assert "PairData, in place" in res.stdout
    res = lowfc("bench", "data", str(tiny_dataset), "--shards", "0")
    assert res.returncode == 2 and "--shards and --repeats must be at least 1" in res.stderr
    res = lowfc("bench", "data", str(tmp_path / "nothing"))
    assert res.returncode == 2 and "nothing" in res.stderr


def test_data_of_the_renderer_before_is_not_extended_with_frames_of_today(tmp_path):
    """A dataset.json written before pupil.rendering and detector.binning_model was rendered by point samples
    and the read-out pixel's centre: a spec of today's default renderer is refused in that directory."""
    from lowfc.learning.dataset import SPEC_FILE, read_spec, write_spec

    spec = DatasetSpec(tiny_config(), DataRecipe(), seed=3, shard_size=16, num_shards=3)
    write_spec(tmp_path, spec)
    doc = json.loads((tmp_path / SPEC_FILE).read_text())
    del doc["instrument"]["pupil"]["rendering"], doc["instrument"]["detector"]["binning_model"]
    (tmp_path / SPEC_FILE).write_text(json.dumps(doc))
    old = read_spec(tmp_path).instrument_config
    assert (old.pupil.rendering, old.detector.binning_model) == ("sampled", "centre")
    with pytest.raises(ValueError, match="different instrument"):
        write_spec(tmp_path, spec)
