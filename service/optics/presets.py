"""Instrument configurations: validated pydantic models and the named presets.

A configuration is plain data. It can be written in YAML or JSON with the same field names
(``lowfc.files.load_instrument_file`` reads one; the optics layer does no file I/O), and
every field is checked with a message that names it.

Units: wavelengths in micrometres, angles on the sky in milliarcseconds (mas), focal-plane
sizes in lambda_0/D (lambda_0 the band centre, D the circumscribed pupil diameter), pupil
sizes as fractions of D, phases and DM strokes in radians rms at lambda_0.
"""

from __future__ import annotations

import hashlib
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

__all__ = [
    "PupilConfig", "LyotStopConfig", "CoronagraphConfig", "BandConfig", "DetectorConfig", "DMConfig",
    "GeometryConfig", "AtmosphereLayer", "AOResidualConfig", "ConditionsConfig", "InstrumentConfig", "PRESETS", "get_preset", "list_presets", "RAD_TO_MAS",
    "NIRC2_FOCAL_PLANE_MASKS_MAS", "NIRC2_FILTERS_UM", "VAMPIRES_FILTERS_UM", "legacy_instrument_doc",
]

RAD_TO_MAS = 180.0 / 3.141592653589793 * 3600e3

# NIRC2 coronagraphic focal-plane masks by catalogue name -> spot DIAMETER in mas.
# Source: the W. M. Keck Observatory NIRC2 documentation (coronagraph page), whose masks are
# named "coronaNNN" after the occulting-spot diameter NNN in milliarcseconds. The reading as
# a diameter matches the paper's Fig. 6/7: the 100 mas spot in K is about 2.4 lambda/D across.
NIRC2_FOCAL_PLANE_MASKS_MAS = {
    "corona100": 100.0, "corona150": 150.0, "corona200": 200.0, "corona300": 300.0, "corona400": 400.0,
    "corona600": 600.0, "corona800": 800.0, "corona1000": 1000.0, "corona1500": 1500.0, "corona2000": 2000.0,
}
NIRC2_FPM_SOURCE = ("W. M. Keck Observatory NIRC2 documentation: masks coronaNNN, NNN = occulting-spot "
                    "diameter in mas")
# NIRC2 filters: name -> (central wavelength um, FWHM um); Keck NIRC2 filter table.
NIRC2_FILTERS_UM = {
    "J": (1.248, 0.163), "H": (1.633, 0.296), "Kp": (2.124, 0.351), "Ks": (2.146, 0.311),
    "K": (2.196, 0.336), "Lp": (3.776, 0.700), "Ms": (4.670, 0.241),
}
# VAMPIRES (SCExAO, Subaru) filters used by the paper's bench test.
# F760: 760 nm with a 4.2 % band (../shared/design/science.md); F750: 750 nm, 50 nm wide.
VAMPIRES_FILTERS_UM = {"F760": (0.760, 0.760 * 0.042), "F750": (0.750, 0.050)}


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def _refuse_unused(section: str, config: BaseModel, used_by: dict[str, tuple[str, ...]]) -> None:
    """A ValueError naming a field set away from its default where ``config.kind`` does not use it
    (``used_by``: field -> the kinds that use it)."""
    for f, users in used_by.items():
        if config.kind not in users and getattr(config, f) != type(config).model_fields[f].default:
            raise ValueError(f"{section}.{f} = {getattr(config, f)!r} does nothing with {section}.kind "
                             f"{config.kind!r} (only with {' or '.join(repr(u) for u in users)}): remove it")


