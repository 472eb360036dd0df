import numpy as np
import pytest

from lowfc.optics.detector import Detector
from lowfc.optics.dm import ModalDM


def test_photon_noise_variance_equals_the_mean():
    det = Detector(1e6, photon_noise=True, dtype="float32", rng=np.random.default_rng(0))
    image = np.full((400, 400), 1e-4)  # 100 photons expected per pixel
    frame = det.expose(image).astype(np.float64)
    assert frame.mean() == pytest.approx(100.0, rel=5e-3)
    assert frame.var() == pytest.approx(frame.mean(), rel=3e-2)


def test_read_noise_and_background_add_as_expected():
    det = Detector(1e6, photon_noise=True, read_noise_e=5.0, background_e_per_px=20.0, rng=np.random.default_rng(1))
    frame = det.expose(np.full((400, 400), 1e-4)).astype(np.float64)
    assert frame.mean() == pytest.approx(120.0, rel=5e-3)
    assert frame.var() == pytest.approx(120.0 + 25.0, rel=3e-2)


def test_saturation_and_uint16_adc():
    det = Detector(1e9, photon_noise=False, full_well_e=5e4, gain_e_per_adu=2.0, dtype="uint16")
    frame = det.expose(np.array([[1e-9, 1e-6, 1e-3]]))
    assert frame.dtype == np.uint16
    assert frame.tolist() == [[0, 500, 25000]]  # 1 e- rounds to 0 ADU; 1e6 e- saturates at 5e4 e- = 25000 ADU
    det16 = Detector(1e12, photon_noise=False, gain_e_per_adu=1.0, dtype="uint16")
    assert det16.expose(np.array([1e-3])).tolist() == [65535]


def test_to_pixel_power_inverts_the_mean_response():
    det = Detector(1e7, photon_noise=False, background_e_per_px=3.0, gain_e_per_adu=4.0)
    image = np.array([1e-5, 2e-4])
    np.testing.assert_allclose(det.to_pixel_power(det.expose(image)), image, rtol=1e-6)


def test_bad_dtype_is_refused():
    with pytest.raises(ValueError, match="uint16"):
        Detector(1e6, dtype="int8")


def test_dm_stroke_limits():
    dm = ModalDM(10, stroke_limit_rad=1.0, total_stroke_rad=1.5)
    c, rep = dm.clip(np.array([2.0, -0.5] + [0.0] * 8))
    assert c[0] == 1.0 and c[1] == -0.5 and rep.clipped_modes == (0,) and not rep.total_scaled
    c, rep = dm.clip(np.full(10, 0.9))
    assert np.sqrt(np.sum(c**2)) == pytest.approx(1.5) and rep.total_scaled and rep.saturated
    c, rep = dm.clip(np.full(10, 0.1))
    assert not rep.saturated and np.allclose(c, 0.1)


@pytest.mark.parametrize("bad,msg", [(np.zeros(9), "10 modal coefficients"), (np.array([np.nan] + [0.0] * 9), "NaN")])
def test_dm_refuses_bad_commands(bad, msg):
    with pytest.raises(ValueError, match=msg):
        ModalDM(10, 1.0, 2.0).clip(bad)
