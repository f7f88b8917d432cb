"""The wire contract of DISK-Serve, declared once: the names of the Triton models and tensors, the
request (the DISK settings, the summaries that seed a step, a rollout request on either transport:
the gateway's JSON body and Triton's flat request parameters) and the answers (the per-step event,
the summary event, the error event, the gateway's other answers). The server imports this module;
the gateway's OpenAPI document is generated from these models.

The defaults and the meaning of every DISK field are those of the controller contract
(``disk-algorithm.md``): theta = 0.01, W = 3, C_max = 4, eps = 1e-6, K = 100, gate
``trajectory_to_vision``, gamma = 0.5, lambda = 1.0, reuse ``hold``, policy ``disk``.

Every request model is strict (no string or boolean is coerced to a number, no number to a string),
refuses unknown keys, and bounds every number (floats finite). The service settings
(``disk.settings``) may bound ``steps`` and ``batch`` tighter (passed as the validation context); the
hard caps here bound the work any request can ask for before those are checked. Adding a DISK
setting is one field of :class:`DiskConfig`: both command lines, Triton's parameters and the
OpenAPI document derive from it.
"""

from __future__ import annotations

import json
import re
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator, model_validator
from pydantic_core import PydanticCustomError

from .errors import MAX_ERROR_CHARS, MAX_INPUT_CHARS, MAX_PROBLEMS, located, short

# -- wire names: the Triton orchestrator a client calls (the network models' tensors, which only
# the orchestrator and the branch models exchange, are the server's: disk.triton.protocol)
ROLLOUT_MODEL = "disk_rollout"

# disk_rollout (decoupled; one response per rollout step)
IN_FRAMES = "FRAMES"  # optional uint8 [B, T, H, W, 3]: the client's own context frames
IN_POSES = "POSES"  # optional fp32 [B, T, 3]: the client's own context ego motions
OUT_FRAMES = "FRAMES"  # uint8 [B, H, W, 3]
OUT_TRAJECTORY = "TRAJECTORY"  # fp32 [B, traj_len, 3]: the event's ``trajectory``
OUT_STEP = "STEP"  # BYTES [1]: JSON of the step's :class:`StepEvent` (without frames and trajectory)
OUT_TRACE = "TRACE"  # BYTES [1]: JSON of the step's :class:`StepTrace` (empty unless asked)

# disk_drive (decoupled, sequence batching: one response per request; a driving session held by a
# sequence: its first request (START) opens or attaches, its last (END) closes or leaves; the
# sequence id names the holder, request parameter "tenant" the namespace)
DRIVE_MODEL = "disk_drive"
IN_MESSAGE = "MESSAGE"  # BYTES [1, 1]: JSON of a drive message (DRIVE_MESSAGES; and "leave", "renew")
OUT_ANSWER = "ANSWER"  # BYTES [1, 1]: JSON of the answer (DriveOpened, a DriveEvent less frames and
# trajectory, DriveClosed or DriveError); a step's FRAMES [1, H, W, 3] and TRAJECTORY [1, n, 3] (n = 0
# without TrajDiT) travel beside it

# a rollout refused for its input (INVALID_ARG) starts with this; a streamed error carries no status
# code, so this is how a client tells "fix your request" from "the server failed"
INVALID_PREFIX = "invalid request: "

# the gateway's media types besides JSON
NDJSON = "application/x-ndjson"
SSE = "text/event-stream"

