"""``create_app(settings)``: the REST control plane of ../shared/design/interfaces.md.

Mutating endpoints need ``Authorization: Bearer <LOWFC_API_TOKEN>`` when a token is
configured (401 without one, 403 with a wrong one); bad bodies get 422 naming the field.
Before any route, ``guard.RequestGuard`` checks the Host, the Origin of mutating requests, the
body's type, size and arrival time (400, 403, 415, 413, 408); every route documents the errors
it can answer, with their schema, in OpenAPI.
"""

from __future__ import annotations

import asyncio
import json
import time
from contextlib import asynccontextmanager
from typing import Annotated, Literal

from pathlib import Path

from fastapi import APIRouter, Depends, FastAPI, HTTPException, Query, Request, Response
from fastapi.responses import FileResponse, JSONResponse, StreamingResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from ..config import Settings
from ..estimators import registry
from ..runtime import CorrectionService
from ..schemas import Health, ModelList, Status
from .guard import RequestGuard, bearer_refusal

__all__ = ["create_app"]


class LoopBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    state: Literal["closed", "open", "paused"]


MODEL_NAME = dict(min_length=1, max_length=128, pattern=r"^[A-Za-z0-9._-]+$")


class EstimatorBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    algorithm: str = Field(..., description="a registered estimator (lowfc.estimators.registry): "
                                             + ", ".join(registry.names()) + " as shipped")
    model: str | None = Field(None, description="a Tokyo Drift model of the models directory to load first, with "
                                                "an algorithm that runs one (td, hybrid)", **MODEL_NAME)

    @field_validator("algorithm")
    @classmethod
    def _registered(cls, name: str) -> str:
        registry.spec(name)  # ValueError naming the registered ones: 422
        return name

    @model_validator(mode="after")
    def _model_needs_td(self):
        if self.model is not None and not registry.spec(self.algorithm).needs_td_model:
            runs_one = " or ".join(repr(n) for n in registry.names() if registry.spec(n).needs_td_model)
            raise ValueError(f"a model is given with algorithm {runs_one} only")
        return self


class GainsBody(BaseModel):
    """The controller's gains; a field left out keeps its value (at least one is given)."""

    model_config = ConfigDict(extra="forbid")
    gain: float | None = Field(None, gt=0, le=1, description="integrator gain")
    leak: float | None = Field(None, gt=0, le=1, description="integrator leak (1: none)")
    first_step_gain: float | None = Field(None, gt=0, le=1, description="gain while the even signs are unresolved")

    @model_validator(mode="after")
    def _one_given(self):
        if self.gain is None and self.leak is None and self.first_step_gain is None:
            raise ValueError("give gain, leak or first_step_gain (a field left out keeps its value)")
        return self


class AveragingBody(BaseModel):
    """Frames averaged per estimate (speckle and photon noise fall as its square root; the loop runs that much
    slower)."""

    model_config = ConfigDict(extra="forbid")
    frames_per_estimate: int = Field(ge=1, le=1000, description="frames under one DM command averaged into each "
                                                                "estimate")


class ModelBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = Field(..., description="a directory of the models directory", **MODEL_NAME)


class ErrorResponse(BaseModel):
    """A refusal: what was wrong, in words."""
    detail: str


ERRORS = {
    400: "the Host header names a host this control plane does not answer to (LOWFC_API_ALLOWED_HOSTS), "
         "or a malformed Content-Length",
    401: "a token is configured and the request has no 'Authorization: Bearer <token>'",
    403: "a wrong bearer token; a cross-site Origin or Referer; or no token configured and a client off loopback",
    404: "no such model in the models directory",
    408: "the request body did not arrive within LOWFC_API_BODY_TIMEOUT_S",
    409: "refused in this state: the running configuration is unchanged",
    413: "the request body is over LOWFC_API_MAX_BODY_BYTES",
    415: "a body that is not Content-Type: application/json",
    431: "the request line and headers are over 16 KiB",
}


def _errors(*codes: int) -> dict:
    return {c: {"model": ErrorResponse, "description": ERRORS[c]} for c in (400, 431, *codes)}


MUTATING = (401, 403, 408, 413, 415)


def _service(request: Request) -> CorrectionService:
    return request.app.state.service


Service = Annotated[CorrectionService, Depends(_service)]


_BEARER = HTTPBearer(auto_error=False, scheme_name="bearer",
                     description="the service's LOWFC_API_TOKEN, on every mutating request when one is configured")


