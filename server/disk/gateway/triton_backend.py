"""The gateway's Triton backend (:class:`TritonBackend`, behind the interface of
:mod:`disk.gateway.backends`): gRPC streaming to ``disk_rollout`` with tritonclient's asyncio client,
over one or several Triton servers (a static list, or found by DNS): fewest active rollouts first,
health probes on channels of their own, a server that is down is skipped, and a rollout that failed
before its first frame is retried on another server."""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import socket
import threading
import time
from collections.abc import AsyncGenerator, Awaitable, Callable, Iterable
from dataclasses import dataclass
from typing import Any

from disk_client import protocol as wire
from disk_client.protocol import RolloutRequest, SeedState
from disk_client.step import Step

from ..logs import clear_context, current_request_id, get_logger
from ..service_rules import Cancelled, InvalidRequest, choose_seed_states
from ..sessions import MemorySessionStore, SessionStore
from ..tracing import trace_parameters
from ..triton import protocol as P
from .backends import Backend, BackendFailure, BackendUnavailable


def _flat_settings(req: RolloutRequest, seed_states: list[SeedState] | None) -> dict:
    """The request as the flat settings of ``disk_rollout`` (the DISK settings beside the others)."""
    fields = set(RolloutRequest.model_fields) - {"disk", "seed_states"}  # not a RolloutBody's extras
    # only what the client set: the server's defaults are the same, and a client context must not
    # arrive with scenario fields (the orchestrator refuses that combination)
    flat = req.model_dump(include=fields, exclude_none=True, exclude_unset=True)
    flat.update(req.disk.model_dump(by_alias=True, exclude_none=True))
    if seed_states is not None:
        flat["seed_states"] = [s.model_dump() for s in seed_states]
    return flat


# -- the Triton backend --------------------------------------------------------------------------

log = get_logger("disk.gateway.backends")  # structured: key=value fields, the request id bound

# gRPC's reconnect back-off between connection attempts of a channel, capped: its default grows to
# 120 s, after which a restarted server was found only up to minutes later (0.5 s to 25 s seen)
RECONNECT_BACKOFF_MS = {"initial": 100, "min": 100, "max": 1000}
CHANNEL_ARGS = [
    # tritonclient's own defaults: no bound on message sizes; no keepalive pings (Triton answers
    # pings more frequent than its policy allows with GOAWAY)
    ("grpc.max_send_message_length", 2**31 - 1),
    ("grpc.max_receive_message_length", 2**31 - 1),
    *((f"grpc.{k}_reconnect_backoff_ms", v) for k, v in RECONNECT_BACKOFF_MS.items()),
]


def _first_line(e: BaseException, limit: int = 300) -> str:
    text = str(e).strip().splitlines()
    return (text[0] if text else type(e).__name__)[:limit]


def _cancelling() -> bool:
    """Whether the running task itself is being cancelled (a CancelledError can also come out of a
    gRPC call whose channel was closed, which is a failure of the server, not a cancellation)."""
    task = asyncio.current_task()
    if task is None:
        return False
    cancelling = getattr(task, "cancelling", None)  # Python 3.11+; on 3.10 every CancelledError counts
    return cancelling() > 0 if cancelling is not None else True


def dns_resolver(name_port: str) -> Callable[[], Awaitable[list[str]]]:
    """A resolver for :class:`TritonBackend`: every address of ``name`` (e.g. a Kubernetes headless
    Service, one A record per ready pod) as ``host:port``."""
    host, sep, port = name_port.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise ValueError(f"triton_dns: expected NAME:PORT, got {name_port!r}")

    async def resolve() -> list[str]:
        infos = await asyncio.get_running_loop().getaddrinfo(host, int(port), type=socket.SOCK_STREAM)
        return sorted({f"[{a[0]}]:{port}" if fam == socket.AF_INET6 else f"{a[0]}:{port}" for fam, *_, a in infos})

    return resolve


