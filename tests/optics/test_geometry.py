"""The geometry between camera, pupil and DM (lowfc.optics.geometry): conventions, the camera's pupil, G."""

import numpy as np
import pytest

from lowfc.files import apply_overrides
from lowfc.optics.geometry import (camera_matrix, dm_matrix, signed_permutation, transform_array,
                                   dm_response_matrix)
from lowfc.optics.instrument import Instrument, build_optical_system
from lowfc.optics.presets import GeometryConfig, get_preset


def _config(*overrides):
    return apply_overrides(get_preset("keck-nirc2-k"), ["coronagraph.kind=none", *overrides])


def test_the_camera_map_applies_transpose_then_flips_then_the_rotation():
    g = GeometryConfig(camera_transpose=True, camera_flip_x=True, camera_rotation_deg=90)
    swap, flip_x, turn = np.array([[0, 1], [1, 0]]), np.diag([-1, 1]), np.array([[0, -1], [1, 0]])
    np.testing.assert_array_equal(camera_matrix(g), turn @ flip_x @ swap)
    assert signed_permutation(camera_matrix(g)) and not signed_permutation(camera_matrix(GeometryConfig(
        camera_rotation_deg=235)))
    r = camera_matrix(GeometryConfig(camera_rotation_deg=30))
    np.testing.assert_allclose(r @ [1, 0], [np.cos(np.pi / 6), np.sin(np.pi / 6)])  # counter-clockwise
    np.testing.assert_allclose(dm_matrix(GeometryConfig(camera_rotation_deg=30, dm_rotation_deg=6)),
                               camera_matrix(GeometryConfig(camera_rotation_deg=36)))


def test_flips_and_quarter_turns_map_arrays_exactly():
    a = np.random.default_rng(0).random((8, 8))
    np.testing.assert_array_equal(transform_array(a, camera_matrix(GeometryConfig(camera_flip_x=True))), a[:, ::-1])
    np.testing.assert_array_equal(transform_array(a, camera_matrix(GeometryConfig(camera_flip_y=True))), a[::-1])
    np.testing.assert_array_equal(transform_array(a, camera_matrix(GeometryConfig(camera_transpose=True))), a.T)
    # f(R^-1 c) for a quarter turn counter-clockwise (x to the right, y up the rows)
    np.testing.assert_array_equal(transform_array(a, camera_matrix(GeometryConfig(camera_rotation_deg=90))),
                                  np.rot90(a, k=-1))


def test_the_camera_sees_the_pupil_turned_and_it_stays_point_symmetric():
    flat = build_optical_system(_config()).pupil.reshape(128, 128)
    turned = build_optical_system(_config("geometry.camera_rotation_deg=235")).pupil.reshape(128, 128)
    sixty = build_optical_system(_config("geometry.camera_rotation_deg=60")).pupil.reshape(128, 128)
    thirty = build_optical_system(_config("geometry.camera_rotation_deg=30")).pupil.reshape(128, 128)
    assert np.abs(turned - turned[::-1, ::-1]).max() < 1e-12  # F&F's real-even pupil survives any rotation
    assert turned.sum() == pytest.approx(flat.sum(), rel=0.01)
    # the hexagon turned by 60 degrees is itself again; by 30 degrees it is not
    assert np.sqrt(np.mean((sixty - flat) ** 2)) < 0.25 * np.sqrt(np.mean((thirty - flat) ** 2))
    np.testing.assert_array_equal(build_optical_system(_config("geometry.camera_flip_y=true")).pupil.reshape(128, 128),
                                  flat[::-1])


