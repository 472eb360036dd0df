"""The Zenoh peers beside the daemon: ``sim`` (the instrument simulator), ``router``, ``record``."""

from __future__ import annotations

from typing import Annotated, Optional

import typer

from .common import SetOpt, _fail

ZenohConfigOpt = Annotated[Optional[str], typer.Option(
    "--zenoh-config", help="a json5 Zenoh session file (deploy/zenoh/: its router and login); --connect replaces "
                           "its endpoints")]
ConnectOpt = Annotated[Optional[str], typer.Option(
    help="Zenoh endpoint(s) of the daemon or router, comma-separated (default: the --zenoh-config file's, or "
         "tcp/127.0.0.1:7447)")]
InstrumentOpt = Annotated[str, typer.Option(help="<inst> of the Zenoh keys")]


def sim(
    preset: Annotated[Optional[str], typer.Option(
        "--preset", "-p", help="preset name or a .yaml/.json instrument file (default: the daemon's configuration, "
                               "asked over Zenoh)")] = None,
    set_: SetOpt = None,
    instrument: InstrumentOpt = "sim",
    rate: Annotated[float, typer.Option(help="frames per second")] = 20.0,
    rms: Annotated[float, typer.Option(help="initial aberration, rad rms")] = 0.5,
    drift: Annotated[float, typer.Option(help="aberration random walk, rad rms per sqrt(s)")] = 0.0,
    burst_rate: Annotated[float, typer.Option(help="aberration bursts per second (average)")] = 0.0,
    burst_rms: Annotated[float, typer.Option(help="rms of each burst, rad")] = 0.3,
    seed: Annotated[int, typer.Option()] = 0,
    connect: ConnectOpt = None,
    zenoh_config: ZenohConfigOpt = None,
    screens: Annotated[Optional[str], typer.Option(
        help="a night preset's AO residual screen library (lowfc data screens)")] = None,
    screens_seed: Annotated[int, typer.Option(help="the seed the screen library was made with")] = 0,
):
    """Run the instrument simulator: DM commands in, camera frames out over Zenoh.

    It renders the daemon's instrument configuration unless --preset names another (the daemon then
    refuses its frames: instrument-mismatch). A night preset (keck-l-night, scexao-night: an instrument with
    conditions) renders the night: its AO residuals (--screens), drifting NCPA (in place of --rms and
    --drift, on the clock of --rate), jitter, band, Lyot-stop shift and flux; its frames carry the nominal
    instrument's identity."""
    import math

    import numpy as np

    from ..files import instrument_from_spec
    from ..simulator import Simulator

    if not math.isfinite(rate) or rate <= 0:
        _fail(f"--rate must be a finite number > 0, got {rate}")
    if preset is not None:
        night = _night_world(preset, set_, seed, screens, screens_seed, rate)
        if night is not None:
            if rms != 0.5 or drift or burst_rate:
                _fail("a night preset brings its own NCPA and drift: leave out --rms, --drift and --burst-rate")
            return _serve(lambda conf: Simulator(None, instrument, conf, rate, seed=seed, night=night), instrument,
                          rate, connect, zenoh_config, f"{preset} (night)")
    if screens is not None:
        _fail("--screens is for a night preset (an instrument with conditions)")

    for name, value, low in (("--rate", rate, 0.0), ("--rms", rms, None), ("--drift", drift, None),
                             ("--burst-rate", burst_rate, None), ("--burst-rms", burst_rms, None)):
        if not math.isfinite(value) or value < 0 or (low is not None and value <= low):
            _fail(f"{name} must be a finite number {'> 0' if low is not None else '>= 0'}, got {value}")
    try:
        inst = (instrument_from_spec(preset, set_, seed=seed) if preset is not None
                else _daemon_instrument(instrument, set_, seed, connect, zenoh_config))
    except ValueError as e:
        _fail(str(e))
    inst.set_aberration(inst.random_aberration(rms, np.random.default_rng(seed)))
    _serve(lambda conf: Simulator(inst, instrument, conf, rate, drift, seed, burst_rate_hz=burst_rate,
                                  burst_rms_rad=burst_rms), instrument, rate, connect, zenoh_config, inst.config.name)