BRANCHES = ("trajectory", "vision")
# the step policies (disk.orchestration.policies): the paper's DISK, full compute, the baselines and the
# field's caches, and error_control (ours); ``fixed``, ``teacache`` and ``magcache`` read a calibration
Policy = Literal["disk", "none", "uniform", "fixed", "teacache", "magcache", "first_block", "error_control"]
CALIBRATED_POLICIES = ("fixed", "teacache", "magcache")
# the policies that measure something before they decide (a probe: a fraction of an evaluation)
PROBING_POLICIES = ("teacache", "first_block")
# the policies beside DISK that take threshold, max_run, keep_first and keep_last
ADAPTIVE_POLICIES = ("teacache", "magcache", "first_block", "error_control")
BUDGET_POLICIES = ("fixed", "error_control")
# how a skipped step forms its velocity: a forecast in t of order 0 (hold), 1 (linear) or 2 (taylor2)
# from the sample's last computed velocities
Reuse = Literal["hold", "linear", "taylor2"]
REUSE_ORDER = {"hold": 0, "linear": 1, "taylor2": 2}
# the reuse rule of a policy whose request leaves it out (the others: hold): each policy's best at
# about DISK's cost on the tiny model (docs/policies.md)
POLICY_REUSE: dict[str, str] = {
    "fixed": "linear",
    "teacache": "linear",
    "magcache": "linear",
    "error_control": "taylor2",
}
# the policies whose skipped steps are the reuse rule's forecast, which the corrector can correct
# (none never skips; first_block's skipped steps are the network's cheap path)
CORRECTED_POLICIES = ("disk", "uniform", "fixed", "teacache", "magcache", "error_control")
# the corrector of a policy whose request leaves it out (the others: off): on where it measured
# better at about DISK's cost on the tiny model (docs/notes/2026-12-24-corrector.md)
POLICY_CORRECTOR: dict[str, bool] = {"fixed": True, "error_control": True}
# the settings only some policies read (any other policy refuses them), and which
POLICY_SETTINGS: dict[str, tuple[str, ...]] = {
    "uniform_steps": ("uniform",),
    "budget": BUDGET_POLICIES,
    "threshold": ADAPTIVE_POLICIES,
    "max_run": ADAPTIVE_POLICIES,
    "keep_first": ("fixed", *ADAPTIVE_POLICIES),
    "keep_last": ("fixed", *ADAPTIVE_POLICIES),
}
# trajectory_to_vision: the paper's gate (the trajectory's sigma_i forces vision compute); the
# others forward only some parts of that sigma (see disk.orchestration.controller.GATE_FLAGS)
Gate = Literal["trajectory_to_vision", "none", "trajectory_to_vision_warmup_stall", "trajectory_to_vision_cap"]

# hard caps of the wire format (the settings' own bounds stay within them)
MAX_DIFFUSION_STEPS = 1000
MAX_ROLLOUT_STEPS = 10_000
MAX_BATCH = 1024
MAX_CONTEXT_FRAMES = 64
MAX_SEED = 2**62
MAX_START_STEP = 2**31 - 1
MAX_POSE_ABS = 1e4  # |x| m, |y| m, |yaw| deg of a context ego motion
MAX_ID_CHARS = 128  # session_id
MAX_NAME_CHARS = 64  # scenario

STRICT = ConfigDict(extra="forbid", strict=True, populate_by_name=True)


class WireModel(BaseModel):
    """Strict, closed: unknown keys are refused in one problem per object (however many there are:
    a body of a million unknown keys costs one error, not a million)."""

    model_config = STRICT

    @model_validator(mode="before")
    @classmethod
    def _unknown_keys(cls, data: Any) -> Any:
        if isinstance(data, dict):
            known = cls._known_keys()
            unknown = [k for k in data if k not in known]
            if unknown:
                names = ", ".join(short(k) for k in unknown[:MAX_PROBLEMS])
                more = f" and {len(unknown) - MAX_PROBLEMS} more" if len(unknown) > MAX_PROBLEMS else ""
                raise PydanticCustomError(
                    "unknown_field",
                    "unknown field{s} {names}{more} (allowed: {allowed})",
                    {
                        "s": "s" if len(unknown) > 1 else "",
                        "names": names,
                        "more": more,
                        "allowed": ", ".join(sorted(known)),
                    },
                )
        return data

    @classmethod
    def _known_keys(cls) -> set:
        keys = set()
        for name, f in cls.model_fields.items():
            keys.add(f.alias or name)
            if cls.model_config.get("populate_by_name"):
                keys.add(name)
        return keys


Ratio = Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False)]
PoseValue = Annotated[float, Field(ge=-MAX_POSE_ABS, le=MAX_POSE_ABS, allow_inf_nan=False)]
Count = Annotated[int, Field(ge=0, le=MAX_DIFFUSION_STEPS)]