class PupilConfig(_Strict):
    """Telescope pupil. Sizes in units of the pupil diameter D."""

    kind: Literal["circular", "obstructed", "keck", "subaru", "user"] = "circular"
    obstruction_ratio: float = Field(0.0, ge=0.0, lt=1.0, description="central obstruction diameter / D")
    num_spiders: int = Field(0, ge=0, le=12)
    spider_width: float = Field(0.0, ge=0.0, lt=0.2, description="spider width / D")
    keck_gap_padding: float = Field(1.0, ge=1.0, le=20.0, description="widening of the 3 mm Keck segment gaps")
    path: str | None = Field(None, description="FITS or .npy transmission map for kind 'user'")
    supersampling: int = Field(4, ge=1, le=32, description="sub-pixels per pixel side over which the pupil's "
                                                         "(and the cold stop's) transmission is averaged; "
                                                         "rendering exact: lines per pixel row")
    rendering: Literal["sampled", "exact"] = Field(
        "exact", description="exact: each pixel's exact area (exact in x, a midpoint rule in y split at horizontal "
                             "edges), which converges on the 3 mm Keck gaps (lowfc.optics.exact_pupils); sampled: the "
                             "mean of supersampling x supersampling point samples a pixel (hcipy's; the default "
                             "before 2026-12-24). A user pupil is a map, used as it is either way")
    cold_stop_diameter_fraction: float = Field(
        1.0, gt=0.3, le=1.0, description="a circular stop conjugate to the pupil, before any focal-plane mask (a "
                                         "cold stop), diameter / D: the imaged pupil is the telescope's within it; "
                                         "1: none. The sampling stays in lambda/D of the telescope")

    @model_validator(mode="after")
    def _check(self):
        if self.kind == "user" and not self.path:
            raise ValueError("pupil.path is required when pupil.kind is 'user' (a FITS or .npy file)")
        if self.kind != "user" and self.path:
            raise ValueError(f"pupil.path is only used with pupil.kind 'user', not {self.kind!r}")
        _refuse_unused("pupil", self, {"obstruction_ratio": ("obstructed",), "num_spiders": ("obstructed",),
                                       "spider_width": ("obstructed",), "keck_gap_padding": ("keck",)})
        if (self.num_spiders > 0) != (self.spider_width > 0):
            raise ValueError(f"pupil.num_spiders {self.num_spiders} with pupil.spider_width {self.spider_width:g} "
                             "draws no spider: give both, or neither")
        return self


class LyotStopConfig(_Strict):
    """Lyot stop: 'circular' annulus or undersized 'pupil'-shaped stop (fractions of D)."""

    kind: Literal["none", "circular", "pupil"] = "none"
    outer_diameter_fraction: float = Field(1.0, gt=0.0, le=1.0)
    inner_diameter_fraction: float = Field(0.0, ge=0.0, lt=1.0)
    shift_x_fraction: float = Field(0.0, gt=-0.2, lt=0.2, description="misalignment along x, fraction of D")
    shift_y_fraction: float = Field(0.0, gt=-0.2, lt=0.2, description="misalignment along y, fraction of D")

    @model_validator(mode="after")
    def _check(self):
        if self.inner_diameter_fraction >= self.outer_diameter_fraction:
            raise ValueError("lyot_stop.inner_diameter_fraction must be smaller than outer_diameter_fraction")
        return self


class CoronagraphConfig(_Strict):
    """Focal-plane coronagraph and its Lyot stop.

    A classical Lyot spot is given by exactly one of: ``fpm`` (a name in the instrument's
    mask catalogue), ``fpm_radius_lod`` (radius in lambda_0/D) or ``fpm_diameter_mas``.
    """

    kind: Literal["none", "lyot", "vortex", "vector-vortex"] = "none"
    fpm: str | None = None
    fpm_radius_lod: float | None = Field(None, gt=0.0, le=64.0)
    fpm_diameter_mas: float | None = Field(None, gt=0.0)
    charge: int = Field(2, ge=2, le=8, description="vortex topological charge (even)")
    vvc_leakage: float = Field(0.0, ge=0.0, lt=0.5, description="unconverted fraction of a vector vortex")
    vortex_q: int | None = Field(None, ge=8, le=2048, description="finest multi-scale sampling, px per lambda/D")
    lyot_stop: LyotStopConfig = LyotStopConfig()

    @model_validator(mode="after")
    def _check(self):
        given = [k for k in ("fpm", "fpm_radius_lod", "fpm_diameter_mas") if getattr(self, k) is not None]
        if self.kind == "lyot" and len(given) != 1:
            raise ValueError("a 'lyot' coronagraph needs exactly one of coronagraph.fpm, coronagraph.fpm_radius_lod "
                             f"or coronagraph.fpm_diameter_mas; got {given or 'none'}")
        if self.kind != "lyot" and given:
            raise ValueError(f"coronagraph.{given[0]} is only used with kind 'lyot', not {self.kind!r}")
        if self.charge % 2:
            raise ValueError(f"coronagraph.charge must be even (2, 4, ...), got {self.charge}")
        vortices = ("vortex", "vector-vortex")
        _refuse_unused("coronagraph", self, {"charge": vortices, "vortex_q": vortices,
                                             "vvc_leakage": ("vector-vortex",)})
        return self


class BandConfig(_Strict):
    """Spectral band. A ``name`` from the instrument's filter catalogue fills in the rest."""

    name: str = "mono"
    center_um: float | None = Field(None, gt=0.1, lt=30.0)
    bandwidth_fraction: float | None = Field(None, ge=0.0, lt=0.5, description="FWHM / centre")
    num_wavelengths: int = Field(1, ge=1, le=21)


