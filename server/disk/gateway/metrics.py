"""Gateway metrics (prometheus-client, Prometheus naming), on the gateway's ``/metrics``."""

from __future__ import annotations

from collections.abc import Callable
from typing import get_args

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.core import GaugeMetricFamily

from disk_client.protocol import BRANCHES, Policy, StepEvent

LATENCY = (0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60, 120)
# the kinds of disk_gateway_errors_total: answered before the stream (invalid_header 400: a malformed
# X-Request-ID, unauthorized 401, too_large 413, invalid 422, busy 429, unavailable 503, internal
# 500), broken off midway (midway: in the stream; backend: 502 for a non-streamed rollout) and
# disconnected (the client went away)
ERROR_KINDS = (
    "invalid_header",
    "unauthorized",
    "too_large",
    "invalid",
    "busy",
    "unavailable",
    "internal",
    "midway",
    "backend",
    "disconnected",
    "stalled",
    "body_timeout",
    # driving sessions (/v1/drive)
    "unknown_session",
    "session_held",
    "session_exists",
    "no_session",
    "sessions",
    "unsupported",
)
RATIO = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)
# the values of the ``policy`` label: the request's step policies (DiskConfig.policy), a bounded set
POLICIES: tuple[str, ...] = get_args(Policy)
# the values of the ``decision`` label of disk_gateway_diffusion_steps_total
DECISIONS = ("computed", "skipped")


class BackendUp:
    """``disk_gateway_backend_up{server}``: 1 while a backend server passes its health probe, 0 while
    it is down or not probed yet; read from the backend at every scrape (servers that leave the pool
    leave the metric)."""

    def __init__(self, states: Callable[[], dict]) -> None:
        self.states = states

    def _family(self) -> GaugeMetricFamily:
        return GaugeMetricFamily(
            "disk_gateway_backend_up", "Backend server up (passes its health probe)", labels=["server"]
        )

    def describe(self):
        yield self._family()

    def collect(self):
        g = self._family()
        for server, up in sorted(self.states().items()):
            g.add_metric([server], 1.0 if up else 0.0)
        yield g


