"""The ``disk_drive`` Triton model: driving sessions (:mod:`disk.driving`) as Triton sequences.

Triton's convention for stateful models: the sequence batcher routes every request of a sequence
(one correlation id) to this instance, flagging its first (START) and last (END). Here a sequence is
one connection's hold of one driving session: its START request opens a session or attaches to one,
the requests between are steps (or lease renewals while the client idles), its END request closes
the session or leaves it (to its TTL, for any sequence to attach to). The session's state lives in
the drive store (memory in this process, or Redis at ``DISK_SESSION_URL``, shared with the other
Triton servers), so a session continues on whichever server the next sequence reaches.

Each request carries ``MESSAGE``, a drive message as JSON (:data:`disk_client.protocol.DRIVE_MESSAGES`,
and ``{"type": "leave"}`` / ``{"type": "renew"}``), and its one response ``ANSWER``, the answer as
JSON: a refusal is an answer too (:class:`~disk_client.protocol.DriveError`, its HTTP-like status),
so a caller tells a bad plan (422) from a held session (409) exactly; a step's frame and TrajDiT's
prediction travel beside it as tensors. The engine runs in this instance's event loop over the
branch models (BLS), as ``disk_rollout``'s does: concurrent sessions' samplings meet there and are
batched per diffusion step.
"""

from __future__ import annotations

import asyncio
import json
import time

import numpy as np
import torch
import triton_python_backend_utils as pb_utils  # only inside the Triton python backend

from disk_client import protocol as wire
from disk_client.errors import MAX_ERROR_CHARS
from disk_client.protocol import DriveError, DriveOpen, DriveStep

from ..drive_rules import parse_message, refusal_of
from ..drive_store import SessionRefused, drive_store_of
from ..driving import DriveHost, DriveService, DriveSession
from ..logs import configure as configure_logs
from ..logs import get_logger
from ..service import RolloutService
from ..settings import get_settings
from .common import load
from .networks import TritonNetworks, wait_on_bls_threads

log = get_logger("disk.triton.drive")
INTERNAL_TYPES = ("leave", "renew")  # besides the wire's messages: a sequence's own


def _answer(doc: dict, frames: np.ndarray | None = None, trajectory: np.ndarray | None = None, shape=(1, 1)):
    """The response: ANSWER (JSON), and a step's FRAMES and TRAJECTORY (empty otherwise)."""
    h, w = shape
    out = [
        pb_utils.Tensor(wire.OUT_ANSWER, np.array([[json.dumps(doc, allow_nan=False).encode()]], dtype=np.object_)),
        pb_utils.Tensor(wire.OUT_FRAMES, frames if frames is not None else np.zeros((1, h, w, 3), np.uint8)),
        pb_utils.Tensor(
            wire.OUT_TRAJECTORY, (trajectory if trajectory is not None else np.zeros((1, 0, 3))).astype(np.float32)
        ),
    ]
    return pb_utils.InferenceResponse(output_tensors=out)


