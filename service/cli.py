"""The ``lowfc`` command."""

from __future__ import annotations

import json
import sys
from typing import Annotated, Optional

import typer

app = typer.Typer(help="lowfc: coronagraphic low-order wavefront control from the science camera.",
                  no_args_is_help=True, add_completion=False)
bench_app = typer.Typer(help="Benchmarks: print a table, optionally write JSON.", no_args_is_help=True)
presets_app = typer.Typer(help="Instrument presets.", no_args_is_help=True)
ctl_app = typer.Typer(help="Steer a running service through its REST control plane.", no_args_is_help=True)
app.add_typer(ctl_app, name="ctl")
UrlOpt = Annotated[str, typer.Option(envvar="LOWFC_URL", help="control plane URL")]
TokenOpt = Annotated[Optional[str], typer.Option(envvar="LOWFC_API_TOKEN", help="bearer token")]
app.add_typer(bench_app, name="bench")
app.add_typer(presets_app, name="presets")
data_app = typer.Typer(help="Tokyo Drift training data.", no_args_is_help=True)
app.add_typer(data_app, name="data")
models_app = typer.Typer(help="Tokyo Drift model directories.", no_args_is_help=True)
app.add_typer(models_app, name="models")

PresetOpt = Annotated[str, typer.Option("--preset", "-p", help="preset name or a .yaml/.json instrument file")]
ZenohConfigOpt = Annotated[Optional[str], typer.Option(
    "--zenoh-config", help="a json5 Zenoh session file (deploy/zenoh/: its router and login); --connect replaces "
                           "its endpoints")]
SetOpt = Annotated[Optional[list[str]], typer.Option("--set", help="override a field, e.g. coronagraph.fpm=corona300")]


def _fail(message: str) -> None:
    typer.secho(f"error: {message}", fg=typer.colors.RED, err=True)
    raise typer.Exit(2)


def _choose(option: str | None, allowed: tuple[str, ...]) -> tuple[str, ...] | None:
    """A comma-separated choice of estimators among ``allowed`` (the registry's that a command runs); None: all."""
    if option is None:
        return None
    algs = tuple(a.strip() for a in option.split(",") if a.strip())
    bad = [a for a in algs if a not in allowed]
    if bad or not algs:
        _fail(f"unknown algorithm(s) {', '.join(bad) or repr(option)}; choose from {', '.join(allowed)}")
    return algs


AlgorithmsOpt = Annotated[Optional[str], typer.Option(
    help="comma-separated estimators of the registry (lowfc.estimators.registry); default: every one this runs")]


def _client_config(connect: str | None, zenoh_config: str | None):
    """A client session's configuration: the endpoints given, else the session file's, else the local daemon's."""
    import zenoh

    from .daemon.zenoh_config import DEFAULT_ENDPOINT, make_config

    endpoints = [e for e in (connect or "").split(",") if e] or ([] if zenoh_config else [DEFAULT_ENDPOINT])
    try:
        return make_config(listen=[], connect=endpoints, config_file=zenoh_config)
    except (zenoh.ZError, ValueError, OSError) as e:
        _fail(f"Zenoh configuration {zenoh_config}: {e}")


@app.command()
def demo(preset: PresetOpt = "keck-nirc2-k", set_: SetOpt = None,
         rms: Annotated[float, typer.Option(help="injected aberration, rad rms over the corrected modes")] = 0.5,
         seconds: Annotated[float, typer.Option(help="how long to run the closed loop")] = 12.0,
         rate: Annotated[float, typer.Option(help="simulated camera frames per second")] = 20.0,
         seed: Annotated[int, typer.Option(help="seed of the aberration and the detector noise")] = 1):
    """Daemon, control plane and simulator embedded: close the loop and watch it converge."""
    import threading

    from .demo import run_demo

    if rms < 0 or seconds <= 0 or rate <= 0:
        _fail("--rms must be >= 0, --seconds and --rate positive")
    stop = threading.Event()
    try:
        run_demo(preset, set_, rms_rad=rms, seconds=seconds, rate_hz=rate, seed=seed, stop=stop)
    except KeyboardInterrupt:
        stop.set()
        typer.echo("stopped")
    except ValueError as e:
        _fail(str(e))


@app.command()
def render(preset: PresetOpt = "keck-nirc2-k", set_: SetOpt = None,
           rms: Annotated[float, typer.Option(help="injected aberration, rad rms over the corrected modes")] = 0.3,
           seed: Annotated[int, typer.Option(help="seed of the aberration and the detector noise")] = 1,
           out: Annotated[str, typer.Option(help="PNG to write")] = "lowfc-render.png"):
    """Render an instrument with an injected aberration to a PNG; print Strehl and raw contrast."""
    from .render import run_render

    if rms < 0:
        _fail(f"--rms must be >= 0, got {rms}")
    try:
        run_render(preset, set_, rms_rad=rms, seed=seed, out=out)
    except ValueError as e:
        _fail(str(e))


