"""Running the loop: ``demo`` and ``render`` in this process, ``serve`` the daemon and its control plane
(the Zenoh peers beside it are peers.py's)."""

from __future__ import annotations

import math
from typing import Annotated, Optional

import typer

from .common import PresetOpt, SetOpt, _fail

RmsOpt = Annotated[float, typer.Option(help="injected aberration, rad rms over the corrected modes")]
SeedOpt = Annotated[int, typer.Option(help="seed of the aberration and the detector noise")]


def demo(preset: PresetOpt = "keck-nirc2-k", set_: SetOpt = None, rms: RmsOpt = 0.5,
         seconds: Annotated[float, typer.Option(help="how long to run the closed loop")] = 12.0,
         rate: Annotated[float, typer.Option(help="simulated camera frames per second")] = 20.0,
         seed: SeedOpt = 1):
    """Daemon, control plane and simulator embedded: close the loop and watch it converge."""
    import threading

    from ..demo import run_demo

    if not (rms >= 0 and seconds > 0 and rate > 0) or not all(map(math.isfinite, (rms, seconds, rate))):
        _fail(f"--rms must be a finite number >= 0, --seconds and --rate finite and positive; got {rms}, {seconds}, "
              f"{rate}")
    stop = threading.Event()
    try:
        run_demo(preset, set_, rms_rad=rms, seconds=seconds, rate_hz=rate, seed=seed, stop=stop)
    except KeyboardInterrupt:
        stop.set()
        typer.echo("stopped")
    except ValueError as e:
        _fail(str(e))


def render(preset: PresetOpt = "keck-nirc2-k", set_: SetOpt = None, rms: RmsOpt = 0.3, seed: SeedOpt = 1,
           out: Annotated[str, typer.Option(help="PNG to write")] = "lowfc-render.png"):
    """Render an instrument with an injected aberration to a PNG; print Strehl and raw contrast."""
    from ..render import run_render

    if not (rms >= 0 and math.isfinite(rms)):
        _fail(f"--rms must be a finite number >= 0, got {rms}")
    try:
        run_render(preset, set_, rms_rad=rms, seed=seed, out=out)
    except ValueError as e:
        _fail(str(e))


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

    from ..api import create_app
    from ..api.guard import H11_MAX_HEADER_BYTES, guarded_h11_protocol

    settings = _serve_settings(dict(preset=preset, overrides=set_, instrument=instrument, api_host=host,
                                    api_port=port, model=model, models_dir=models_dir,
                                    td_precision=td_precision, td_views=td_views))
    service = _started_service(settings)
    if not service.models():
        typer.secho(f"warning: the models directory {settings.models_dir} holds no model (LOWFC_MODELS_DIR, "
                    "--models-dir)", fg=typer.colors.YELLOW, err=True)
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


def _serve_settings(options: dict):
    """The LOWFC_* settings with the options given; a refused one, or an open API without a token, ends here."""
    from pydantic import ValidationError

    from ..api.guard import is_loopback_host
    from ..config import Settings

    try:
        settings = Settings(**{k: v for k, v in options.items() if v})
        settings.loop_limits()  # the limits' own checks (e.g. LOWFC_FLUX_RATIO above 1)
    except ValidationError as e:
        _fail("; ".join(f"LOWFC_{'_'.join(map(str, err['loc'])).upper()}: {err['msg']} (got {err.get('input')!r})"
                        for err in e.errors()))
    except (ValueError, LookupError) as e:
        _fail(str(e))
    if not settings.api_token and not is_loopback_host(settings.api_host):
        _fail(f"LOWFC_API_HOST={settings.api_host} is reachable from other machines: set LOWFC_API_TOKEN (the bearer "
              "token of mutating requests), or bind to 127.0.0.1")
    return settings


def _started_service(settings):
    """The correction service, built and started here, so that a bad instrument, model or Zenoh login ends on
    one line."""
    import zenoh

    from ..runtime import CorrectionService

    try:
        service = CorrectionService(settings)
        service.start()
    except (ValueError, LookupError, OSError) as e:
        _fail(str(e))
    except zenoh.ZError as e:
        _fail(f"Zenoh ({', '.join(settings.zenoh_connect + settings.zenoh_listen) or settings.zenoh_config}): {e}")
    return service
