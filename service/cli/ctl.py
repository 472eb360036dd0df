"""``lowfc ctl``: steer a running service through its REST control plane (lowfc.clients.control).

Each command prints a few lines for a person; ``--json`` prints the service's whole document.
The control plane's address: ``--url``, else ``LOWFC_URL``, else ``LOWFC_API_HOST`` and
``LOWFC_API_PORT`` (the settings ``lowfc serve`` listens on), else ``http://127.0.0.1:8000``.
"""

from __future__ import annotations

import json
import os
from typing import Annotated, Literal, Optional

import typer

from .common import _fail

ctl_app = typer.Typer(help="Steer a running service through its REST control plane.", no_args_is_help=True)

UrlOpt = Annotated[Optional[str], typer.Option(
    envvar="LOWFC_URL", show_default=False,
    help="control plane URL [default: http://LOWFC_API_HOST:LOWFC_API_PORT, i.e. http://127.0.0.1:8000]")]
TokenOpt = Annotated[Optional[str], typer.Option(envvar="LOWFC_API_TOKEN", help="bearer token")]
JsonFlag = Annotated[bool, typer.Option("--json", help="print the service's whole JSON document")]


def control_url(url: str | None = None) -> str:
    """The control plane's URL: the given one, else where ``lowfc serve`` listens by its settings."""
    if url:
        return url
    host = os.environ.get("LOWFC_API_HOST") or "127.0.0.1"
    port = os.environ.get("LOWFC_API_PORT") or "8000"
    if not port.isdigit():
        _fail(f"LOWFC_API_PORT must be a port number, got {port!r}")
    return f"http://{'127.0.0.1' if host in ('0.0.0.0', '::') else host}:{port}"


def _rad(x) -> str:
    return "-" if x is None else f"{x:.3f} rad"


def status_lines(st) -> list[str]:
    """A Status in a few lines of at most 80 columns."""
    lines = [f"loop {st.state} · {st.algorithm}" + (f" ({st.model})" if st.model else "")
             + f" · gain {st.gain:g} (first step {st.first_step_gain:g}) · leak {st.leak:g}",
             f"instrument {st.instrument} ({st.preset}) · {st.modes.count} modes from Noll {st.modes.first_noll}"]
    cam = st.camera
    age = "" if cam.frame_age_s is None else f", last frame {cam.frame_age_s:.1f} s ago"
    lines.append(f"camera {cam.state}{age} · frames {st.frames_in} in, {st.frames_accepted} accepted, "
                 f"{st.dropped} dropped · commands {st.commands_out}")
    if st.rejected:
        lines.append("refused: " + ", ".join(f"{k} {v}" for k, v in sorted(st.rejected.items(), key=lambda kv: -kv[1])))
    est = st.last_estimate
    if est is not None:
        lines.append(f"last estimate: residual {_rad(est.residual_rms_rad)} rms, quality {est.quality:.2f}"
                     + ("" if est.sign_resolved else ", even signs unresolved"))
    if st.latency.p50_ms is not None:
        lines.append(f"latency p50 {st.latency.p50_ms:.2f} ms, p99 {st.latency.p99_ms:.2f} ms")
    if st.building is not None:
        lines.append(f"{st.building.state} {st.building.algorithm} ({st.building.elapsed_s:.0f} s): "
                     f"{st.building.message}")
    if st.last_opened is not None:
        lines.append(f"last opened ({st.last_opened.reason}): {st.last_opened.message}")
    if not st.loop.ok:
        lines.append(f"LOOP THREAD {st.loop.status}: {st.loop.last_fault or 'no beat'}")
    return lines


def _metric(m) -> list[str]:
    """A model's headline figures: the trials that converged in each campaign of its card."""
    out = []
    for campaign, rows in (m.metrics or {}).items():
        n = sum(int(r.get("trials", 0)) for r in rows)
        ok = sum(round(r.get("converged_fraction", 0) * r.get("trials", 0)) for r in rows)
        if n:
            out.append(f"  {campaign}: {ok}/{n} trials converged")
    return out


def model_lines(listed) -> list[str]:
    if not listed.models:
        return [f"no models in the service's models directory {listed.models_dir or ''} (LOWFC_MODELS_DIR)"]
    out = []
    for m in listed.models:
        if m.error:
            out.append(f"{m.name}: unusable ({m.error})")
            continue
        modes = (m.modes or {}).get("num_modes")
        out.append("  ".join(x for x in (m.name, m.preset or "", f"{modes} modes" if modes else "") if x))
        out += _metric(m)
    return out


def _ctl(url: str | None, token: str | None, as_json: bool, call, lines=status_lines):
    """Print what ``call`` gets from the control plane: a few lines, or (``--json``) the document."""
    from ..clients.control import ControlClient, ControlError

    try:
        with ControlClient(control_url(url), token) as c:
            doc = call(c)
    except ControlError as e:
        _fail(str(e))
    if as_json:
        dumped = [d.model_dump(mode="json") for d in doc] if isinstance(doc, list) else doc.model_dump(mode="json")
        typer.echo(json.dumps(dumped, indent=2))
    else:
        typer.echo("\n".join(lines(doc)))


@ctl_app.command("status")
def ctl_status(url: UrlOpt = None, token: TokenOpt = None, as_json: JsonFlag = False):
    """Print the service status."""
    _ctl(url, token, as_json, lambda c: c.status())


@ctl_app.command("loop")
def ctl_loop(state: Annotated[Literal["closed", "open", "paused", "reset"],
                              typer.Argument(help="closed, open, paused or reset")],
             url: UrlOpt = None, token: TokenOpt = None, as_json: JsonFlag = False):
    """Close, open or pause the loop, or reset the offset."""
    _ctl(url, token, as_json, lambda c: c.reset() if state == "reset" else c.set_loop(state))


@ctl_app.command("estimator")
def ctl_estimator(algorithm: Annotated[str, typer.Argument(help="ff, 2f2f, td, model or hybrid")],
                  model: Annotated[Optional[str], typer.Option(help="model name for td")] = None,
                  url: UrlOpt = None, token: TokenOpt = None, as_json: JsonFlag = False):
    """Switch the algorithm (from the next frame)."""
    _ctl(url, token, as_json, lambda c: c.set_estimator(algorithm, model))


# ignore_unknown_options: "ctl gains -0.2" is a (refused) gain, not an unknown option "-0"
@ctl_app.command("gains", context_settings={"ignore_unknown_options": True})
def ctl_gains(gain: Annotated[Optional[float], typer.Argument(help="integrator gain (0, 1]")] = None,
              leak: Annotated[Optional[float], typer.Option(help="integrator leak (0, 1], 1: none")] = None,
              first_step_gain: Annotated[Optional[float], typer.Option(
                  help="gain while the even signs are unresolved (0, 1]")] = None,
              url: UrlOpt = None, token: TokenOpt = None, as_json: JsonFlag = False):
    """Set the integrator gain, leak or first-step gain; one not given keeps its value."""
    if gain is None and leak is None and first_step_gain is None:
        _fail("give a gain, --leak or --first-step-gain")
    _ctl(url, token, as_json, lambda c: c.set_gains(gain, leak, first_step_gain))


@ctl_app.command("models")
def ctl_models(load: Annotated[Optional[str], typer.Option(help="load this model")] = None,
               url: UrlOpt = None, token: TokenOpt = None, as_json: JsonFlag = False):
    """List the trained models, or load one."""
    if load:
        _ctl(url, token, as_json, lambda c: c.load_model(load))
    else:
        _ctl(url, token, as_json, lambda c: c.model_list(), model_lines)