class DiskConfig(WireModel):
    """The DISK settings of one rollout (the same for both branches)."""

    model_config = ConfigDict(**STRICT, frozen=True)

    policy: Policy = Field(
        "disk",
        description="disk: the DISK controller (the paper's); none: every step computed; uniform: N evenly "
        "spaced computed steps; fixed: a calibrated schedule of budget steps; teacache, magcache, first_block: "
        "the field's caches; error_control: skip runs set by a step-size controller on the reuse rule's error",
    )
    reuse: Reuse = Field(
        "hold",
        description="how a skipped step forms its velocity: the cached one (hold), extrapolated in t from "
        "the last two (linear) or the last three (taylor2) computed velocities; default: hold for disk, none, "
        "uniform and first_block, the policy's own for the others (error_control taylor2; fixed, teacache and "
        "magcache linear)",
    )
    corrector: bool = Field(
        False,
        description="after a skip run, integrate the skipped steps again with the polynomial through the "
        "fresh velocity and the reuse rule's nodes (a predictor-corrector: no extra evaluation); policies "
        + ", ".join(CORRECTED_POLICIES)
        + "; default: on for "
        + " and ".join(p for p, on in POLICY_CORRECTOR.items() if on)
        + ", off for the others (disk: the paper's)",
    )
    diffusion_steps: int = Field(100, ge=1, le=MAX_DIFFUSION_STEPS, description="K, diffusion steps per branch")
    theta: float = Field(
        0.01, ge=0.0, le=10.0, allow_inf_nan=False, description="relative tolerance of the smoothness test"
    )
    warmup: int = Field(3, ge=0, le=MAX_DIFFUSION_STEPS, description="W, warm-up steps (<= K; default min(3, K))")
    max_skips: int = Field(4, ge=0, le=MAX_DIFFUSION_STEPS, description="C_max, most consecutive skips")
    eps: float = Field(1e-6, ge=0.0, le=1.0, allow_inf_nan=False, description="stall threshold")
    gamma: float = Field(0.5, ge=0.0, le=10.0, allow_inf_nan=False, description="warm-up seeding gain")
    lambda_: float = Field(
        1.0, ge=0.0, le=100.0, allow_inf_nan=False, alias="lambda", description="threshold seeding gain"
    )
    gate: Gate = Field(
        "trajectory_to_vision",
        description="trajectory_to_vision (the paper's): the trajectory's "
        "sigma forces vision compute; none; or a variant forwarding only part of it",
    )
    uniform_steps: int | None = Field(
        None,
        ge=1,
        le=MAX_DIFFUSION_STEPS,
        description="policy uniform: computed steps per branch (<= K; default K // 2)",
    )

    budget: int | None = Field(
        None,
        ge=1,
        le=MAX_DIFFUSION_STEPS,
        description="policies fixed and error_control: network evaluations per branch and rollout step (<= K; "
        "fixed computes exactly this many, error_control at most this many); default: the policy's own",
    )
    threshold: float | None = Field(
        None,
        ge=0.0,
        le=100.0,
        allow_inf_nan=False,
        description="teacache: bound on the accumulated rescaled input change; magcache: on the accumulated "
        "magnitude-ratio error; first_block: on the relative change of the first block's residual; "
        "error_control: the local error tolerance; default: the policy's own",
    )
    max_run: int | None = Field(
        None,
        ge=0,
        le=MAX_DIFFUSION_STEPS,
        description="teacache, magcache, first_block, error_control: the longest run of skipped steps; "
        "default: the policy's own",
    )
    keep_first: int | None = Field(
        None,
        ge=1,
        le=MAX_DIFFUSION_STEPS,
        description="fixed, teacache, magcache, first_block, error_control: the first steps always computed "
        "(<= K); default: the policy's own",
    )
    keep_last: int | None = Field(
        None,
        ge=0,
        le=MAX_DIFFUSION_STEPS,
        description="fixed, teacache, magcache, first_block, error_control: the last steps always computed "
        "(<= K); default: the policy's own",
    )

    @model_validator(mode="before")
    @classmethod
    def _default_warmup(cls, data: Any) -> Any:
        # the default W = 3 stands for min(3, K): with K < 3 every step is a warm-up step either way
        if isinstance(data, dict) and "warmup" not in data:
            k = data.get("diffusion_steps")
            if type(k) is int and 1 <= k < 3:
                data = {**data, "warmup": k}
        # the default reuse rule is the policy's own (hold, the paper's, for disk, none and uniform)
        # (a policy that is not a string is the field's own error below, not a lookup here)
        policy = data.get("policy") if isinstance(data, dict) else None
        if isinstance(data, dict) and "reuse" not in data and isinstance(policy, str) and policy in POLICY_REUSE:
            data = {**data, "reuse": POLICY_REUSE[data["policy"]]}
        if (
            isinstance(data, dict)
            and "corrector" not in data
            and isinstance(policy, str)
            and policy in POLICY_CORRECTOR
        ):
            data = {**data, "corrector": POLICY_CORRECTOR[policy]}
        return data

    @field_validator("warmup", "uniform_steps", "budget", "keep_first", "keep_last")
    @classmethod
    def _at_most_k(cls, v: int | None, info: ValidationInfo) -> int | None:
        k = info.data.get("diffusion_steps")
        if v is not None and k is not None and v > k:
            raise ValueError(f"must be <= diffusion_steps ({k})")
        return v

    @model_validator(mode="after")
    def _settings_of_the_policy(self) -> DiskConfig:
        # a setting the chosen policy does not read is refused, never silently ignored
        for name, policies in POLICY_SETTINGS.items():
            if getattr(self, name) is not None and self.policy not in policies:
                raise located(name, f"policy {self.policy} does not take it (policies: {', '.join(policies)})")
        if self.corrector and self.policy not in CORRECTED_POLICIES:
            raise located(
                "corrector", f"policy {self.policy} does not take it (policies: {', '.join(CORRECTED_POLICIES)})"
            )
        first, last = self.keep_first or 0, self.keep_last or 0
        if first + last > self.diffusion_steps:
            raise located("keep_last", f"keep_first + keep_last must be <= diffusion_steps ({self.diffusion_steps})")
        if self.budget is not None and first + last > self.budget:
            raise located("budget", f"must be >= keep_first + keep_last ({first + last})")
        return self

    @property
    def reuse_order(self) -> int:
        """The order q of the reuse rule's forecast (hold 0, linear 1, taylor2 2)."""
        return REUSE_ORDER[self.reuse]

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
        for name in ("budget", "threshold", "max_run", "keep_first", "keep_last"):
            if getattr(self, name) is not None:
                out[name] = getattr(self, name)
        if self.corrector or POLICY_CORRECTOR.get(self.policy):  # where it is on or not the default
            out["corrector"] = self.corrector
        return out

    @classmethod
    def from_trace_config(cls, cfg: dict) -> DiskConfig:
        return cls.model_validate(cfg)


