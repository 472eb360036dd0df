"""Coronagraph physics: vortex null, Lyot suppression with spot size."""

import numpy as np
import pytest

from lowfc.optics.propagator import BatchedPropagator

from .helpers import small_system


@pytest.mark.parametrize("kind", ["vortex", "vector-vortex"])
@pytest.mark.parametrize("charge", [2, 4])
def test_vortex_nulls_a_flat_wavefront_on_a_clear_circular_pupil(kind, charge):
    system = small_system(kind, pupil="circular", n=128, camera_px=64, px_per_lod=4.0, outer=0.95, charge=charge)
    prop = BatchedPropagator(system)
    flat = np.zeros((1, system.pupil_grid.size))
    peak = prop.images(flat, coronagraph=False).numpy().max()
    leak = prop.images(flat).numpy().max()
    assert leak < 1e-6 * peak
    # ... and it is the vortex doing it: a star 1 lambda/D off axis is not nulled
    # (charge 4 rejects tilt to higher order than charge 2, hence the modest threshold)
    tilt = 2 * np.pi * 1.0 * np.asarray(system.pupil_grid.x)[None]
    assert prop.images(tilt).numpy().max() > 1e-3 * peak


def test_vector_vortex_leakage_shows_the_unocculted_psf():
    sys0 = small_system("vector-vortex", pupil="circular", n=64, outer=0.95, charge=2)
    sys1 = small_system("vector-vortex", pupil="circular", n=64, outer=0.95, charge=2, vvc_leakage=0.01)
    flat = np.zeros((1, sys0.pupil_grid.size))
    peak = BatchedPropagator(sys0).images(flat, coronagraph=False).numpy().max()
    leaked = BatchedPropagator(sys1).images(flat).numpy().max()
    assert leaked == pytest.approx(0.01 * peak, rel=0.02)


def test_lyot_suppression_grows_with_spot_size():
    radii = [0.5, 1.0, 2.0, 3.0, 4.0]
    flat = None
    transmitted, peaks = [], []
    for r in radii:
        system = small_system("lyot", pupil="circular", n=64, camera_px=48, px_per_lod=3.0, lyot_stop="circular",
                              outer=0.9, fpm_radius_lod=r)
        prop = BatchedPropagator(system)
        flat = np.zeros((1, system.pupil_grid.size)) if flat is None else flat
        img = prop.images(flat).numpy()[0]
        transmitted.append(img.sum())
        peaks.append(img.max() / prop.images(flat, coronagraph=False).numpy().max())
    assert all(a > b for a, b in zip(transmitted, transmitted[1:]))
    assert peaks[-1] < 0.1 * peaks[0]