class GatewayMetrics:
    """The gateway's metrics, in one registry: requests, rollout steps, the backend's events and the
    driving sessions (one helper per family)."""

    def __init__(self, backend_states: Callable[[], dict] | None = None) -> None:
        self.registry = CollectorRegistry()
        if backend_states is not None:
            self.registry.register(BackendUp(backend_states))
        # each family exports its label values from the start (at 0), so rates and alerts see them
        # before the first event; registered in this order (the order of /metrics)
        self._request_metrics()
        self._step_metrics()
        self._error_metrics()
        self._backend_metrics()
        self._drive_metrics()

    def _request_metrics(self) -> None:
        """Rollout requests: duration, time to the first frame, frames sent, rollouts in flight."""
        r = self.registry
        self.duration = Histogram(
            "disk_gateway_request_duration_seconds", "Whole rollout request duration", buckets=LATENCY, registry=r
        )
        self.first_frame = Histogram(
            "disk_gateway_time_to_first_frame_seconds",
            "Time from request to the first frame",
            buckets=LATENCY,
            registry=r,
        )
        self.frames = Counter(
            "disk_gateway_frames_streamed_total", "Frames sent to clients (one per sample and step)", registry=r
        )
        self.active = Gauge("disk_gateway_active_rollouts", "Rollouts in flight", registry=r)

    def _step_metrics(self) -> None:
        """What the rollout steps did, by branch and step policy: skip ratio, diffusion steps, probes."""
        r = self.registry
        self.skip_ratio = Histogram(
            "disk_gateway_skip_ratio",
            "Skipped share of the diffusion steps per sample and rollout step, by branch and step policy",
            ["branch", "policy"],
            buckets=RATIO,
            registry=r,
        )
        # Diffusion steps by decision: computed (the step ran the branch network: one network
        # evaluation) or skipped (the step policy skipped it: no evaluation). One counter whose two
        # decisions partition the K steps of every sample and rollout step, so the skip ratio is one
        # metric (skipped / all) and the network evaluations are its decision="computed" series,
        # exactly: no second counter of the same fact to drift from it or to double the series. The
        # probes (partial calls of teacache and first_block) are disk_gateway_network_probes_total.
        self.diffusion_steps = Counter(
            "disk_gateway_diffusion_steps_total",
            "Diffusion steps by branch, decision and step policy (computed: the step made one network "
            "evaluation; skipped: the step policy skipped it, no evaluation)",
            ["branch", "decision", "policy"],
            registry=r,
        )
        # DEPRECATED (issue 29): the old name of disk_gateway_diffusion_steps_total, whose
        # decision="skipped" counted steps that were no network evaluation. Exported one more release
        # with the same labels and values, then removed; its name is not reused for another meaning.
        self.deprecated_evaluations = Counter(
            "disk_gateway_network_evaluations_total",
            "DEPRECATED: use disk_gateway_diffusion_steps_total; removed in the next release",
            ["branch", "decision", "policy"],
            registry=r,
        )
        self.probes = Counter(
            "disk_gateway_network_probes_total",
            "Probes by branch and step policy (partial network calls of policies teacache and first_block, "
            "each a fraction of an evaluation)",
            ["branch", "policy"],
            registry=r,
        )
        for b in BRANCHES:
            for p in POLICIES:
                self.skip_ratio.labels(branch=b, policy=p)
                self.probes.labels(branch=b, policy=p)
                for d in DECISIONS:
                    self.diffusion_steps.labels(branch=b, decision=d, policy=p)
                    self.deprecated_evaluations.labels(branch=b, decision=d, policy=p)

    def _error_metrics(self) -> None:
        """Errors by kind (:data:`ERROR_KINDS`)."""
        self.errors = Counter("disk_gateway_errors_total", "Errors by kind", ["kind"], registry=self.registry)
        for kind in ERROR_KINDS:
            self.errors.labels(kind=kind)

    def _backend_metrics(self) -> None:
        """What the backend reports (it calls failover / server_state / cancelled: see Backend.events)."""
        r = self.registry
        self.failovers = Counter(
            "disk_gateway_failovers_total",
            "Rollouts that failed on this server before their first frame (another server takes them if one is left)",
            ["server"],
            registry=r,
        )
        self.server_changes = Counter(
            "disk_gateway_backend_state_changes_total",
            "A backend server found up or down (against its last state)",
            ["server", "state"],
            registry=r,
        )
        self.cancellations = Counter(
            "disk_gateway_cancelled_rollouts_total",
            "Rollouts cancelled in the backend because their client went away",
            registry=r,
        )

    def _drive_metrics(self) -> None:
        """Driving sessions (WebSocket /v1/drive)."""
        r = self.registry
        self.drive_connections = Gauge(
            "disk_gateway_drive_connections", "WebSocket connections open on /v1/drive", registry=r
        )
        self.drive_sessions = Gauge(
            "disk_gateway_drive_sessions_held", "Driving sessions held by a connection of this gateway", registry=r
        )
        self.drive_step = Histogram(
            "disk_gateway_drive_step_seconds",
            "A driven step: from its plan received to its frame sent",
            buckets=LATENCY,
            registry=r,
        )
        self.drive_messages = Counter(
            "disk_gateway_drive_messages_total",
            "Messages of driving clients by type (open, attach, step, close) and outcome (ok, refused)",
            ["type", "outcome"],
            registry=r,
        )
        for t in ("open", "attach", "step", "close"):
            for outcome in ("ok", "refused"):
                self.drive_messages.labels(type=t, outcome=outcome)

    def observe_step(self, event: StepEvent, policy: Policy) -> None:
        """One rollout step (its wire event: a rollout's or a driven step's) of a request whose step
        policy is ``policy`` (its ``disk.policy``): one frame per sample."""
        self.frames.inc(event.batch)
        probes = event.probes  # only from the policies that probe
        for b in BRANCHES:
            counters = (self.diffusion_steps, self.deprecated_evaluations)  # the same values in both
            computed = [c.labels(branch=b, decision="computed", policy=policy) for c in counters]
            skipped = [c.labels(branch=b, decision="skipped", policy=policy) for c in counters]
            ratio = self.skip_ratio.labels(branch=b, policy=policy)
            for s, dec in zip(event.evaluations[b], event.decisions[b]):
                k = len(dec)
                if not k:  # the branch did not run (a driven step without TrajDiT)
                    continue
                for c in computed:
                    c.inc(s)
                for c in skipped:
                    c.inc(k - s)
                ratio.observe((k - s) / k)
            if probes is not None:
                self.probes.labels(branch=b, policy=policy).inc(sum(probes[b]))

    # -- the backend's events (disk.gateway.backends.BackendEvents)
    def failover(self, server: str, reason: str) -> None:
        self.failovers.labels(server=server).inc()

    def server_state(self, server: str, up: bool) -> None:
        self.server_changes.labels(server=server, state="up" if up else "down").inc()
        self.failovers.labels(server=server)  # exported (at 0) from the server's first state on

    def cancelled(self) -> None:
        self.cancellations.inc()

    def server_left(self, server: str) -> None:
        for metric, labels in (
            (self.failovers, [(server,)]),
            (self.server_changes, [(server, "up"), (server, "down")]),
        ):
            for values in labels:
                try:
                    metric.remove(*values)
                except KeyError:  # never exported with these labels
                    pass

    def render(self) -> bytes:
        return generate_latest(self.registry)