class BranchSummary(WireModel):
    """s_s^(b) of one sample: compute / skip counts, compute ratio and safety ratio rho."""

    compute: Count
    skip: Count
    compute_ratio: Ratio
    safety_ratio: Ratio
    tolerance: float | None = Field(
        None,
        gt=0.0,
        le=1e6,
        allow_inf_nan=False,
        description="policy error_control: the seeded tolerance of the next rollout step (absent otherwise)",
    )


class SeedState(WireModel):
    """What seeds a sample's next rollout step: the last step's summaries of both branches.

    It travels with requests (a session's next request passes it back) so that seeding works
    whichever server instance runs the next request.
    """

    trajectory: BranchSummary | None = Field(
        None,
        description="absent where the step ran no trajectory branch (a driven step with predict_trajectory off): "
        "beta is then the vision's safety ratio alone",
    )
    vision: BranchSummary

    @property
    def beta(self) -> float:
        rho = [s.safety_ratio for s in (self.vision, self.trajectory) if s is not None]
        return max(rho)


# a float on Triton's flat transport travels as a decimal string (request parameters hold only
# integers, booleans and strings): this is the only spelling parsed, for float fields only
_DECIMAL = re.compile(r"[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?|[+-]?(inf|infinity|nan)", re.IGNORECASE)
_FLAT_FLOATS = {"theta", "eps", "gamma", "lambda", "lambda_", "threshold"}


