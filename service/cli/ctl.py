"""``lowfc ctl``: steer a running service through its REST control plane (lowfc.clients.control)."""

from __future__ import annotations

import json
from typing import Annotated, Literal, Optional

import typer

from .common import _fail

ctl_app = typer.Typer(help="Steer a running service through its REST control plane.", no_args_is_help=True)

UrlOpt = Annotated[str, typer.Option(envvar="LOWFC_URL", help="control plane URL")]
TokenOpt = Annotated[Optional[str], typer.Option(envvar="LOWFC_API_TOKEN", help="bearer token")]


def _ctl(url: str, token: str | None, call):
    """Print, as JSON, the document that ``call`` gets from the control plane."""
    from ..clients.control import ControlClient, ControlError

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
def ctl_loop(state: Annotated[Literal["closed", "open", "paused", "reset"],
                              typer.Argument(help="closed, open, paused or reset")],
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