class DetectorConfig(_Strict):
    """Science camera: sampling, field, noise, saturation and output data type."""

    num_px: int = Field(64, ge=8, le=512, description="frame is num_px x num_px")
    pixel_scale_mas: float = Field(..., gt=0.0)
    binning: int = Field(1, ge=1, le=8, description="pixels per side summed into one read-out pixel")
    binning_model: Literal["sum", "centre"] = Field(
        "sum", description="how a binned frame is rendered: sum, the native pixels' power summed (as the camera "
                           "bins); centre, the field sampled at the read-out pixel's centre (lowfc's renderer "
                           "before 2026-12-24, kept to reproduce what was made on it)")
    photons_per_frame: float = Field(1e8, gt=0.0, description="photons entering the pupil per frame")
    photon_noise: bool = True
    read_noise_e: float = Field(0.0, ge=0.0)
    background_e_per_px: float = Field(0.0, ge=0.0)
    full_well_e: float | None = Field(None, gt=0.0, description="saturation level; None: never saturates")
    gain_e_per_adu: float = Field(1.0, gt=0.0)
    dtype: Literal["uint16", "float32"] = "float32"

    @model_validator(mode="after")
    def _check_binning(self):
        if self.binning == 1 and self.binning_model != "sum":
            raise ValueError(f"detector.binning_model {self.binning_model!r} does nothing with detector.binning 1: "
                             "remove it")
        if self.num_px * self.binning > 1024:
            raise ValueError(f"detector.num_px {self.num_px} x detector.binning {self.binning} is "
                             f"{self.num_px * self.binning} native pixels a side; at most 1024 are rendered")
        return self


def legacy_instrument_doc(doc: dict) -> dict:
    """An InstrumentConfig document as written before the renderer's fields, with what it was rendered by: no
    ``pupil.rendering``, point samples; no ``detector.binning_model`` on a binned camera, the read-out pixel's
    centre sampled, unless its pupil is recorded as exact (exact areas and summed pixels came together)."""
    doc = dict(doc)
    pupil, det = doc.get("pupil"), doc.get("detector")
    if isinstance(pupil, dict) and "rendering" not in pupil:
        doc["pupil"] = pupil = {**pupil, "rendering": "sampled"}
    if isinstance(det, dict) and "binning_model" not in det and int(det.get("binning", 1)) > 1:
        exact = isinstance(pupil, dict) and pupil.get("rendering") == "exact"
        doc["detector"] = {**det, "binning_model": "sum" if exact else "centre"}
    return doc


class DMConfig(_Strict):
    """Modal deformable mirror: Zernike modes from ``first_noll`` (or disk harmonics) with stroke limits."""

    basis: Literal["zernike", "disk-harmonics", "user"] = Field(
        "zernike", description="modal basis: zernike (Noll order from first_noll), disk-harmonics (hcipy's, "
                               "Dirichlet, over a disk of basis_diameter) or user (basis_path: a cube of pupil maps)")
    basis_path: str | None = Field(None, description="basis user: a FITS or .npy cube (modes, pupil_px, pupil_px) "
                                                     "of pupil maps, the first num_modes of them used")
    num_modes: int = Field(20, ge=10, le=35, description="corrected modes, 10 to 35")
    first_noll: int = Field(2, ge=2, le=4, description="Noll index of the first mode (2: tip); Zernike modes only")
    basis_diameter: float = Field(1.0, ge=1.0, le=2.0, description="disk harmonics: the diameter of their disk, "
                                                                   "units of D (1: the pupil's)")

    @model_validator(mode="after")
    def _check_basis(self):
        if self.basis == "zernike" and self.basis_diameter != 1.0:
            raise ValueError(f"dm.basis_diameter applies to disk harmonics; Zernike modes are the pupil's "
                             f"(got {self.basis_diameter})")
        if (self.basis == "user") != (self.basis_path is not None):
            raise ValueError("dm.basis_path is the cube of a user basis: give dm.basis user and dm.basis_path "
                             f"together (got basis {self.basis}, basis_path {self.basis_path!r})")
        if self.basis == "user" and self.basis_diameter != 1.0:
            raise ValueError("dm.basis_diameter applies to disk harmonics, not to a user basis")
        if self.basis != "zernike" and self.first_noll != 2:
            raise ValueError(f"dm.first_noll applies to Zernike modes; {self.basis} start at their first "
                             f"(got {self.first_noll})")
        return self
    stroke_limit_rad: float = Field(3.0, gt=0.0, description="largest coefficient of any mode, rad rms")
    total_stroke_rad: float = Field(6.0, gt=0.0, description="largest rms of the whole command, rad")