class RolloutRequest(WireModel):
    """A rollout request of a transport (Triton's ``disk_rollout``, the gateway): where the context
    comes from, how long to roll out, the noise seed, the DISK settings, the session and tracing.

    Either a built-in scenario (``scenario_seed``, optionally a ``scenario`` preset) or the client's
    own context (frames and poses passed as tensors beside the request) is used.
    """

    steps: int = Field(
        1,
        ge=1,
        json_schema_extra={"maximum": MAX_ROLLOUT_STEPS},
        description="rollout steps (at most the server's max_rollout_steps)",
    )
    seed: int = Field(0, ge=0, lt=MAX_SEED, description="noise seed of sample 0; sample b uses seed + b")
    batch: int = Field(
        1,
        ge=1,
        json_schema_extra={"maximum": MAX_BATCH},
        description="samples of a built-in scenario (at most the server's max_batch)",
    )
    scenario_seed: int | None = Field(None, ge=0, lt=MAX_SEED, description="world scene of sample 0 (+b)")
    scenario: str | None = Field(
        None, min_length=1, max_length=MAX_NAME_CHARS, description="a scenario preset (GET /v1/scenarios)"
    )
    session_id: str | None = Field(None, min_length=1, max_length=MAX_ID_CHARS)
    seed_states: list[SeedState] | None = Field(
        None,
        max_length=MAX_BATCH,
        description="explicit seeding, one per sample (compute + skip = diffusion_steps)",
    )
    start_step: int = Field(0, ge=0, le=MAX_START_STEP, description="rollout step index of the first step (noise)")
    trace: bool = False
    trace_sample: int = Field(0, ge=0, lt=MAX_BATCH, description="the sample whose trace is returned (< batch)")
    disk: DiskConfig = Field(default_factory=DiskConfig)

    # the server's own limits come in the validation context (``Settings.request_limits``); without
    # one, the hard caps of the wire format apply
    @field_validator("steps")
    @classmethod
    def _steps_limit(cls, v: int, info: ValidationInfo) -> int:
        most = (info.context or {}).get("max_rollout_steps", MAX_ROLLOUT_STEPS)
        if v > most:
            raise ValueError(f"must be <= {most} (max_rollout_steps)")
        return v

    @field_validator("batch")
    @classmethod
    def _batch_limit(cls, v: int, info: ValidationInfo) -> int:
        most = (info.context or {}).get("max_batch", MAX_BATCH)
        if v > most:
            raise ValueError(f"must be <= {most} (max_batch)")
        return v

    @model_validator(mode="after")
    def _seed_states_match_k(self) -> RolloutRequest:
        k = self.disk.diffusion_steps
        for b, state in enumerate(self.seed_states or ()):
            for branch in BRANCHES:
                s = getattr(state, branch)
                if s is not None and s.compute + s.skip != k:
                    raise located(
                        f"seed_states[{b}].{branch}",
                        f"compute + skip must equal diffusion_steps ({k}), got {s.compute} + {s.skip}",
                    )
        return self

    @classmethod
    def from_flat(cls, params: dict, context: dict | None = None) -> RolloutRequest:
        """From flat key/values (Triton request parameters): DISK settings sit beside the others;
        ``seed_states`` is a JSON string; a float setting is a decimal string or an integer."""
        params = dict(params)
        if "disk" in params:  # flat: the DISK settings are parameters of their own
            raise ValueError(
                "disk: unknown field (on this transport the DISK settings are request parameters "
                "of their own: theta, warmup, ...)"
            )
        disk_keys = set(DiskConfig.model_fields) | {"lambda"}
        disk = {k: params.pop(k) for k in list(params) if k in disk_keys}
        for k, v in disk.items():
            if k in _FLAT_FLOATS and isinstance(v, str) and len(v) <= 64 and _DECIMAL.fullmatch(v.strip()):
                disk[k] = float(v)
        if isinstance(params.get("seed_states"), str):
            try:
                params["seed_states"] = json.loads(params["seed_states"])
            except (json.JSONDecodeError, RecursionError) as e:
                raise ValueError(f"seed_states: not valid JSON ({str(e)[:MAX_INPUT_CHARS]})") from e
        return cls.model_validate({**params, "disk": disk}, context=context)


class ClientContext(WireModel):
    """The client's own context: per sample, the past frames as base64 PNG and their ego motions.

    Validated with ``context={"max_batch": B, "context_frames": T}`` (the gateway does), the counts
    are checked against the server's limits before any entry is, so a body of wrong entries costs
    at most B x T x 4 problems."""

    frames: list[
        Annotated[
            list[
                Annotated[str, Field(json_schema_extra={"contentEncoding": "base64", "contentMediaType": "image/png"})]
            ],
            Field(min_length=1, max_length=MAX_CONTEXT_FRAMES),
        ]
    ] = Field(..., min_length=1, max_length=MAX_BATCH, description="[B][T] base64 PNG frames of the model's frame size")
    poses: list[
        Annotated[
            list[Annotated[list[PoseValue], Field(min_length=3, max_length=3)]],
            Field(min_length=1, max_length=MAX_CONTEXT_FRAMES),
        ]
    ] = Field(..., min_length=1, max_length=MAX_BATCH, description="[B][T][3] ego motions (x m, y m, yaw deg)")

    @model_validator(mode="before")
    @classmethod
    def _counts_first(cls, data: Any, info: ValidationInfo) -> Any:
        limits = info.context or {}
        if not isinstance(data, dict) or "context_frames" not in limits:
            return data
        t, most = limits["context_frames"], limits.get("max_batch", MAX_BATCH)
        for key in ("frames", "poses"):
            rows = data.get(key)
            if not isinstance(rows, list):
                continue
            if len(rows) > most:
                raise located(key, f"at most {most} samples (max_batch), got {len(rows)}")
            for b, row in enumerate(rows):
                if isinstance(row, list) and len(row) != t:
                    raise located(f"{key}[{b}]", f"expected {t} frames, got {len(row)}")
        return data


