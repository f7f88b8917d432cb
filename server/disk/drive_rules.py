"""What every transport of driving sessions shares and the gateway in front of Triton needs without
torch (as :mod:`disk.service_rules` is for rollouts): a drive message parsed to its wire model, a
failure turned into the refusal it is answered with, and a driven step as a transport sends it."""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
from pydantic import ValidationError

from disk_client.errors import describe_validation_error
from disk_client.protocol import DRIVE_MESSAGES, DriveEvent

from .drive_store import SessionRefused
from .service_rules import InvalidRequest
from .sessions import SessionsUnavailable


@dataclass
class Stepped:
    """A driven step as a transport sends it: ``event``, the step's typed wire event without its
    frames and trajectory (each transport sends those in its own encoding: base64 PNG and lists at
    the gateway, tensors beside the JSON answer on Triton), the frame [1, H, W, 3] uint8 and
    TrajDiT's prediction [1, traj_len, 3] (None without it)."""

    event: DriveEvent
    frames: np.ndarray
    trajectory: np.ndarray | None
    policy: str


def parse_message(text: str, limits: dict, internal: tuple[str, ...] = ()):
    """A drive message as its wire model (:data:`~disk_client.protocol.DRIVE_MESSAGES`), validated
    with the server's ``limits``, or the name of one of the ``internal`` types a transport adds;
    SessionRefused 400 for what is not JSON, 422 naming the fields otherwise."""
    try:
        data = json.loads(text)
    except (ValueError, RecursionError) as e:
        raise SessionRefused(400, "invalid", f"message: not JSON ({str(e)[:120]})") from None
    kind = data.get("type") if isinstance(data, dict) else None
    if isinstance(kind, str) and kind in internal:
        return kind
    model = DRIVE_MESSAGES.get(kind) if isinstance(kind, str) else None
    if model is None:
        shown = kind[:40] if isinstance(kind, str) else type(kind).__name__
        raise SessionRefused(422, "invalid", f"type: one of {', '.join((*DRIVE_MESSAGES, *internal))}, got {shown!r}")
    try:
        return model.model_validate_json(text, context=limits)
    except ValidationError as e:
        raise SessionRefused(422, "invalid", describe_validation_error(e, flat=False)) from None


def refusal_of(e: Exception) -> SessionRefused | None:
    """The refusal a failed drive message is answered with (its status as HTTP would say it), or None
    for a failure that is the transport's to answer."""
    if isinstance(e, SessionRefused):
        return e
    if isinstance(e, InvalidRequest):
        return SessionRefused(422, "invalid", str(e))
    if isinstance(e, SessionsUnavailable):
        return SessionRefused(503, "sessions", str(e))
    return None