class GeometryConfig(_Strict):
    """How the camera sees the pupil and how the DM sits on it (``lowfc.optics.geometry``): the camera's
    transpose, flips and rotation of the image, then the DM's rotation and actuation scale. Fit them with
    ``lowfc calibrate geometry``."""

    camera_transpose: bool = Field(False, description="the camera's x and y exchanged (applied first)")
    camera_flip_x: bool = Field(False, description="the camera's image mirrored in x (after the transpose)")
    camera_flip_y: bool = Field(False, description="the camera's image mirrored in y (after flip_x)")
    camera_rotation_deg: float = Field(0.0, ge=-360.0, le=360.0, description="the camera's image turned "
                                       "counter-clockwise (+x towards +y) by this angle, after the flips, deg")
    dm_rotation_deg: float = Field(0.0, ge=-180.0, le=180.0, description="the DM's modes turned "
                                   "counter-clockwise on the pupil by this angle, deg")
    dm_actuation_scale: float = Field(1.0, gt=0.05, le=20.0, description="phase the DM makes per unit "
                                      "command over the nominal (1: a command of 1 rad makes 1 rad rms)")

    @property
    def is_identity(self) -> bool:
        return self == GeometryConfig()


class AtmosphereLayer(_Strict):
    """One frozen-flow turbulent layer."""

    altitude_m: float = Field(0.0, ge=0.0, le=30e3)
    fractional_r0: float = Field(1.0, gt=0.0, le=1.0, description="fraction of the turbulence (Cn2) in this layer")
    wind_speed_m_s: float = Field(10.0, ge=0.0, le=100.0)
    wind_direction_deg: float = Field(0.0, ge=-360.0, le=360.0)


class AOResidualConfig(_Strict):
    """The AO system whose residual turbulence fills every frame (``lowfc.optics.ao_residuals``).

    ``oopao``: OOPAO's closed AO loop (multi-layer atmosphere, Shack-Hartmann of ``subapertures`` across,
    a Fried-geometry DM of subapertures + 1 actuators across, an integrator at ``loop_rate_hz``).
    ``ideal``: hcipy's frozen-flow layers with every spatial frequency the DM controls removed (the
    fitting error alone, no servo lag or noise): the fast fallback without OOPAO.
    A frame integrates ``exposure_steps`` AO steps, of which ``samples_per_exposure`` evenly spaced
    residual screens are rendered and their images averaged.
    """

    simulator: Literal["oopao", "ideal"] = "oopao"
    r0_m: float = Field(0.16, gt=0.01, le=2.0, description="Fried parameter at 500 nm, m")
    L0_m: float = Field(25.0, gt=1.0, le=1000.0, description="outer scale, m")
    layers: tuple[AtmosphereLayer, ...] = Field(
        (AtmosphereLayer(altitude_m=0.0, fractional_r0=0.5, wind_speed_m_s=10.0, wind_direction_deg=0.0),
         AtmosphereLayer(altitude_m=4e3, fractional_r0=0.3, wind_speed_m_s=10.0, wind_direction_deg=60.0),
         AtmosphereLayer(altitude_m=10e3, fractional_r0=0.2, wind_speed_m_s=10.0, wind_direction_deg=150.0)),
        min_length=1, max_length=10)
    subapertures: int = Field(20, ge=4, le=64, description="Shack-Hartmann lenslets across D")
    px_per_subaperture: int = Field(6, ge=2, le=16, description="OOPAO's pupil samples per lenslet")
    loop_rate_hz: float = Field(1000.0, gt=0.0, le=10e3)
    loop_gain: float = Field(0.4, gt=0.0, le=1.0, description="AO integrator gain")
    loop_leak: float = Field(0.999, gt=0.9, le=1.0, description="AO integrator leak (1: none)")
    wfs_band: str = Field("I", description="OOPAO's band of the AO guide star")
    guide_star_magnitude: float = Field(8.0, ge=-2.0, le=20.0)
    exposure_steps: int = Field(50, ge=1, le=10000, description="AO steps a science frame integrates")
    samples_per_exposure: int = Field(8, ge=1, le=64, description="residual screens rendered per frame")
    warmup_steps: int = Field(200, ge=0, le=10000, description="AO steps run before the first screen is kept")

    @model_validator(mode="after")
    def _check(self):
        if self.samples_per_exposure > self.exposure_steps:
            raise ValueError(f"samples_per_exposure {self.samples_per_exposure} exceeds exposure_steps "
                             f"{self.exposure_steps}")
        total = sum(layer.fractional_r0 for layer in self.layers)
        if abs(total - 1.0) > 1e-6:
            raise ValueError(f"the layers' fractional_r0 sum to {total:g}, not 1")
        return self

    @property
    def control_radius_lod(self) -> float:
        """The DM's control radius, lambda/D: half its actuators across (subapertures / 2)."""
        return self.subapertures / 2.0