# the fields a client context replaces (a context is the alternative to a built-in scenario)
SCENARIO_FIELDS = ("batch", "scenario", "scenario_seed")


class RolloutBody(RolloutRequest):
    """``POST /v1/rollouts``: a rollout request, optionally with the client's own context."""

    context: ClientContext | None = Field(None, description="the client's own context instead of a scenario")
    stream: bool = Field(True, description="false: the whole rollout as one JSON document")

    @model_validator(mode="after")
    def _context_or_scenario(self) -> RolloutBody:
        if self.context is not None:
            clash = conflicting_scenario_fields(self)
            if clash:
                raise located(
                    "context",
                    f"cannot be combined with {', '.join(clash)} (a context replaces the "
                    "built-in scenario; its batch is the number of samples it holds)",
                )
        return self


def conflicting_scenario_fields(req: RolloutRequest) -> list[str]:
    """The scenario fields a request sets (refused together with a client context)."""
    return [f for f in SCENARIO_FIELDS if f in req.model_fields_set and getattr(req, f) is not None]


def json_value_bound(max_batch: int, context_frames: int) -> int:
    """An upper bound on the commas of any JSON body within the limits (top-level and DISK keys, and
    per sample its context frames, their poses and a seed state), checked before a body is parsed:
    the parse of a body of a million tiny values costs seconds however small each problem is."""
    return 512 + max_batch * (6 * context_frames + 32)


# -- the answers: one event per rollout step, the summary, the error ------------------------------
class ByBranch(BaseModel):
    """Per branch values, also readable as ``values["vision"]``."""

    def __getitem__(self, branch: str):
        if branch not in BRANCHES:
            raise KeyError(branch)
        return getattr(self, branch)


class BranchCounts(ByBranch):
    """One number per sample for each branch."""

    trajectory: list[int]
    vision: list[int]


class BranchDecisions(ByBranch):
    trajectory: list[str] = Field(..., description="per sample one C (computed) / S (skipped) per diffusion step")
    vision: list[str]


class BranchMeans(ByBranch):
    trajectory: float
    vision: float


class StepTrace(BaseModel):
    """The trace of one streamed step (``disk-algorithm.md`` schema): the config and the step entry
    of the request's ``trace_sample``; a client assembles a whole trace from these."""

    config: dict[str, Any]
    step: dict[str, Any]


class StepEvent(BaseModel):
    """One rollout step, for every sample of the request (the SSE / NDJSON ``frame`` event, an entry
    of a non-streamed answer's ``steps``, and Triton's ``STEP`` output, whose ``frames`` and
    ``trajectory`` travel as tensors beside it)."""

    step: int = Field(..., description="rollout step index")
    batch: int
    session_id: str | None = None
    warmup: list[int] = Field(..., description="per sample W_s used by this step")
    theta: list[float] = Field(..., description="per sample theta_s used by this step")
    beta: list[float] = Field(..., description="per sample beta_s of this step (seeds the next)")
    seed_states: list[SeedState] = Field(
        ..., description="per sample the summaries of this step: pass them back as seed_states"
    )
    evaluations: BranchCounts = Field(..., description="network evaluations per sample")
    probes: BranchCounts | None = Field(
        None,
        description="policies teacache and first_block: partial network calls per sample (a probe costs a "
        "fraction of an evaluation: teacache's the first block's input modulation, first_block's the first block)",
    )
    decisions: BranchDecisions
    gate_triggers: list[int] = Field(..., description="per sample the vision steps the gate forced")
    network_calls: dict[str, int] = Field(default_factory=dict, description="network calls of the batch")
    timings: dict[str, float] = Field(default_factory=dict, description="seconds per component")
    frames: list[str] | None = Field(
        None,
        description="per sample the generated frame as base64 PNG (gateway; a tensor on Triton)",
        json_schema_extra={"items": {"contentEncoding": "base64", "contentMediaType": "image/png"}},
    )
    trajectory: list[list[list[float]]] | None = Field(
        None,
        description="per sample 15 predicted poses [x m, y m, yaw deg] relative to the current frame "
        "(gateway; a tensor on Triton)",
    )
    trace: StepTrace | None = Field(None, description="when the request set trace")


