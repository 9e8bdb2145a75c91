"""The FastAPI app: assembles the routers, the error handlers, request metrics and lifespan.

`create_app` builds nothing at import time. Without a registry it makes one and loads
`settings.checkpoint_dir` in the background once the app starts, so /healthz answers at
once and /readyz turns 200 when the model is verified and warmed up. The lifespan also
starts the Zenoh bridge (zenoh_bridge.py) over the same service unless `zenoh_enabled` is
false, so one process serves HTTP and Zenoh.
"""

from __future__ import annotations

import gc
import logging
import threading
import time
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager

import zenoh
from fastapi import FastAPI, Request, Response
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect
from starlette.routing import Match
from starlette.types import ASGIApp, Message, Receive, Scope, Send

import mapdream
from mapdream_server import errors, schemas
from mapdream_server.errors import StepError
from mapdream_server.metrics import ServerMetrics
from mapdream_server.registry import ModelRegistry
from mapdream_server.ros2_view import Ros2View
from mapdream_server.routes import admin, ops, sessions, step
from mapdream_server.routes.common import error_reply
from mapdream_server.service import StepService
from mapdream_server.settings import ServerSettings, get_settings
from mapdream_server.zenoh_bridge import ZenohBridge

log = logging.getLogger(__name__)
HTTP_METHODS = ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS")
CLIENT_CLOSED_REQUEST = 499  # the metrics' status label of a client gone mid-request
DESCRIPTION = """MapDream's inference service: a robot sends its newest camera frame(s) and
the instruction, the server keeps the episode's history and answers the next 3 actions (and,
if asked, the generated BEV map). Bodies are `mapdream.v1` protos (protos/mapdream/v1) as
`application/x-protobuf`, or the same fields as JSON with images in base64."""


def freeze_startup_heap() -> None:
    """Put every object alive after start-up (modules, the app, the model) out of the cyclic
    garbage collector's reach. A full collection of them took about 80 ms here, on whichever
    thread triggered it: the event loop stalled for one HTTP step in a hundred. Objects made
    later (requests, sessions, a hot-swapped model) are collected as usual."""
    gc.collect()
    gc.freeze()


def _load_in_background(service: StepService, path: str) -> None:
    def run() -> None:
        try:
            service.registry.load(path)
            service.metrics.model_loads.labels(result="ok").inc()
            freeze_startup_heap()
        except StepError as err:
            service.metrics.model_loads.labels(result="refused").inc()
            log.error("the start-up checkpoint was refused; not ready: %s", err.message)

    threading.Thread(target=run, name="mapdream-load", daemon=True).start()


def _openapi(app: FastAPI) -> Callable[[], dict]:
    """The generated schema plus the models of the bodies read by hand (/step, admin)."""

    def build() -> dict:
        if app.openapi_schema is None:
            spec = get_openapi(
                title=app.title,
                version=app.version,
                description=app.description,
                routes=app.routes,
            )
            components = spec.setdefault("components", {}).setdefault("schemas", {})
            body = schemas.StepRequest.model_json_schema(
                ref_template="#/components/schemas/{model}"
            )
            components.update(body.pop("$defs", {}))
            limits = app.state.service.settings  # this server's own bounds, as it checks them
            body["properties"]["frames"]["maxItems"] = limits.max_frames_per_request
            body["properties"]["instruction"]["maxLength"] = limits.max_instruction_chars
            components["StepRequest"] = body
            components["CheckpointLoad"] = schemas.CheckpointLoad.model_json_schema()
            app.openapi_schema = spec
        return app.openapi_schema

    return build


