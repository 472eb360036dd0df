"""The exact-area pupil renderer (pupil.rendering: exact): hcipy's shapes, and a renderer that converges
where point samples do not (the 3 mm Keck gaps)."""

import numpy as np
import pytest
from hcipy import (evaluate_supersampled, make_circular_aperture, make_keck_aperture,
                   make_obstructed_circular_aperture, make_pupil_grid, make_subaru_aperture)

from lowfc.files import apply_overrides, instrument_from_spec
from lowfc.optics.exact_pupils import exact_aperture, render_exact
from lowfc.optics.presets import get_preset
from lowfc.optics.pupils import render_pupil

GRID = make_pupil_grid(128, 1.0)
CASES = {
    "keck": (make_keck_aperture(normalized=True, gap_padding=1.0), {}),
    "subaru": (make_subaru_aperture(normalized=True), {}),
    "obstructed": (make_obstructed_circular_aperture(1.0, 0.3, 4, 0.02),
                   {"obstruction_ratio": 0.3, "num_spiders": 4, "spider_width": 0.02}),
    "circular": (make_circular_aperture(1.0), {}),
}


def _rms(a, b):
    return float(np.sqrt(np.mean((a - b) ** 2)))


@pytest.mark.parametrize("kind", list(CASES))
def test_the_exact_shapes_are_hcipys(kind):
    generator, options = CASES[kind]
    sampled = np.asarray(evaluate_supersampled(generator, GRID, 32))
    exact = render_exact(exact_aperture(kind, **options), 128, 32)
    assert exact.sum() == pytest.approx(sampled.sum(), rel=2e-4)  # the same area
    assert _rms(exact, sampled) < 1e-3  # pixel by pixel, within what 32 x 32 point samples resolve
    image = exact.reshape(128, 128)
    assert np.abs(image - image[::-1, ::-1]).max() < 1e-12  # real-even, as F&F needs


def test_the_keck_gaps_converge_exactly_and_point_samples_do_not():
    keck = exact_aperture("keck")
    exact = {s: render_exact(keck, 128, s) for s in (4, 8, 16)}
    generator = CASES["keck"][0]
    sampled = {s: np.asarray(evaluate_supersampled(generator, GRID, s)) for s in (8, 16, 32)}
    # exact in x, a midpoint rule in y split at the horizontal edges: each doubling 4 times closer
    assert _rms(exact[8], exact[16]) < 0.35 * _rms(exact[4], exact[8]) and _rms(exact[8], exact[16]) < 5e-4
    assert _rms(sampled[16], sampled[32]) > 0.8 * _rms(sampled[8], sampled[16])  # point samples: no better
    padded = render_exact(exact_aperture("keck", keck_gap_padding=10.0), 128, 16)
    hcipy_padded = np.asarray(evaluate_supersampled(make_keck_aperture(normalized=True, gap_padding=10.0), GRID, 32))
    assert padded.sum() == pytest.approx(hcipy_padded.sum(), rel=5e-4) and padded.sum() < exact[16].sum()


def test_frames_of_the_default_renderer_agree_with_twice_its_lines_to_a_thousandth():
    """The issue's bar for a converged renderer, on the NIRC2 L' vortex: the default (exact areas, 4 lines a
    pixel) agrees with 8 lines to 0.1 % rms of the frame (measured 0.04 %), and 8 with 16 closer still."""
    config = get_preset("keck-nirc2-lp-vortex")
    assert (config.pupil.rendering, config.pupil.supersampling) == ("exact", 4)
    frames = {}
    for s in (4, 8, 16):
        inst = instrument_from_spec("keck-nirc2-lp-vortex", [f"pupil.supersampling={s}"], seed=0)
        frames[s] = inst.images(inst.random_aberration(0.3, np.random.default_rng(1)))[0].astype(np.float64)

    def rel(a, b):
        return _rms(frames[a], frames[b]) / float(np.sqrt(np.mean(frames[b] ** 2)))

    assert rel(8, 16) < 1e-3 and rel(4, 8) < 1e-3 and rel(8, 16) < rel(4, 8)


def test_a_cold_stop_and_a_user_pupil():
    stopped = instrument_from_spec("keck-nirc2-k", ["pupil.rendering=exact", "pupil.cold_stop_diameter_fraction=0.9"])
    g = stopped.system.pupil_grid
    r = np.hypot(np.asarray(g.x), np.asarray(g.y))
    assert stopped.system.pupil[r > 0.45 + 1 / 128].max() == 0 and stopped.system.pupil[r < 0.3].max() == 1
    # a user pupil is a map, used as it is whatever the rendering
    user = np.pad(np.ones((60, 60)), 2)
    for rendering in ("exact", "sampled"):
        cfg = apply_overrides(get_preset("keck-nirc2-k"), ["pupil_px=64", "pupil.kind=user", "pupil.path=p.npy",
                                                           f"pupil.rendering={rendering}"])
        assert np.array_equal(render_pupil(cfg.pupil, 64, 4, user).reshape(64, 64), user)


def test_the_renderer_benchmark_tables_two_settings_apart(tmp_path):
    """lowfc bench renderer's pairs: exact rendering converges where point samples do not."""
    import json

    from lowfc.bench.renderer import run

    out = tmp_path / "renderer.json"
    pairs = (("sampled 4 against 8", ("pupil.rendering=sampled", "pupil.supersampling=4"),
              ("pupil.rendering=sampled", "pupil.supersampling=8")),
             ("exact 8 against 16", ("pupil.rendering=exact", "pupil.supersampling=8"),
              ("pupil.rendering=exact", "pupil.supersampling=16")))
    result = run(str(out), preset="keck-nirc2-k", pairs=pairs)
    sampled, exact = (r["frame_rms_difference"] for r in result["rows"])
    assert exact < 1e-3 < sampled and json.loads(out.read_text())["rows"][1]["pair"] == "exact 8 against 16"