class ConditionsConfig(_Strict):
    """A night at the telescope: what the world adds to the nominal instrument (``lowfc evaluate night``,
    ``lowfc sim``). The estimators keep modelling the nominal instrument; the frames carry its config_id."""

    instrument: str = Field("", description="the nominal instrument's name (the preset its estimators and models "
                            "are made for); empty: this configuration's own")
    ao: AOResidualConfig | None = Field(AOResidualConfig(), description="AO residual turbulence; None: none")
    ncpa_rms_rad: float = Field(0.5, ge=0.0, le=3.0, description="static NCPA over the corrected modes, rad rms")
    ncpa_beyond_rms_rad: float = Field(0.1, ge=0.0, le=1.0, description="static NCPA over the "
                                       "ncpa_beyond_modes Zernike modes after the corrected ones, rad rms")
    ncpa_beyond_modes: int = Field(24, ge=0, le=100)
    drift_rad_per_min: float = Field(0.05, ge=0.0, le=2.0, description="random walk of the NCPA in the "
                                     "corrected modes: rms change over one minute of wall time, rad")
    jitter_lod_rms: float = Field(0.05, ge=0.0, le=2.0, description="pointing jitter per axis, lambda_0/D rms, "
                                  "drawn for every rendered AO sample")
    frame_period_s: float = Field(1.0, gt=0.0, le=3600.0, description="wall time between frames (the drift's "
                                  "clock); the AO residuals of a frame span exposure_steps / loop_rate_hz")
    photons_per_frame: float | None = Field(None, gt=0.0, description="the exposure's flux; None: the detector's")
    num_wavelengths: int | None = Field(None, ge=1, le=21, description="wavelengths rendered across the band; "
                                        "None: the band's")
    lyot_shift_x_fraction: float = Field(0.0, gt=-0.2, lt=0.2, description="Lyot-stop misalignment the "
                                         "nominal instrument does not know, fraction of D")
    lyot_shift_y_fraction: float = Field(0.0, gt=-0.2, lt=0.2)