class SummaryEvent(BaseModel):
    """The end of a rollout (the ``summary`` event, a non-streamed answer's ``summary``)."""

    steps: int
    mean_evaluations_per_step: BranchMeans | None = None
    seed_states: list[SeedState] | None = Field(None, description="the last step's summaries")


class ErrorEvent(BaseModel):
    """A rollout that failed midway (the ``error`` event; the stream ends with it)."""

    kind: str = Field(..., description="backend: the server went away; sessions; internal")
    message: str = Field(..., max_length=MAX_ERROR_CHARS)
    steps_streamed: int


class RolloutResult(BaseModel):
    """A non-streamed rollout (``"stream": false``)."""

    steps: list[StepEvent]
    summary: SummaryEvent


# the names of the streamed events and what each carries
EVENTS: dict[str, type[BaseModel]] = {"frame": StepEvent, "summary": SummaryEvent, "error": ErrorEvent}


def summarize(steps: list[StepEvent]) -> SummaryEvent:
    """The summary event of the streamed steps."""
    if not steps:
        return SummaryEvent(steps=0)
    mean = {
        b: sum(sum(getattr(s.evaluations, b)) / len(getattr(s.evaluations, b)) for s in steps) / len(steps)
        for b in BRANCHES
    }
    return SummaryEvent(
        steps=len(steps), mean_evaluations_per_step=BranchMeans(**mean), seed_states=steps[-1].seed_states
    )


# -- driving: a closed-loop session over one WebSocket (``/v1/drive``) -----------------------------
# The client opens a session (a scenario or its own context), then sends one plan per rollout step:
# the ego's next ``traj_len`` poses relative to the current frame, of which the first is executed
# (VisDiT renders the frame it leads to, and it enters the context window). The server keeps the
# session's state (the latent context window, the seeding) in its session store, so a session
# survives a disconnect until its TTL and any gateway replica sharing the store can take the next
# step. Each message is one JSON object with a ``type``; every answer too.
MAX_PLAN_POSES = 64  # the wire's cap; the model's traj_len is what a step must send
MAX_PLAN_ABS = 200.0  # |x| m, |y| m, |yaw| deg of a planned pose (the model's pose range bounds the first)
PlanValue = Annotated[float, Field(ge=-MAX_PLAN_ABS, le=MAX_PLAN_ABS, allow_inf_nan=False)]
PlanPose = Annotated[list[PlanValue], Field(min_length=3, max_length=3)]


class DriveOpen(WireModel):
    """Open a new session: where its context comes from (a built-in scene, or the client's own
    context of one sample), the noise seed, the DISK settings, and whether TrajDiT still runs."""

    type: Literal["open"]
    session_id: str | None = Field(
        None, min_length=1, max_length=MAX_ID_CHARS, description="the id to open (default: one the server makes)"
    )
    seed: int = Field(0, ge=0, lt=MAX_SEED, description="noise seed")
    scenario_seed: int | None = Field(None, ge=0, lt=MAX_SEED, description="world scene (default: seed)")
    scenario: str | None = Field(
        None, min_length=1, max_length=MAX_NAME_CHARS, description="a scenario preset (GET /v1/scenarios)"
    )
    context: ClientContext | None = Field(
        None, description="the client's own context of one sample instead of a scene (such a drive is not scored)"
    )
    predict_trajectory: bool = Field(
        True,
        description="run TrajDiT too, and return its prediction beside the plan (false: the vision branch alone; "
        "no trajectory flags reach the gate, and beta is the vision's safety ratio alone)",
    )
    disk: DiskConfig = Field(default_factory=DiskConfig)

    @model_validator(mode="after")
    def _context_or_scenario(self) -> DriveOpen:
        if self.context is not None:
            if len(self.context.frames) != 1:
                raise located("context.frames", f"a drive has one sample, got {len(self.context.frames)}")
            clash = [f for f in ("scenario", "scenario_seed") if getattr(self, f) is not None]
            if clash:
                raise located("context", f"cannot be combined with {', '.join(clash)} (a context replaces the scene)")
        return self