def _night_world(preset, set_, seed, screens, screens_seed, rate):
    """The NightWorld of a night preset, or None for an instrument without conditions; its drift on the clock of
    the simulator's frames (a frame every 1 / rate s)."""
    from ..files import resolve_instrument_config

    try:
        cfg = resolve_instrument_config(preset, set_)
        if cfg.conditions is None:
            return None
        cfg = cfg.model_copy(update={"conditions": cfg.conditions.model_copy(update={"frame_period_s": 1.0 / rate})})
        from ..files.screen_library import LibraryMismatch, ScreenLibrary, library_identity
        from ..optics.instrument import Instrument
        from ..optics.night import NightWorld

        library = None
        if cfg.conditions.ao is not None:
            if screens is None:
                _fail(f"{cfg.name} has AO residuals (conditions.ao): give --screens, a library made by lowfc data "
                      f"screens --preset {preset}")
            pupil = Instrument(cfg.observed()).system.pupil
            library = ScreenLibrary(screens, expect=library_identity(cfg.conditions.ao, cfg.telescope_diameter_m,
                                                                     pupil, screens_seed))
        return NightWorld(cfg, library, seed)
    except (ValueError, FileNotFoundError, LibraryMismatch) as e:
        _fail(str(e))


def _serve(make, instrument, rate, connect, zenoh_config, what) -> None:
    """Run a simulator until SIGTERM or Ctrl-C, a line a second."""
    from ..simulator import Simulator

    done = _until_signalled()
    simulator = _opened(make, Simulator.start, connect, zenoh_config)
    try:
        typer.echo(f"lowfc sim: {what} at {rate} Hz on lowfc/{instrument}/camera/frame")
        refused = 0
        while not done.wait(1.0):
            typer.echo(f"frame {simulator.frame_id}  command {simulator.command_id}  "
                       f"residual {simulator.residual_rms_rad:.4f} rad rms")
            if simulator.bad_commands > refused:
                refused = simulator.bad_commands
                typer.echo(f"lowfc sim: {refused} DM commands refused, the last: {simulator.last_refusal}", err=True)
    finally:
        simulator.stop()


def router(
    config: Annotated[Optional[str], typer.Option(
        help="router json5 configuration [default: deploy/zenoh/router.json5 of the source tree]",
        show_default=False)] = None,
    listen: Annotated[Optional[str], typer.Option(help="listen endpoint(s) in place of the file's, comma-separated")] = None,
):
    """Run a Zenoh router (a router session of the zenoh package) until SIGTERM or Ctrl-C."""
    import zenoh

    from ..config import source_tree_path
    from ..daemon.zenoh_config import router_config

    if config is None:
        found = source_tree_path("deploy", "zenoh", "router.json5")
        if found is None:
            _fail("no router configuration: give --config (a json5 file in mode router; see deploy/zenoh/ of the "
                  "lowfc repository)")
        config = str(found)
    try:
        conf = router_config(config, None if listen is None else [e for e in listen.split(",") if e])
        session = zenoh.open(conf)
    except (ValueError, zenoh.ZError) as e:
        _fail(f"router {config}: {_zenoh_error(e)}")
    done = _until_signalled()
    typer.echo(f"lowfc router {session.zid()} listening on {conf.get_json('listen/endpoints')}", err=False)
    try:
        done.wait()
    finally:
        session.close()


