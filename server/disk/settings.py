"""Settings in one place (pydantic-settings): read from ``DISK_*`` environment variables.

Transports (the Triton adapters, the gateway) and the CLI take their defaults from here.
"""

from __future__ import annotations

import hashlib
import re
from functools import lru_cache
from typing import Literal, cast

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from disk_client.protocol import MAX_BATCH, MAX_ROLLOUT_STEPS


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="DISK_", extra="ignore")

    model: Literal["tiny", "analytic", "epona"] = Field("tiny", description="world model by name")
    checkpoint: str | None = Field(None, description="a safetensors checkpoint (default: packaged weights)")
    device: str = Field("cpu", description="torch device: cpu, cuda, cuda:1, ...")
    threads: int | None = Field(None, ge=1, le=256, description="torch intra-op threads (default: torch's)")
    max_rollout_steps: int = Field(200, ge=1, le=MAX_ROLLOUT_STEPS, description="bound on rollout steps per request")
    max_batch: int = Field(16, ge=1, le=MAX_BATCH, description="bound on samples per request")
    weight_seed: int = Field(0, ge=0, lt=2**63, description="seed of random weights when no checkpoint exists")
    dtype: Literal["auto", "float32", "bfloat16"] = Field(
        "auto", description="Epona weights' dtype (auto: bfloat16 on CUDA, float32 on the CPU)"
    )
    compile: bool = Field(False, description="Epona: torch.compile the TrajDiT and VisDiT evaluations")
    calibration: str | None = Field(
        None,
        description="a calibration file of the calibrated step policies (fixed, teacache, magcache), made by "
        "disk calibrate (default: the one shipped for the model, where there is one)",
    )

    # -- the HTTP gateway
    backend: Literal["auto", "embedded", "triton"] = Field(
        "auto", description="auto: triton when triton_urls or triton_dns is set, else the embedded engine"
    )
    batching: bool = Field(
        True,
        description="embedded backend: concurrent rollouts advance together, one network call per diffusion "
        "step for all of them (off: they take turns step by step, and a rollout's outputs are bit for bit "
        "those of it run alone, also under concurrency)",
    )
    render_process: bool = Field(
        True,
        description="embedded backend: render scenario contexts (the synthetic world: numpy that holds the "
        "GIL) in a child process, so that the engine's torch calls do not wait for the GIL meanwhile (off: "
        "on a thread of the gateway)",
    )
    render_workers: int = Field(
        2,
        ge=1,
        le=64,
        description="embedded backend with render_process and batching: how many render processes, each "
        "rendering one request at a time, so that requests which arrive together (a batch's rollouts end "
        "together, and their clients come back together) render side by side and join the batch sooner "
        "(with batching off: one)",
    )
    render_timeout_s: float = Field(
        60.0,
        gt=0,
        le=3600,
        description="embedded backend: how long the render process may take to answer one request; one that "
        "does not answer in time is killed and started again once, and where the second does not either, "
        "the request is answered 503",
    )
    share_cores: bool = Field(
        True,
        description="embedded backend with batching: while a scenario context renders, the engine computes on "
        "one torch thread fewer than its own (at least one), leaving the render a core (off: its own count "
        "throughout)",
    )
    triton_urls: str = Field("", description="comma-separated Triton gRPC addresses (host:port)")
    triton_dns: str = Field(
        "", description="a DNS name and gRPC port (name:port, e.g. a headless Service) resolved to every Triton server"
    )
    triton_dns_interval_s: float = Field(5.0, gt=0, le=3600, description="triton_dns: seconds between re-resolutions")
    triton_probe_interval_s: float = Field(
        1.0, gt=0, le=60, description="triton backend: seconds between health probes of each server"
    )
    triton_probe_timeout_s: float = Field(
        1.0, gt=0, le=60, description="triton backend: a server that does not answer its probe within this is down"
    )
    api_keys: str = Field(
        "",
        description="comma-separated API keys, each plain or as sha256:<hex digest>; empty: no authentication",
        json_schema_extra={"secret": True},
    )
    max_concurrency: int = Field(4, ge=1, le=1024, description="rollouts in flight before 429")
    max_body_bytes: int = Field(16 * 2**20, ge=1024, le=2**30, description="largest accepted request body")
    sse_ping_s: float = Field(15.0, gt=0, le=3600, description="seconds between keep-alive comments of an SSE stream")
    # -- slow and hostile clients (the gateway): backpressure and connection limits
    stream_buffer_steps: int = Field(
        2,
        ge=1,
        le=64,
        description="rollout steps the embedded engine may run ahead of a client that reads its stream "
        "slower than they come; past it the rollout pauses (its batch goes on without it)",
    )
    send_timeout_s: float = Field(
        30.0,
        gt=0,
        le=3600,
        description="a stream whose client takes none of its bytes for this long is closed, its rollout "
        "cancelled and its slot freed (counted as errors of kind stalled)",
    )
    body_timeout_s: float = Field(
        30.0, gt=0, le=3600, description="seconds a client may take to send a request body (408 past it)"
    )
    max_body_bytes_in_flight: int = Field(
        64 * 2**20,
        ge=1024,
        le=2**34,
        description="request body bytes all clients together may have in the gateway's memory while "
        "bodies are read; a body that would pass it is answered 503 with Retry-After",
    )
    header_timeout_s: float = Field(
        10.0, gt=0, le=3600, description="seconds a client may take to send a request's headers (408 past it)"
    )
    max_header_bytes: int = Field(
        32 * 1024, ge=1024, le=2**24, description="largest request line and headers, in bytes (431 past it)"
    )
    max_connections: int = Field(
        1000, ge=1, le=1_000_000, description="connections the gateway keeps open at once (503 past it)"
    )
    keep_alive_s: float = Field(
        5.0, gt=0, le=3600, description="seconds an idle keep-alive connection is kept open between requests"
    )
    step_timeout_s: float = Field(
        300.0,
        gt=0,
        le=3600,
        description="triton backend: a server that streams no rollout step for this long has failed",
    )
    # -- sessions (the gateway; the Triton orchestrator when its model parameters leave them empty)
    session_url: str = Field(
        "",
        description="where sessions live: empty in memory (per process), redis://host:port/db in Redis "
        "(shared by gateway replicas)",
        json_schema_extra={"secret": True},
    )
    session_ttl_s: float = Field(
        600.0, gt=0, le=30 * 86400, description="a session expires this long after its last step"
    )
    max_sessions: int = Field(1024, ge=1, le=10_000_000, description="sessions kept (the least recently used go first)")
    session_timeout_s: float = Field(
        0.5,
        gt=0,
        le=60,
        description="how long one call of the session store (Redis) may take; one that does not answer "
        "opens the circuit breaker (session requests answered 503 at once for session_breaker_s)",
    )
    session_breaker_s: float = Field(
        5.0,
        gt=0,
        le=3600,
        description="seconds session requests are answered 503 without trying the store after it failed",
    )
    # -- driving sessions (WebSocket /v1/drive; their state in the session store above)
    drive_lease_s: float = Field(
        30.0,
        gt=0,
        le=3600,
        description="how long a driving session stays held by a connection that stopped answering (it renews "
        "the lease with every step and while it idles; another connection is refused 409 until then)",
    )
    max_drive_connections: int = Field(
        64, ge=1, le=100_000, description="WebSocket connections to /v1/drive a gateway holds before 429"
    )
    # -- tenants (with api_keys)
    max_sessions_per_key: int = Field(
        256, ge=1, le=10_000_000, description="sessions one API key keeps (its least recently used go first)"
    )
    max_concurrency_per_key: int = Field(
        0, ge=0, le=1024, description="rollouts one API key may have in flight before 429 (0: max_concurrency)"
    )
    metrics_key: str = Field(
        "",
        description="an API key that /metrics then requires (Authorization: Bearer KEY); empty: /metrics is public",
        json_schema_extra={"secret": True},
    )
    cors_origins: str = Field(
        "",
        description="comma-separated origins whose web pages may call the gateway (CORS); empty: none (no CORS headers); *: any",
    )
    host: str = Field("127.0.0.1", description="gateway listen address")
    port: int = Field(8080, ge=1, le=65535, description="gateway port")

    # -- logs and traces (disk.logs, disk.tracing; the gateway, the Triton orchestrator, disk triton)
    log_level: Literal["debug", "info", "warning", "error"] = Field("info", description="lowest level logged")
    log_format: Literal["json", "console"] = Field(
        "json", description="json: one JSON object per line (for log collectors); console: for people at a terminal"
    )
    otel_exporter: Literal["none", "otlp", "console"] = Field(
        "none",
        description="OpenTelemetry traces of the gateway (the otel extra): none (off), otlp (to otel_endpoint), "
        "console (spans printed to stdout)",
    )
    otel_endpoint: str = Field(
        "http://127.0.0.1:4318",
        description="OTLP/HTTP collector base URL (traces go to /v1/traces): the gateway's "
        "spans, and Triton's with triton_trace=opentelemetry",
    )
    otel_service_name: str = Field(
        "disk-gateway", min_length=1, max_length=100, description="service.name of the gateway's spans"
    )
    triton_sampling: Literal["per_branch", "per_evaluation"] = Field(
        "per_branch",
        description="the Triton orchestrator: per_branch sends each branch's whole sampling (its K diffusion "
        "steps, the controller with them) to the branch model in one request; per_evaluation sends one request "
        "per computed diffusion step, which Triton's dynamic batcher merges across concurrent rollouts",
    )
    branch_max_batch: int = Field(
        64,
        ge=1,
        le=4096,
        description="the Triton branch models (trajdit, visdit): the most samples one network call evaluates "
        "when concurrent rollouts' samplings share a diffusion step (their continuous batching); more wait for "
        "the next call of the same step",
    )
    branch_max_queue: int = Field(
        256,
        ge=1,
        le=100_000,
        description="the Triton branch models: the most requests (samplings and evaluations) one model instance "
        "holds at once; past it a request is refused with UNAVAILABLE naming this setting",
    )
    triton_log_file: str = Field(
        "", description="disk triton: append Triton's log (and its models') to this file; empty: to stderr"
    )
    triton_trace: Literal["off", "triton", "opentelemetry"] = Field(
        "off",
        description="disk triton: Triton's trace mode (triton: JSON to triton_trace_file; opentelemetry: to otel_endpoint)",
    )
    triton_trace_file: str = Field(
        "", description="disk triton: the trace file of triton_trace=triton (written at shutdown)"
    )
    triton_trace_rate: int = Field(1, ge=1, le=1_000_000, description="disk triton: trace one request in this many")

    @classmethod
    def secret_fields(cls) -> set[str]:
        """The settings whose values may hold a credential: never echoed in an error."""
        return {n for n, f in cls.model_fields.items() if cast(dict, f.json_schema_extra or {}).get("secret")}

    @property
    def triton_url_list(self) -> list[str]:
        return [u.strip() for u in self.triton_urls.split(",") if u.strip()]

    @field_validator("triton_dns")
    @classmethod
    def _check_dns(cls, v: str) -> str:
        v = v.strip()
        host, sep, port = v.rpartition(":")
        if v and not (sep and host and port.isdigit() and 1 <= int(port) <= 65535):
            raise ValueError(f"triton_dns: expected NAME:PORT with a port in [1, 65535], got {v!r}")
        return v

    def request_limits(self, context_frames: int | None = None) -> dict:
        """The validation context of a rollout request (``disk_client.protocol``): this server's limits."""
        out = {"max_rollout_steps": self.max_rollout_steps, "max_batch": self.max_batch}
        if context_frames is not None:
            out["context_frames"] = context_frames
        return out

    @property
    def cors_origin_list(self) -> list[str]:
        return [o.strip() for o in self.cors_origins.split(",") if o.strip()]

    @field_validator("api_keys")
    @classmethod
    def _check_digests(cls, v: str) -> str:
        if v and not any(k.strip() for k in v.split(",")):
            # "," or a blank would otherwise switch authentication off without a word
            raise ValueError(f"api_keys: {v!r} holds no key (leave it empty to run without authentication)")
        for k in (k.strip() for k in v.split(",")):
            if k.startswith("sha256:") and not re.fullmatch(r"[0-9a-fA-F]{64}", k[7:]):
                raise ValueError("api_keys: a sha256: entry needs 64 hex digits")
        return v

    @field_validator("session_url")
    @classmethod
    def _check_session_url(cls, v: str) -> str:
        from .sessions import check_session_url

        return check_session_url(v.strip())

    @property
    def api_key_digests(self) -> set[str]:
        """The SHA-256 hex digest of every accepted key (keys may be configured by digest only)."""
        out = set()
        for k in (k.strip() for k in self.api_keys.split(",")):
            if k:
                out.add(k[7:].lower() if k.startswith("sha256:") else key_digest(k))
        return out

    @property
    def resolved_backend(self) -> str:
        if self.backend == "auto":
            return "triton" if self.triton_url_list or self.triton_dns else "embedded"
        return self.backend


def key_digest(key: str) -> str:
    """What ``DISK_API_KEYS`` may hold instead of the key itself: ``sha256:`` + this."""
    return hashlib.sha256(key.encode()).hexdigest()


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    return Settings()