def test_the_dm_response_maps_zernike_modes_as_the_camera_sees_them():
    plain = Instrument(_config())
    assert plain.dm_response is None  # the identity geometry: no matrix, nothing changes
    flipped = Instrument(_config("geometry.camera_flip_x=true"))
    # Noll 2 (tip, x) changes sign under x -> -x, Noll 3 (tilt, y) does not
    assert flipped.dm_response[0, 0] == pytest.approx(-1, abs=1e-9)
    assert flipped.dm_response[1, 1] == pytest.approx(1, abs=1e-9)
    quarter = Instrument(_config("geometry.dm_rotation_deg=90"))
    # tip (x) turned counter-clockwise by 90 degrees is tilt (y); tilt becomes -tip
    assert quarter.dm_response[1, 0] == pytest.approx(1, abs=1e-6)
    assert quarter.dm_response[0, 1] == pytest.approx(-1, abs=1e-6)
    g = Instrument(_config("geometry.camera_rotation_deg=235", "geometry.dm_rotation_deg=6",
                           "geometry.dm_actuation_scale=1.3")).dm_response
    np.testing.assert_allclose(np.linalg.svd(g)[1], 1.3, rtol=2e-3)  # a rotation within each radial order, scaled
    assert abs(g[0, 0]) < 0.99 * 1.3  # and it mixes tip and tilt
    # the residual a command leaves is G u
    inst = Instrument(_config("geometry.dm_rotation_deg=6", "geometry.dm_actuation_scale=1.3"))
    u = np.zeros(20)
    u[0] = 0.2
    inst.apply_dm(u)
    np.testing.assert_allclose(inst.residual_rad, inst.dm_response @ u)


def test_a_dm_response_that_cannot_be_inverted_is_refused():
    modes = np.eye(3)
    inside = np.ones(3, bool)
    with pytest.raises(ValueError, match="not spanned"):
        dm_response_matrix(modes, np.array([[1.0, 0, 0], [0, 1e-3, 0], [0, 0, 1]]), inside)


def test_bad_geometry_fields_are_refused_naming_them():
    with pytest.raises(ValueError, match="dm_actuation_scale"):
        _config("geometry.dm_actuation_scale=0")
    with pytest.raises(ValueError, match="camera_rotation_deg"):
        _config("geometry.camera_rotation_deg=400")
    with pytest.raises(ValueError, match="camera_spin"):
        _config("geometry.camera_spin=3")


def test_the_new_fields_at_their_old_values_keep_the_configuration_ids():
    """The ids of commit 91095f7, before the geometry and the rendering fields: the identity geometry and the
    point-sampled pupil (the default then) still name that release's configurations; the exact pupil, the
    default now, makes other frames and has another id."""
    for preset, old in (("keck-nirc2-k", "a7cf2529f572b3c2"), ("subaru-vampires", "6992581a4242903c")):
        assert apply_overrides(get_preset(preset), ["pupil.rendering=sampled"]).config_id == old
        assert get_preset(preset).pupil.rendering == "exact" and get_preset(preset).config_id != old
    base = _config()
    assert base.model_copy(update={"geometry": GeometryConfig(dm_rotation_deg=1.0)}).config_id != base.config_id
    assert apply_overrides(base, ["pupil.rendering=sampled"]).config_id != base.config_id


@pytest.mark.parametrize("preset, extra", [("keck-nirc2-lp-vortex", []), ("keck-nirc2-k",
                                           ["coronagraph.lyot_stop.shift_x_fraction=0.02"])])
def test_a_mirrored_camera_sees_the_mirrored_frame(preset, extra):
    """Physics, not the model's bookkeeping: the camera-frame instrument of a camera mirrored in x renders, for
    the same DM command, the mirror image of the frame the unmirrored camera sees (a scalar vortex's charge,
    a Lyot stop's shift and the DM's modes all turn with it)."""
    from lowfc.files import instrument_from_spec

    u = np.random.default_rng(0).normal(0, 0.1, 20)
    plain = instrument_from_spec(preset, extra)
    mirrored = instrument_from_spec(preset, [*extra, "geometry.camera_flip_x=true"])
    a, b = plain.image(u), mirrored.image(u)
    assert np.sqrt(np.mean((b - a[:, ::-1]) ** 2)) < 1e-4 * np.sqrt(np.mean(a ** 2))
