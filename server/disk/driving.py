"""Closed-loop driving: a session rolled out one step at a time, the ego's motion chosen by the
client's planner instead of TrajDiT (see :class:`~disk_client.protocol.DriveStep`).

Transport-free, like :mod:`disk.service`, over which it is built: a :class:`Drive` is one session's
state between steps (the rollout state of its one sample, the settings it was opened with, the
path driven so far, and the scene it started from), stored as bytes in the drive store
(:mod:`disk.drive_store`) after every step; :class:`DriveService` validates what a client sends
and turns an opening message into a drive, a plan into the next rollout step (the engine's
:meth:`~disk.orchestration.RolloutEngine.astep` with the plan), and a closed drive of a scene into
its score (:func:`disk.world.scoring.score_path`, against the scene's ground truth).

The bytes are safetensors (no pickle: a store shared with others never runs what it reads), the
tensors of the rollout state plus a JSON header; a drive read back must fit the model serving it
(its context window's shape), else it is refused as unknown to this server.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import uuid
from dataclasses import dataclass, field

import numpy as np
import torch

from disk_client.protocol import (
    BRANCHES,
    DiskConfig,
    DriveClosed,
    DriveEvent,
    DriveOpen,
    DriveOpened,
    DriveScore,
    RolloutRequest,
)

from .drive_rules import Stepped
from .drive_store import DriveStore, SessionRefused, holding, no_session
from .orchestration import RolloutState, StepResult
from .orchestration.trace import step_event
from .service import RolloutService
from .service_rules import InvalidRequest
from .sessions import SessionsUnavailable

DRIVE_FORMAT = "disk-drive/1"


@dataclass
class Drive:
    """One driving session between two steps."""

    session_id: str
    state: RolloutState  # batch 1
    config: DiskConfig
    predict_trajectory: bool = True
    # the scene a drive of a built-in scene started from (scored at the end), else None
    scene: dict | None = None  # {"seed": int, "scenario": str | None, "start": frame index}
    motions: list[list[float]] = field(default_factory=list)  # the executed motion of each step

    def to_bytes(self) -> bytes:
        from safetensors.torch import save

        s = self.state
        tensors = {"latents": s.latents.detach().cpu().contiguous(), "poses": s.poses.detach().cpu().contiguous()}
        tensors["beta"] = s.beta.detach().cpu().to(torch.float64).contiguous()
        for b, tol in s.tolerance.items():
            tensors[f"tolerance.{b}"] = tol.detach().cpu().to(torch.float64).contiguous()
        header = {
            "format": DRIVE_FORMAT,
            "session_id": self.session_id,
            "seeds": s.seeds,
            "step": s.step,
            "config": self.config.model_dump(mode="json", by_alias=True),
            "predict_trajectory": self.predict_trajectory,
            "scene": self.scene,
            "motions": self.motions,
        }
        return save(tensors, metadata={"drive": json.dumps(header)})

    @classmethod
    def from_bytes(cls, data: bytes, latent_shape: tuple[int, ...], device: torch.device) -> Drive:
        """A drive read back; ValueError when the bytes are not a drive of a model of this
        ``latent_shape`` (the context window's [T, tokens, C])."""
        from safetensors import SafetensorError
        from safetensors.torch import load

        try:
            tensors = load(bytes(data))
            header = json.loads(_metadata(data)["drive"])
            if header.get("format") != DRIVE_FORMAT:
                raise ValueError(f"format {header.get('format')!r}, expected {DRIVE_FORMAT}")
            latents = tensors["latents"]
            if tuple(latents.shape[1:]) != tuple(latent_shape) or latents.shape[0] != 1:
                raise ValueError(
                    f"a context window of shape {list(latents.shape)}, this model's is [1, {latent_shape}]"
                )
            state = RolloutState(
                latents=latents.to(device),
                poses=tensors["poses"].to(device),
                beta=tensors["beta"],
                seeds=[int(v) for v in header["seeds"]],
                step=int(header["step"]),
                tolerance={b: tensors[f"tolerance.{b}"] for b in BRANCHES if f"tolerance.{b}" in tensors},
            )
            return cls(
                session_id=str(header["session_id"]),
                state=state,
                config=DiskConfig.model_validate(header["config"]),
                predict_trajectory=bool(header["predict_trajectory"]),
                scene=header["scene"],
                motions=[[float(v) for v in m] for m in header["motions"]],
            )
        except (KeyError, TypeError, ValueError, SafetensorError) as e:
            raise ValueError(f"not a stored drive ({type(e).__name__}: {e})") from e

    def path(self) -> np.ndarray:
        """The driven path ``[T, 3]``: poses relative to the start frame (the motions integrated)."""
        from disk_client.geometry import integrate_deltas

        if not self.motions:
            return np.zeros((0, 3))
        return integrate_deltas(np.asarray(self.motions, dtype=np.float64))


def _metadata(data: bytes) -> dict:
    """The string metadata of safetensors bytes (the header's ``__metadata__``)."""
    n = int.from_bytes(data[:8], "little")
    if n > len(data) - 8:
        raise ValueError("a truncated safetensors header")
    return json.loads(data[8 : 8 + n]).get("__metadata__") or {}


class DriveService:
    """Driving sessions over a :class:`RolloutService` (its engine, settings and scenes)."""

    def __init__(self, service: RolloutService) -> None:
        self.service = service
        self.model = service.model
        low = self.model.denormalize_trajectory(torch.full((3,), -1.0, dtype=torch.float64))
        high = self.model.denormalize_trajectory(torch.full((3,), 1.0, dtype=torch.float64))
        # where the executed pose may lie: the range the trajectory branch's poses are normalised over
        # (VisDiT has seen nothing outside it)
        self.pose_range = [[float(a), float(b)] for a, b in zip(low.tolist(), high.tolist())]

    @property
    def latent_shape(self) -> tuple[int, ...]:
        return (self.model.context_frames, *self.model.vision_shape)

    def request(self, msg: DriveOpen, own: bool = False) -> RolloutRequest:
        """The rollout request an opening message stands for (batch 1); ``own``: the client sent its
        own context (in the message, or as tensors beside it), else it drives a scene."""
        fields = {"seed": msg.seed, "disk": msg.disk}
        if not own and msg.context is None:
            fields["scenario_seed"] = msg.seed if msg.scenario_seed is None else msg.scenario_seed
            if msg.scenario is not None:
                fields["scenario"] = msg.scenario
        return RolloutRequest(**fields)

    def context(self, msg: DriveOpen, frames: torch.Tensor | None = None, poses: torch.Tensor | None = None):
        """Validate an opening message and build its context (renders a scene: no network)."""
        return self.service.context(self.request(msg, frames is not None), frames, poses)

    def start(
        self, msg: DriveOpen, session_id: str, frames: torch.Tensor, poses: torch.Tensor, own: bool = False
    ) -> Drive:
        """A new drive of a validated message and its :meth:`context` (encodes it: engine work);
        ``own`` as for :meth:`request`."""
        req = self.request(msg, own)
        state = self.service.start(req, frames, poses, stored=None)
        scene = None
        if not own and msg.context is None:
            scene = {"seed": req.scenario_seed, "scenario": req.scenario, "start": self.model.context_frames - 1}
        return Drive(session_id, state, msg.disk, msg.predict_trajectory, scene)

    def plan(self, plan: list[list[float]]) -> torch.Tensor:
        """A step's plan as ``[1, traj_len, 3]`` float32, or InvalidRequest naming the field and the
        limit (the wire model has bounded each value already)."""
        n = self.model.traj_len
        if len(plan) != n:
            raise InvalidRequest(f"plan: expected {n} poses (the model's traj_len), got {len(plan)}")
        for name, (lo, hi), v in zip(("x", "y", "yaw"), self.pose_range, plan[0]):
            if not lo <= v <= hi:
                raise InvalidRequest(
                    f"plan[0]: {name} must be within [{lo:g}, {hi:g}] (the model's pose range: the executed "
                    f"pose conditions VisDiT), got {v:g}"
                )
        return torch.tensor([plan], dtype=torch.float32)

    async def astep(self, drive: Drive, plan: torch.Tensor, cancelled=None) -> StepResult:
        """The drive's next rollout step with ``plan`` (:meth:`plan`); advances ``drive``."""
        result = await self.service.engine.astep(
            drive.state, drive.config, cancelled=cancelled, plan=plan, predict_trajectory=drive.predict_trajectory
        )
        drive.motions.append([float(v) for v in plan[0, 0].tolist()])
        return result

    def score(self, drive: Drive) -> DriveScore | None:
        """The drive of a scene scored against its ground truth (None: a client's own context, or
        no step driven). Steps past the scene's last frame are left out (``scored_steps``)."""
        if drive.scene is None or not drive.motions:
            return None
        from .world import make_scenes
        from .world.scoring import score_path

        sc = make_scenes([drive.scene["seed"]], self.model.codec.image_size, drive.scene["scenario"])[0]
        start = int(drive.scene["start"])
        path = drive.path()[: max(0, sc.num_frames - start - 1)]
        if not len(path):
            return None
        return DriveScore(**score_path(sc, start, path), scored_steps=len(path))


class DriveHost:
    """Driving sessions kept in a drive store, around a :class:`DriveService`: what a transport's
    connection does (the gateway's WebSocket, Triton's sequence). ``start`` and ``run`` are where the
    engine work runs: ``start(msg, session_id, frames, poses)`` makes a drive (rendering and encoding
    its context), ``run(drive, plan)`` its next step; the defaults run them here."""

    def __init__(self, drives: DriveService, store: DriveStore, start=None, run=None) -> None:
        self.drives, self.store = drives, store
        self._start, self._run = start, run

    def session(self, owner: str, tenant: str) -> DriveSession:
        return DriveSession(self, owner, tenant)

    async def start(self, msg: DriveOpen, session_id: str, frames, poses) -> Drive:
        if self._start is not None:
            return await self._start(msg, session_id, frames, poses)
        f, p = self.drives.context(msg, frames, poses)
        return self.drives.start(msg, session_id, f, p, own=frames is not None)

    async def run(self, drive: Drive, plan: torch.Tensor) -> StepResult:
        if self._run is not None:
            return await self._run(drive, plan)
        return await self.drives.astep(drive, plan)

    def load(self, blob: bytes) -> Drive:
        return Drive.from_bytes(blob, self.drives.latent_shape, self.drives.model.device)


class DriveSession:
    """One connection's hold of at most one driving session: open or attach, steps, close or leave.
    Raises :class:`~disk.drive_store.SessionRefused` (404 / 409 / 429), InvalidRequest (422) and, from
    the store, SessionsUnavailable (503)."""

    def __init__(self, host: DriveHost, owner: str, tenant: str) -> None:
        self.host, self.owner, self.tenant = host, owner, tenant
        self.store = host.store
        self.drive: Drive | None = None

    def opened(self):
        d, ds = self._held(), self.host.drives
        return DriveOpened(
            session_id=d.session_id,
            step=d.state.step,
            traj_len=ds.model.traj_len,
            pose_range=ds.pose_range,
            motion=[float(v) for v in d.state.poses[0, -1].tolist()],
            scored=d.scene is not None,
            predict_trajectory=d.predict_trajectory,
            disk=d.config,
            ttl_s=self.store.ttl_s,
        )

    def _free(self) -> None:
        if self.drive is not None:
            raise holding(self.drive.session_id)

    def _held(self) -> Drive:
        if self.drive is None:
            raise no_session()
        return self.drive

    async def open(self, msg: DriveOpen, frames=None, poses=None):
        self._free()
        session_id = msg.session_id or uuid.uuid4().hex
        drive = await self.host.start(msg, session_id, frames, poses)
        await self.store.acreate(session_id, self.tenant, self.owner, await asyncio.to_thread(drive.to_bytes))
        self.drive = drive
        return self.opened()

    async def attach(self, session_id: str):
        self._free()
        blob = await self.store.aclaim(session_id, self.tenant, self.owner)
        try:
            drive = await asyncio.to_thread(self.host.load, blob)
        except ValueError as e:
            await self.store.arelease(session_id, self.tenant, self.owner)
            raise SessionRefused(
                404, "unknown_session", f"session_id: {session_id!r} cannot be driven here ({e})"
            ) from None
        self.drive = drive
        return self.opened()

    async def step(self, plan: list[list[float]]) -> Stepped:
        """The next step with ``plan``; it is kept (the store written) before it is answered. A
        connection that lost its lease meanwhile gets 409 and holds nothing any more."""
        drive = self._held()
        tensor = self.host.drives.plan(plan)

        async def keep() -> None:  # a step longer than the lease keeps it (Epona on a CPU: tens of seconds)
            while True:
                await asyncio.sleep(self.store.lease_s / 3)
                with contextlib.suppress(SessionRefused, SessionsUnavailable):
                    await self.store.arenew(drive.session_id, self.tenant, self.owner)

        keeper = asyncio.create_task(keep())
        try:
            result = await self.host.run(drive, tensor)
        finally:
            keeper.cancel()
        blob = await asyncio.to_thread(drive.to_bytes)
        try:
            await self.store.asave(drive.session_id, self.tenant, self.owner, blob)
        except SessionRefused as e:
            self.drive = None
            raise SessionRefused(e.status, e.kind, f"{e}; this step was not kept") from None
        # the rollout step's typed event with the plan executed (its fields as they are: no JSON between)
        event = DriveEvent(**dict(step_event(result, drive.session_id)), plan=plan)
        trajectory = result.trajectory.numpy() if result.trajectory.shape[1] else None
        return Stepped(event, result.frames.numpy(), trajectory, drive.config.policy)

    async def close(self):
        drive = self._held()
        score = await asyncio.to_thread(self.host.drives.score, drive)
        await self.store.adelete(drive.session_id, self.tenant, self.owner)
        self.drive = None
        return DriveClosed(
            session_id=drive.session_id, steps=len(drive.motions), path=drive.path().tolist(), score=score
        )

    async def renew(self) -> None:
        if self.drive is not None:
            await self.store.arenew(self.drive.session_id, self.tenant, self.owner)

    async def leave(self) -> None:
        """Leave the held session to its TTL (any connection may attach to it then)."""
        drive, self.drive = self.drive, None
        if drive is not None:
            with contextlib.suppress(SessionRefused, SessionsUnavailable):
                await self.store.arelease(drive.session_id, self.tenant, self.owner)
