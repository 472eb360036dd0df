"""A recorded loop session written to the files an observatory keeps: FITS, and AOT through aotpy.

``LoopRecord`` holds what a recorder heard on Zenoh (``lowfc.recorder``): the camera frames,
the DM commands, the daemon's per-frame telemetry and its status document.

``write_fits``: one multi-extension FITS file.

* primary HDU: no data; ORIGIN, INSTRUME (the ``<inst>`` of the keys), PRESET, TELESCOP,
  DATE-OBS / DATE-END (UTC, ISO 8601, from the frames' acquisition times), the modal basis
  (BASIS, FIRSTNOL, NMODES, BUNITS of the coefficients: rad rms of phase at lambda_0);
* FRAMES: the camera frames as a cube (N, ny, nx) in the camera's dtype, BUNIT 'adu';
  FRAMETAB: frame_id, t_acq_ns, exposure_s, dm_command_id (-1 when none) per frame;
* COMMANDS: the absolute DM commands (M, modes), BUNIT 'rad'; CMDTAB: command_id, frame_id
  (-1 when none), t_pub_ns, gain, algorithm;
* ESTIMATE: the estimated residual (K, modes) of each telemetry document (NaN for a rejected
  frame), BUNIT 'rad'; TELEMTAB: frame_id, command_id, accepted, reject_reason, probe,
  residual_rms_rad, quality, latency_ms, algorithm, state.

``write_aot``: the Adaptive Optics Telemetry standard (aotpy). AOT 1.x describes a loop as a
Shack-Hartmann or pyramid wavefront sensor driving a corrector; it has no focal-plane
wavefront sensor, and aotpy refuses any other sensor type, so the file holds what the standard
can say of this system: the telescope, the target, the science camera (a scoring camera, its detector's
pixel intensities the frames, with their time stamps and frame numbers) and the DM (modal,
one "actuator" per corrected mode). The commands and estimates are in the FITS file.
"""

from __future__ import annotations

import datetime as _dt
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["LoopRecord", "write_fits", "write_aot"]


@dataclass
class LoopRecord:
    instrument: str
    status: dict = field(default_factory=dict)
    frames: list = field(default_factory=list)  # codec.FrameMessage
    commands: list = field(default_factory=list)  # codec.CommandMessage
    telemetry: list = field(default_factory=list)  # dict per processed frame

    @property
    def num_modes(self) -> int:
        if self.commands:
            return int(self.commands[0].coefficients_rad.size)
        return int(self.status.get("modes", {}).get("count", 0))

    def _utc(self, t_ns: int) -> str:
        return _dt.datetime.fromtimestamp(t_ns / 1e9, _dt.timezone.utc).isoformat(timespec="milliseconds")

    def span(self) -> tuple[str, str]:
        if not self.frames:
            now = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds")
            return now, now
        return self._utc(self.frames[0].t_acq_ns), self._utc(self.frames[-1].t_acq_ns)


def _primary_header(record: LoopRecord):
    from astropy.io import fits

    h = fits.Header()
    start, end = record.span()
    modes = record.status.get("modes", {})
    h["ORIGIN"] = ("lowfc", "low-order wavefront control service")
    h["INSTRUME"] = (record.instrument, "<inst> of the Zenoh keys")
    h["PRESET"] = (str(record.status.get("preset", "")), "lowfc instrument preset")
    h["DATE-OBS"] = (start, "UTC of the first frame")
    h["DATE-END"] = (end, "UTC of the last frame")
    basis = modes.get("basis") or (record.commands[0].basis if record.commands else "zernike-noll")
    h["BASIS"] = (basis, "modal basis of commands and estimates")
    h["FIRSTNOL"] = (int(modes.get("first_noll", 2)), "Noll index of the first mode (Zernike)")
    h["NMODES"] = (record.num_modes, "corrected modes")
    h["CUNITS"] = ("rad", "coefficients: rad rms of phase at lambda_0")
    h["NFRAMES"] = (len(record.frames), "camera frames recorded")
    h["NCMDS"] = (len(record.commands), "DM commands recorded")
    cal = (record.status.get("camera") or {}).get("calibration")
    if cal and cal.get("digest"):  # a raw camera: replayed through the same calibration only
        h["CAMCALSH"] = (str(cal["digest"]), "sha256 of the camera calibration")
    return h