@app.command()
def evaluate(
    name: Annotated[str, typer.Argument(help="campaign: td, td-robust, td-modes, model-based, 2f2f-vs-rms, 2f2f-vs-mask, "
                                             "2f2f-variants, ff-vs-rms, first-step")],
    trials: Annotated[Optional[int], typer.Option(help="trials per point (default: the campaign's)")] = None,
    seed: Annotated[int, typer.Option(help="seed of the initial states and the noise")] = 0,
    photons: Annotated[Optional[float], typer.Option(help="photons per frame: adds the preset's detector noise")] = None,
    iterations: Annotated[Optional[int], typer.Option(help="closed-loop iterations per trial (default: the campaign's)")] = None,
    model: Annotated[Optional[str], typer.Option(help="td, td-robust, td-modes, model-based: TD model directory (the campaign runs its instrument); several comma-separated: the mean of their estimates (an ensemble)")] = None,
    algorithm: Annotated[Optional[str], typer.Option(
        help="algorithms, comma-separated: td, td-robust, model-based: td,2f2f,model,hybrid; 2f2f-vs-rms: 2f2f,model; "
             "ff-vs-rms: ff,model")] = None,
    higher_order: Annotated[Optional[float], typer.Option(
        help="td, td-robust, td-modes, model-based: rms (rad) of static higher orders, the 24 Noll modes after the "
             "corrected ones (22-45 for 20 modes)")] = None,
    bandwidth: Annotated[Optional[float], typer.Option(help="td, td-robust, td-modes, model-based: fractional bandwidth")] = None,
    lyot_shift: Annotated[Optional[float], typer.Option(help="td, td-robust, td-modes, model-based: Lyot-stop shift, fraction of D")] = None,
    set_: Annotated[Optional[list[str]], typer.Option("--set", help="td, td-robust, td-modes, model-based: override an instrument field")] = None,
    td_precision: Annotated[Optional[str], typer.Option(
        help="td, td-robust, td-modes, model-based: TD's dense layers, fp32 (the export) or int8 (quantised at load; "
             "the files get an -int8 suffix)")] = None,
    td_views: Annotated[Optional[str], typer.Option(
        help="td, td-robust, td-modes, model-based: TD's estimate averaged over the instrument's frame symmetries "
             "(group, the default), over the pair and its half turn (half-turn) or of the pair alone (single); the "
             "files get a -half-turn or -single suffix")] = None,
    record: Annotated[bool, typer.Option(help="td, td-robust: record the rows in the model card's metrics")] = False,
    out: Annotated[str, typer.Option(help="folder for the JSON table and the PNG plot")] = "out/evaluation",
):
    """Closed-loop campaigns that reproduce the paper's figures (JSON table + PNG plot)."""
    import inspect

    from threadpoolctl import threadpool_limits

    from .estimators.tokyo_drift import PRECISIONS, VIEWS
    from .evaluation import run_campaign
    from .evaluation.campaigns import CAMPAIGNS

    if iterations is not None and iterations < 1:
        _fail(f"--iterations must be at least 1, got {iterations}")
    for flag, v in (("--photons", photons), ("--higher-order", higher_order), ("--bandwidth", bandwidth),
                    ("--lyot-shift", lyot_shift)):
        if v is not None and v < 0 or (flag == "--photons" and v is not None and v <= 0):
            _fail(f"{flag} must be positive, got {v}")
    options = {k: v for k, v in (("iterations", iterations), ("model", model), ("higher_order", higher_order),
                                 ("bandwidth", bandwidth), ("lyot_shift", lyot_shift), ("td_precision", td_precision),
                                 ("td_views", td_views))
               if v is not None}
    if td_precision is not None and td_precision not in PRECISIONS:
        _fail(f"--td-precision must be one of {', '.join(PRECISIONS)}, got {td_precision!r}")
    if td_views is not None and td_views not in VIEWS:
        _fail(f"--td-views must be one of {', '.join(VIEWS)}, got {td_views!r}")
    if record and td_precision not in (None, "fp32"):
        _fail("--record writes the model card's metrics, which are of its float32 graph: run without --td-precision")
    if record and td_views not in (None, "group"):
        _fail("--record writes the model card's metrics, which are of TD's default (group) views: run without --td-views")
    if record and model is not None and "," in model:
        _fail("--record writes one model card's metrics: an ensemble (--model A,B) is not one model")
    if algorithm is not None:
        options["algorithms"] = tuple(a.strip() for a in algorithm.split(",") if a.strip())
    if set_:
        options["overrides"] = tuple(set_)
    if name in CAMPAIGNS:
        accepted = inspect.signature(CAMPAIGNS[name]).parameters
        for k in options:
            if k not in accepted:
                flag = {"algorithms": "algorithm", "overrides": "set"}.get(k, k).replace("_", "-")
                _fail(f"campaign {name} does not take --{flag}")
    if record and name not in ("td", "td-robust", "model-based"):  # td-modes rows are per mode, not per bin
        _fail("--record writes a Tokyo Drift model card: td, td-robust and model-based only")
    try:
        with threadpool_limits(limits=1, user_api="blas"):  # small matrices: one BLAS thread is fastest
            doc = run_campaign(name, out, trials=trials, seed=seed, photons=photons, **options)
    except (ValueError, FileNotFoundError) as e:
        _fail(str(e))
    if record:
        from pathlib import Path

        from .evaluation.campaigns import DEFAULT_TD_MODEL
        from .learning.workflow import campaign_metrics_into_card

        model_dir = model or DEFAULT_TD_MODEL
        campaign_metrics_into_card(model_dir, Path(doc["json_path"]).stem,
                                   [r for r in doc["rows"] if r.get("algorithm", "td") == "td"])
        typer.echo(f"recorded in {model_dir}/card.json")