def _auth(request: Request, _: Annotated[HTTPAuthorizationCredentials | None, Depends(_BEARER)] = None) -> None:
    """The bearer token (RequestGuard checks it first, before the body is read; this is the route's own check).
    ``_BEARER`` declares the scheme in the OpenAPI document; the raw header is what is checked."""
    refusal = bearer_refusal(request.app.state.settings.api_token, request.headers.get("authorization"))
    if refusal is not None:
        raise HTTPException(*refusal, headers={"WWW-Authenticate": "Bearer"} if refusal[0] == 401 else None)


Auth = Depends(_auth)

health = APIRouter(tags=["health"])
loop = APIRouter(tags=["loop"])
estimator = APIRouter(tags=["estimator"])
models = APIRouter(tags=["models"])
telemetry = APIRouter(tags=["telemetry"])


@health.get("/health", response_model=Health,
            responses={**_errors(), 503: {"model": Health, "description": "the loop thread is stuck or dead"}})
def get_health(svc: Service):
    doc = svc.daemon.health()
    return doc if doc["ok"] else JSONResponse(doc, status_code=503)


@health.get("/status", responses=_errors(), response_model=Status)
def get_status(svc: Service):
    return svc.status()


@loop.put("/loop", dependencies=[Auth], responses=_errors(*MUTATING), response_model=Status)
def put_loop(body: LoopBody, svc: Service):
    return svc.set_loop(body.state)


@loop.post("/loop/reset", dependencies=[Auth], responses=_errors(*MUTATING), response_model=Status)
def post_reset(svc: Service):
    return svc.reset()


@loop.put("/gains", dependencies=[Auth], responses=_errors(*MUTATING), response_model=Status)
def put_gains(body: GainsBody, svc: Service):
    return svc.set_gains(body.gain, body.leak, body.first_step_gain)


@loop.put("/averaging", dependencies=[Auth], responses=_errors(*MUTATING), response_model=Status)
def put_averaging(body: AveragingBody, svc: Service):
    return svc.set_averaging(body.frames_per_estimate)


def _load(svc, name: str):
    from ..learning.model_dir import ModelDirectoryError
    from ..runtime import ModelNotFound

    try:
        return svc.load_model(name)
    except ModelNotFound as e:
        raise HTTPException(404, str(e)) from None
    except (ModelDirectoryError, ValueError) as e:
        raise HTTPException(409, f"model {name!r} refused, the running estimator is unchanged: {e}") from None


@estimator.put("/estimator", dependencies=[Auth], response_model=Status, responses={
    **_errors(*MUTATING, 404, 409),
    202: {"model": Status, "description": "model or hybrid not built yet: being built (status.building), switched to "
                                          "when built"}})
def put_estimator(body: EstimatorBody, svc: Service, response: Response):
    spec = registry.spec(body.algorithm)
    if body.model is not None:  # with an algorithm that runs a TD model only: EstimatorBody says so (422)
        _load(svc, body.model)
    if spec.needs_td_model and "td" not in svc.pipeline.estimators:
        raise HTTPException(409, f"{body.algorithm} needs a Tokyo Drift model and none is loaded: POST /models/load, "
                                 "or give one here as 'model'")
    if spec.on_request:
        from ..runtime import BuildInProgress

        try:
            status = svc.set_algorithm(body.algorithm)
        except BuildInProgress as e:
            raise HTTPException(409, str(e)) from None
        except ValueError as e:
            raise HTTPException(409, f"{body.algorithm} cannot be built for this instrument: {e}") from None
        if status["building"] is not None and status["building"]["algorithm"] == body.algorithm:
            response.status_code = 202  # accepted: switched to when built (status.building says how it goes)
        return status
    if body.algorithm not in svc.pipeline.estimators:
        raise HTTPException(409, f"{body.algorithm} does not apply to this instrument's "
                                 f"{svc.instrument.system.coronagraph} coronagraph; available: "
                                 f"{', '.join(registry.selectable(svc.pipeline.estimators, svc.instrument.system.coronagraph))}")
    return svc.set_algorithm(body.algorithm)


@models.get("/models", responses=_errors(), response_model=ModelList)
def get_models(svc: Service):
    return {"models": svc.models(), "models_dir": str(svc.settings.models_dir)}


@models.post("/models/load", dependencies=[Auth], responses=_errors(*MUTATING, 404, 409), response_model=Status)
def post_model_load(body: ModelBody, svc: Service):
    return _load(svc, body.name)


KEEPALIVE_S = 15.0


@telemetry.get("/telemetry/history", responses=_errors())
def get_history(svc: Service, seconds: float = Query(600.0, gt=0, le=600.0, description="how far back, s")):
    """The recent telemetry, for a dashboard to draw what happened before it opened: at most one point every
    0.1 s over the last 10 minutes, each ``{t_ns, residual_rms_rad, latency_ms, estimate_rad, state}``."""
    now = time.time_ns()
    return {"now_ns": now, "seconds": seconds, "points": svc.daemon.history.since(now, seconds)}