class InstrumentConfig(_Strict):
    """One instrument: telescope pupil, coronagraph, band, camera and DM."""

    name: str
    description: str = ""
    telescope_diameter_m: float = Field(..., gt=0.0)
    pupil_px: int = Field(128, ge=32, le=1024, description="pupil grid samples across D (even)")
    pupil: PupilConfig = PupilConfig()
    coronagraph: CoronagraphConfig = CoronagraphConfig()
    band: BandConfig
    detector: DetectorConfig
    dm: DMConfig = DMConfig()
    geometry: GeometryConfig = GeometryConfig()
    fpm_catalogue_mas: dict[str, float] = Field(default_factory=dict, description="mask name -> spot diameter, mas")
    fpm_catalogue_source: str = ""
    filter_catalogue_um: dict[str, tuple[float, float]] = Field(default_factory=dict,
                                                                  description="filter -> (centre, FWHM), um")
    conditions: ConditionsConfig | None = Field(None, description="a night's conditions (the sky, drifts and "
                                                "misalignments the estimators are not told); not the instrument's "
                                                "identity: left out of config_id")

    @model_validator(mode="after")
    def _check(self):
        if self.pupil_px % 2:
            raise ValueError(f"pupil_px must be even (a flip-symmetric grid), got {self.pupil_px}")
        b = self.band
        if (b.center_um is None or b.bandwidth_fraction is None) and b.name not in self.filter_catalogue_um:
            raise ValueError(f"band.name {b.name!r} is not in this instrument's filter catalogue "
                             f"{sorted(self.filter_catalogue_um)}; give band.center_um and band.bandwidth_fraction")
        fpm = self.coronagraph.fpm
        if fpm is not None and fpm not in self.fpm_catalogue_mas:
            raise ValueError(f"coronagraph.fpm {fpm!r} is not in this instrument's mask catalogue "
                             f"{sorted(self.fpm_catalogue_mas)}")
        return self

    # -- derived quantities --------------------------------------------------------------
    @property
    def wavelength_um(self) -> float:
        """Band centre lambda_0 in um: the wavelength at which phases are quoted."""
        if self.band.center_um is not None:
            return float(self.band.center_um)
        return float(self.filter_catalogue_um[self.band.name][0])

    @property
    def bandwidth_fraction(self) -> float:
        """Band FWHM / centre."""
        if self.band.bandwidth_fraction is not None:
            return float(self.band.bandwidth_fraction)
        centre, fwhm = self.filter_catalogue_um[self.band.name]
        return float(fwhm / centre)

    @property
    def lod_mas(self) -> float:
        """lambda_0 / D in milliarcseconds."""
        return self.wavelength_um * 1e-6 / self.telescope_diameter_m * RAD_TO_MAS

    @property
    def px_per_lod(self) -> float:
        """Read-out pixels per lambda_0 / D."""
        return self.lod_mas / (self.detector.pixel_scale_mas * self.detector.binning)

    @property
    def fpm_radius_lod(self) -> float | None:
        """Classical Lyot spot radius in lambda_0/D, or None without a Lyot spot."""
        c = self.coronagraph
        if c.kind != "lyot":
            return None
        if c.fpm_radius_lod is not None:
            return float(c.fpm_radius_lod)
        diameter = c.fpm_diameter_mas if c.fpm_diameter_mas is not None else self.fpm_catalogue_mas[c.fpm]
        return 0.5 * diameter / self.lod_mas

    @property
    def frame_shape(self) -> tuple[int, int]:
        return (self.detector.num_px, self.detector.num_px)

    def nominal(self) -> "InstrumentConfig":
        """The instrument its estimators model: this configuration under the name of the instrument they are of
        (``conditions.instrument``), with the night's flux (``conditions.photons_per_frame``: the loop's frame
        calibration is told the star's flux) and no conditions."""
        c = self.conditions
        if c is None:
            return self
        doc = self.model_dump()
        doc.update(conditions=None, name=c.instrument or self.name)
        if c.photons_per_frame is not None:
            doc["detector"]["photons_per_frame"] = c.photons_per_frame
        return InstrumentConfig.model_validate(doc)

    def observed(self) -> "InstrumentConfig":
        """The instrument as its night renders it: the nominal one with the conditions' wavelengths and Lyot-stop
        shift (added to the stop's own), which the estimators are not told."""
        c = self.conditions
        nominal = self.nominal()
        if c is None:
            return nominal
        doc = nominal.model_dump()
        if c.num_wavelengths is not None:
            doc["band"]["num_wavelengths"] = c.num_wavelengths
        stop = doc["coronagraph"]["lyot_stop"]
        stop["shift_x_fraction"] += c.lyot_shift_x_fraction
        stop["shift_y_fraction"] += c.lyot_shift_y_fraction
        return InstrumentConfig.model_validate(doc)

    @property
    def config_id(self) -> str:
        """A short hash (16 hex digits) of every field but the name and description: the identity that a
        simulator's frames carry (``instrument_config``) and the daemon checks, so that frames of another
        instrument, or of the same preset with other settings, are refused."""
        # the identity geometry, point-sampled rendering and centre-sampled binning are left out: the ids of
        # configurations written before those fields existed stay theirs
        exclude = {"name", "description", "conditions"} | ({"geometry"} if self.geometry.is_identity else set())
        doc = self.model_dump(mode="json", exclude=exclude)
        if doc["pupil"]["rendering"] == "sampled":
            del doc["pupil"]["rendering"]
        if doc["detector"]["binning"] == 1 or doc["detector"]["binning_model"] == "centre":
            del doc["detector"]["binning_model"]  # the renderer before the field
        doc = _canonical(doc)
        return hashlib.sha256(repr(doc).encode()).hexdigest()[:16]


def _canonical(value):
    """A mapping's items sorted, recursively, lists as tuples: a repr that does not depend on key order."""
    if isinstance(value, dict):
        return tuple((k, _canonical(value[k])) for k in sorted(value))
    if isinstance(value, (list, tuple)):
        return tuple(_canonical(v) for v in value)
    return value


_NIRC2 = dict(fpm_catalogue_mas=NIRC2_FOCAL_PLANE_MASKS_MAS, fpm_catalogue_source=NIRC2_FPM_SOURCE,
              filter_catalogue_um=NIRC2_FILTERS_UM, telescope_diameter_m=10.95)
