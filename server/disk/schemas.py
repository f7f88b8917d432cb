"""Schemas in one place: the DISK settings, the per-step summaries and the trace.

The defaults and the meaning of every field are those of the controller contract
(``disk-algorithm.md``): theta = 0.01, W = 3, C_max = 4, eps = 1e-6, K = 100, gate
``trajectory_to_vision``, gamma = 0.5, lambda = 1.0, reuse ``hold``, policy ``disk``.
"""

from __future__ import annotations

from typing import Literal, Optional

from pydantic import BaseModel, ConfigDict, Field, model_validator

BRANCHES = ("trajectory", "vision")
Policy = Literal["disk", "none", "uniform"]
Reuse = Literal["hold", "linear"]
# trajectory_to_vision: the paper's gate (the trajectory's sigma_i forces vision compute); the
# others forward only some parts of that sigma (see disk.orchestration.controller.GATE_FLAGS)
Gate = Literal["trajectory_to_vision", "none", "trajectory_to_vision_warmup_stall", "trajectory_to_vision_cap"]

MAX_DIFFUSION_STEPS = 1000


class DiskConfig(BaseModel):
    """The DISK settings of one rollout (the same for both branches)."""

    model_config = ConfigDict(extra="forbid", populate_by_name=True, frozen=True)

    policy: Policy = "disk"
    reuse: Reuse = "hold"
    diffusion_steps: int = Field(100, ge=1, le=MAX_DIFFUSION_STEPS, description="K")
    theta: float = Field(0.01, ge=0.0, le=10.0, allow_inf_nan=False, description="relative tolerance")
    warmup: int = Field(3, ge=0, le=MAX_DIFFUSION_STEPS, description="W, warm-up steps")
    max_skips: int = Field(4, ge=0, le=MAX_DIFFUSION_STEPS, description="C_max")
    eps: float = Field(1e-6, ge=0.0, le=1.0, allow_inf_nan=False, description="stall threshold")
    gamma: float = Field(0.5, ge=0.0, le=10.0, allow_inf_nan=False)
    lambda_: float = Field(1.0, ge=0.0, le=100.0, allow_inf_nan=False, alias="lambda")
    gate: Gate = "trajectory_to_vision"
    uniform_steps: Optional[int] = Field(
        None, ge=1, le=MAX_DIFFUSION_STEPS,
        description="policy uniform: computed steps per branch (default K // 2)",
    )

    @model_validator(mode="after")
    def _check_against_k(self) -> "DiskConfig":
        k = self.diffusion_steps
        if self.uniform_steps is not None and self.uniform_steps > k:
            raise ValueError(
                f"uniform_steps must be <= diffusion_steps ({k}), got {self.uniform_steps}"
            )
        return self

    @property
    def uniform_count(self) -> int:
        return self.uniform_steps if self.uniform_steps is not None else max(1, self.diffusion_steps // 2)

    def trace_config(self) -> dict:
        """The ``config`` object of a trace, exactly the contract's keys (plus ``uniform_steps``
        for policy ``uniform``, which its decisions depend on)."""
        out = {
            "diffusion_steps": self.diffusion_steps,
            "theta": self.theta,
            "warmup": self.warmup,
            "max_skips": self.max_skips,
            "eps": self.eps,
            "gamma": self.gamma,
            "lambda": self.lambda_,
            "gate": self.gate,
            "reuse": self.reuse,
            "policy": self.policy,
        }
        if self.policy == "uniform":
            out["uniform_steps"] = self.uniform_count
        return out

    @classmethod
    def from_trace_config(cls, cfg: dict) -> "DiskConfig":
        return cls.model_validate(cfg)


class BranchSummary(BaseModel):
    """s_s^(b) of one sample: compute / skip counts, compute ratio and safety ratio rho."""

    compute: int
    skip: int
    compute_ratio: float
    safety_ratio: float


class SeedState(BaseModel):
    """What seeds a sample's next rollout step: the last step's summaries of both branches.

    It travels with requests (a session's next request passes it back) so that seeding works
    whichever server instance runs the next request.
    """

    trajectory: BranchSummary
    vision: BranchSummary

    @property
    def beta(self) -> float:
        return max(self.vision.safety_ratio, self.trajectory.safety_ratio)


class RolloutRequest(BaseModel):
    """A rollout request of a transport (Triton's ``disk_rollout``, the gateway): where the context
    comes from, how long to roll out, the noise seed, the DISK settings, the session and tracing.

    Either a built-in scenario (``scenario_seed``, optionally a ``scenario`` preset) or the client's
    own context (frames and poses passed as tensors beside the request) is used.
    """

    model_config = ConfigDict(extra="forbid", populate_by_name=True)

    steps: int = Field(1, ge=1, description="rollout steps (bounded by the server's max_rollout_steps)")
    seed: int = Field(0, ge=0, lt=2**62, description="noise seed of sample 0; sample b uses seed + b")
    batch: int = Field(1, ge=1, description="samples of a built-in scenario (bounded by max_batch)")
    scenario_seed: Optional[int] = Field(None, ge=0, lt=2**62, description="world scene of sample 0 (+b)")
    scenario: Optional[str] = Field(None, max_length=64)
    session_id: Optional[str] = Field(None, min_length=1, max_length=128)
    seed_states: Optional[list[SeedState]] = Field(None, description="explicit seeding, one per sample")
    start_step: int = Field(0, ge=0, lt=2**31, description="rollout step index of the first step (noise)")
    trace: bool = False
    trace_sample: int = Field(0, ge=0)
    disk: DiskConfig = Field(default_factory=DiskConfig)

    @classmethod
    def from_flat(cls, params: dict) -> "RolloutRequest":
        """From flat key/values (Triton request parameters): DISK settings sit beside the others;
        ``seed_states`` may be a JSON string."""
        import json

        params = dict(params)
        disk_keys = set(DiskConfig.model_fields) | {"lambda"}
        disk = {k: params.pop(k) for k in list(params) if k in disk_keys}
        if isinstance(params.get("seed_states"), str):
            try:
                params["seed_states"] = json.loads(params["seed_states"])
            except json.JSONDecodeError as e:
                raise ValueError(f"seed_states: not valid JSON ({e})") from e
        return cls.model_validate({**params, "disk": disk})


def describe_validation_error(err, flat: bool = True) -> str:
    """A pydantic ValidationError as one line naming each field and its limit. ``flat``: name the
    DISK settings as the flat transports spell them (``theta``), else as in the JSON body
    (``disk.theta``)."""
    parts = []
    for e in err.errors():
        loc = [str(x) for x in e.get("loc", ()) if not (flat and str(x) == "disk")]
        msg = e["msg"].removeprefix("Value error, ")
        field = ".".join(loc)
        parts.append(f"{field}: {msg} (got {e.get('input')!r})" if field else msg)
    return "; ".join(parts)


class ClientContext(BaseModel):
    """The client's own context: per sample, the past frames as base64 PNG and their ego motions."""

    model_config = ConfigDict(extra="forbid")

    frames: list[list[str]] = Field(..., min_length=1, description="[B][T] base64 PNG frames")
    poses: list[list[list[float]]] = Field(..., min_length=1, description="[B][T][3] ego motions (x, y, yaw deg)")


class RolloutBody(RolloutRequest):
    """``POST /v1/rollouts``: a rollout request, optionally with the client's own context."""

    context: Optional[ClientContext] = None
    stream: bool = Field(True, description="false: the whole rollout as one JSON document")
