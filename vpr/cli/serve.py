"""`vpr serve`: the HTTP service (API + web page) over one index."""

from __future__ import annotations

from pathlib import Path

from ..log import logger
from .args import bounded, positive_int

LOOPBACK = ("127.0.0.1", "localhost", "::1")
# `vpr serve` options that override a service setting (their defaults are the settings')
LIMITS = {
    "max_upload_bytes": (positive_int, "upload size cap in bytes"),
    "max_pixels": (positive_int, "decoded-pixel cap"),
    "max_concurrency": (positive_int, "requests computed at once"),
    "max_queue": (bounded(int, 0), "requests waiting for a slot before 503"),
    "request_timeout_s": (bounded(float, 0, open_lo=True), "per-request budget in seconds before 504"),
}


def register(sub) -> None:
    from service.config import Settings

    p = sub.add_parser(
        "serve",
        help="serve an index over HTTP (API + web page)",
        description="Start the HTTP service: POST /v1/query, /v1/images, GET /v1/index, /metrics, "
        "a web page at /. Limits also come from VPR_* environment variables.",
    )
    p.add_argument("index", help="index directory")
    p.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1)")
    p.add_argument(
        "--port", type=bounded(int, 0, 65535), default=8000, help="port (default 8000; 0: any free)"
    )
    for name, (kind, what) in LIMITS.items():
        default = Settings.model_fields[name].default
        shown = f"{default:g}" if isinstance(default, float) else str(default)
        p.add_argument(
            f"--{name.replace('_', '-')}", type=kind, help=f"{what} (default {shown}, VPR_{name.upper()})"
        )
    p.set_defaults(func=run)


def run(args) -> None:
    import uvicorn

    from service.config import Settings
    from service.main import create_app
    from service.protocol import with_header_timeout

    from ..index import Index, writer_lock

    given = {name: getattr(args, name) for name in LIMITS if getattr(args, name) is not None}
    settings = Settings(index=str(args.index), **given)
    if not settings.api_token and args.host not in LOOPBACK:
        logger.warning(
            "additions and deletions are open to anyone who can reach %s; set VPR_API_TOKEN to require "
            "a token for them",
            args.host,
        )
    # lock and load here, once: a busy or broken index is a one-line error, not a uvicorn traceback
    with writer_lock(Path(args.index), "vpr serve"):
        index = Index.load(args.index)
        print(f"serving {args.index} on http://{args.host}:{args.port}/ (API docs at /docs)", flush=True)
        uvicorn.run(
            create_app(settings, index),
            host=args.host,
            port=args.port,
            log_level="info",
            http=with_header_timeout(settings.header_timeout_s),
        )