@app.command()
def serve(
    preset: Annotated[Optional[str], typer.Option("--preset", "-p", help="preset or instrument file (LOWFC_PRESET)")] = None,
    set_: SetOpt = None,
    instrument: Annotated[Optional[str], typer.Option(help="<inst> of the Zenoh keys (LOWFC_INSTRUMENT)")] = None,
    host: Annotated[Optional[str], typer.Option(help="REST host (LOWFC_API_HOST)")] = None,
    port: Annotated[Optional[int], typer.Option(help="REST port (LOWFC_API_PORT)")] = None,
    model: Annotated[Optional[str], typer.Option(help="Tokyo Drift model to load, in the models directory (LOWFC_MODEL)")] = None,
    models_dir: Annotated[Optional[str], typer.Option(help="models directory (LOWFC_MODELS_DIR)")] = None,
    td_precision: Annotated[Optional[str], typer.Option(
        help="Tokyo Drift's dense layers: fp32 or int8 (LOWFC_TD_PRECISION)")] = None,
    td_views: Annotated[Optional[str], typer.Option(
        help="Tokyo Drift's estimate over the frame symmetries' views: group, half-turn or single (LOWFC_TD_VIEWS)")] = None,
):
    """Run the correction daemon and its REST control plane (settings from LOWFC_* variables)."""
    import uvicorn

    from .api import create_app
    from .api.guard import H11_MAX_HEADER_BYTES, guarded_h11_protocol, is_loopback_host
    from .config import Settings

    import zenoh
    from pydantic import ValidationError

    from .runtime import CorrectionService

    given = {k: v for k, v in dict(preset=preset, overrides=set_, instrument=instrument, api_host=host,
                                   api_port=port, model=model, models_dir=models_dir,
                                   td_precision=td_precision, td_views=td_views).items() if v}
    try:
        settings = Settings(**given)
        settings.loop_limits()  # the limits' own checks (e.g. LOWFC_FLUX_RATIO above 1)
    except ValidationError as e:
        _fail("; ".join(f"LOWFC_{'_'.join(map(str, err['loc'])).upper()}: {err['msg']} (got {err.get('input')!r})"
                        for err in e.errors()))
    except (ValueError, LookupError) as e:
        _fail(str(e))
    if not settings.api_token and not is_loopback_host(settings.api_host):
        _fail(f"LOWFC_API_HOST={settings.api_host} is reachable from other machines: set LOWFC_API_TOKEN (the bearer "
              "token of mutating requests), or bind to 127.0.0.1")
    try:  # built and started here, so that a bad instrument, model or Zenoh login ends on one line
        service = CorrectionService(settings)
        service.start()
    except (ValueError, LookupError, OSError) as e:
        _fail(str(e))
    except zenoh.ZError as e:
        _fail(f"Zenoh ({', '.join(settings.zenoh_connect + settings.zenoh_listen) or settings.zenoh_config}): {e}")
    app_ = create_app(settings, service)
    typer.echo(f"lowfc serve: instrument {settings.instrument}, preset {settings.preset}; Zenoh listens on "
               f"{', '.join(settings.zenoh_listen) or '-'}; dashboard http://{settings.api_host}:{settings.api_port}/, "
               f"API http://{settings.api_host}:{settings.api_port}/docs")
    # an open dashboard stream never ends by itself: give it 2 s, then stop (daemon, Zenoh) all the same.
    # h11 (never httptools) with a deadline on each request's line and headers, and a cap on their size;
    # body size, body time, Host and Origin are create_app's RequestGuard
    try:
        uvicorn.run(app_, host=settings.api_host, port=settings.api_port, log_level="warning",
                    timeout_graceful_shutdown=2, http=guarded_h11_protocol(settings.api_header_timeout_s),
                    h11_max_incomplete_event_size=H11_MAX_HEADER_BYTES)
    finally:
        service.stop()  # (the lifespan stopped it already, unless uvicorn never started: a port in use)


@app.command()
def sim(
    preset: PresetOpt = "keck-nirc2-k", set_: SetOpt = None,
    instrument: Annotated[str, typer.Option(help="<inst> of the Zenoh keys")] = "sim",
    rate: Annotated[float, typer.Option(help="frames per second")] = 20.0,
    rms: Annotated[float, typer.Option(help="initial aberration, rad rms")] = 0.5,
    drift: Annotated[float, typer.Option(help="aberration random walk, rad rms per sqrt(s)")] = 0.0,
    burst_rate: Annotated[float, typer.Option(help="aberration bursts per second (average)")] = 0.0,
    burst_rms: Annotated[float, typer.Option(help="rms of each burst, rad")] = 0.3,
    seed: Annotated[int, typer.Option()] = 0,
    connect: Annotated[Optional[str], typer.Option(
        help="Zenoh endpoint(s) of the daemon or router, comma-separated (default: the --zenoh-config file's, or "
             "tcp/127.0.0.1:7447)")] = None,
    zenoh_config: ZenohConfigOpt = None,
):
    """Run the instrument simulator: DM commands in, camera frames out over Zenoh."""
    import signal
    import threading

    import numpy as np
    import zenoh

    from .simulator import Simulator

    from .files import instrument_from_spec

    if rate <= 0:
        _fail(f"--rate must be positive, got {rate}")
    try:
        inst = instrument_from_spec(preset, set_, seed=seed)
    except ValueError as e:
        _fail(str(e))
    inst.set_aberration(inst.random_aberration(rms, np.random.default_rng(seed)))
    done = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: done.set())
    conf = _client_config(connect, zenoh_config)
    try:
        simulator = Simulator(inst, instrument, conf, rate, drift, seed, burst_rate_hz=burst_rate,
                              burst_rms_rad=burst_rms)
    except ValueError as e:
        _fail(str(e))
    try:
        simulator.start()
    except zenoh.ZError as e:
        _fail(f"cannot reach {connect or zenoh_config or 'tcp/127.0.0.1:7447'}: {e}")
    try:
        typer.echo(f"lowfc sim: {inst.config.name} at {rate} Hz on lowfc/{instrument}/camera/frame")
        while not done.wait(1.0):
            typer.echo(f"frame {simulator.frame_id}  command {simulator.command_id}  "
                       f"residual {simulator.residual_rms_rad:.4f} rad rms")
    finally:
        simulator.stop()