@dataclass(eq=False)
class _Channel:
    """A gRPC channel to one server and the streams on it. A channel is never closed under a
    stream: one retired (the server came back, or left the pool) closes when its last stream ends."""

    client: Any
    streams: int = 0
    retired: bool = False


@dataclass(eq=False)
class TritonServerState:
    url: str
    static: bool = True  # named in triton_urls (kept), or found by discovery (dropped when it goes)
    up: bool | None = None  # None: not probed yet (a candidate; a failure fails over)
    reason: str = "not probed yet"
    failures: int = 0  # health probes failed in a row
    active: int = 0
    channel: _Channel | None = None


class TritonBackend(Backend):
    """Rollouts over Triton servers.

    - **Spreading**: a rollout goes to the server with the fewest active rollouts (ties in turn), and
      is counted against it before anything is awaited, so simultaneous requests spread.
    - **Health**: a monitor probes every server every ``probe_interval_s`` (server and
      ``disk_rollout`` ready) on a short-lived channel of its own, never on the channel the streams
      use; ``probe_failures`` probes in a row that fail or go unanswered within ``probe_timeout_s``
      (a dead or hung server) mark it down. States are logged on change and exported as
      ``disk_gateway_backend_up{server}``. A stream that breaks with UNAVAILABLE or sends no step
      within ``step_timeout_s`` marks its server down at once.
    - **Recovery**: a server found up again gets a fresh channel for new streams (no gRPC reconnect
      back-off to wait out; the back-off is capped at 1 s anyway), so a restarted server is used again
      within ``probe_interval_s + probe_timeout_s`` (2 s by default). While every server is thought
      down, a request or ``/readyz`` probes them all at once.
    - **Failures**: a rollout that fails before its first frame is retried on another server; no
      server left: :class:`BackendUnavailable` (503). A stream that fails midway raises
      :class:`BackendFailure` naming the server (an ``error`` event; 502 for a non-streamed rollout).
    - **Cancellation**: a rollout the server cancelled (the orchestrator's final response is a
      CANCELLED error, :data:`disk.triton.protocol.CANCELLED_PREFIX`) raises
      :class:`~disk.orchestration.Cancelled`: no failover, the server is not marked down.
    - **Discovery**: ``resolver`` (a callable returning ``host:port`` addresses, or a coroutine
      function; :func:`dns_resolver` for a headless Service) is asked every ``resolve_interval_s``;
      servers it adds join the pool, servers it no longer lists leave it (their streams in flight
      finish). A failing resolver keeps the pool as it was.
    """

    name = "triton"
    drive_problem = None  # driving sessions: sequences of disk_drive (disk.gateway.triton_drive)
    sessions: SessionStore  # always a store (a memory one unless given)

    def __init__(
        self,
        urls: Iterable[str] = (),
        sessions: SessionStore | None = None,
        step_timeout_s: float = 300.0,
        probe_interval_s: float = 1.0,
        probe_timeout_s: float = 1.0,
        probe_failures: int = 2,
        resolver: Callable[[], Any] | None = None,
        resolve_interval_s: float = 5.0,
    ) -> None:
        urls = list(dict.fromkeys(urls))
        if not urls and resolver is None:
            raise ValueError("triton_urls: at least one Triton address is needed (or triton_dns)")
        import tritonclient.grpc.aio as grpcaio

        self._aio = grpcaio
        self.servers: dict[str, TritonServerState] = {u: TritonServerState(u) for u in urls}
        self.sessions = sessions if sessions is not None else MemorySessionStore()
        self.step_timeout_s = step_timeout_s  # a server that sends no step for this long has failed
        self.probe_interval_s = probe_interval_s
        self.probe_timeout_s = probe_timeout_s
        self.probe_failures = probe_failures  # failed probes in a row that mark an up server down
        self.resolver = resolver
        self.resolve_interval_s = resolve_interval_s
        self._loop: asyncio.AbstractEventLoop | None = None
        self._monitor_task: asyncio.Task | None = None
        self._tasks: set = set()  # channels being closed
        self._turn = 0

    # -- state -------------------------------------------------------------------------------
    @property
    def urls(self) -> list[str]:
        return list(self.servers)

    @property
    def active(self) -> dict[str, int]:
        return {u: s.active for u, s in self.servers.items()}

    def server_states(self) -> dict[str, bool | None]:
        return {u: s.up for u, s in self.servers.items()}

    def _set_state(self, server: TritonServerState, up: bool, reason: str) -> None:
        was, server.reason = server.up, reason
        if was is up:
            return
        server.up = up
        self.events.server_state(server.url, up)
        if up:
            log.info("Triton server up", server=server.url, reason=reason)
            if was is False:
                self._retire_channel(server)  # new streams on a fresh channel: no back-off to wait out
        else:
            log.warning("Triton server down", server=server.url, reason=reason)

    # -- the event loop, the monitor ---------------------------------------------------------
    def _bind_loop(self) -> None:
        """Channels and the monitor belong to the running event loop (grpc.aio channels are bound to
        the loop they were made in)."""
        loop = asyncio.get_running_loop()
        if loop is not self._loop:
            self._loop, self._monitor_task = loop, None
            for s in self.servers.values():
                s.channel = None
        if self._monitor_task is None or self._monitor_task.done():
            self._monitor_task = loop.create_task(self._monitor(), name="disk-triton-monitor")

    async def start(self) -> None:
        self._bind_loop()

    async def _monitor(self) -> None:
        clear_context()  # started from whichever request came first: its lines are no part of it
        next_resolve = 0.0
        while True:
            try:
                if self.resolver is not None and time.monotonic() >= next_resolve:
                    next_resolve = time.monotonic() + self.resolve_interval_s
                    await self._resolve()
                await self.probe_all()
            except asyncio.CancelledError:
                raise
            except Exception:  # noqa: BLE001 - the monitor keeps going
                log.exception("Triton health monitor")
            await asyncio.sleep(self.probe_interval_s)

    async def _resolve(self) -> None:
        try:
            assert self.resolver is not None  # the monitor resolves only with a resolver
            got = self.resolver()
            if inspect.isawaitable(got):
                got = await asyncio.wait_for(got, max(2.0, self.probe_timeout_s))
            found = list(dict.fromkeys(str(u) for u in got))
        except Exception as e:  # noqa: BLE001 - keep the pool as it is
            log.warning("Triton discovery failed, keeping the pool", servers=len(self.servers), error=_first_line(e))
            return
        for u in found:
            if u not in self.servers:
                self.servers[u] = TritonServerState(u, static=False)
                log.info("Triton server discovered", server=u)
        for u, s in list(self.servers.items()):
            if not s.static and u not in found:
                del self.servers[u]
                self._retire_channel(s)
                log.info("Triton server left the pool (its rollouts finish there)", server=u, active=s.active)
                self.events.server_left(u)

    async def probe_all(self) -> None:
        await asyncio.gather(*(self._probe(s) for s in list(self.servers.values())))

    async def _probe(self, server: TritonServerState) -> bool:
        """One health probe on a channel of its own, closed afterwards."""
        client = self._aio.InferenceServerClient(server.url, channel_args=CHANNEL_ARGS)

        async def check() -> str | None:
            if not await client.is_server_ready():
                return "server not ready"
            if not await client.is_model_ready(wire.ROLLOUT_MODEL):  # its rollout model must be loaded too
                return f"model {wire.ROLLOUT_MODEL} not ready"
            return None

        try:
            problem = await asyncio.wait_for(check(), self.probe_timeout_s)
        except asyncio.TimeoutError:
            problem = f"no answer to the health probe within {self.probe_timeout_s:g} s"
        except Exception as e:  # noqa: BLE001 - any failure means not ready
            problem = f"health probe failed: {_first_line(e)}"
        finally:
            with contextlib.suppress(Exception):
                await client.close()
        if problem is None:
            server.failures = 0
            self._set_state(server, True, "health probe passed")
            return True
        server.failures += 1
        if server.up is True and server.failures < self.probe_failures:
            # one slow answer on a loaded machine is not a dead server: it stays up for now
            log.info(
                "Triton server failed a health probe (not down yet)",
                server=server.url,
                failures=server.failures,
                down_after=self.probe_failures,
                problem=problem,
            )
        else:
            self._set_state(server, False, problem)
        return False

    async def ready(self) -> bool:
        self._bind_loop()
        if any(s.up for s in self.servers.values()):
            return True
        # none known up: ask them all now (a restarted server is found without waiting a round)
        servers = list(self.servers.values())
        return bool(servers) and any(await asyncio.gather(*(self._probe(s) for s in servers)))

    # -- channels ----------------------------------------------------------------------------
    def _open(self, server: TritonServerState) -> _Channel:
        if server.channel is None:
            server.channel = _Channel(self._aio.InferenceServerClient(server.url, channel_args=CHANNEL_ARGS))
        server.channel.streams += 1
        return server.channel

    def _release(self, channel: _Channel) -> None:
        channel.streams -= 1
        if channel.retired and channel.streams == 0:
            self._close_later(channel)

    def _retire_channel(self, server: TritonServerState, channel: _Channel | None = None) -> None:
        """New streams to ``server`` get a fresh channel (``channel``: only if it is still the one)."""
        if channel is not None and server.channel is not channel:
            return
        channel, server.channel = server.channel, None
        if channel is not None:
            channel.retired = True
            if channel.streams == 0:
                self._close_later(channel)

    def _close_later(self, channel: _Channel) -> None:
        async def close():
            with contextlib.suppress(Exception):
                await channel.client.close()

        if self._loop is None or self._loop.is_closed():
            return
        task = self._loop.create_task(close())
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    # -- rollouts ----------------------------------------------------------------------------
    def _pick(self, exclude: list[str]) -> TritonServerState | None:
        """The server for the next rollout, counted against it at once (no await in between, so
        requests arriving together see each other's choice)."""
        servers = [s for u, s in self.servers.items() if u not in exclude and s.up is not False]
        if not servers:
            return None
        n, turn = len(servers), self._turn
        best = min(range(n), key=lambda i: (servers[i].active, (i - turn) % n))
        self._turn += 1
        servers[best].active += 1
        return servers[best]

    async def stream(
        self, req, frames, poses, cancelled: threading.Event, tenant: str = ""
    ) -> AsyncGenerator[Step, None]:
        self._bind_loop()
        stored = None
        if req.seed_states is None and req.session_id is not None:
            stored = await self.sessions.aget(req.session_id, tenant)  # SessionsUnavailable: 503
        seed_states = choose_seed_states(req, req.batch if frames is None else frames.shape[0], stored)
        # the gateway owns its sessions (kept per tenant above): the orchestrator is sent none, so it
        # neither reads nor writes its own store for this request (an id of one API key must not
        # reach another's state through it); the id goes back on every step
        flat = _flat_settings(req.model_copy(update={"session_id": None}), seed_states)
        tried: list[str] = []
        notes: list[str] = []
        probed = False
        while True:
            server = self._pick(tried)
            if server is None:
                rest = [s for u, s in self.servers.items() if u not in tried]
                if probed or not rest:
                    break
                probed = True  # every server left is thought down: ask them now
                await asyncio.gather(*(self._probe(s) for s in rest))
                for s in rest:
                    if not s.up:
                        tried.append(s.url)
                        notes.append(f"{s.url} (down: {s.reason})")
                continue
            tried.append(server.url)
            got_frame = False
            channel = None
            try:
                channel = self._open(server)
                async for step in self._stream_one(server, channel, flat, frames, poses, cancelled):
                    got_frame = True
                    if req.session_id is not None:
                        await self.sessions.aput(req.session_id, step.event.seed_states, tenant)
                        step.event.session_id = req.session_id
                    yield step
                return
            except BackendFailure as e:  # failover only before the first frame
                if got_frame:
                    raise
                notes.append(str(e))
                log.warning(
                    "failover: the rollout failed before its first frame (another server takes it if one is left)",
                    server=server.url,
                    error=_first_line(e),
                )
                self.events.failover(server.url, str(e))
            finally:
                server.active -= 1
                if channel is not None:
                    self._release(channel)
        raise BackendUnavailable(f"no Triton server could run the rollout: {'; '.join(notes) or 'no server known'}")

    async def _stream_one(self, server, channel, flat, frames, poses, cancelled) -> AsyncGenerator[Step, None]:
        """One rollout on one server. Every failure of the server comes out as
        :class:`BackendFailure` naming it (and new streams to it get a fresh channel); refused input
        as :class:`InvalidRequest`; a rollout the server cancelled (its final response a CANCELLED
        error) as :class:`Cancelled`, as the embedded backend reports a cancelled rollout."""
        from disk_client.triton import RolloutError, astream_rollout

        url = server.url
        flat = {**flat, **trace_parameters()}  # the trace context, when the gateway traces (disk.tracing)
        steps = astream_rollout(channel.client, flat, frames, poses, request_id=current_request_id() or "")
        try:
            while True:
                try:
                    step = await asyncio.wait_for(steps.__anext__(), self.step_timeout_s)
                except StopAsyncIteration:
                    return
                except asyncio.TimeoutError:
                    reason = f"no rollout step within {self.step_timeout_s:g} s"
                    self._set_state(server, False, reason)
                    self._retire_channel(server, channel)
                    raise BackendFailure(f"Triton at {url}: {reason}") from None
                except asyncio.CancelledError:
                    if _cancelling():
                        raise
                    self._retire_channel(server, channel)
                    raise BackendFailure(f"Triton at {url}: the stream was cut off (its channel closed)") from None
                except RolloutError as e:
                    if e.invalid:
                        raise InvalidRequest(str(e).removeprefix(wire.INVALID_PREFIX)) from e
                    if str(e).startswith(P.CANCELLED_PREFIX):
                        # Triton cancelled the request and the orchestrator stopped it: nothing is
                        # wrong with the server (it stays up, its channel is kept, no failover)
                        log.info("rollout cancelled on the Triton server", server=url, error=_first_line(e))
                        raise Cancelled(f"Triton at {url}: {e}") from e
                    if e.status:  # the stream broke (a gRPC status), not the rollout on the server
                        self._retire_channel(server, channel)
                    if e.status == "UNAVAILABLE":
                        self._set_state(server, False, _first_line(e))
                    raise BackendFailure(f"Triton at {url}: {e}") from e
                except Exception as e:  # noqa: BLE001 - whatever broke, it broke on this server
                    self._retire_channel(server, channel)
                    raise BackendFailure(f"Triton at {url}: {type(e).__name__}: {_first_line(e)}") from e
                yield step  # the client library's typed event (its trace on it) and the tensors
                if cancelled.is_set():
                    raise Cancelled("the client went away")
        finally:
            with contextlib.suppress(Exception):
                await steps.aclose()  # cancels the rollout on the server if it is still running

    def drive_session(self, owner: str, tenant: str):
        from .triton_drive import TritonDriveSession

        return TritonDriveSession(self, tenant)

    async def close(self) -> None:
        task, self._monitor_task = self._monitor_task, None
        if task is not None and not task.done():
            task.cancel()
            with contextlib.suppress(BaseException):
                await task
        for s in self.servers.values():
            channel, s.channel = s.channel, None
            if channel is not None:
                with contextlib.suppress(Exception):
                    await channel.client.close()
        if self._tasks:
            await asyncio.gather(*self._tasks, return_exceptions=True)
