"""Structured logs: structlog over the standard library's ``logging``, one JSON object per line.

:func:`configure` sets up the root logger once per process (the gateway, the Triton orchestrator's
model processes, the launcher): every record, from structlog loggers and from plain ``logging``
loggers alike (uvicorn, tritonclient, ...), is rendered by one formatter, with the time (UTC, ISO
8601), the level, the logger's name and whatever is bound in the context, such as the request id
(:func:`bind_request_id`). ``DISK_LOG_LEVEL`` and ``DISK_LOG_FORMAT`` (``json``, or ``console`` for
people at a terminal) choose the rest.

The request id: accepted from the client's ``X-Request-ID`` header when it is well formed
(:func:`check_request_id`: at most :data:`REQUEST_ID_MAX_CHARS` characters of
:data:`REQUEST_ID_CHARSET`), generated otherwise, bound into every log line of that request,
returned in the answer's ``X-Request-ID`` and passed to Triton as the gRPC request id.
"""

from __future__ import annotations

import contextvars
import logging
import re
import sys
import uuid
from collections.abc import Mapping, MutableMapping
from typing import IO, Any, cast

import structlog

REQUEST_ID_HEADER = "X-Request-ID"
REQUEST_ID_MAX_CHARS = 128
REQUEST_ID_CHARSET = "letters, digits and . _ : - (no spaces)"
_REQUEST_ID = re.compile(r"[A-Za-z0-9._:-]+")
LEVELS = ("debug", "info", "warning", "error")
FORMATS = ("json", "console")


def check_request_id(value: str) -> str:
    """A client's request id as it is, or ValueError naming the header and its limits."""
    if not value:
        raise ValueError(f"{REQUEST_ID_HEADER}: must not be empty (leave the header out to get a generated id)")
    if len(value) > REQUEST_ID_MAX_CHARS:
        raise ValueError(f"{REQUEST_ID_HEADER}: must be <= {REQUEST_ID_MAX_CHARS} characters, got {len(value)}")
    if not _REQUEST_ID.fullmatch(value):
        raise ValueError(
            f"{REQUEST_ID_HEADER}: only {REQUEST_ID_CHARSET} allowed, "
            f"got {value[:40].encode('ascii', 'backslashreplace').decode()!r}"
        )
    return value


def new_request_id() -> str:
    return uuid.uuid4().hex


def bind_request_id(request_id: str) -> dict[str, contextvars.Token[Any]]:
    """Bind ``request_id`` into every log line of the current context (an asyncio task or thread
    and what it starts); returns the tokens that :func:`unbind` takes."""
    return cast("dict[str, contextvars.Token[Any]]", structlog.contextvars.bind_contextvars(request_id=request_id))


def unbind(tokens: Mapping[str, contextvars.Token[Any]]) -> None:
    """Undo a :func:`bind_request_id`."""
    structlog.contextvars.reset_contextvars(**tokens)


def current_request_id() -> str | None:
    return structlog.contextvars.get_contextvars().get("request_id")


def clear_context() -> None:
    """Forget what is bound (a long-lived task started from a request's context, such as the
    backend's health monitor, is no part of that request)."""
    structlog.contextvars.clear_contextvars()


def get_logger(name: str):
    return structlog.stdlib.get_logger(name)


# structlog's loggers hand their events to the standard library's (the event as the message, the
# fields as the record's extras), so every record takes one path: the handler of configure(), or
# the standard library's defaults in a process that did not call it
structlog.configure(
    processors=[
        structlog.stdlib.filter_by_level,
        structlog.stdlib.PositionalArgumentsFormatter(),
        structlog.stdlib.render_to_log_kwargs,
    ],
    logger_factory=structlog.stdlib.LoggerFactory(),
    wrapper_class=structlog.stdlib.BoundLogger,
    cache_logger_on_first_use=True,
)


def _drop_color_message(_logger: Any, _method: str, event: MutableMapping[str, Any]) -> MutableMapping[str, Any]:
    event.pop("color_message", None)  # uvicorn's copy of the message with terminal colours
    return event


class _Handler(logging.StreamHandler):
    """The one handler :func:`configure` installs (found again and replaced when it runs twice)."""


def configure(level: str | None = None, fmt: str | None = None, stream: IO[str] | None = None) -> None:
    """Structured logs to ``stream`` (default: stderr) at ``level`` in ``fmt``; both default to the
    settings (``DISK_LOG_LEVEL``, ``DISK_LOG_FORMAT``). Safe to call again (it replaces its own
    handler, and leaves other handlers alone)."""
    if level is None or fmt is None:
        from .settings import get_settings

        s = get_settings()
        level, fmt = level or s.log_level, fmt or s.log_format
    if level not in LEVELS:
        raise ValueError(f"log_level: one of {', '.join(LEVELS)}, got {level!r}")
    if fmt not in FORMATS:
        raise ValueError(f"log_format: one of {', '.join(FORMATS)}, got {fmt!r}")
    renderer = (
        structlog.processors.JSONRenderer(default=str) if fmt == "json" else structlog.dev.ConsoleRenderer(colors=False)
    )
    handler = _Handler(stream if stream is not None else sys.stderr)
    handler.setFormatter(
        structlog.stdlib.ProcessorFormatter(
            foreign_pre_chain=[
                structlog.contextvars.merge_contextvars,  # at format time: in the thread that logs
                structlog.stdlib.add_log_level,
                structlog.stdlib.add_logger_name,
                structlog.processors.TimeStamper(fmt="iso", utc=True, key="time"),
                structlog.stdlib.ExtraAdder(),
                _drop_color_message,
            ],
            processors=[
                structlog.stdlib.ProcessorFormatter.remove_processors_meta,
                structlog.processors.format_exc_info if fmt == "json" else (lambda _l, _m, ed: ed),
                renderer,
            ],
        )
    )
    root = logging.getLogger()
    for h in [h for h in root.handlers if isinstance(h, _Handler)]:
        root.removeHandler(h)
    root.addHandler(handler)
    root.setLevel(level.upper())
    # uvicorn's loggers carry handlers of their own: theirs go through ours instead
    for name in ("uvicorn", "uvicorn.error", "uvicorn.access"):
        lg = logging.getLogger(name)
        lg.handlers, lg.propagate = [], True