@app.command()
def router(
    config: Annotated[str, typer.Option(help="router json5 configuration")] = "deploy/zenoh/router.json5",
    listen: Annotated[Optional[str], typer.Option(help="listen endpoint(s) in place of the file's, comma-separated")] = None,
):
    """Run a Zenoh router (a router session of the zenoh package) until SIGTERM or Ctrl-C."""
    import signal
    import threading

    import zenoh

    from .daemon.zenoh_config import router_config

    try:
        conf = router_config(config, None if listen is None else [e for e in listen.split(",") if e])
        session = zenoh.open(conf)
    except (ValueError, zenoh.ZError) as e:
        _fail(f"router {config}: {e}")
    done = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: done.set())
    typer.echo(f"lowfc router {session.zid()} listening on {conf.get_json('listen/endpoints')}", err=False)
    try:
        done.wait()
    finally:
        session.close()


@app.command()
def record(
    out: Annotated[str, typer.Argument(help="output path stem: writes STEM.fits and STEM.aot.fits")],
    instrument: Annotated[str, typer.Option(help="<inst> of the Zenoh keys")] = "sim",
    connect: Annotated[Optional[str], typer.Option(
        help="Zenoh endpoint(s) of the daemon or router, comma-separated (default: the --zenoh-config file's, or "
             "tcp/127.0.0.1:7447)")] = None,
    zenoh_config: ZenohConfigOpt = None,
    seconds: Annotated[float, typer.Option(help="how long to record")] = 10.0,
    max_frames: Annotated[int, typer.Option(help="keep at most this many frames")] = 100_000,
    preset: Annotated[Optional[str], typer.Option(help="instrument preset or file for the AOT file's optics "
                                                       "(default: the daemon's status says)")] = None,
):
    """Record a loop session from Zenoh (frames, DM commands, telemetry) as FITS and AOT files."""
    import time
    from pathlib import Path

    from .recorder import Recorder

    from .files import instrument_from_spec
    from .files.telemetry_files import write_aot, write_fits

    if seconds <= 0:
        _fail(f"--seconds must be positive, got {seconds}")
    try:
        rec = Recorder(instrument, _client_config(connect, zenoh_config), max_frames=max_frames)
    except ValueError as e:
        _fail(str(e))
    import zenoh

    try:
        rec.open()
    except zenoh.ZError as e:
        _fail(f"cannot reach {connect or zenoh_config or 'tcp/127.0.0.1:7447'}: {e}")
    try:
        time.sleep(seconds)
    finally:
        rec.close()
    record_ = rec.record()
    name = preset or record_.status.get("preset")
    config = None
    if name:
        try:
            config = instrument_from_spec(name).config
        except ValueError:
            config = None
    stem = Path(out)
    stem.parent.mkdir(parents=True, exist_ok=True)
    fits_path = write_fits(record_, stem.with_suffix(".fits"))
    aot_path = write_aot(record_, stem.with_suffix(".aot.fits"), config)
    typer.echo(f"{len(record_.frames)} frames, {len(record_.commands)} commands, {len(record_.telemetry)} telemetry "
               f"documents ({rec.bad_messages} undecodable{', truncated' if rec.truncated else ''}) -> {fits_path}, "
               f"{aot_path}")


@app.command()
def report(directory: Annotated[str, typer.Argument(help="folder of campaign JSON files")] = "out/evaluation",
           update: Annotated[Optional[str], typer.Option(help="refresh the table blocks of this markdown file")] = None):
    """Print the campaign results of a folder as markdown tables (or refresh a document's tables)."""
    from .evaluation.report import report as make_report
    from .evaluation.report import update_markdown

    try:
        if update:
            typer.echo(f"refreshed {update_markdown(update, directory)} table(s) in {update}")
        else:
            typer.echo(make_report(directory))
    except ValueError as e:
        _fail(str(e))


@models_app.command("export")
def models_export(
    directories: Annotated[list[str], typer.Argument(help="model directories (card.json, weights.safetensors)")],
    out: Annotated[Optional[str], typer.Option(help="also write the graph to this .onnx file (one directory)")] = None,
):
    """Export each model's ONNX graph from its weights into the cache (what the first load would do)."""
    import time
    from pathlib import Path

    from .learning.model_dir import ModelDirectoryError, onnx_cache_dir, onnx_graph

    if out is not None and len(directories) != 1:
        _fail("--out writes one model's graph: give one directory")
    for d in directories:
        t0 = time.perf_counter()
        try:
            graph = onnx_graph(d)
        except ModelDirectoryError as e:
            _fail(str(e))
        typer.echo(f"{d}: {len(graph) / 1e6:.1f} MB graph in {onnx_cache_dir()} ({time.perf_counter() - t0:.1f} s)")
        if out is not None:
            Path(out).write_bytes(graph)
            typer.echo(f"wrote {out}")


@bench_app.command("propagate")
def bench_propagate(
    json_path: Annotated[Optional[str], typer.Option("--json", help="write the results to this JSON file")] = None,
    pupils: Annotated[str, typer.Option(help="comma-separated pupil sizes (px)")] = "128,256",
    wavelengths: Annotated[str, typer.Option(help="comma-separated numbers of wavelengths")] = "1,5",
    coronagraphs: Annotated[str, typer.Option(help="comma-separated: none,lyot,vortex")] = "none,lyot,vortex",
    batch: Annotated[int, typer.Option(help="phase screens per batched call")] = 64,
    repeats: Annotated[int, typer.Option(help="timed repeats; the best is kept")] = 5,
    threads: Annotated[Optional[int], typer.Option(help="torch threads (default: all cores)")] = None,
):
    """Batched torch propagator vs hcipy one at a time: PSF/s and largest difference."""
    from .bench import propagate

    try:
        cgs = tuple(c.strip() for c in coronagraphs.split(","))
        bad = [c for c in cgs if c not in propagate.CORONAGRAPHS]
        if bad:
            _fail(f"unknown coronagraph(s) {bad}; choose from {', '.join(propagate.CORONAGRAPHS)}")
        propagate.run(json_path, pupils=tuple(int(p) for p in pupils.split(",")),
                      wavelengths=tuple(int(w) for w in wavelengths.split(",")), coronagraphs=cgs, batch=batch,
                      repeats=repeats, torch_threads=threads)
    except ValueError as e:
        _fail(str(e))


