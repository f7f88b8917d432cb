"""The rollout service's rules that need no engine (no torch): what a refused or a cancelled request
raises, and what seeds a request's first step. :mod:`disk.service` and the gateway in front of
Triton use them from here (the gateway so that it loads no torch)."""

from __future__ import annotations

from disk_client.protocol import RolloutRequest, SeedState


class Cancelled(Exception):
    """The rollout was cancelled between two diffusion steps (its client went away, or its server
    stopped it); :mod:`disk.orchestration` raises it, and the gateway in front of Triton too."""


class InvalidRequest(ValueError):
    """A request that breaks a limit; the message names the field and the limit."""


def choose_seed_states(req: RolloutRequest, batch: int, stored: list[SeedState] | None) -> list[SeedState] | None:
    """What seeds a request's first step, the one rule of both backends: the request's own
    ``seed_states`` win; else the session's stored summaries (``stored``) when they fit its batch;
    else none (an unseeded start, as a new session)."""
    if req.seed_states is not None:
        return req.seed_states
    if stored is not None and len(stored) == batch:
        return stored
    return None