def create_app(
    settings: ServerSettings | None = None,
    registry: ModelRegistry | None = None,
    service: StepService | None = None,
    zenoh_session: zenoh.Session | None = None,
) -> FastAPI:
    """The HTTP app over one `StepService`.

    Args:
        settings: the configuration (default: `get_settings()`, from the environment).
        registry: the models; None: a new one that loads `settings.checkpoint_dir` at start.
        service: a prepared service (tests pass one with a wrapped pipeline or fake clock);
            it overrides `settings` and `registry`.
        zenoh_session: a session already open on the listen endpoints (the CLI opens it
            first to report a taken port plainly); the bridge declares on it and closes it.
    """
    if service is not None:
        settings, registry = service.settings, service.registry
    settings = settings or get_settings()
    load_at_start = registry is None
    registry = registry or ModelRegistry(
        settings.device, limits=settings.checkpoint_limits(), runtime=settings.runtime
    )
    service = service or StepService(settings, registry)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        service.start()
        bridge = ZenohBridge(service) if settings.zenoh_enabled else None
        view = None
        try:
            if bridge is not None:
                bridge.start(zenoh_session)  # a taken endpoint fails the start-up, loudly
            app.state.zenoh = bridge
            if settings.ros2_view:  # BEVs and chunks for RViz (ros2_view.py)
                view = Ros2View(settings)
                service.step_listeners.append(view.observe)
            if load_at_start:
                _load_in_background(service, str(settings.checkpoint_dir))
            yield
        finally:
            if view is not None:
                service.step_listeners.remove(view.observe)
                view.close()
            if bridge is not None:
                bridge.close()
            service.close()

    app = FastAPI(
        title="MapDream server",
        version=mapdream.__version__,
        description=DESCRIPTION,
        lifespan=lifespan,
    )
    app.state.service = service
    for router in (step.router, sessions.router, ops.router):
        app.include_router(router)
    if settings.admin_enabled():
        app.include_router(admin.router)
    _add_handlers(app, service)
    app.openapi = _openapi(app)
    return app


def _add_handlers(app: FastAPI, service: StepService) -> None:
    @app.exception_handler(StepError)
    async def on_step_error(request: Request, err: StepError) -> Response:
        return error_reply(request, err)

    @app.exception_handler(RequestValidationError)
    async def on_invalid(request: Request, err: RequestValidationError) -> Response:
        parts = [f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in err.errors()[:5]]
        return error_reply(request, StepError(422, errors.INVALID_REQUEST, "; ".join(parts)))

    @app.exception_handler(StarletteHTTPException)
    async def on_http(request: Request, err: StarletteHTTPException) -> Response:
        code = {404: "not_found", 405: "method_not_allowed"}.get(err.status_code, "http_error")
        headers = dict(err.headers or {})
        if err.status_code == 405:  # RFC 9110: Allow lists every method of the path
            headers["Allow"] = ", ".join(_allowed_methods(request))
        return error_reply(request, StepError(err.status_code, code, str(err.detail)), headers)

    @app.exception_handler(ClientDisconnect)
    async def on_disconnect(request: Request, err: ClientDisconnect) -> Response:
        # the client went away mid-upload: not a server error, nobody reads the answer
        log.debug("client disconnected during %s %s", request.method, request.url.path)
        return Response(status_code=CLIENT_CLOSED_REQUEST)

    @app.exception_handler(Exception)
    async def on_bug(request: Request, err: Exception) -> Response:
        return _internal_error(request)  # what RequestMetrics did not catch (itself)

    app.add_middleware(RequestMetrics, metrics=service.metrics)


def _allowed_methods(request: Request) -> list[str]:
    """The methods some route of the request's path answers (Starlette's own 405 names only
    the first route's methods, and a session's GET and DELETE are two routes)."""
    scope = {**request.scope, "type": "http"}
    return [
        method
        for method in HTTP_METHODS
        if any(r.matches({**scope, "method": method})[0] is Match.FULL for r in request.app.routes)
    ]


def _internal_error(request: Request) -> Response:
    log.exception("unhandled error on %s %s", request.method, request.url.path)
    return error_reply(request, errors.internal())


class RequestMetrics:
    """Counts and times every HTTP request by route and status; answers a bug with a 500.

    A plain ASGI middleware rather than `@app.middleware("http")`, whose per-request task
    and streams cost about 0.2 ms of every step on a 2-core machine (mapdream-bench serve).
    It also turns an unhandled exception into the 500 `internal` reply itself: Starlette's
    outer error middleware re-raises after replying, and uvicorn then closes the keep-alive
    connection, so the client's next request would meet a reset. A client that disconnects
    mid-upload is counted under status 499 (nginx's "client closed request"), not as 500.
    """

    def __init__(self, app: ASGIApp, metrics: ServerMetrics) -> None:
        self.app, self.metrics = app, metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        status = 500  # what the outer error middleware answers if the app raises

        started = False

        async def send_and_note(message: Message) -> None:
            nonlocal status, started
            if message["type"] == "http.response.start":
                status, started = message["status"], True
            await send(message)

        try:
            await self.app(scope, receive, send_and_note)
        except Exception:
            if started:  # too late for an error reply: let the server close the connection
                raise
            await _internal_error(Request(scope))(scope, receive, send_and_note)
        finally:
            label = getattr(scope.get("route"), "path", "unmatched")
            self.metrics.requests.labels(route=label, status=str(status)).inc()
            self.metrics.request_latency.labels(route=label).observe(time.perf_counter() - t0)