# NIRC2 narrow camera: 9.942 mas per pixel. Detector noise figures are assumptions of a
# co-added, multi-read frame, not a calibration; set them from the real camera.
_NIRC2_CAMERA = dict(pixel_scale_mas=9.942, photons_per_frame=1e7, read_noise_e=10.0, background_e_per_px=5.0,
                     full_well_e=1.0e5, gain_e_per_adu=4.0, dtype="uint16")

PRESETS: dict[str, InstrumentConfig] = {
    "keck-nirc2-k": InstrumentConfig(
        name="keck-nirc2-k",
        description="Keck II / NIRC2 narrow camera, K band, classical Lyot (corona100 by default), 20 Zernike modes",
        pupil=PupilConfig(kind="keck", keck_gap_padding=1.0),
        coronagraph=CoronagraphConfig(kind="lyot", fpm="corona100",
                                      lyot_stop=LyotStopConfig(kind="pupil", outer_diameter_fraction=0.9)),
        band=BandConfig(name="K", num_wavelengths=1),
        detector=DetectorConfig(num_px=64, **_NIRC2_CAMERA),
        dm=DMConfig(num_modes=20),
        **_NIRC2,
    ),
    "keck-nirc2-lp-vortex": InstrumentConfig(
        name="keck-nirc2-lp-vortex",
        description="Keck II / NIRC2 L' band with the charge-2 vortex, inscribed-circle Lyot stop, 2x2-binned frames, "
                    "20 Zernike modes",
        pupil=PupilConfig(kind="keck", keck_gap_padding=1.0),
        coronagraph=CoronagraphConfig(kind="vortex", charge=2,
                                      lyot_stop=LyotStopConfig(kind="circular", outer_diameter_fraction=0.8,
                                                               inner_diameter_fraction=0.3)),
        band=BandConfig(name="Lp", num_wavelengths=1),
        detector=DetectorConfig(num_px=64, binning=2, **{**_NIRC2_CAMERA, "photons_per_frame": 2e7}),
        dm=DMConfig(num_modes=20),
        **_NIRC2,
    ),
    "keck-osiris-k": InstrumentConfig(
        name="keck-osiris-k",
        description="Keck I / OSIRIS imager at 2.1693 um, no coronagraph, as modelled by the Keck focal-plane "
                    "wavefront-sensing runs (mb2448/FPWFSC): a 10.9 m open circular aperture on a 64 px grid, "
                    "10 mas/px, 64 px frames, 35 disk harmonics over the 11.3 m of that grid",
        telescope_diameter_m=10.9,
        pupil_px=64,
        pupil=PupilConfig(kind="circular"),
        coronagraph=CoronagraphConfig(kind="none"),
        band=BandConfig(name="mono", center_um=2.1693, bandwidth_fraction=0.0),
        # the runs' frames are processed (background-subtracted, registered); noise figures are assumptions
        detector=DetectorConfig(num_px=64, pixel_scale_mas=10.0, photons_per_frame=1e7, read_noise_e=10.0),
        dm=DMConfig(basis="disk-harmonics", num_modes=35, basis_diameter=11.3 / 10.9),
    ),
    "subaru-vampires": InstrumentConfig(
        name="subaru-vampires",
        description="Subaru / SCExAO VAMPIRES, F760, no coronagraph (the paper's bench test), 10 Zernike modes; "
                    "set coronagraph.kind to lyot or vector-vortex (charge 4) for the coronagraphic modes",
        telescope_diameter_m=7.95,
        pupil=PupilConfig(kind="subaru"),
        coronagraph=CoronagraphConfig(kind="none"),
        band=BandConfig(name="F760", num_wavelengths=1),
        # VAMPIRES after its 2023 upgrade: about 5.9 mas per pixel; noise figures are assumptions.
        detector=DetectorConfig(num_px=64, pixel_scale_mas=5.9, photons_per_frame=5e5, read_noise_e=0.5,
                                full_well_e=6.0e4, dtype="uint16"),
        dm=DMConfig(num_modes=10),
        filter_catalogue_um=VAMPIRES_FILTERS_UM,
    ),
}


def _variant(base: InstrumentConfig, **update) -> InstrumentConfig:
    """A validated copy of ``base`` with top-level fields replaced."""
    return InstrumentConfig.model_validate({**base.model_dump(), **update})


