"""Small optical systems for the tests (kept small so the suite stays fast)."""

import numpy as np

from lowfc.optics.grids import make_camera_grid, make_symmetric_pupil_grid
from lowfc.optics.pupils import make_lyot_stop, make_pupil
from lowfc.optics.system import OpticalSystem, band_wavelengths
from lowfc.optics.zernike import make_zernike_modes


def small_system(coronagraph="none", *, pupil="keck", n=64, camera_px=48, px_per_lod=3.0, wavelengths=1,
                 bandwidth=0.15, lyot_stop="circular", outer=0.9, inner=0.0, **kw):
    pg = make_symmetric_pupil_grid(n)
    a = make_pupil(pupil, pg)
    stop = None if lyot_stop == "none" else make_lyot_stop(lyot_stop, pg, a, outer_diameter_fraction=outer,
                                                            inner_diameter_fraction=inner)
    wl, w = band_wavelengths(bandwidth, wavelengths)
    return OpticalSystem(pg, a, make_camera_grid(camera_px, px_per_lod), wl, w, coronagraph=coronagraph,
                         lyot_stop=stop, **kw)


def random_phases(system, count, rms_rad, num_modes=20, seed=0):
    modes = make_zernike_modes(num_modes, system.pupil_grid)
    c = np.random.default_rng(seed).normal(size=(count, num_modes))
    c *= rms_rad / np.linalg.norm(c, axis=1, keepdims=True)
    return c @ modes