@bench_app.command("estimators")
def bench_estimators(
    json_path: Annotated[Optional[str], typer.Option("--json", help="write the results to this JSON file")] = None,
    frames: Annotated[str, typer.Option(help="comma-separated frame sizes (px)")] = "64,128",
    algorithms: AlgorithmsOpt = None,
    modes: Annotated[int, typer.Option(help="corrected modes")] = 20,
    repeats: Annotated[int, typer.Option(help="timed estimates per case")] = 200,
    model: Annotated[str, typer.Option(help="td: the model directory (its own instrument and frame size); several "
                                         "comma-separated: their ensemble")] =
        "models/nirc2-vortex-20",
):
    """Per-frame estimate time (median, p99) of each algorithm, one BLAS thread."""
    from .bench import estimators

    algs = _choose(algorithms, estimators.default_algorithms())
    try:
        estimators.run(json_path, algorithms=algs, frames=tuple(int(f) for f in frames.split(",")), modes=modes,
                       repeats=repeats, model=model)
    except ValueError as e:
        _fail(str(e))


@bench_app.command("train")
def bench_train(
    json_path: Annotated[Optional[str], typer.Option("--json", help="write the results to this JSON file")] = None,
    model: Annotated[Optional[str], typer.Option(
        help="a model directory whose network to time (default: the shipped model's shape)")] = None,
    batch: Annotated[int, typer.Option(help="samples per step")] = 256,
    steps: Annotated[int, typer.Option(help="optimiser steps per timed run")] = 10,
    repeats: Annotated[int, typer.Option(help="timed runs; the best is kept")] = 3,
    threads: Annotated[Optional[int], typer.Option(help="torch threads (default: all cores)")] = None,
):
    """Training throughput of a TD network (samples/s): the default and channels-last conv layouts, and
    channels-last under bfloat16 autocast (lowfc train --precision bf16)."""
    from .bench import train as bench

    try:
        bench.run(json_path, model=model, batch=batch, steps=steps, repeats=repeats, torch_threads=threads)
    except (ValueError, FileNotFoundError) as e:
        _fail(str(e))


@bench_app.command("data")
def bench_data(
    directory: Annotated[str, typer.Argument(help="a dataset directory (lowfc data generate)")],
    json_path: Annotated[Optional[str], typer.Option("--json", help="write the results to this JSON file")] = None,
    shards: Annotated[int, typer.Option(help="how many of its first shards to load")] = 6,
    repeats: Annotated[int, typer.Option(help="timed runs of each way; the best is kept")] = 3,
):
    """Loading a dataset's training arrays: np.load and a concatenation, against dataset.read_shards (straight
    into the result, CRC checked); seconds, MB/s and peak memory. Then the frames' map to the network's
    inputs (train.PairData) against the two passes of before."""
    from .bench import data as bench

    try:
        bench.run(directory, json_path, shards=shards, repeats=repeats)
    except (ValueError, FileNotFoundError) as e:
        _fail(str(e))


@bench_app.command("loop")
def bench_loop(
    json_path: Annotated[Optional[str], typer.Option("--json", help="write the results to this JSON file")] = None,
    frames: Annotated[str, typer.Option(help="comma-separated frame sizes (px)")] = "64,128",
    algorithms: AlgorithmsOpt = None,
    seconds: Annotated[float, typer.Option(help="throughput run per case (s)")] = 60.0,
    latency_frames: Annotated[int, typer.Option(help="frames timed one at a time per case")] = 300,
    offer_hz: Annotated[float, typer.Option(help="frame rate offered in the throughput phase (0: as fast as possible)")] = 1000.0,
):
    """End-to-end frame -> command latency and throughput through real Zenoh, with the echo floor."""
    from .bench import loop

    algs = _choose(algorithms, loop.default_algorithms())
    if seconds <= 0 or latency_frames < 10 or offer_hz < 0:
        _fail("--seconds > 0, --latency-frames >= 10 and --offer-hz >= 0, please")
    try:
        loop.run(json_path, algorithms=algs, frames=tuple(int(f) for f in frames.split(",")), seconds=seconds,
                 latency_frames=latency_frames, offer_hz=offer_hz)
    except ValueError as e:  # e.g. the TD model is missing or does not fit
        _fail(str(e))


@bench_app.command("pipeline")
def bench_pipeline(
    json_path: Annotated[Optional[str], typer.Option("--json", help="write the results to this JSON file")] = None,
    algorithms: AlgorithmsOpt = None,
    frames: Annotated[str, typer.Option(help="comma-separated frame sizes (px)")] = "64",
    repeats: Annotated[int, typer.Option(help="frames timed per case")] = 600,
):
    """Pipeline.step per frame with the loop's plausibility limits and watchdogs on and off, in one run."""
    from .bench import pipeline

    algs = _choose(algorithms, pipeline.default_algorithms())
    if repeats < 100:
        _fail(f"--repeats must be at least 100, got {repeats}")
    try:
        sizes = tuple(int(f) for f in frames.split(","))
    except ValueError:
        _fail(f"--frames is comma-separated integers, got {frames!r}")
    pipeline.run(json_path, algorithms=algs, frames=sizes, repeats=repeats)