_VAMPIRES = PRESETS["subaru-vampires"]
PRESETS["subaru-vampires-lyot"] = _variant(
    _VAMPIRES, name="subaru-vampires-lyot",
    description="Subaru / SCExAO VAMPIRES, F760, classical Lyot spot of 3 lambda/D radius, 10 Zernike modes",
    coronagraph={"kind": "lyot", "fpm_radius_lod": 3.0,
                 "lyot_stop": {"kind": "pupil", "outer_diameter_fraction": 0.9}},
)
PRESETS["subaru-vampires-vvc"] = _variant(
    _VAMPIRES, name="subaru-vampires-vvc",
    description="Subaru / SCExAO VAMPIRES, F760, vector vortex of charge 4 (0.5 % leakage), 10 Zernike modes",
    coronagraph={"kind": "vector-vortex", "charge": 4, "vvc_leakage": 0.005,
                 "lyot_stop": {"kind": "circular", "outer_diameter_fraction": 0.9, "inner_diameter_fraction": 0.35}},
)

# The instrument of Tokyo Drift's second model (vampires-vvc-35, tried and not shipped: CHANGELOG.md): the paper's
# VAMPIRES vector vortex with 35 modes in F750.
PRESETS["subaru-vampires-vvc-35"] = _variant(
    PRESETS["subaru-vampires-vvc"], name="subaru-vampires-vvc-35",
    description="Subaru / SCExAO VAMPIRES, F750, vector vortex of charge 4 (0.5 % leakage), 35 Zernike modes",
    band={"name": "F750", "num_wavelengths": 1}, dm={**PRESETS["subaru-vampires-vvc"].dm.model_dump(), "num_modes": 35},
)

# Nights (``lowfc evaluate night``): the nominal instrument, what its estimators model, with a night's conditions.
# Keck: r0 = 16 cm at 500 nm, three layers at 10 m/s, a Keck-AO-like 20 x 20 Shack-Hartmann at 1 kHz;
# 0.5 rad rms of static NCPA over the 20 corrected modes and 0.1 rad over the 24 after them, a drift of 0.05
# rad rms a minute, 0.05 lambda/D rms jitter per axis, 1e6 photons a frame over 3 wavelengths of the band, the
# Lyot stop shifted by 0.01 D. A frame integrates 50 ms of AO residuals (50 steps, 8 rendered).
_KECK_NIGHT = dict(photons_per_frame=1e6, num_wavelengths=3, lyot_shift_x_fraction=0.01)
PRESETS["keck-l-night"] = _variant(
    PRESETS["keck-nirc2-lp-vortex"], name="keck-l-night",
    description="A night with Keck II / NIRC2 L' and the charge-2 vortex: Keck AO residuals (OOPAO), drifting NCPA, "
                "jitter, 1e6 photons a frame, 3 wavelengths, the Lyot stop shifted by 0.01 D",
    conditions=ConditionsConfig(instrument="keck-nirc2-lp-vortex", **_KECK_NIGHT))
PRESETS["keck-k-night"] = _variant(
    PRESETS["keck-nirc2-k"], name="keck-k-night",
    description="The keck-l-night conditions on Keck II / NIRC2 K with corona100 (2F2F; coronagraph.kind=none: "
                "F&F)",
    conditions=ConditionsConfig(instrument="keck-nirc2-k", **_KECK_NIGHT))
# SCExAO: extreme AO (the closest OOPAO set-up that runs on 2 cores: a 32 x 32 Shack-Hartmann at 2 kHz, 1089
# actuators, for the real 2000-actuator pyramid loop), r0 = 16 cm; VAMPIRES' vector vortex at 760 nm.
PRESETS["scexao-night"] = _variant(
    PRESETS["subaru-vampires-vvc"], name="scexao-night",
    description="A night with Subaru / SCExAO VAMPIRES' vector vortex: extreme-AO residuals (OOPAO, 32 x 32 "
                "Shack-Hartmann at 2 kHz), drifting NCPA, jitter, 3 wavelengths",
    conditions=ConditionsConfig(instrument="subaru-vampires-vvc", ao=AOResidualConfig(subapertures=32, px_per_subaperture=4, loop_rate_hz=2000.0,
                                                    exposure_steps=100, guide_star_magnitude=6.0),
                                ncpa_rms_rad=0.3, ncpa_beyond_rms_rad=0.05, ncpa_beyond_modes=26,
                                num_wavelengths=3, photons_per_frame=1e6))


def list_presets() -> list[str]:
    return sorted(PRESETS)


def get_preset(name: str) -> InstrumentConfig:
    """The named preset; a ValueError lists the known names otherwise."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown instrument preset {name!r}; known presets: {', '.join(list_presets())}") from None
