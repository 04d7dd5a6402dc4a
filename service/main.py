"""The FastAPI app: `create_app(settings)`; the index is loaded in the lifespan, not at import."""

from __future__ import annotations

import asyncio
from contextlib import asynccontextmanager, nullcontext
from pathlib import Path
from urllib.parse import urlsplit

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import FileResponse, JSONResponse
from fastapi.routing import APIRoute
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from vpr import __version__
from vpr.errors import BackendError, ImageError, StorageError, VprError
from vpr.index import Index, writer_lock
from vpr.log import logger
from vpr.retrieval import Retriever
from vpr.runtime import OutOfTime

from . import memory
from .compaction import Compactor
from .config import Settings
from .deps import MISSING_IMAGE
from .limits import AdmissionMiddleware, BodyLimitMiddleware, WriteAuthMiddleware
from .routers import admin, images, query, sequence, system
from .sessions import Sessions
from .state import State

STATIC = Path(__file__).parent / "static"


KNOWN_METHODS = {"GET", "HEAD", "POST", "PUT", "DELETE", "OPTIONS", "PATCH"}


# the page loads only its own script, style and images (thumbnails, the dropped photo as a blob: URL)
def csp(tile_url: str | None = None) -> str:
    """The page's Content-Security-Policy: its own origin only, plus the configured tile server's origin
    for images when there is one."""
    tiles = ""
    if tile_url:
        parts = urlsplit(tile_url)
        tiles = f" {parts.scheme}://{parts.netloc}"
    return (
        f"default-src 'self'; img-src 'self' blob: data:{tiles}; object-src 'none'; base-uri 'none'; "
        "frame-ancestors 'none'; form-action 'self'"
    )


def create_app(settings: Settings | None = None, index: Index | None = None) -> FastAPI:
    """The app; with index given, the caller has loaded it and holds the index's writer lock."""
    settings = settings or Settings()
    app = FastAPI(
        title="vpr",
        description="Visual place recognition: where was this photo taken?",
        version=__version__,
        lifespan=_lifespan(settings, index),
        docs_url=None,  # served below from the package's own files: the docs work on a closed network
        redoc_url=None,
    )
    app.add_middleware(
        BodyLimitMiddleware,
        max_bytes=settings.max_upload_bytes,
        body_timeout_s=settings.body_timeout_s,
        min_rate=settings.min_body_bytes_per_s,
    )

    def busy() -> str | None:  # the compute queue is full: an upload now would be read only to be refused
        state = getattr(app.state, "vpr", None)
        return None if state is None else state.queue_full()

    # outside the body limit: an upload beyond the queue is refused before a byte of its body is read ...
    app.add_middleware(AdmissionMiddleware, busy=busy, max_bytes=settings.max_receiving_bytes)
    # ... and so is a write without the token (outermost: it answers 401, not 503)
    app.add_middleware(WriteAuthMiddleware, token=settings.api_token)
    for router in (query.router, sequence.router, images.router, admin.router, system.router):
        app.include_router(router)
    app.mount("/static", StaticFiles(directory=STATIC), name="static")

    @app.get("/", include_in_schema=False)
    def page() -> FileResponse:
        return FileResponse(STATIC / "index.html")

    docs = swagger_files()
    if docs is not None:
        app.mount("/docs/static", StaticFiles(directory=docs), name="docs-static")

        @app.get("/docs", include_in_schema=False)
        def api_docs():
            return get_swagger_ui_html(
                openapi_url=app.openapi_url,
                title="vpr API",
                swagger_js_url="/docs/static/swagger-ui-bundle.js",
                swagger_css_url="/docs/static/swagger-ui.css",
                swagger_favicon_url="/docs/static/favicon.png",
            )

    _add_error_handlers(app)
    app.add_middleware(CountAndSecure, csp=csp(settings.tile_url))  # outermost of the app's own
    return app


def swagger_files() -> Path | None:
    """The folder of Swagger UI's files in the fastapi-offline package (found without importing it), or
    None when it is not installed (then there is no /docs page, never one that loads a CDN)."""
    import importlib.util

    spec = importlib.util.find_spec("fastapi_offline")
    if spec is None or not spec.submodule_search_locations:
        return None
    folder = Path(spec.submodule_search_locations[0]) / "static"
    return folder if (folder / "swagger-ui-bundle.js").is_file() else None