class DriveModel:
    """The ``disk_drive`` orchestrator (decoupled, ``async def execute``, sequence batching)."""

    def initialize(self, args: dict) -> None:
        configure_logs()
        self.model, params = load(args, "drive")
        settings = get_settings()
        # threads_alone (as disk_rollout's): the torch threads of the networks while one step is this
        # orchestrator's only one
        alone = int(params.get("threads_alone") or 0)
        self.stepping = 0  # requests in flight in this instance
        self.networks = TritonNetworks(self.model, settings.triton_sampling, lambda: alone if self.stepping == 1 else 0)
        service = RolloutService(self.model, self.networks, settings=settings)
        drives = DriveService(service)
        networks = self.networks

        async def start(msg, session_id, frames, poses):
            own = frames is not None  # the client's context came as tensors beside the message
            ctx = await service.acontext(drives.request(msg, own), frames, poses)
            with networks.computing():
                return drives.start(msg, session_id, *ctx, own)

        self.host = DriveHost(drives, drive_store_of(settings), start)
        # correlation id -> (its session, a lock: one request of a sequence at a time, last used)
        self.sequences: dict[int, tuple[DriveSession, asyncio.Lock, float]] = {}
        self.idle_s = 3 * settings.drive_lease_s  # a sequence Triton ended without END: forgotten then
        self.image_size = self.model.codec.image_size
        self.limits = settings.request_limits(self.model.context_frames)

    def _sweep(self, now: float) -> None:
        for corr in [c for c, (_, _, used) in self.sequences.items() if now - used > self.idle_s]:
            del self.sequences[corr]

    def _message(self, request):
        raw = pb_utils.get_input_tensor_by_name(request, wire.IN_MESSAGE)
        if raw is None:
            raise SessionRefused(400, "invalid", f"{wire.IN_MESSAGE}: required (a drive message as JSON)")
        value = raw.as_numpy().reshape(-1)
        if value.size != 1:
            raise SessionRefused(400, "invalid", f"{wire.IN_MESSAGE}: one message a request, got {value.size}")
        text = value[0].decode() if isinstance(value[0], bytes) else str(value[0])
        return parse_message(text, self.limits, INTERNAL_TYPES)

    def _tenant(self, request) -> str:
        raw = request.parameters()
        params = json.loads(raw) if raw else {}
        tenant = params.get("tenant", "") if isinstance(params, dict) else ""
        return tenant if isinstance(tenant, str) else ""

    async def _one(self, request):
        flags = request.flags()
        corr = request.correlation_id()
        start = bool(flags & pb_utils.TRITONSERVER_REQUEST_FLAG_SEQUENCE_START)
        end = bool(flags & pb_utils.TRITONSERVER_REQUEST_FLAG_SEQUENCE_END)
        now = time.monotonic()
        self._sweep(now)
        try:
            msg = self._message(request)
            if start:
                old = self.sequences.pop(corr, None)
                if old is not None:
                    await old[0].leave()
                session, lock = self.host.session(str(corr), self._tenant(request)), asyncio.Lock()
            elif corr in self.sequences:
                session, lock, _ = self.sequences[corr]
            else:
                raise SessionRefused(
                    409, "no_session", "sequence: its first request (START) opens or attaches a session"
                )
            self.sequences[corr] = (session, lock, now)
            async with lock:
                try:
                    return await self._handle(session, msg, request)
                finally:
                    if end:
                        await session.leave()
                        self.sequences.pop(corr, None)
        except Exception as e:  # noqa: BLE001 - answered; the server keeps serving
            refused = refusal_of(e)
            if refused is None:
                log.exception("drive request failed")
                refused = SessionRefused(500, "internal", f"drive request failed: {e}")
            return _answer(self._error(refused.status, refused.kind, str(refused)), shape=self.image_size)

    @staticmethod
    def _error(status: int, kind: str, message: str) -> dict:
        return DriveError(status=status, error={"kind": kind, "message": message[:MAX_ERROR_CHARS]}).model_dump(
            mode="json"
        )

    async def _handle(self, session: DriveSession, msg, request):
        def dump(model) -> dict:
            return model.model_dump(mode="json", exclude_none=True)

        if msg == "renew":
            await session.renew()
            return _answer({"type": "renewed"}, shape=self.image_size)
        if msg == "leave":
            await session.leave()
            return _answer({"type": "left"}, shape=self.image_size)
        if isinstance(msg, DriveOpen):
            frames = pb_utils.get_input_tensor_by_name(request, wire.IN_FRAMES)
            poses = pb_utils.get_input_tensor_by_name(request, wire.IN_POSES)
            f = None if frames is None else torch.from_numpy(frames.as_numpy().copy())
            p = None if poses is None else torch.from_numpy(poses.as_numpy().copy())
            return _answer(dump(await session.open(msg, f, p)), shape=self.image_size)
        if msg.type == "attach":
            return _answer(dump(await session.attach(msg.session_id)), shape=self.image_size)
        if isinstance(msg, DriveStep):
            out = await session.step(msg.plan)
            return _answer(dump(out.event), out.frames, out.trajectory, shape=self.image_size)
        return _answer(dump(await session.close()), shape=self.image_size)

    async def _run(self, request) -> None:
        sender = request.get_response_sender()
        self.stepping += 1
        try:
            response = await self._one(request)
        finally:
            self.stepping -= 1
        sender.send(response, flags=pb_utils.TRITONSERVER_RESPONSE_COMPLETE_FINAL)

    async def execute(self, requests):
        wait_on_bls_threads()
        await asyncio.gather(*(self._run(r) for r in requests))

    def finalize(self) -> None:
        self.host.store.close()