class DriveAttach(WireModel):
    """Take up a session opened before (on this or another connection that has left it)."""

    type: Literal["attach"]
    session_id: str = Field(..., min_length=1, max_length=MAX_ID_CHARS)


class DriveStep(WireModel):
    """One rollout step: the plan, ``traj_len`` poses [x m, y m, yaw deg] relative to the current
    frame (cumulative, as TrajDiT predicts them); its first pose is the motion executed."""

    type: Literal["step"]
    plan: list[PlanPose] = Field(..., min_length=1, max_length=MAX_PLAN_POSES)


class DriveClose(WireModel):
    """End the session: it is deleted, and a drive of a scene is scored."""

    type: Literal["close"]


DRIVE_MESSAGES: dict[str, type[WireModel]] = {
    "open": DriveOpen,
    "attach": DriveAttach,
    "step": DriveStep,
    "close": DriveClose,
}


class DriveOpened(BaseModel):
    """The session is this connection's: what a step must send, and where it stands."""

    type: Literal["opened"] = "opened"
    session_id: str
    step: int = Field(..., description="the index of the next rollout step")
    traj_len: int = Field(..., description="poses per plan")
    pose_range: list[list[float]] = Field(
        ..., description="[[min, max] of x m, y m, yaw deg]: the executed (first) pose must lie within it"
    )
    motion: list[float] = Field(
        ..., description="the last executed ego motion [x m, y m, yaw deg] (the context's last, before any step)"
    )
    scored: bool = Field(..., description="whether closing scores the drive (a scene's drive)")
    predict_trajectory: bool = Field(..., description="whether TrajDiT runs (its prediction in every frame)")
    disk: DiskConfig = Field(..., description="the session's DISK settings (those it was opened with)")
    ttl_s: float = Field(..., description="the session expires this long after its last step")


class DriveEvent(StepEvent):
    """One driven step: the rollout step's event (its ``trajectory`` is TrajDiT's own prediction,
    absent with predict_trajectory off) and the plan that was executed."""

    type: Literal["frame"] = "frame"
    plan: list[list[float]] = Field(..., description="the plan of this step, as sent")


class DriveScore(BaseModel):
    """The driven path scored against the scene's ground truth (:mod:`disk.world.scoring`)."""

    no_collision: float
    drivable_area: float
    drivable_area_ok: float
    progress: float
    comfort: float
    ttc: float
    pdms: float
    scored_steps: int = Field(..., description="the steps scored: all, or those the scene still holds")


class DriveClosed(BaseModel):
    type: Literal["closed"] = "closed"
    session_id: str
    steps: int = Field(..., description="rollout steps driven")
    path: list[list[float]] = Field(..., description="the driven path: poses relative to the start frame")
    score: DriveScore | None = Field(None, description="a scene's drive only")


class DriveError(BaseModel):
    """A message refused (the connection stays open unless ``status`` is 401) or a step failed."""

    type: Literal["error"] = "error"
    status: int = Field(..., description="as HTTP would say it: 400, 401, 404, 409, 413, 422, 429, 503")
    error: ErrorDetail


# -- the gateway's answers (what its OpenAPI document promises) ---------------------------------
class ErrorDetail(BaseModel):
    kind: str = Field(
        ..., description="unauthorized, unsupported_media_type, too_large, invalid, busy, backend, unavailable, ..."
    )
    message: str = Field(..., max_length=MAX_ERROR_CHARS, description="names the field and the limit")


class ErrorBody(BaseModel):
    error: ErrorDetail


class Health(BaseModel):
    status: Literal["ok"]


class Readiness(BaseModel):
    ready: bool
    backend: str


class CameraInfo(BaseModel):
    image_size: list[int] = Field(..., min_length=2, max_length=2, description="[H, W]")
    intrinsics: list[list[float]] = Field(..., description="3 x 3 pinhole matrix")
    rotation: list[list[float]] = Field(..., description="3 x 3, world to camera")
    position: list[float] = Field(..., description="camera position in the ego frame, m")


class ScenarioInfo(BaseModel):
    scenarios: list[str]
    splits: dict[str, list[int]] = Field(..., description="[first, last] scene seed of each split")
