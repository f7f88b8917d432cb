"""The rollout engine's networks reached by BLS requests, inside the ``disk_rollout`` model.

:class:`TritonNetworks` implements :class:`disk.orchestration.Networks` with ``async_exec`` calls to
the ``mst``, ``trajdit`` and ``visdit`` Triton models; tensors travel by DLPack. A skipped step never
gets here (the sampler issues no call); a partly skipped step sends only its computing samples,
which Triton's dynamic batcher may merge with other rollouts' requests. Decoding stays in process
(the frame codec is a reshape for the tiny model).
"""

from __future__ import annotations

from contextvars import ContextVar

import torch
import triton_python_backend_utils as pb_utils  # only inside the Triton python backend
from torch.utils.dlpack import from_dlpack, to_dlpack

from ..models.base import Cond, WorldModel
from ..orchestration.rollout import Networks
from ..tracing import network_span
from . import protocol as P


def to_pb(name: str, t: torch.Tensor) -> "pb_utils.Tensor":
    return pb_utils.Tensor.from_dlpack(name, to_dlpack(t.contiguous()))


def from_pb(t: "pb_utils.Tensor") -> torch.Tensor:
    return from_dlpack(t.to_dlpack())


class BackendError(RuntimeError):
    pass


# the request id of the rollout a BLS request belongs to, set by the orchestrator for the rollout's
# task (and so for every network call the engine makes in it)
ROLLOUT_REQUEST: ContextVar[str] = ContextVar("disk_rollout_request", default="")


async def infer(model: str, inputs: list, outputs: list[str], device: torch.device) -> list[torch.Tensor]:
    """One BLS request; the outputs come back on ``device`` (the orchestrator's), wherever the
    network model ran (a GPU instance answers with GPU tensors). It carries the rollout's request
    id, and has a span in the rollout's trace when the rollout has one (disk.tracing). The
    rollout's Triton trace is not passed on (``trace=``): with tracing on, tritonserver 2.51 crashed
    (SIGSEGV in TRITONSERVER_ServerInferAsync) on the first BLS request given it, likely because a
    decoupled model's requests are released as soon as its async ``execute`` is scheduled."""
    request = pb_utils.InferenceRequest(model_name=model, inputs=inputs, requested_output_names=outputs,
                                        request_id=ROLLOUT_REQUEST.get())
    with network_span(model):
        response = await request.async_exec()
    if response.has_error():
        raise BackendError(f"{model}: {response.error().message()}")
    return [from_pb(pb_utils.get_output_tensor_by_name(response, name)).to(device) for name in outputs]


class TritonNetworks(Networks):
    """Networks of a rollout reached by BLS; ``model`` supplies the codec and the shapes only."""

    def __init__(self, model: WorldModel) -> None:
        self.model = model

    async def condition(self, latents: torch.Tensor, poses: torch.Tensor) -> Cond:
        (cond,) = await infer(
            P.MST_MODEL, [to_pb(P.LATENTS, latents.float()), to_pb(P.POSES, poses.float())], [P.COND], self.model.device
        )
        return {"packed": cond}

    async def trajectory(self, x: torch.Tensor, t: torch.Tensor, cond: Cond) -> torch.Tensor:
        (v,) = await infer(
            P.TRAJDIT_MODEL,
            [to_pb(P.X, x), to_pb(P.TIME, t.reshape(-1, 1)), to_pb(P.COND, cond["packed"])],
            [P.VELOCITY],
            self.model.device,
        )
        return v

    async def vision(self, x: torch.Tensor, t: torch.Tensor, cond: Cond, pose: torch.Tensor) -> torch.Tensor:
        (v,) = await infer(
            P.VISDIT_MODEL,
            [to_pb(P.X, x), to_pb(P.TIME, t.reshape(-1, 1)), to_pb(P.COND, cond["packed"]), to_pb(P.POSE, pose)],
            [P.VELOCITY],
            self.model.device,
        )
        return v

    async def decode(self, latents: torch.Tensor) -> torch.Tensor:
        return self.model.codec.decode(latents)
