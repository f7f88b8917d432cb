"""DISK metrics on Triton's ``:8002/metrics``, beside the ``nv_*`` series (Prometheus naming)."""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any, get_args

import triton_python_backend_utils as pb_utils  # only inside the Triton python backend

from disk_client.protocol import BRANCHES, Policy

STEP_BUCKETS = [0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0]
COMPONENTS = ("mst", "trajectory", "vision", "decode", "controller")
# the values of the ``policy`` label: the request's step policies (DiskConfig.policy), a bounded set
POLICIES: tuple[str, ...] = get_args(Policy)
# the values of the ``decision`` label of disk_diffusion_steps_total
DECISIONS = ("computed", "skipped")


def _families(owner: Any) -> tuple[Callable[[str, str, Any], Any], tuple[Any, Any, Any]]:
    """A maker of metric families kept on ``owner`` (they must outlive their metrics), and the kinds
    (counter, gauge, histogram)."""
    owner._families = []

    def make(name: str, description: str, kind: Any) -> Any:
        family = pb_utils.MetricFamily(name=name, description=description, kind=kind)
        owner._families.append(family)
        return family

    kinds = pb_utils.MetricFamily
    return make, (kinds.COUNTER, kinds.GAUGE, kinds.HISTOGRAM)


class RolloutMetrics:
    def __init__(self) -> None:
        F, (COUNTER, GAUGE, HISTOGRAM) = _families(self)
        # Diffusion steps by decision: computed (the step ran the branch network: one network
        # evaluation) or skipped (the step policy skipped it: no evaluation). The two decisions
        # partition the K steps of every sample and rollout step, so the skip ratio is one metric and
        # the network evaluations are its decision="computed" series (the gateway's
        # disk_gateway_diffusion_steps_total is the same scheme; probes: disk_network_probes_total).
        steps = F(
            "disk_diffusion_steps_total",
            "Diffusion steps by branch, decision and step policy (computed: the step made one network "
            "evaluation; skipped: the step policy skipped it, no evaluation)",
            COUNTER,
        )
        # DEPRECATED (issue 29): the old name of disk_diffusion_steps_total (its decision="skipped"
        # counted steps that were no network evaluation): the same labels and values one more
        # release, then removed; the name is not reused for another meaning
        deprecated = F(
            "disk_network_evaluations_total",
            "DEPRECATED: use disk_diffusion_steps_total; removed in the next release",
            COUNTER,
        )
        keys = [(b, d, p) for b in BRANCHES for d in DECISIONS for p in POLICIES]
        self.diffusion_steps = {
            (b, d, p): steps.Metric(labels={"branch": b, "decision": d, "policy": p}) for b, d, p in keys
        }
        self.deprecated_evals = {
            (b, d, p): deprecated.Metric(labels={"branch": b, "decision": d, "policy": p}) for b, d, p in keys
        }
        probes = F(
            "disk_network_probes_total",
            "Probes by branch and step policy (partial network calls of policies teacache and first_block, "
            "each a fraction of an evaluation)",
            COUNTER,
        )
        self.probes = {(b, p): probes.Metric(labels={"branch": b, "policy": p}) for b in BRANCHES for p in POLICIES}
        self.gate = F(
            "disk_gate_triggers_total",
            "Diffusion steps where the trajectory's safety flag forced vision compute",
            COUNTER,
        ).Metric(labels={})
        self.step_hist = F("disk_rollout_step_duration_seconds", "Duration of one rollout step", HISTOGRAM).Metric(
            labels={}, buckets=STEP_BUCKETS
        )
        comp = F("disk_component_duration_seconds", "Duration of one component within a rollout step", HISTOGRAM)
        self.components = {c: comp.Metric(labels={"component": c}, buckets=STEP_BUCKETS) for c in COMPONENTS}
        self.active_gauge = F("disk_active_rollouts", "Rollout requests in progress", GAUGE).Metric(labels={})
        req = F("disk_rollout_requests_total", "Rollout requests by outcome", COUNTER)
        self.requests = {o: req.Metric(labels={"outcome": o}) for o in ("ok", "invalid", "cancelled", "error")}
        self.steps = F("disk_rollout_steps_total", "Rollout steps completed", COUNTER).Metric(labels={})

    def step(self, result, seconds: float, policy: Policy) -> None:
        """One rollout step of a request whose step policy is ``policy`` (its ``disk.policy``)."""
        k = result.records["trajectory"].decisions.shape[0]
        for b in BRANCHES:
            computed = int(result.evaluations(b).sum())
            for counter in (self.diffusion_steps, self.deprecated_evals):  # the same values in both
                counter[(b, "computed", policy)].increment(computed)
                counter[(b, "skipped", policy)].increment(k * result.batch - computed)
            probes = int(result.probes(b).sum())
            if probes:
                self.probes[(b, policy)].increment(probes)
        self.gate.increment(int(result.gate_triggers().sum()))
        self.step_hist.observe(seconds)
        for c in COMPONENTS:
            self.components[c].observe(result.timings[f"{c}_s"])
        self.steps.increment(1)

    def active(self, delta: int) -> None:
        self.active_gauge.increment(delta)

    def request(self, outcome: str) -> None:
        self.requests[outcome].increment(1)