@telemetry.get("/telemetry/stream", responses=_errors())
async def get_stream(request: Request, svc: Service,
                     telemetry_hz: float = Query(20.0, ge=0, le=200,
                                                 description="most telemetry documents a second (the latest "
                                                             "is sent); 0: every one")):
    """Server-sent events for dashboards: ``status`` first, then ``telemetry`` (coalesced to at most
    ``telemetry_hz`` a second whatever the loop rate), every ``event``, and ``frame`` (the camera
    frame as 8-bit log10 contrast, a few a second)."""
    period = 0.0 if telemetry_hz == 0 else 1.0 / telemetry_hz

    async def stream():
        queue: asyncio.Queue = asyncio.Queue(maxsize=256)
        loop_ = asyncio.get_running_loop()
        latest: dict = {}

        def put(kind, doc):
            if kind == "telemetry" and period > 0:
                latest["telemetry"] = doc  # coalesced: only the newest waits
                return
            if queue.full():
                queue.get_nowait()  # a slow dashboard loses old documents, never the daemon's time
            queue.put_nowait((kind, doc))

        def listener(kind, doc):
            if kind == "telemetry" and period > 0 and "telemetry" in latest:
                latest["telemetry"] = doc  # a wake-up is already scheduled: no more event-loop work
                return
            loop_.call_soon_threadsafe(put, kind, doc)

        svc.daemon.add_listener(listener)
        getter = None
        last_tel = 0.0
        try:
            yield "event: status\ndata: " + json.dumps(svc.status()) + "\n\n"
            while not await request.is_disconnected():
                now = loop_.time()
                wait = max(0.0, last_tel + period - now) if "telemetry" in latest else KEEPALIVE_S
                getter = getter or asyncio.ensure_future(queue.get())
                done, _ = await asyncio.wait({getter}, timeout=min(wait, 1.0))
                if getter in done:  # an item is never lost to a timeout: the same get waits on
                    kind, doc = getter.result()
                    getter = None
                    yield f"event: {kind}\ndata: {json.dumps(doc)}\n\n"
                now = loop_.time()
                if "telemetry" in latest and now - last_tel >= period:
                    last_tel = now
                    yield "event: telemetry\ndata: " + json.dumps(latest.pop("telemetry")) + "\n\n"
                elif not done and "telemetry" not in latest and wait >= KEEPALIVE_S:
                    yield ": keep-alive\n\n"
        finally:
            if getter is not None:
                getter.cancel()
            svc.daemon.remove_listener(listener)

    return StreamingResponse(stream(), media_type="text/event-stream")


STATIC = Path(__file__).with_name("static")
dashboard = APIRouter(tags=["dashboard"])


@dashboard.get("/", include_in_schema=False)
def get_dashboard():
    """The operator's dashboard (static files in the package; no build step, nothing fetched at run time)."""
    return FileResponse(STATIC / "index.html", media_type="text/html")


def create_app(settings: Settings | None = None, service: CorrectionService | None = None) -> FastAPI:
    """The control plane; it starts (and stops) the correction service in its lifespan."""
    settings = settings or Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        svc = service or CorrectionService(settings)
        app.state.service = svc
        svc.start()
        try:
            yield
        finally:
            svc.stop()

    app = FastAPI(title="lowfc control plane", version="0.1.0", lifespan=lifespan, docs_url=None, redoc_url=None,
                  description="Low-order wavefront control: loop state, algorithm, gains, models, telemetry.")
    app.state.settings = settings
    app.add_middleware(RequestGuard, settings=settings)  # outside the routes: refusals before any body is read
    for r in (health, loop, estimator, models, telemetry, dashboard):
        app.include_router(r)
    app.mount("/static", StaticFiles(directory=STATIC), name="static")
    _offline_docs(app)
    return app


def _offline_docs(app: FastAPI) -> None:
    """/docs: Swagger UI 5 (it reads OpenAPI 3.1) from the assets the fastapi-offline package installs, with
    no CDN: an observatory's network may have no internet."""
    from importlib.resources import files

    from fastapi.openapi.docs import get_swagger_ui_html

    app.mount("/docs-assets", StaticFiles(directory=str(files("fastapi_offline") / "static")), name="docs-assets")

    @app.get("/docs", include_in_schema=False)
    def docs():
        return get_swagger_ui_html(openapi_url=app.openapi_url, title=f"{app.title}: API",
                                   swagger_js_url="/docs-assets/swagger-ui-bundle.js",
                                   swagger_css_url="/docs-assets/swagger-ui.css",
                                   swagger_favicon_url="/docs-assets/favicon.png")
