"""The gateway's driving sessions through Triton: one connection's session held as a sequence of
``disk_drive`` (:mod:`disk.triton.drive_model`) on one Triton server, over one bidirectional gRPC
stream with Triton's sequence flags (a correlation id of the connection's own; START with the open
or attach, END with the close or the leave). The session's state lives on the Triton side, in its
drive store: with ``DISK_SESSION_URL`` shared by every Triton server, a session left on one can be
attached to through another.

The methods are those of :class:`disk.driving.DriveSession` (the embedded backend's), so the
gateway's WebSocket handler serves both alike; a refusal comes back as the server's answer
(:class:`~disk_client.protocol.DriveError`) and is raised as :class:`~disk.drive_store.SessionRefused`
with its status, a broken stream or server as :class:`BackendFailure`.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import secrets
from typing import TYPE_CHECKING, Any

import numpy as np
from pydantic import ValidationError

from disk_client import protocol as wire
from disk_client.errors import describe_validation_error
from disk_client.protocol import DriveClosed, DriveEvent, DriveOpen, DriveOpened

from ..drive_rules import Stepped
from ..drive_store import SessionRefused, holding, no_session
from .backends import BackendFailure, BackendUnavailable

if TYPE_CHECKING:
    from .triton_backend import TritonBackend


class TritonDriveSession:
    def __init__(self, backend: TritonBackend, tenant: str) -> None:
        self.backend, self.tenant = backend, tenant
        self.corr = secrets.randbits(62) + 1  # the sequence's correlation id: this connection's own
        self.server: Any = None  # the TritonServerState the sequence lives on (counted active while held)
        self.channel: Any = None
        self.queue: asyncio.Queue | None = None
        self.responses: Any = None
        self.drive: str | None = None  # the session id held
        self.policy = "disk"
        # one message of the sequence at a time: its answers come back on one stream, in order
        self.lock = asyncio.Lock()

    # -- the stream ------------------------------------------------------------------------------
    def _connect(self) -> None:
        b = self.backend
        b._bind_loop()
        server = b._pick([])
        if server is None:
            raise BackendUnavailable("no Triton server is up to hold a driving session")
        self.server, self.channel = server, b._open(server)
        queue: asyncio.Queue = asyncio.Queue()

        async def requests():
            while True:
                item = await queue.get()
                if item is None:
                    return
                yield item

        self.queue = queue
        self.responses = self.channel.client.stream_infer(requests()).__aiter__()

    async def _disconnect(self) -> None:
        if self.queue is not None:
            self.queue.put_nowait(None)
        self.queue, self.responses = None, None
        if self.server is not None:
            self.server.active -= 1
            self.backend._release(self.channel)
        self.server = self.channel = None

    async def _ask(self, msg: dict, start: bool = False, end: bool = False, frames=None, poses=None):
        """Send one message of the sequence; its answer (a dict), FRAMES and TRAJECTORY."""
        async with self.lock:
            return await self._ask_now(msg, start, end, frames, poses)

    async def _ask_now(self, msg: dict, start: bool, end: bool, frames, poses):
        from tritonclient.grpc import InferInput

        if start and self.queue is None:
            self._connect()
        if self.queue is None:
            raise no_session()
        inputs = []
        x = InferInput(wire.IN_MESSAGE, [1, 1], "BYTES")
        x.set_data_from_numpy(np.array([[json.dumps(msg).encode()]], dtype=np.object_))
        inputs.append(x)
        for name, arr, dtype in ((wire.IN_FRAMES, frames, "UINT8"), (wire.IN_POSES, poses, "FP32")):
            if arr is not None:
                t = InferInput(name, list(arr.shape), dtype)
                t.set_data_from_numpy(arr)
                inputs.append(t)
        self.queue.put_nowait(
            {
                "model_name": wire.DRIVE_MODEL,
                "inputs": inputs,
                "sequence_id": self.corr,
                "sequence_start": start,
                "sequence_end": end,
                "parameters": {"tenant": self.tenant},
            }
        )
        url = self.server.url if self.server is not None else "?"
        try:
            result, error = await asyncio.wait_for(self.responses.__anext__(), self.backend.step_timeout_s)
        except (asyncio.TimeoutError, StopAsyncIteration, Exception) as e:  # noqa: BLE001 - the stream is gone
            self.drive = None
            await self._disconnect()
            raise BackendFailure(f"Triton at {url}: the driving stream failed ({type(e).__name__}: {e})") from None
        if error is not None:
            self.drive = None
            await self._disconnect()
            raise BackendFailure(f"Triton at {url}: {error}")
        answer = json.loads(result.as_numpy(wire.OUT_ANSWER).reshape(-1)[0])
        if answer.get("type") == "error":
            err = answer["error"]
            raise SessionRefused(int(answer["status"]), err["kind"], err["message"])
        return answer, result.as_numpy(wire.OUT_FRAMES), result.as_numpy(wire.OUT_TRAJECTORY)

    # -- DriveSession's methods ------------------------------------------------------------------
    def _free(self) -> None:
        if self.drive is not None:
            raise holding(self.drive)

    async def _start(self, msg: dict, frames=None, poses=None) -> DriveOpened:
        self._free()
        try:
            answer, _, _ = await self._ask(msg, start=True, frames=frames, poses=poses)
        except SessionRefused:
            await self._disconnect()  # the sequence holds nothing: it ends with the next START anyway
            raise
        opened = DriveOpened.model_validate(answer)
        self.drive, self.policy = opened.session_id, opened.disk.policy
        return opened

    async def open(self, msg: DriveOpen, frames=None, poses=None) -> DriveOpened:
        return await self._start(msg.model_dump(mode="json", by_alias=True, exclude={"context"}), frames, poses)

    async def attach(self, session_id: str) -> DriveOpened:
        return await self._start({"type": "attach", "session_id": session_id})

    async def step(self, plan: list[list[float]]) -> Stepped:
        if self.drive is None:
            raise no_session()
        try:
            answer, frames, trajectory = await self._ask({"type": "step", "plan": plan})
        except SessionRefused as e:
            if e.status in (404, 409):  # the lease or the session is gone: this connection holds nothing
                self.drive = None
            raise
        try:  # the step's typed event, parsed here once (the frame and the prediction came as tensors)
            event = DriveEvent.model_validate(answer)
        except ValidationError as e:
            url = self.server.url if self.server is not None else "?"
            raise BackendFailure(
                f"Triton at {url}: a step's answer that is no drive event ({describe_validation_error(e)})"
            ) from None
        return Stepped(event, frames, trajectory if trajectory.shape[1] else None, self.policy)

    async def close(self) -> DriveClosed:
        if self.drive is None:
            raise no_session()
        answer, _, _ = await self._ask({"type": "close"}, end=True)
        self.drive = None
        await self._disconnect()
        return DriveClosed.model_validate(answer)

    async def renew(self) -> None:
        # a message in flight renews the lease itself (a step keeps it while it runs)
        if self.drive is not None and not self.lock.locked():
            await self._ask({"type": "renew"})

    async def leave(self) -> None:
        if self.drive is not None and self.queue is not None:
            self.drive = None
            with contextlib.suppress(SessionRefused, BackendFailure):
                await self._ask({"type": "leave"}, end=True)
        await self._disconnect()