QUEUE_BUCKETS = [0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5]
BRANCH_OUTCOMES = ("ok", "invalid", "cancelled", "rejected", "error")


class BranchMetrics:
    """A branch model's (trajdit, visdit) continuous batching, labelled by ``model``. A metric update
    is a round trip to the Triton process, so the per-call counts are kept here and sent with each
    answered request (:meth:`outcome`), not per network call."""

    def __init__(self, model: str) -> None:
        F, (COUNTER, GAUGE, HISTOGRAM) = _families(self)
        labels = {"model": model}
        self._calls = F(
            "disk_branch_network_calls_total",
            "Network calls of a branch model (each evaluates the samples of every request in its batch at that step)",
            COUNTER,
        ).Metric(labels=labels)
        self._samples = F(
            "disk_branch_network_samples_total",
            "Samples the network calls of a branch model evaluated (over disk_branch_network_calls_total: the "
            "mean batch occupancy)",
            COUNTER,
        ).Metric(labels=labels)
        self._queue = F(
            "disk_branch_queue_seconds",
            "From a request's arrival at a branch model to its first turn in the batch",
            HISTOGRAM,
        ).Metric(labels=labels, buckets=QUEUE_BUCKETS)
        self._in_flight = F(
            "disk_branch_requests_in_flight", "Requests (samplings and evaluations) in a branch model's batch", GAUGE
        ).Metric(labels=labels)
        outcomes = F("disk_branch_requests_total", "Requests of a branch model by outcome", COUNTER)
        self._outcomes = {o: outcomes.Metric(labels={**labels, "outcome": o}) for o in BRANCH_OUTCOMES}
        cache = F("disk_cond_cache_total", "COND cache lookups and stores of a branch model", COUNTER)
        self._cache = {o: cache.Metric(labels={**labels, "outcome": o}) for o in ("hit", "miss", "store")}
        self._lock = threading.Lock()
        self._pending = [0, 0]  # calls, samples not sent yet

    def call(self, kind: str, samples: int, seconds: float) -> None:
        """One merged network call (the batcher's observer, on its thread): counted here."""
        with self._lock:
            self._pending[0] += 1
            self._pending[1] += samples

    def outcome(self, outcome: str) -> None:
        """A request answered: its outcome, and the calls counted since the last one."""
        with self._lock:
            calls, samples = self._pending
            self._pending = [0, 0]
        if calls:
            self._calls.increment(calls)
            self._samples.increment(samples)
        self._outcomes[outcome].increment(1)

    def queued(self, seconds: float) -> None:
        self._queue.observe(seconds)

    def in_flight(self, n: int) -> None:
        self._in_flight.set(n)

    def cache(self, outcome: str, n: int) -> None:
        self._cache[outcome].increment(n)
