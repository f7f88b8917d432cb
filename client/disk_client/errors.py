"""The one formatter of validation errors: a pydantic ``ValidationError`` as one bounded line that
names each field (as the body, the flat transports or a command line spell it), its limit and the
value given. The gateway (422), Triton (INVALID_ARG) and both command lines (exit 2) use it.

Also the errors the HTTP gateway's client raises (:class:`GatewayError`, and
:class:`GatewayConnectionError` where no answer came at all): each carries what a caller needs to
decide what to do next and what an operator needs to find the request in the gateway's logs (the
status, the gateway's error kind, its request id, its Retry-After and how many attempts were made)."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

from pydantic_core import PydanticCustomError

# at most this many problems are listed (then a count), each input shown in at most MAX_INPUT_CHARS
# characters, the whole message at most MAX_ERROR_CHARS characters
MAX_PROBLEMS = 20
MAX_INPUT_CHARS = 60
MAX_ERROR_CHARS = 4000


def located(path: str, detail: str) -> PydanticCustomError:
    """A problem found by a model-level check, at ``path`` below the model's own location."""
    return PydanticCustomError("located", "{path}: {detail}", {"path": path, "detail": detail})


def short(value: Any) -> str:
    """``repr(value)`` in at most :data:`MAX_INPUT_CHARS` characters."""
    text = repr(value)
    return text if len(text) <= MAX_INPUT_CHARS else text[: MAX_INPUT_CHARS - 3] + "..."


def field_path(loc, flat: bool = False) -> str:
    """A pydantic location as the body spells it, the one way paths are written:
    ``context.frames[0][3]``, ``seed_states[1].vision.compute``, ``disk.theta``. ``flat``: the DISK
    settings as the flat transports (Triton's request parameters, the CLI) spell them (``theta``)."""
    out = ""
    for i, part in enumerate(loc):
        if isinstance(part, int):
            out += f"[{part}]"
        elif flat and i == 0 and part == "disk":
            continue
        else:
            out += f".{part}" if out else str(part)
    return out


def bounded_message(problems: list[str], total: int | None = None) -> str:
    """Problems joined with ``; ``: at most :data:`MAX_PROBLEMS`, then how many more, and at most
    :data:`MAX_ERROR_CHARS` characters in all."""
    total = len(problems) if total is None else total
    msg = "; ".join(problems[:MAX_PROBLEMS])
    if total > MAX_PROBLEMS:
        msg += f"; ... and {total - MAX_PROBLEMS} more problems ({total} in all)"
    if len(msg) > MAX_ERROR_CHARS:
        msg = msg[: MAX_ERROR_CHARS - 40] + f" ... (message cut at {MAX_ERROR_CHARS} characters)"
    return msg


def describe_validation_error(
    err, flat: bool = True, name: Callable[[str], str] | None = None, hidden: Iterable[str] = ()
) -> str:
    """``err`` as one bounded line naming each field (:func:`field_path`), the limit and the value
    given. ``flat``: name the DISK settings as the flat transports spell them (``theta``), else as in
    the JSON body (``disk.theta``). ``name``: how a command line spells a path (``theta`` ->
    ``--theta``); applied to each named field. ``hidden``: paths whose value is never shown (it may
    hold a credential)."""
    name = name or (lambda path: path)
    hidden = set(hidden)
    total = err.error_count()
    parts = []
    for e in err.errors(include_url=False)[:MAX_PROBLEMS]:
        field = field_path(e.get("loc", ()), flat)
        msg = e["msg"].removeprefix("Value error, ")
        if e["type"] == "located":
            ctx = e["ctx"]
            sub = ctx["path"]
            if field and sub:
                sub = field + ("" if sub.startswith("[") else ".") + sub
            if flat and sub:
                sub = sub.removeprefix("disk.")
            parts.append(f"{name(sub or field)}: {ctx['detail']}")
        elif e["type"] == "unknown_field":
            parts.append(f"{name(field)}: {msg}" if field else msg)
        elif field and e["type"] == "extra_forbidden":
            parts.append(f"{name(field)}: unknown field")
        elif field in hidden:
            parts.append(f"{name(field)}: {msg}")
        elif field:
            parts.append(f"{name(field)}: {msg} (got {short(e.get('input'))})")
        else:
            parts.append(msg)
    return bounded_message(parts, total)


# the statuses a request may be sent again after: the gateway refused it before any rollout ran
# (429 busy: too many rollouts in flight; 503: no backend, or the session store, could take it)
RETRY_STATUSES = frozenset({429, 503})


class GatewayError(RuntimeError):
    """The gateway refused a request (``status`` >= 400, the body's error ``kind`` and ``message``),
    or a streamed rollout ended with an ``error`` event (``status`` 200: the stream had started).

    ``request_id``: the gateway's ``X-Request-ID`` answer header (every log line of the request
    carries it); ``retry_after``: its ``Retry-After`` header in seconds (None when it named none);
    ``attempts``: how many times the request was sent before this error was raised (the client
    retries busy and unavailable answers, see :class:`~disk_client.gateway.RetryPolicy`)."""

    def __init__(
        self,
        status: int | None,
        kind: str,
        message: str,
        *,
        request_id: str | None = None,
        retry_after: float | None = None,
        attempts: int = 1,
    ):
        super().__init__(status, kind, message)
        self.status, self.kind, self.message = status, kind, message
        self.request_id, self.retry_after, self.attempts = request_id, retry_after, attempts

    @property
    def retryable(self) -> bool:
        """Whether sending the same request again may succeed: the gateway said it was busy or
        unavailable before any rollout ran (an error event of a started stream never is)."""
        return self.status in RETRY_STATUSES

    def __str__(self) -> str:  # ``attempts`` is set once the retries are over, so built when shown
        head = f"{self.status} {self.kind}" if self.status is not None else self.kind
        notes = [f"request id {self.request_id}"] if self.request_id else []
        if self.attempts > 1:
            notes.append(f"after {self.attempts} attempts")
        return f"{head}: {self.message}" + (f" ({', '.join(notes)})" if notes else "")


class GatewayConnectionError(GatewayError):
    """No answer from the gateway: the connection was refused, timed out while connecting, or was
    reset before any event of the rollout arrived (``status`` None, ``kind`` ``"connection"``; the
    transport's own exception is the ``__cause__``). Retryable: nothing of the rollout reached the
    client, so nothing is lost by starting it again."""

    @property
    def retryable(self) -> bool:
        return True