@bench_app.command("soak")
def bench_soak(
    json_path: Annotated[Optional[str], typer.Option("--json", help="write the results to this JSON file")] = None,
    seconds: Annotated[float, typer.Option(help="how long the camera sends")] = 600.0,
    rate: Annotated[float, typer.Option(help="messages per second the camera sends")] = 1000.0,
    malformed: Annotated[float, typer.Option(help="fraction of messages that are not frames")] = 0.01,
    implausible: Annotated[float, typer.Option(help="fraction of frames with a valid header over bad content")] = 0.01,
    preset: PresetOpt = "keck-nirc2-k",
    set_: Annotated[Optional[list[str]], typer.Option("--set", help="override an instrument field")] = None,
    seed: Annotated[int, typer.Option(help="seed of the aberration, the noise and the mix")] = 0,
):
    """A closed loop against a real `lowfc serve` under a hostile camera: deaths, accounting, memory."""
    from .bench import soak

    try:
        result = soak.run(json_path, seconds=seconds, rate_hz=rate, malformed=malformed, implausible=implausible,
                          preset=preset, overrides=tuple(set_ or ("detector.photons_per_frame=1e8",)), seed=seed)
    except (ValueError, RuntimeError) as e:
        _fail(str(e))
    if not result["passed"]:
        _fail("soak failed: " + ", ".join(k for k, ok in result["checks"].items() if not ok))


def _dataset_spec(preset, set_, recipe, pairs, shard_size, seed, policy=None, loop_steps=10, loop_gain="0.2,1.0"):
    from .files import resolve_instrument_config
    from .learning.dataset import DatasetSpec, LoopPolicy
    from .learning.workflow import load_recipe, pairs_to_shards

    if pairs < 1 or shard_size < 1:
        _fail("--pairs and --shard-size must be positive")
    cfg = resolve_instrument_config(preset, set_)
    loop = None
    if policy is not None:
        loop = LoopPolicy.of_model(policy, steps=loop_steps, gain_range=_gain_range(loop_gain))
    return DatasetSpec(cfg, load_recipe(recipe), seed, shard_size, pairs_to_shards(pairs, shard_size), loop)


def _gain_range(text: str) -> tuple[float, float]:
    try:
        gains = tuple(float(g) for g in text.split(","))
    except ValueError:
        gains = ()
    if len(gains) != 2:
        _fail(f"--loop-gain is LOW,HIGH, got {text!r}")
    return gains


PolicyOpt = Annotated[Optional[str], typer.Option(
    help="on-policy data: the pairs of closed loops that this model directory steers")]
LoopStepsOpt = Annotated[int, typer.Option(help="with --policy: pairs per loop (divides --shard-size)")]
LoopGainOpt = Annotated[str, typer.Option(help="with --policy: LOW,HIGH range of the loop gain")]


RecipeOpt = Annotated[str, typer.Option(help="'ideal', 'randomised', 'mixed' (randomised, a quarter ideal) or a JSON file of recipe "
                                             "fields, with a 'base' recipe name that they change")]


@data_app.command("generate")
def data_generate(
    directory: Annotated[str, typer.Argument(help="dataset directory (shards and dataset.json)")],
    preset: PresetOpt = "keck-nirc2-lp-vortex", set_: SetOpt = None, recipe: RecipeOpt = "randomised",
    pairs: Annotated[int, typer.Option(help="training pairs in all")] = 200_000,
    shard_size: Annotated[int, typer.Option(help="pairs per shard file")] = 5000,
    seed: Annotated[int, typer.Option(help="base seed; shard k is drawn with (seed, k)")] = 0,
    workers: Annotated[int, typer.Option(help="processes making shards")] = 2,
    shards: Annotated[Optional[str], typer.Option(help="only these shards, e.g. 0-9 (a job array's slice)")] = None,
    policy: PolicyOpt = None, loop_steps: LoopStepsOpt = 10, loop_gain: LoopGainOpt = "0.2,1.0",
):
    """Make Tokyo Drift training pairs (resumable: shards on disk are kept)."""
    from rich.console import Console
    from rich.progress import Progress

    from .learning.dataset import generate
    from .learning.workflow import make_dataset

    try:
        spec = _dataset_spec(preset, set_, recipe, pairs, shard_size, seed, policy, loop_steps, loop_gain)
        with Progress(transient=True) as bar:
            task = bar.add_task("shards", total=spec.num_shards)
            if shards:
                a, _, b = shards.partition("-")
                ks = list(range(int(a), int(b or a) + 1))
                res = generate(directory, spec, ks, progress=lambda k: bar.advance(task))
            else:
                res = make_dataset(directory, spec, workers, lambda d, n: bar.update(task, completed=d))
    except (ValueError, RuntimeError) as e:
        _fail(str(e))
    Console().print(f"{res['shards_made']} shard(s) made in {res['seconds']:.0f} s "
                    f"({res['pairs_per_s']:.0f} pairs/s) in {directory}")


@data_app.command("score")
def data_score(
    directory: Annotated[str, typer.Argument(help="dataset directory (random or on-policy pairs)")],
    model: Annotated[str, typer.Option(help="TD model directory (trained for the data's instrument)")],
    rms: Annotated[str, typer.Option(help="LOW,HIGH: only the pairs whose current error rms (rad) lies in it")] = "0.05,0.3",
    gain: Annotated[float, typer.Option(help="loop gain of the step_left column")] = 0.6,
    json_path: Annotated[Optional[str], typer.Option("--json", help="write the rows to this JSON file")] = None,
):
    """A model's estimates of a dataset's pairs against the truth, per regime: slope, correlation, signs, MAE,
    what a loop step leaves, and the share of the error that the higher orders explain linearly."""
    from rich.console import Console
    from rich.table import Table

    from .bench.common import write_json
    from .learning.scoring import score_model_on_data

    try:
        lo, hi = (float(v) for v in rms.split(","))
    except ValueError:
        _fail(f"--rms takes LOW,HIGH in rad, got {rms!r}")
    try:
        doc = score_model_on_data(model, directory, (lo, hi), gain)
    except (ValueError, FileNotFoundError) as e:
        _fail(str(e))
    console = Console()
    table = Table(title=f"lowfc data score: {doc['model_name']} on {directory} ({doc['pairs']} pairs; current error "
                        f"{lo:g}-{hi:g} rad rms; step at gain {gain:g})")
    cols = ("pairs", "slope", "correlation", "sign_accuracy", "mae_rad", "step_left", "higher_order_share")
    table.add_column("regime")
    for head in ("pairs", "slope", "corr", "signs", "MAE rad", "step left", "HO share"):
        table.add_column(head, justify="right")
    for r in doc["rows"]:
        cells = [str(r["pairs"])] + [("-" if r.get(c) is None else f"{r[c]:.3f}") for c in cols[1:]]
        table.add_row(r["regime"], *cells)
    console.print(table)
    write_json(doc, json_path, console)


