"""``create_app(settings)``: the REST control plane of ../shared/design/interfaces.md.

Mutating endpoints need ``Authorization: Bearer <LOWFC_API_TOKEN>`` when a token is
configured (401 without one, 403 with a wrong one); bad bodies get 422 naming the field.
"""

from __future__ import annotations

import asyncio
import json
import secrets
from contextlib import asynccontextmanager
from typing import Annotated, Literal

from pathlib import Path

from fastapi import APIRouter, Depends, FastAPI, Header, HTTPException, Query, Request
from fastapi.responses import FileResponse, StreamingResponse
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, ConfigDict, Field

from ..config import Settings
from ..runtime import MODEL_BASED, CorrectionService

__all__ = ["create_app"]


class LoopBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    state: Literal["closed", "open", "paused"]


class EstimatorBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    algorithm: Literal["ff", "2f2f", "td", "model", "hybrid"]
    model: str | None = None


class GainsBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    gain: float = Field(..., gt=0, le=1)
    leak: float = Field(1.0, gt=0, le=1)


class ModelBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = Field(..., min_length=1, pattern=r"^[A-Za-z0-9._-]+$")


def _service(request: Request) -> CorrectionService:
    return request.app.state.service


Service = Annotated[CorrectionService, Depends(_service)]


def _auth(request: Request, authorization: Annotated[str | None, Header()] = None) -> None:
    token = request.app.state.settings.api_token
    if not token:
        return
    if authorization is None or not authorization.startswith("Bearer "):
        raise HTTPException(401, "this control plane needs 'Authorization: Bearer <token>' on mutating requests",
                            headers={"WWW-Authenticate": "Bearer"})
    if not secrets.compare_digest(authorization[7:], token):
        raise HTTPException(403, "the bearer token is not the configured one")


Auth = Depends(_auth)

health = APIRouter(tags=["health"])
loop = APIRouter(tags=["loop"])
estimator = APIRouter(tags=["estimator"])
models = APIRouter(tags=["models"])
telemetry = APIRouter(tags=["telemetry"])


@health.get("/health")
def get_health():
    return {"status": "ok"}


@health.get("/status")
def get_status(svc: Service):
    return svc.status()


@loop.put("/loop", dependencies=[Auth])
def put_loop(body: LoopBody, svc: Service):
    return svc.set_loop(body.state)


@loop.post("/loop/reset", dependencies=[Auth])
def post_reset(svc: Service):
    return svc.reset()


@loop.put("/gains", dependencies=[Auth])
def put_gains(body: GainsBody, svc: Service):
    return svc.set_gains(body.gain, body.leak)


def _load(svc, name: str):
    from ..learning.model_dir import ModelDirectoryError
    from ..runtime import ModelNotFound

    try:
        return svc.load_model(name)
    except ModelNotFound as e:
        raise HTTPException(404, str(e)) from None
    except (ModelDirectoryError, ValueError) as e:
        raise HTTPException(409, f"model {name!r} refused, the running estimator is unchanged: {e}") from None


@estimator.put("/estimator", dependencies=[Auth])
def put_estimator(body: EstimatorBody, svc: Service):
    if body.model is not None:
        if body.algorithm not in ("td", "hybrid"):
            raise HTTPException(422, "a model is given with algorithm 'td' or 'hybrid' only")
        _load(svc, body.model)
    if body.algorithm in ("td", "hybrid") and "td" not in svc.pipeline.estimators:
        raise HTTPException(409, f"{body.algorithm} needs a Tokyo Drift model and none is loaded: POST /models/load, "
                                 "or give one here as 'model'")
    if body.algorithm in MODEL_BASED:
        try:
            return svc.set_algorithm(body.algorithm)
        except ValueError as e:
            raise HTTPException(409, f"{body.algorithm} cannot be built for this instrument: {e}") from None
    if body.algorithm not in svc.pipeline.estimators:
        raise HTTPException(409, f"{body.algorithm} does not apply to this instrument's "
                                 f"{svc.instrument.system.coronagraph} coronagraph; available: "
                                 f"{', '.join(sorted(svc.pipeline.estimators))}")
    return svc.set_algorithm(body.algorithm)


@models.get("/models")
def get_models(svc: Service):
    return {"models": svc.models()}


@models.post("/models/load", dependencies=[Auth])
def post_model_load(body: ModelBody, svc: Service):
    return _load(svc, body.name)


KEEPALIVE_S = 15.0


@telemetry.get("/telemetry/stream")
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

    app = FastAPI(title="lowfc control plane", version="0.1.0", lifespan=lifespan,
                  description="Low-order wavefront control: loop state, algorithm, gains, models, telemetry.")
    app.state.settings = settings
    for r in (health, loop, estimator, models, telemetry, dashboard):
        app.include_router(r)
    app.mount("/static", StaticFiles(directory=STATIC), name="static")
    return app
