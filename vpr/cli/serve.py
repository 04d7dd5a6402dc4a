"""`vpr serve`: the HTTP service (API + web page) over one index."""

from __future__ import annotations

import errno
from pathlib import Path

from ..errors import VprError
from ..log import logger
from .args import accept_missing_mark, accept_missing_mark_option, bounded, positive_int
from .commands import summary

LOOPBACK = ("127.0.0.1", "localhost", "::1")
# `vpr serve` options that override a service setting (their defaults are the settings')
LIMITS = {
    "max_upload_bytes": (positive_int, "upload size cap in bytes"),
    "max_pixels": (positive_int, "decoded-pixel cap"),
    "max_request_pixels": (positive_int, "decoded pixels of all the frames of one request"),
    "max_concurrency": (positive_int, "requests computed at once"),
    "max_queue": (bounded(int, 0), "requests waiting for a slot before 503"),
    "request_timeout_s": (bounded(float, 0, open_lo=True), "per-request budget in seconds before 504"),
    "max_sessions": (positive_int, "open sequence sessions before 429"),
    "session_ttl_s": (bounded(float, 0, open_lo=True), "seconds a sequence session may stay idle"),
    "body_timeout_s": (bounded(float, 0, open_lo=True), "seconds for a whole request body before 408"),
    "header_timeout_s": (bounded(float, 0, open_lo=True), "seconds for a request's headers"),
    "min_body_bytes_per_s": (bounded(float, 0), "bytes a second a body must average after 5 s (0: none)"),
    "max_receiving_bytes": (positive_int, "bytes of the uploads being received at once, before 503"),
    "compact_after_changes": (
        bounded(int, 0),
        "live changes folded into a new version in the background (0: only when asked)",
    ),
    "compact_after_log_bytes": (bounded(int, 0), "log size that starts a background compaction (0: none)"),
}


def register(sub) -> None:
    from service.config import Settings

    p = sub.add_parser(
        "serve",
        help=summary("serve"),
        description="Start the HTTP service: POST /v1/query, /v1/query/sequence, /v1/sessions, /v1/images, "
        "GET /v1/index, /metrics, POST /v1/admin/compact, "
        "a web page at /. Limits also come from VPR_* environment variables.",
    )
    p.add_argument("index", help="index directory")
    p.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1)")
    p.add_argument(
        "--port", type=bounded(int, 0, 65535), default=8000, help="port (default 8000; 0: any free)"
    )
    accept_missing_mark_option(p)
    for name, (kind, what) in LIMITS.items():
        default = Settings.model_fields[name].default
        shown = f"{default:g}" if isinstance(default, float) else str(default)
        p.add_argument(
            f"--{name.replace('_', '-')}", type=kind, help=f"{what} (default {shown}, VPR_{name.upper()})"
        )
    p.set_defaults(func=run)


def run(args) -> None:
    import uvicorn

    from service.main import create_app
    from service.protocol import with_header_timeout

    from ..index import Index, writer_lock

    accept_missing_mark(args)
    given = {name: getattr(args, name) for name in LIMITS if getattr(args, name) is not None}
    settings = settings_or_error(index=str(args.index), **given)
    if not settings.api_token and args.host not in LOOPBACK:
        logger.warning(
            "additions and deletions are open to anyone who can reach %s; set VPR_API_TOKEN to require "
            "a token for them",
            args.host,
        )
    _check_port(args.host, args.port)  # before the index loads, not after (uvicorn's exit 3)
    # lock and load here, once: a busy or broken index is a one-line error, not a uvicorn traceback
    with writer_lock(Path(args.index), "vpr serve"):
        index = Index.load(args.index)
        print(f"serving {args.index} on http://{args.host}:{args.port}/ (API docs at /docs)", flush=True)
        app = create_app(settings, index)
        del index  # the service owns it now (a background compaction replaces and closes it)
        uvicorn.run(
            app,
            host=args.host,
            port=args.port,
            log_level="info",
            http=with_header_timeout(settings.header_timeout_s),
        )


def settings_or_error(**given):
    """The service's settings (options and VPR_* variables), or a VprError of one line per bad value."""
    from pydantic import ValidationError

    from service.config import Settings

    try:
        return Settings(**given)
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(map(str, e['loc'])) or 'settings'}: {e['msg'].removeprefix('Value error, ')}"
            for e in exc.errors()
        )
        raise VprError(f"invalid service settings: {problems}") from None


def _check_port(host: str, port: int) -> None:
    """VprError when host:port cannot be listened on (in use, or not an address of this machine)."""
    import socket

    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as exc:
        raise VprError(f"--host {host}: not an address of this machine ({exc.strerror})") from None
    family, kind, proto, _, address = infos[0]
    with socket.socket(family, kind, proto) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(address)
        except OSError as exc:
            taken = exc.errno == errno.EADDRINUSE
            why = (
                "is in use (another vpr serve?); choose another with --port"
                if taken
                else f"cannot be used ({exc.strerror})"
            )
            raise VprError(f"port {port} on {host} {why}") from None