@app.command()
def train(
    out: Annotated[str, typer.Option(help="model directory to write (models/NAME)")],
    data: Annotated[str, typer.Option(
        help="dataset directory (made first when --pairs is given); several made before, comma-separated, are "
             "trained on together (one instrument and shard size: the loops of several rounds; the last one's "
             "last shards validate, the first one keeps the checkpoint)")],
    preset: PresetOpt = "keck-nirc2-lp-vortex", set_: SetOpt = None, recipe: RecipeOpt = "randomised",
    pairs: Annotated[Optional[int], typer.Option(help="make this many pairs first (missing shards only)")] = None,
    shard_size: Annotated[int, typer.Option(help="pairs per shard file")] = 5000,
    seed: Annotated[int, typer.Option(help="data and training seed")] = 0,
    workers: Annotated[int, typer.Option(help="processes making shards")] = 2,
    epochs: Annotated[int, typer.Option()] = 12,
    batch_size: Annotated[int, typer.Option()] = 256,
    learning_rate: Annotated[float, typer.Option()] = 2e-3,
    patience: Annotated[int, typer.Option(help="early stop after this many epochs without improvement")] = 4,
    relative_floor: Annotated[Optional[float], typer.Option(
        help="weigh each sample's magnitude error by 1 / (its rms + this, rad): precision relative to the error")] = None,
    max_minutes: Annotated[Optional[float], typer.Option(help="stop after this much training time")] = None,
    threads: Annotated[Optional[int], typer.Option(
        help="torch threads while training (default: this machine's cores, shared among torchrun's ranks; "
             "OMP_NUM_THREADS=1 for the data workers does not limit it)")] = None,
    precision: Annotated[str, typer.Option(
        help="fp32, or bf16: the forward pass under bfloat16 autocast (for CPUs with AMX or AVX512-BF16; "
             "weights, optimiser and the exported graphs stay float32)")] = "fp32",
    augment: Annotated[bool, typer.Option(
        help="map each training pair by a random symmetry of the instrument (frame flips, mode signs)")] = False,
    resolve_flip: Annotated[bool, typer.Option(
        help="for a coronagraph whose frame hides a common sign flip (a vector vortex's even modes): score those "
             "signs up to the flip, train on pairs both ways in time, set the flip from the reversed pair")] = False,
    soft_floor: Annotated[float, typer.Option(
        help="contrast added to the frames before the log: squeezes the dark pixels' detector noise")] = 0.0,
    difference_scale: Annotated[float, typer.Option(
        help="> 0: the frame difference as a third input, asinh(difference / this contrast)")] = 0.0,
    channels: Annotated[str, typer.Option(help="conv channels, comma-separated")] = "16,32,64,128",
    dense: Annotated[str, typer.Option(help="dense layers, comma-separated")] = "512,512",
    resume: Annotated[bool, typer.Option(help="carry on from the checkpoint in DATA/checkpoints/NAME")] = False,
    rank_data: Annotated[str, typer.Option(
        help="under torchrun: 'shards' splits the training shards across the ranks, 'all' gives each rank all")] = "shards",
    search: Annotated[Optional[int], typer.Option(help="run an Optuna TPE + Hyperband search of this many trials")] = None,
    study: Annotated[str, typer.Option(help="SQLite file of the search (resumes)")] = "out/td-search.sqlite",
    init: Annotated[Optional[str], typer.Option(
        help="fine-tune this model directory (its network and weights; repeat its normalisation options)")] = None,
    policy: PolicyOpt = None, loop_steps: LoopStepsOpt = 10, loop_gain: LoopGainOpt = "0.2,1.0",
    loop_rounds: Annotated[int, typer.Option(
        help="then this many rounds of on-policy data (closed loops the last model steers) and fine-tuning")] = 0,
    loop_pairs: Annotated[int, typer.Option(help="pairs of each round")] = 50_000,
    loop_epochs: Annotated[int, typer.Option(help="fine-tuning epochs of each round")] = 3,
    loop_learning_rate: Annotated[float, typer.Option(help="peak learning rate of the rounds")] = 5e-4,
    loop_average: Annotated[int, typer.Option(
        help="the model is the mean of the weights of the last this many rounds (1: the last round's model)")] = 1,
    loop_recipe: Annotated[Optional[str], typer.Option(
        help="the rounds' loops run on this recipe's instruments (a name or a JSON file, as --recipe; "
             "default: the first training data's recipe)")] = None,
):
    """Train a Tokyo Drift model into a model directory (card and safetensors weights; its ONNX graph cached)."""
    from rich.console import Console

    from .learning.train import TrainSettings
    from .learning.workflow import LoopRounds, load_recipe, train_model, train_with_loop_rounds

    console = Console()
    try:
        spec = (_dataset_spec(preset, set_, recipe, pairs, shard_size, seed, policy, loop_steps, loop_gain)
                if pairs else None)
    except ValueError as e:
        _fail(str(e))
    try:
        settings = TrainSettings(epochs=epochs, batch_size=batch_size, learning_rate=learning_rate, patience=patience,
                                 max_minutes=max_minutes, seed=seed, relative_floor_rad=relative_floor,
                                 augment=augment, soft_floor=soft_floor,
                                 difference_scale=difference_scale, resolve_flip=resolve_flip, threads=threads,
                                 precision=precision)
    except ValueError as e:
        _fail(str(e))
    net = {"channels": tuple(int(c) for c in channels.split(",")), "dense": tuple(int(c) for c in dense.split(","))}
    if search and (init or loop_rounds):
        _fail("--search trains new networks: it takes no --init or --loop-rounds")
    if loop_rounds and policy:
        _fail("--loop-rounds makes its own policies (the last model of each round): give no --policy")
    if loop_recipe is not None and not loop_rounds:
        _fail("--loop-recipe is the recipe of the --loop-rounds: give --loop-rounds too")
    data_dirs = [d for d in data.split(",") if d]
    if not data_dirs:
        _fail("--data names no dataset directory")
    if len(data_dirs) > 1 and (pairs or search or loop_rounds):
        _fail("several --data directories are trained on as they are: no --pairs, --search or --loop-rounds")
    data = data_dirs[0] if len(data_dirs) == 1 else data
    try:
        loop = LoopRounds(loop_rounds, loop_pairs, loop_epochs, loop_learning_rate, loop_steps, _gain_range(loop_gain),
                          loop_average, None if loop_recipe is None else load_recipe(loop_recipe))
    except ValueError as e:
        _fail(str(e))
    try:
        if search:
            from .learning.search import run_search

            best = run_search(data, spec, settings, search, study, workers=workers, console=console)
            console.print(f"best trial {best['number']}: validation loss {best['value']:.4f}, {best['params']}")
            return
        if loop.rounds:
            card = train_with_loop_rounds(data, out, spec, settings, loop, net, workers, resume, console,
                                          init_model=init)
        else:
            card = train_model(data_dirs if len(data_dirs) > 1 else data, out, spec, settings, net, workers,
                               resume, console, rank_data=rank_data, init_model=init)
    except (ValueError, RuntimeError, FileNotFoundError) as e:
        _fail(str(e))
    if card is None:  # a rank other than 0 of a distributed run: rank 0 wrote the model
        return
    t = card.training
    console.print(f"wrote {out}: {card.parameters} parameters, best epoch {t['best_epoch']} "
                  f"({t['stopped']}), {t['total_minutes_data_and_training']:.1f} min with the data")