def _lifespan(settings: Settings, index: Index | None):
    # the caller's index is handed over, not kept here: after a background compaction the served index
    # is another one, and the first must not stay referenced for the life of the service
    given, external = [index] if index is not None else [], index is not None
    del index

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        # the server is the only writer of the index's live log while it runs (compaction refuses)
        with nullcontext() if external else writer_lock(Path(settings.index), "vpr serve"):
            served = given.pop() if given else Index.load(settings.index)
            state = State(settings, served, Retriever(served, time_budget_ms=settings.verify_budget_ms))
            state.slots = asyncio.Semaphore(settings.max_concurrency)
            memory.cap_arenas(max(2, settings.max_concurrency))  # see service.memory
            state.sessions = Sessions(settings.max_sessions, settings.session_ttl_s)
            state.compactor = Compactor(state)
            app.state.vpr = state
            logger.info(
                "serving index %s (%d images); limits: %d bytes upload, %d pixels, %d concurrent queries",
                served.version,
                len(served),
                settings.max_upload_bytes,
                settings.max_pixels,
                settings.max_concurrency,
            )
            del served  # the state holds the served index; this frame lives as long as the service
            state.compactor.maybe()  # changes logged before a restart count too
            try:
                yield
            finally:
                state.compactor.wait()  # a compaction in flight ends (its version published or not)
                app.state.vpr = None
                if not external or state.compactor.compactions:  # ours (a compaction's) to release
                    state.index.close()

    return lifespan


def _add_error_handlers(app: FastAPI) -> None:
    """Every error answers one JSON line {"detail": ...} with its status; nothing becomes a 500."""

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException):
        headers = dict(exc.headers or {})
        if exc.status_code == 405:  # Allow lists every method of the path, not only the first route's
            allowed = set()
            for route in app.router.routes:
                if isinstance(route, APIRoute) and route.matches(request.scope)[0] != Match.NONE:
                    allowed |= route.methods
            headers["Allow"] = ", ".join(sorted(allowed))
        return JSONResponse({"detail": exc.detail}, status_code=exc.status_code, headers=headers)

    @app.exception_handler(RequestValidationError)
    async def invalid_request(request: Request, exc: RequestValidationError):
        errors = exc.errors()
        if any(e.get("type") == "missing" and tuple(e.get("loc", ())) == ("body", "image") for e in errors):
            return JSONResponse({"detail": MISSING_IMAGE}, status_code=400)  # the one-line message
        return JSONResponse({"detail": jsonable_encoder(errors)}, status_code=422)

    @app.exception_handler(ImageError)
    async def image_error(request: Request, exc: ImageError):
        return JSONResponse({"detail": str(exc)}, status_code=exc.status)

    @app.exception_handler(BackendError)
    async def backend_error(request: Request, exc: BackendError):
        logger.error("search backend: %s", exc)
        return JSONResponse({"detail": str(exc)}, status_code=503, headers={"Retry-After": "5"})

    @app.exception_handler(StorageError)
    async def storage_error(request: Request, exc: StorageError):
        logger.error("%s", exc)
        return JSONResponse({"detail": str(exc)}, status_code=507)

    @app.exception_handler(OutOfTime)
    async def out_of_time(request: Request, exc: OutOfTime):
        return JSONResponse({"detail": str(exc)}, status_code=504, headers={"Retry-After": "5"})

    @app.exception_handler(VprError)
    async def vpr_error(request: Request, exc: VprError):
        return JSONResponse({"detail": str(exc)}, status_code=400)


class CountAndSecure:
    """Pure ASGI middleware, outermost of the app's own: counts every answer for /metrics (method, route,
    status) and sets the security headers of every page but the API docs (Swagger UI's page starts
    itself with an inline script; its files are the package's own, no CDN). A BaseHTTPMiddleware costs each request a task group, memory streams and a cancel scope
    on the event loop, which every query's upload and answer share: 0.6-0.9 ms more CPU a request
    (GET /healthz), all of it holding the GIL that the queries' threads need between native calls."""

    def __init__(self, app, csp: str):
        self.app = app
        self.security = [
            (b"content-security-policy", csp.encode("latin-1")),
            (b"x-content-type-options", b"nosniff"),
        ]

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        secure = scope.get("path", "") != "/docs"

        async def answer(message):
            if message["type"] == "http.response.start":
                self._started(scope, message, secure)
            await send(message)

        await self.app(scope, receive, answer)

    def _started(self, scope, message: dict, secure: bool) -> None:
        """The answer's start: its security headers (its own values win), its count."""
        if secure:
            headers = message["headers"] = list(message.get("headers", ()))
            have = {name.lower() for name, _ in headers}
            headers.extend(h for h in self.security if h[0] not in have)
        state = getattr(scope["app"].state, "vpr", None) if "app" in scope else None
        if state is not None:
            # only known methods and routes become metric labels: made-up ones must not grow /metrics
            method = scope.get("method") if scope.get("method") in KNOWN_METHODS else "other"
            state.metrics.count(method, getattr(scope.get("route"), "path", "unmatched"), message["status"])