def record(
    out: Annotated[str, typer.Argument(help="output path stem: writes STEM.fits and STEM.aot.fits")],
    instrument: InstrumentOpt = "sim",
    connect: ConnectOpt = None,
    zenoh_config: ZenohConfigOpt = None,
    seconds: Annotated[float, typer.Option(help="how long to record")] = 10.0,
    max_frames: Annotated[int, typer.Option(help="keep at most this many frames")] = 100_000,
    preset: Annotated[Optional[str], typer.Option(help="instrument preset or file for the AOT file's optics "
                                                       "(default: the daemon's status says)")] = None,
):
    """Record a loop session from Zenoh (frames, DM commands, telemetry) as FITS and AOT files."""
    import time
    from pathlib import Path

    from ..files.telemetry_files import write_aot, write_fits
    from ..recorder import Recorder

    if seconds <= 0:
        _fail(f"--seconds must be positive, got {seconds}")
    rec = _opened(lambda conf: Recorder(instrument, conf, max_frames=max_frames), Recorder.open, connect,
                  zenoh_config)
    try:
        time.sleep(seconds)
    finally:
        rec.close()
    record_ = rec.record()
    if not (record_.status or record_.frames or record_.commands or record_.telemetry):
        _fail(f"nothing to record on lowfc/{instrument}/: no daemon answered lowfc/{instrument}/status and no frame, "
              f"command or telemetry came in {seconds:g} s (is --instrument the daemon's LOWFC_INSTRUMENT?)")
    config = _optics(preset or record_.status.get("preset"))
    stem = Path(out)
    stem.parent.mkdir(parents=True, exist_ok=True)
    fits_path = write_fits(record_, stem.with_suffix(".fits"))
    aot_path = write_aot(record_, stem.with_suffix(".aot.fits"), config)
    typer.echo(f"{len(record_.frames)} frames, {len(record_.commands)} commands, {len(record_.telemetry)} telemetry "
               f"documents ({rec.bad_messages} undecodable{', truncated' if rec.truncated else ''}) -> {fits_path}, "
               f"{aot_path}")


def _daemon_instrument(instrument: str, overrides, seed: int, connect: str | None, zenoh_config: str | None):
    """The Instrument of the daemon serving ``lowfc/<instrument>`` (its ``config`` queryable)."""
    import zenoh

    from ..files.instrument_files import instrument_from_config
    from ..optics.presets import InstrumentConfig
    from ..simulator import daemon_configuration

    where = connect or zenoh_config or "tcp/127.0.0.1:7447"
    try:
        doc = daemon_configuration(_client_config(connect, zenoh_config), instrument)
    except zenoh.ZError as e:
        _fail(f"cannot reach {where}: {_zenoh_error(e)}")
    except ValueError as e:
        _fail(f"the daemon's configuration on lowfc/{instrument}/config is not JSON: {e}")
    if doc is None:
        _fail(f"no lowfc daemon answers on lowfc/{instrument}/config at {where}: start `lowfc serve` (with "
              f"LOWFC_INSTRUMENT={instrument}), or give the instrument with --preset")
    try:
        config = InstrumentConfig.model_validate(doc["config"])
    except (KeyError, TypeError, ValueError) as e:
        _fail(f"the daemon's configuration on lowfc/{instrument}/config is not an instrument configuration: {e}")
    return instrument_from_config(config, overrides, seed=seed)


def _optics(name: str | None):
    """The instrument configuration of the AOT file: the preset or file named, if it loads; else None."""
    from ..files import instrument_from_spec

    if not name:
        return None
    try:
        return instrument_from_spec(name).config
    except ValueError:
        return None


def _client_config(connect: str | None, zenoh_config: str | None):
    """A client session's configuration: the endpoints given, else the session file's, else the local daemon's."""
    import zenoh

    from ..daemon.zenoh_config import DEFAULT_ENDPOINT, make_config

    endpoints = [e for e in (connect or "").split(",") if e] or ([] if zenoh_config else [DEFAULT_ENDPOINT])
    try:
        return make_config(listen=[], connect=endpoints, config_file=zenoh_config)
    except (zenoh.ZError, ValueError, OSError) as e:
        _fail(f"Zenoh configuration {zenoh_config}: {e}")


def _opened(build, open_, connect: str | None, zenoh_config: str | None):
    """A Zenoh client, ``build(configuration)``, opened with ``open_(client)``: a refused configuration or an
    unreachable daemon or router ends on one line."""
    import zenoh

    conf = _client_config(connect, zenoh_config)
    try:
        client = build(conf)
    except ValueError as e:
        _fail(str(e))
    try:
        open_(client)
    except zenoh.ZError as e:
        _fail(f"cannot reach {connect or zenoh_config or 'tcp/127.0.0.1:7447'}: {_zenoh_error(e)}")
    return client


def _zenoh_error(e) -> str:
    """A Zenoh error without the Rust source location it ends with."""
    return str(e).split("  at /")[0].rstrip(". ")


def _until_signalled():
    """An event that SIGTERM or SIGINT (Ctrl-C) sets."""
    import signal
    import threading

    done = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: done.set())
    return done
