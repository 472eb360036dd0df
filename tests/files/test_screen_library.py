"""The AO residual screen library: made once, replayed; a wrong or damaged library is named, never replayed."""

import json

import numpy as np
import pytest

from lowfc.files.screen_library import LibraryMismatch, ScreenLibrary, library_identity, make_library
from lowfc.optics.grids import make_symmetric_pupil_grid
from lowfc.optics.presets import AOResidualConfig
from lowfc.optics.pupils import make_pupil

D = 10.95
AO = AOResidualConfig(simulator="ideal", subapertures=8, exposure_steps=4, samples_per_exposure=2, warmup_steps=0)


@pytest.fixture(scope="module")
def pupil():
    return make_pupil("keck", make_symmetric_pupil_grid(48))


@pytest.fixture
def library(tmp_path, pupil):
    make_library(tmp_path / "lib", AO, D, pupil, exposures=7, shard_exposures=3, seed=4)
    return tmp_path / "lib"


def test_a_library_replays_the_generator_shard_by_shard(library, pupil):
    from lowfc.optics.ao_residuals import make_residuals

    lib = ScreenLibrary(library, expect=library_identity(AO, D, pupil, 4)).bind(pupil)
    assert lib.exposures == 7 and len(lib.manifest["shards"]) == 3
    # shard 1 is its own AO run, seeded seed + 1000
    want = list(make_residuals(AO, D, pupil, seed=4 + 1000).exposures(3))
    for j in range(3):
        np.testing.assert_allclose(lib.exposure(3 + j), want[j], atol=0.05 + 1e-3 * np.abs(want[j]).max())
    e = lib.exposure(6)
    assert e.shape == (2, pupil.size) and np.all(e[:, pupil == 0] == 0)
    np.testing.assert_array_equal(lib.exposure(7 + 2), lib.exposure(2))  # a longer night replays it
    assert lib.wraps(7) == 0 and lib.wraps(15) == 2


def test_a_truncated_shard_is_named(library, pupil):
    path = library / "shard-00001.npy"
    path.write_bytes(path.read_bytes()[:-100])
    lib = ScreenLibrary(library).bind(pupil)
    lib.exposure(0)  # shard 0 is intact
    with pytest.raises(ValueError, match="shard-00001.npy is truncated or altered"):
        lib.exposure(4)


@pytest.mark.parametrize("change, field", [
    (dict(seed=5), "seed"),
    (dict(ao=AO.model_copy(update={"r0_m": 0.1})), "ao.r0_m"),
    (dict(ao=AO.model_copy(update={"samples_per_exposure": 4})), "ao.samples_per_exposure"),
    (dict(diameter=8.0), "telescope_diameter_m"),
])
def test_a_library_of_another_night_is_refused_with_the_field(library, pupil, change, field):
    want = library_identity(change.get("ao", AO), change.get("diameter", D), pupil, change.get("seed", 4))
    with pytest.raises(LibraryMismatch, match=field.split(".")[-1]) as e:
        ScreenLibrary(library, expect=want)
    assert e.value.field == field


def test_a_library_of_another_pupil_is_refused(library):
    other = make_pupil("keck", make_symmetric_pupil_grid(64))
    with pytest.raises(LibraryMismatch, match="pupil_px") as e:
        ScreenLibrary(library, expect=library_identity(AO, D, other, 4))
    assert e.value.field == "pupil_px"
    circular = make_pupil("circular", make_symmetric_pupil_grid(48))
    with pytest.raises(LibraryMismatch, match="pupil's shape"):
        ScreenLibrary(library, expect=library_identity(AO, D, circular, 4))


def test_making_again_keeps_intact_shards_and_remakes_a_damaged_one(library, pupil):
    before = {p.name: p.stat().st_mtime_ns for p in library.glob("shard-*.npy")}
    path = library / "shard-00002.npy"
    path.write_bytes(b"garbage")
    made = []
    make_library(library, AO, D, pupil, exposures=7, shard_exposures=3, seed=4, progress=made.append)
    assert made == [2]
    after = {p.name: p.stat().st_mtime_ns for p in library.glob("shard-*.npy")}
    assert after["shard-00000.npy"] == before["shard-00000.npy"]
    ScreenLibrary(library).bind(pupil).exposure(6)  # readable again
    with pytest.raises(LibraryMismatch, match="seed"):
        make_library(library, AO, D, pupil, exposures=7, shard_exposures=3, seed=9)
    with pytest.raises(LibraryMismatch, match="exposures"):
        make_library(library, AO, D, pupil, exposures=8, shard_exposures=3, seed=4)


def test_an_incomplete_library_is_refused(library):
    doc = json.loads((library / "library.json").read_text())
    del doc["shards"]["shard-00001.npy"]
    (library / "library.json").write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="incomplete: 1 shard"):
        ScreenLibrary(library)
    with pytest.raises(FileNotFoundError, match="not a screen library"):
        ScreenLibrary(library / "nowhere")


def test_a_runaway_ao_loop_is_not_written(tmp_path, pupil, monkeypatch):
    import lowfc.files.screen_library as sl

    monkeypatch.setattr(sl, "_MAX_RMS_NM", 1.0)
    with pytest.raises(RuntimeError, match="ran away"):
        make_library(tmp_path / "x", AO, D, pupil, exposures=2, shard_exposures=2)
    assert not (tmp_path / "x" / "shard-00000.npy").exists()