def write_fits(record: LoopRecord, path) -> Path:
    """The record as one multi-extension FITS file (see the module docstring)."""
    from astropy.io import fits

    path = Path(path)
    n = record.num_modes
    hdus = [fits.PrimaryHDU(header=_primary_header(record))]
    if record.frames:
        cube = np.stack([f.image for f in record.frames])
    else:
        shape = record.status.get("frame_shape", [0, 0])
        cube = np.zeros((0, *shape), np.uint16)
    frames = fits.ImageHDU(cube, name="FRAMES")
    frames.header["BUNIT"] = "adu"
    hdus.append(frames)
    hdus.append(fits.BinTableHDU.from_columns([
        fits.Column("frame_id", "K", array=[f.frame_id for f in record.frames]),
        fits.Column("t_acq_ns", "K", array=[f.t_acq_ns for f in record.frames]),
        fits.Column("exposure_s", "D", array=[f.exposure_s for f in record.frames]),
        fits.Column("dm_command_id", "K", array=[-1 if f.dm_command_id is None else f.dm_command_id
                                                for f in record.frames]),
    ], name="FRAMETAB"))
    cmds = np.array([c.coefficients_rad for c in record.commands], dtype=np.float64).reshape(len(record.commands), n)
    hdu = fits.ImageHDU(cmds, name="COMMANDS")
    hdu.header["BUNIT"] = "rad"
    hdus.append(hdu)
    hdus.append(fits.BinTableHDU.from_columns([
        fits.Column("command_id", "K", array=[c.command_id for c in record.commands]),
        fits.Column("frame_id", "K", array=[-1 if c.frame_id is None else c.frame_id for c in record.commands]),
        fits.Column("t_pub_ns", "K", array=[c.t_pub_ns for c in record.commands]),
        fits.Column("gain", "D", array=[c.gain for c in record.commands]),
        fits.Column("algorithm", "16A", array=[c.algorithm for c in record.commands]),
    ], name="CMDTAB"))
    tel = record.telemetry
    est = np.full((len(tel), n), np.nan)
    for i, t in enumerate(tel):
        if t.get("estimate_rad") is not None:
            est[i] = t["estimate_rad"]
    hdu = fits.ImageHDU(est, name="ESTIMATE")
    hdu.header["BUNIT"] = "rad"
    hdus.append(hdu)

    def col(name, fmt, key, missing):
        return fits.Column(name, fmt, array=[missing if t.get(key) is None else t[key] for t in tel])

    hdus.append(fits.BinTableHDU.from_columns([
        col("frame_id", "K", "frame_id", -1), col("command_id", "K", "command_id", -1),
        col("accepted", "L", "accepted", False), col("reject_reason", "24A", "reject_reason", ""),
        col("probe", "L", "probe", False), col("residual_rms_rad", "D", "residual_rms_rad", np.nan),
        col("quality", "D", "quality", np.nan), col("latency_ms", "D", "latency_ms", np.nan),
        col("algorithm", "16A", "algorithm", ""), col("state", "8A", "state", ""),
    ], name="TELEMTAB"))
    fits.HDUList(hdus).writeto(path, overwrite=True)
    return path


def write_aot(record: LoopRecord, path, config=None) -> Path:
    """The record as an AOT file (aotpy): telescope, science camera with its frames, DM.

    ``config``: the InstrumentConfig (telescope diameter, wavelength, pixel scale), when known.
    """
    import aotpy

    path = Path(path)
    start, end = record.span()
    tel = aotpy.MainTelescope(uid="telescope", enclosing_diameter=None if config is None else config.telescope_diameter_m)
    frames = None
    if record.frames:  # AOT has no empty image or time table: a session without frames has no intensities
        clock = aotpy.Time("science camera time", timestamps=[f.t_acq_ns / 1e9 for f in record.frames],
                           frame_numbers=[f.frame_id for f in record.frames])
        frames = aotpy.Image("science camera frames", np.stack([f.image for f in record.frames]).astype(np.float32),
                             unit="adu", time=clock)
    detector = aotpy.Detector(uid="science camera detector", pixel_intensities=frames)
    if config is not None:
        detector.pixel_scale = config.detector.pixel_scale_mas * np.pi / (180 * 3600e3)  # rad per detector pixel
        detector.binning = config.detector.binning
    camera = aotpy.ScoringCamera(uid="science camera", detector=detector,
                                 wavelength=None if config is None else config.wavelength_um * 1e-6)
    dm = aotpy.DeformableMirror(uid="DM (modal: one actuator per corrected mode)", telescope=tel,
                                n_valid_actuators=record.num_modes)
    system = aotpy.AOSystem(ao_mode="SCAO", name=f"lowfc {record.instrument}",
                            date_beginning=_dt.datetime.fromisoformat(start), date_end=_dt.datetime.fromisoformat(end),
                            main_telescope=tel, sources=[aotpy.ScienceStar(uid="science target")],
                            scoring_cameras=[camera], wavefront_correctors=[dm])
    with warnings.catch_warnings():  # aotpy notes every empty table (no WFS, no loop rows): not news
        warnings.filterwarnings("ignore", message=".*contains no data", module="aotpy")
        system.write_to_file(str(path), overwrite=True)
    return path