@presets_app.command("list")
def presets_list():
    """List the instrument presets."""
    from .optics.presets import PRESETS

    for name, cfg in sorted(PRESETS.items()):
        typer.echo(f"{name:24s} {cfg.description}")


@presets_app.command("show")
def presets_show(name: Annotated[str, typer.Argument(help="preset name or instrument file")], set_: SetOpt = None,
                 fmt: Annotated[str, typer.Option("--format", help="yaml or json")] = "yaml"):
    """Print a preset (with overrides) as YAML or JSON: a starting point for an instrument file."""
    from .files import resolve_instrument_config

    try:
        cfg = resolve_instrument_config(name, set_)
    except ValueError as e:
        _fail(str(e))
    data = cfg.model_dump(mode="json")
    if fmt == "json":
        typer.echo(json.dumps(data, indent=2))
    elif fmt == "yaml":
        import yaml

        sys.stdout.write(yaml.safe_dump(data, sort_keys=False))
    else:
        _fail(f"--format must be yaml or json, got {fmt!r}")


def _ctl(url: str, token: str | None, call):
    from .clients.control import ControlClient, ControlError

    try:
        with ControlClient(url, token) as c:
            doc = call(c)
            doc = [d.model_dump(mode="json") for d in doc] if isinstance(doc, list) else doc.model_dump(mode="json")
            typer.echo(json.dumps(doc, indent=2))
    except ControlError as e:
        _fail(str(e))


@ctl_app.command("status")
def ctl_status(url: UrlOpt = "http://127.0.0.1:8000", token: TokenOpt = None):
    """Print the service status."""
    _ctl(url, token, lambda c: c.status())


@ctl_app.command("loop")
def ctl_loop(state: Annotated[str, typer.Argument(help="closed, open, paused or reset")],
             url: UrlOpt = "http://127.0.0.1:8000", token: TokenOpt = None):
    """Close, open or pause the loop, or reset the offset."""
    _ctl(url, token, lambda c: c.reset() if state == "reset" else c.set_loop(state))


@ctl_app.command("estimator")
def ctl_estimator(algorithm: Annotated[str, typer.Argument(help="ff, 2f2f, td, model or hybrid")],
                  model: Annotated[Optional[str], typer.Option(help="model name for td")] = None,
                  url: UrlOpt = "http://127.0.0.1:8000", token: TokenOpt = None):
    """Switch the algorithm (from the next frame)."""
    _ctl(url, token, lambda c: c.set_estimator(algorithm, model))


@ctl_app.command("gains")
def ctl_gains(gain: Annotated[float, typer.Argument()], leak: Annotated[float, typer.Option()] = 1.0,
              url: UrlOpt = "http://127.0.0.1:8000", token: TokenOpt = None):
    """Set the integrator gain and leak."""
    _ctl(url, token, lambda c: c.set_gains(gain, leak))


@ctl_app.command("models")
def ctl_models(load: Annotated[Optional[str], typer.Option(help="load this model")] = None,
               url: UrlOpt = "http://127.0.0.1:8000", token: TokenOpt = None):
    """List the trained models, or load one."""
    _ctl(url, token, lambda c: c.load_model(load) if load else c.models())


def main() -> None:  # pragma: no cover - console entry point
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
