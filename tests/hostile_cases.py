"""Bad rollout requests, shared by the HTTP battery (tests/gateway/test_hostile.py) and the gRPC battery
(tests/triton_serving/test_triton.py): each with the field path its error must name and, where there is one, the
limit it must state.

A case is written in the gateway's JSON spelling (DISK settings under ``disk``); :func:`flat` turns
it into Triton's request parameters (DISK settings beside the others, lists and objects as JSON,
floats as decimal strings: what ``disk_client.triton.parameters`` sends), where a DISK setting is
named without ``disk.``. Cases that only one transport can express are marked.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional

NAN, INF = float("nan"), float("inf")
K = 100  # the default diffusion_steps


def summary(compute=50, skip=None, compute_ratio=None, safety_ratio=0.1, **extra):
    skip = K - compute if skip is None else skip
    cr = compute / K if compute_ratio is None and isinstance(compute, int) else compute_ratio
    return {"compute": compute, "skip": skip, "compute_ratio": cr, "safety_ratio": safety_ratio, **extra}


def state(**kw):
    return {"trajectory": summary(), "vision": summary(**kw)}


@dataclass
class Case:
    body: dict
    needle: str  # the field path (gateway spelling), with what follows it
    limit: Optional[str] = None  # must appear in the message too
    only: Optional[str] = None  # "http" or "grpc"
    status: int = 422
    name: str = field(default="")

    @property
    def flat_needle(self) -> str:
        return self.needle.replace("disk.", "", 1) if self.needle.startswith("disk.") else self.needle


INT_FIELDS = ["steps", "seed", "batch", "scenario_seed", "start_step", "trace_sample",
              "disk.diffusion_steps", "disk.warmup", "disk.max_skips", "disk.uniform_steps"]
FLOAT_FIELDS = {"disk.theta": 10, "disk.eps": 1, "disk.gamma": 10, "disk.lambda": 100}


def put(path: str, value: Any) -> dict:
    if path.startswith("disk."):
        return {"disk": {path[5:]: value}}
    return {path: value}


def cases() -> list[Case]:
    out: list[Case] = []
    add = out.append
    # -- strict types: no string, boolean, float or container is taken for an integer
    for f in INT_FIELDS:
        for v in ("2", True, 2.5, [1], {"a": 1}):
            add(Case(put(f, v), f"{f}: Input should be a valid integer"))
    # -- floats: strict, finite, bounded
    for f, hi in FLOAT_FIELDS.items():
        add(Case(put(f, "0.1"), f"{f}: Input should be a valid number", only="http"))  # Triton's float spelling
        add(Case(put(f, True), f"{f}: Input should be a valid number"))
        add(Case(put(f, [0.1]), f"{f}: Input should be a valid number"))
        add(Case(put(f, NAN), f"{f}: Input should be a finite number"))
        add(Case(put(f, INF), f"{f}: Input should be a finite number"))
        add(Case(put(f, -INF), f"{f}: Input should be a finite number"))
        add(Case(put(f, -1), f"{f}: Input should be greater than or equal to 0", "(got -1)"))
        add(Case(put(f, hi + 0.5), f"{f}: Input should be less than or equal to {hi}"))
    # -- booleans: strict
    for f, where in (("trace", None), ("stream", "http")):
        for v in (1, 0, "true", "false"):
            add(Case({f: v}, f"{f}: Input should be a valid boolean", only=where))
        add(Case({f: None}, f"{f}: Input should be a valid boolean", only="http"))  # Triton drops a None
    # -- bounds (the hard caps of the model, and the server's settings: max_rollout_steps 200, max_batch 16)
    bounds = [
        ({"steps": 0}, "steps: Input should be greater than or equal to 1"),
        ({"steps": -1}, "steps: Input should be greater than or equal to 1"),
        ({"steps": 201}, "steps: must be <= 200", None),
        ({"steps": 10_001}, "steps: must be <= 200 (max_rollout_steps)", "(got 10001)"),
        ({"seed": -1}, "seed: Input should be greater than or equal to 0"),
        ({"seed": 2**62}, "seed: Input should be less than 4611686018427387904"),
        ({"batch": 0}, "batch: Input should be greater than or equal to 1"),
        ({"batch": 17}, "batch: must be <= 16"),
        ({"batch": 1025}, "batch: must be <= 16 (max_batch)", "(got 1025)"),
        ({"scenario_seed": -1}, "scenario_seed: Input should be greater than or equal to 0"),
        ({"scenario_seed": 2**62}, "scenario_seed: Input should be less than"),
        ({"start_step": -1}, "start_step: Input should be greater than or equal to 0"),
        ({"start_step": 2**31}, "start_step: Input should be less than or equal to 2147483647"),
        ({"trace_sample": -1}, "trace_sample: Input should be greater than or equal to 0"),
        ({"trace_sample": 1}, "trace_sample: must be in [0, 0]"),
        ({"trace_sample": 1024}, "trace_sample: Input should be less than 1024"),
        ({"disk": {"diffusion_steps": 0}}, "disk.diffusion_steps: Input should be greater than or equal to 1"),
        ({"disk": {"diffusion_steps": 1001}}, "disk.diffusion_steps: Input should be less than or equal to 1000"),
        ({"disk": {"warmup": -1}}, "disk.warmup: Input should be greater than or equal to 0"),
        ({"disk": {"warmup": 101}}, "disk.warmup: must be <= diffusion_steps (100)", "(got 101)"),
        ({"disk": {"warmup": 1001}}, "disk.warmup: Input should be less than or equal to 1000"),
        ({"disk": {"diffusion_steps": 10, "warmup": 11}}, "disk.warmup: must be <= diffusion_steps (10)"),
        ({"disk": {"max_skips": -1}}, "disk.max_skips: Input should be greater than or equal to 0"),
        ({"disk": {"max_skips": 1001}}, "disk.max_skips: Input should be less than or equal to 1000"),
        ({"disk": {"uniform_steps": 0}}, "disk.uniform_steps: Input should be greater than or equal to 1"),
        ({"disk": {"uniform_steps": 101}}, "disk.uniform_steps: must be <= diffusion_steps (100)"),
        ({"disk": {"diffusion_steps": 10, "uniform_steps": 11}}, "disk.uniform_steps: must be <= diffusion_steps (10)"),
    ]
    for b, n, *rest in bounds:
        add(Case(b, n, *rest))
    add(Case({"steps": 2**70}, "steps: must be <= 200", only="http"))  # no int64 carries it to Triton
    add(Case({"seed": 2**64}, "seed: Input should be less than", only="http"))
    # -- strings and choices
    for b, n in [
        ({"session_id": ""}, "session_id: String should have at least 1 character"),
        ({"session_id": "x" * 129}, "session_id: String should have at most 128 characters"),
        ({"session_id": 5}, "session_id: Input should be a valid string"),
        ({"scenario": ""}, "scenario: String should have at least 1 character"),
        ({"scenario": "moon"}, "scenario: "),
        ({"scenario": "x" * 65}, "scenario: String should have at most 64 characters"),
        ({"scenario": 7}, "scenario: Input should be a valid string"),
        ({"disk": {"policy": "fast"}}, "disk.policy: Input should be 'disk', 'none', 'uniform', 'fixed', 'teacache', 'magcache', 'first_block' or 'error_control'"),
        ({"disk": {"policy": 1}}, "disk.policy: Input should be 'disk', 'none', 'uniform', 'fixed', 'teacache', 'magcache', 'first_block' or 'error_control'"),
        ({"disk": {"reuse": "cubic"}}, "disk.reuse: Input should be 'hold', 'linear' or 'taylor2'"),
        ({"disk": {"gate": "both"}}, "disk.gate: Input should be 'trajectory_to_vision', 'none', "),
    ]:
        add(Case(b, n))
    add(Case({"disk": {"gate": None}}, "disk.gate: Input should be", only="http"))
    add(Case({"disk": 5}, "disk: Input should be an object (got 5)", only="http"))
    add(Case({"disk": "x"}, "disk: unknown field", only="grpc"))  # flat: "disk" is no parameter
    # -- seed_states: bounded counts summing to K, ratios in [0, 1], strict, closed
    for b, n in [
        ({"seed_states": [1]}, "seed_states[0]: Input should be "),  # an object (JSON) / a valid dictionary
        # the trajectory summary may be left out (a driven step without TrajDiT has none), the vision's not
        ({"seed_states": [{}]}, "seed_states[0].vision: Field required"),
        ({"seed_states": [{"trajectory": summary()}]}, "seed_states[0].vision: Field required"),
        ({"seed_states": [{**state(), "gate": 1}]}, "seed_states[0]: unknown field 'gate'"),
        ({"seed_states": [state(extra=1)]}, "seed_states[0].vision: unknown field 'extra'"),
        ({"seed_states": [state(compute=-1, skip=101)]}, "seed_states[0].vision.compute: Input should be greater than or equal to 0"),
        ({"seed_states": [state(compute=1001, skip=0)]}, "seed_states[0].vision.compute: Input should be less than or equal to 1000"),
        ({"seed_states": [state(compute="50", skip=50, compute_ratio=0.5)]}, "seed_states[0].vision.compute: Input should be a valid integer"),
        ({"seed_states": [state(compute=True, skip=99, compute_ratio=0.01)]}, "seed_states[0].vision.compute: Input should be a valid integer"),
        ({"seed_states": [state(compute=50, skip=20)]}, "seed_states[0].vision: compute + skip must equal diffusion_steps (100), got 50 + 20"),
        ({"seed_states": [state(safety_ratio=1.5)]}, "seed_states[0].vision.safety_ratio: Input should be less than or equal to 1"),
        ({"seed_states": [state(safety_ratio=-0.5)]}, "seed_states[0].vision.safety_ratio: Input should be greater than or equal to 0"),
        ({"seed_states": [state(safety_ratio=1e300)]}, "seed_states[0].vision.safety_ratio: Input should be less than or equal to 1"),
        ({"seed_states": [state(safety_ratio=NAN)]}, "seed_states[0].vision.safety_ratio: Input should be a finite number"),
        ({"seed_states": [state(safety_ratio=INF)]}, "seed_states[0].vision.safety_ratio: Input should be a finite number"),
        ({"seed_states": [state(safety_ratio="0.5")]}, "seed_states[0].vision.safety_ratio: Input should be a valid number"),
        ({"seed_states": [state(safety_ratio=True)]}, "seed_states[0].vision.safety_ratio: Input should be a valid number"),
        ({"seed_states": [state(compute_ratio=2.0)]}, "seed_states[0].vision.compute_ratio: Input should be less than or equal to 1"),
        ({"seed_states": [state(), state()]}, "seed_states: expected 1 entries (one per sample), got 2"),
        ({"seed_states": [state()], "disk": {"diffusion_steps": 20}}, "seed_states[0].trajectory: compute + skip must equal diffusion_steps (20)"),
    ]:
        add(Case(b, n))
    # (over HTTP, so many entries are over the body's bound on JSON values: 413 before parsing)
    add(Case({"seed_states": [state()] * 1025}, "seed_states: List should have at most 1024 items", only="grpc"))
    add(Case({"seed_states": "notalist"}, "seed_states: Input should be a valid array", only="http"))
    add(Case({"seed_states": "notalist"}, "seed_states: not valid JSON", only="grpc"))
    # -- unknown keys, everywhere
    add(Case({"warp": 1}, "unknown field 'warp'"))
    add(Case({"Steps": 2}, "unknown field 'Steps'"))
    add(Case({"disk": {"warp": 1}}, "unknown field 'warp'"))
    add(Case({"context": {"frames": [["x"] * 10], "poses": [[[0, 0, 0]] * 10], "extra": 1}},
             "context: unknown field 'extra'", only="http"))
    add(Case({"context": 5}, "context: Input should be an object", only="http"))
    for c in out:
        c.name = c.needle
    return out


def flat(body: dict) -> dict:
    """A gateway body as Triton's flat request settings (before ``parameters``)."""
    out = {k: v for k, v in body.items() if k != "disk"}
    disk = body.get("disk")
    if isinstance(disk, dict):
        out.update(disk)
    elif "disk" in body:
        out["disk"] = disk
    return out
