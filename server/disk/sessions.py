"""Server-side session state: the last summaries of each session, to seed its next request.

A convenience only: responses carry the summaries and a request may pass them back explicitly
(which wins), so sessions keep working across server instances and restarts. Entries expire
``ttl_s`` after they were last written and at most ``max_sessions`` are kept (the least recently used
go first).

Two stores behind one interface, :class:`SessionStore`:

- :class:`MemorySessionStore`: in the process (the default; one gateway or one Triton server).
- :class:`RedisSessionStore`: in Redis (``session_url = redis://host:port/db``), shared by every
  gateway replica, so a session begun on one continues on another. The summaries are stored as the
  wire model (:class:`~disk_client.protocol.SeedState` as JSON). When Redis cannot be reached a session
  request fails with :class:`SessionsUnavailable` (the gateway answers 503); requests without a
  session never touch the store.

Tenants: each session lives in the namespace of a ``tenant`` (the gateway passes the digest of the
caller's API key; ``""`` without authentication), so an id that one key uses never reaches
another key's state, and each tenant keeps at most ``max_per_tenant`` sessions (its least recently
used go first), so one key cannot flush everyone's (found: 25 new sessions a second flushed the
default 1,024 in 41 s). Without a tenant only ``max_sessions`` bounds them.

A hung store: async callers (the gateway) go through :meth:`SessionStore.aget` / :meth:`aput`,
which run the store's calls on threads of its own (never the engine's), give each ``timeout_s``,
and after a failure answer :class:`SessionsUnavailable` at once for ``breaker_s`` (a circuit
breaker), so a Redis that stops answering costs the requests that name a session one short wait
each, and the others nothing. Measured before (issue 29): with Redis SIGSTOPped and one client
looping session requests, a 200-step rollout without a session took 223 s instead of 5.4 s,
because the store was called on the shared engine thread.

:func:`open_session_store` picks one from the settings.
"""

from __future__ import annotations

import asyncio
import json
import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

from pydantic import ValidationError

from disk_client.protocol import SeedState

log = logging.getLogger(__name__)


class SessionsUnavailable(RuntimeError):
    """The session store cannot be reached; the message says which and why, ``retry_after`` (seconds)
    when to try again."""

    def __init__(self, message: str, retry_after: float = 5.0) -> None:
        super().__init__(message)
        self.retry_after = retry_after


def scoped(tenant: str, session_id: str) -> str:
    """The store's key of ``session_id`` in ``tenant``'s namespace (ids of no tenant as they are)."""
    return f"{tenant}/{session_id}" if tenant else session_id


class BoundedStore:
    """Calls of a store that may block on the network (Redis), made bounded for async callers: each
    runs on the store's own threads (never the engine's) within ``timeout_s``, and after a failure
    every call is answered :class:`SessionsUnavailable` at once for ``breaker_s`` (a circuit
    breaker). The session store and the drive store (:mod:`disk.drive_store`) share it."""

    name = "store"

    def __init__(self, timeout_s: float = 2.0, breaker_s: float = 5.0) -> None:
        if timeout_s <= 0 or breaker_s <= 0:
            raise ValueError("timeout_s and breaker_s must be > 0")
        self.timeout_s, self.breaker_s = float(timeout_s), float(breaker_s)
        self._open_until = 0.0  # the breaker: calls fail at once until then (time.monotonic)
        self._pool: ThreadPoolExecutor | None = None  # the store's own threads (made at first use)
        self._pool_lock = threading.Lock()

    def available(self) -> bool:
        """Whether the store answers now (for ``/readyz``; never raises)."""
        return True

    def describe(self) -> str:
        return f"the {self.name} session store"

    async def _bounded(self, fn: Callable, *args):
        """``fn(*args)`` on the store's threads within ``timeout_s``, behind the breaker."""
        now = time.monotonic()
        if now < self._open_until:
            wait = self._open_until - now
            raise SessionsUnavailable(
                f"sessions: {self.describe()} failed less than {self.breaker_s:g} s ago (session_breaker_s); "
                "requests without session_id are not affected",
                retry_after=wait,
            )
        with self._pool_lock:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(max_workers=4, thread_name_prefix=f"disk-sessions-{self.name}")
        loop = asyncio.get_running_loop()
        try:
            return await asyncio.wait_for(loop.run_in_executor(self._pool, fn, *args), self.timeout_s)
        except asyncio.TimeoutError:
            self._open_until = time.monotonic() + self.breaker_s
            raise SessionsUnavailable(
                f"sessions: {self.describe()} did not answer within {self.timeout_s:g} s (session_timeout_s); "
                "requests without session_id are not affected",
                retry_after=self.breaker_s,
            ) from None
        except SessionsUnavailable as e:
            self._open_until = time.monotonic() + self.breaker_s
            e.retry_after = self.breaker_s
            raise

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)


class SessionStore(BoundedStore):
    """The interface: ``get`` / ``put`` the summaries of a session (one :class:`SeedState` per sample)
    in a tenant's namespace.

    ``get`` and ``put`` may block on the network (Redis): async callers use ``aget`` / ``aput``
    (bounded in time, with the breaker; see the module)."""

    def __init__(
        self,
        ttl_s: float = 600.0,
        max_sessions: int = 1024,
        max_per_tenant: int | None = None,
        timeout_s: float = 2.0,
        breaker_s: float = 5.0,
    ) -> None:
        if ttl_s <= 0 or max_sessions < 1 or (max_per_tenant is not None and max_per_tenant < 1):
            raise ValueError("ttl_s must be > 0, max_sessions >= 1 and max_per_tenant >= 1")
        super().__init__(timeout_s, breaker_s)
        self.ttl_s = float(ttl_s)
        self.max_sessions = int(max_sessions)
        self.max_per_tenant = int(max_per_tenant or max_sessions)

    def get(self, session_id: str, tenant: str = "") -> list[SeedState] | None:
        raise NotImplementedError

    def put(self, session_id: str, states: list[SeedState], tenant: str = "") -> None:
        raise NotImplementedError

    async def aget(self, session_id: str, tenant: str = "") -> list[SeedState] | None:
        return await self._bounded(self.get, session_id, tenant)

    async def aput(self, session_id: str, states: list[SeedState], tenant: str = "") -> None:
        await self._bounded(self.put, session_id, states, tenant)


class MemorySessionStore(SessionStore):
    name = "memory"

    def __init__(
        self,
        ttl_s: float = 600.0,
        max_sessions: int = 1024,
        clock: Callable[[], float] = time.monotonic,
        max_per_tenant: int | None = None,
    ):
        super().__init__(ttl_s, max_sessions, max_per_tenant)
        self._clock = clock
        self._lock = threading.Lock()
        # (tenant, id) in the order of last use, and each tenant's ids in that order (for its bound)
        self._items: OrderedDict[tuple[str, str], tuple[float, list[SeedState]]] = OrderedDict()
        self._tenants: dict[str, OrderedDict[str, None]] = {}

    def _drop(self, key: tuple[str, str]) -> None:
        del self._items[key]
        ids = self._tenants[key[0]]
        del ids[key[1]]
        if not ids:
            del self._tenants[key[0]]

    def get(self, session_id: str, tenant: str = "") -> list[SeedState] | None:
        now, key = self._clock(), (tenant, session_id)
        with self._lock:
            item = self._items.get(key)
            if item is None:
                return None
            stamp, states = item
            if now - stamp > self.ttl_s:
                self._drop(key)
                return None
            self._items.move_to_end(key)
            self._tenants[tenant].move_to_end(session_id)
            return states

    def put(self, session_id: str, states: list[SeedState], tenant: str = "") -> None:
        now, key = self._clock(), (tenant, session_id)
        with self._lock:
            self._items[key] = (now, list(states))
            self._items.move_to_end(key)
            ids = self._tenants.setdefault(tenant, OrderedDict())
            ids[session_id] = None
            ids.move_to_end(session_id)
            while len(ids) > (self.max_per_tenant if tenant else self.max_sessions):
                self._drop((tenant, next(iter(ids))))
            while len(self._items) > self.max_sessions:
                self._drop(next(iter(self._items)))

    async def aget(self, session_id: str, tenant: str = "") -> list[SeedState] | None:
        return self.get(session_id, tenant)  # no I/O: no thread, no timeout needed

    async def aput(self, session_id: str, states: list[SeedState], tenant: str = "") -> None:
        self.put(session_id, states, tenant)

    def __len__(self) -> int:
        with self._lock:
            return len(self._items)


# Keys: one string per session (its summaries, expiring with the TTL), a sorted set of the session
# ids by last use for the bound, and the clock of that set. The {braces} are a Redis Cluster
# hash tag: every key of the store lives in one slot, so the scripts may touch them all.
# a strictly increasing clock of last use: Redis' time in microseconds, one more than the last one
# given when two calls fall in the same microsecond (scripts run one at a time)
_CLOCK = """
local t = redis.call('TIME')
local now = tonumber(t[1]) * 1000000 + tonumber(t[2])
local last = tonumber(redis.call('GET', KEYS[3]) or '0')
if now <= last then now = last + 1 end
now = string.format('%d', now)
redis.call('SET', KEYS[3], now)
"""

# KEYS: the index, the session's entry, the clock, the tenant's index. ARGV: the member (the scoped
# id), the value, the TTL (ms), max_sessions, the entries' prefix, max_per_tenant, the prefix of the
# tenants' indexes. A member evicted by the global bound leaves its tenant's index too (the tenant
# is the member up to its first "/": a digest holds none).
_PUT = (
    _CLOCK
    + """
local ttl = tonumber(ARGV[3])
local old = string.format('%d', tonumber(now) - ttl * 1000)
redis.call('SET', KEYS[2], ARGV[2], 'PX', ttl)
redis.call('ZADD', KEYS[1], now, ARGV[1])
redis.call('ZADD', KEYS[4], now, ARGV[1])
redis.call('ZREMRANGEBYSCORE', KEYS[1], '-inf', old)
redis.call('ZREMRANGEBYSCORE', KEYS[4], '-inf', old)
local mine = redis.call('ZCARD', KEYS[4]) - tonumber(ARGV[6])
if mine > 0 then
  local gone = redis.call('ZPOPMIN', KEYS[4], mine)
  for i = 1, #gone, 2 do
    redis.call('DEL', ARGV[5] .. gone[i])
    redis.call('ZREM', KEYS[1], gone[i])
  end
end
local over = redis.call('ZCARD', KEYS[1]) - tonumber(ARGV[4])
if over > 0 then
  local gone = redis.call('ZPOPMIN', KEYS[1], over)
  for i = 1, #gone, 2 do
    redis.call('DEL', ARGV[5] .. gone[i])
    local tenant = string.match(gone[i], '^([^/]*)/') or ''
    redis.call('ZREM', ARGV[7] .. tenant, gone[i])
  end
end
return over
"""
)

_GET = (
    """
local v = redis.call('GET', KEYS[2])
if not v then
  redis.call('ZREM', KEYS[1], ARGV[1])
  redis.call('ZREM', KEYS[4], ARGV[1])
  return v
end
"""
    + _CLOCK
    + """
redis.call('ZADD', KEYS[1], 'XX', now, ARGV[1])
redis.call('ZADD', KEYS[4], 'XX', now, ARGV[1])
return v
"""
)


def redis_connection(url: str, timeout_s: float):
    """A client of the Redis at ``url`` that fails fast (``timeout_s`` to connect and to answer, one
    try, no back-off: the breaker decides what comes next), the errors that mean it cannot be
    reached, and where it points (without any password the URL may hold)."""
    import redis
    from redis.backoff import NoBackoff
    from redis.retry import Retry

    errors = (redis.exceptions.ConnectionError, redis.exceptions.TimeoutError)
    client = redis.Redis.from_url(
        url,
        socket_connect_timeout=timeout_s,
        socket_timeout=timeout_s,
        retry=Retry(NoBackoff(), 1),
        retry_on_error=[redis.exceptions.ConnectionError],
    )
    kw = client.connection_pool.connection_kwargs
    where = (
        f"redis://{kw.get('host', '?')}:{kw.get('port', '?')}/{kw.get('db', 0)}"
        if "host" in kw
        else f"redis+unix://{kw.get('path', '?')}"
    )
    return client, errors, where


class RedisSessionStore(SessionStore):
    name = "redis"

    def __init__(
        self,
        url: str,
        ttl_s: float = 600.0,
        max_sessions: int = 1024,
        namespace: str = "disk",
        timeout_s: float = 2.0,
        max_per_tenant: int | None = None,
        breaker_s: float = 5.0,
    ) -> None:
        super().__init__(ttl_s, max_sessions, max_per_tenant, timeout_s, breaker_s)
        self._redis, self._errors, self.where = redis_connection(url, timeout_s)
        self._index = f"{namespace}:{{sessions}}:index"
        self._clock = f"{namespace}:{{sessions}}:clock"
        self._prefix = f"{namespace}:{{sessions}}:s:"
        self._tenant_index = f"{namespace}:{{sessions}}:t:"
        self._put = self._redis.register_script(_PUT)
        self._get = self._redis.register_script(_GET)

    def describe(self) -> str:
        return f"the session store at {self.where}"

    def _keys(self, session_id: str, tenant: str) -> list[str]:
        member = scoped(tenant, session_id)
        return [self._index, self._prefix + member, self._clock, self._tenant_index + tenant]

    def _unavailable(self, e: Exception) -> SessionsUnavailable:
        return SessionsUnavailable(
            f"sessions: the session store at {self.where} cannot be reached ({e}); "
            "requests without session_id are not affected"
        )

    def get(self, session_id: str, tenant: str = "") -> list[SeedState] | None:
        try:
            raw = self._get(keys=self._keys(session_id, tenant), args=[scoped(tenant, session_id)])
        except self._errors as e:
            raise self._unavailable(e) from e
        if raw is None:
            return None
        try:
            return [SeedState.model_validate(d) for d in json.loads(raw)]
        except (ValueError, TypeError, ValidationError) as e:
            # written by something else (another version): not this store's summaries; the request
            # then runs unseeded, as a new session would, and the next put replaces the entry
            log.warning("session %r: stored summaries do not parse as SeedState, ignored (%s)", session_id, e)
            return None

    def put(self, session_id: str, states: list[SeedState], tenant: str = "") -> None:
        value = json.dumps([s.model_dump(mode="json") for s in states])
        ttl_ms = max(1, round(self.ttl_s * 1000))
        try:
            self._put(
                keys=self._keys(session_id, tenant),
                args=[
                    scoped(tenant, session_id),
                    value,
                    ttl_ms,
                    self.max_sessions,
                    self._prefix,
                    self.max_per_tenant if tenant else self.max_sessions,
                    self._tenant_index,
                ],
            )
        except self._errors as e:
            raise self._unavailable(e) from e

    def available(self) -> bool:
        try:
            return bool(self._redis.ping())
        except Exception:  # noqa: BLE001 - any failure means not available
            return False

    def __len__(self) -> int:
        """Sessions in the index (entries past their TTL leave it on the next write or read)."""
        try:
            return int(self._redis.zcard(self._index))
        except self._errors as e:
            raise self._unavailable(e) from e

    def close(self) -> None:
        self._redis.close()


REDIS_SCHEMES = ("redis", "rediss", "unix")


def check_session_url(url: str) -> str:
    """``url`` if it names a store (empty: in memory), else a ValueError naming the field."""
    if url and url.split("://", 1)[0] not in REDIS_SCHEMES:
        shown = url.split("@")[-1]  # never echo a password
        raise ValueError(f"session_url: expected empty (in memory) or redis://host:port/db, got {shown!r}")
    return url


def open_session_store(
    url: str = "",
    ttl_s: float = 600.0,
    max_sessions: int = 1024,
    max_per_tenant: int | None = None,
    timeout_s: float = 2.0,
    breaker_s: float = 5.0,
) -> SessionStore:
    """The store that ``session_url`` names: empty for in memory, ``redis://`` / ``rediss://`` /
    ``unix://`` for Redis. Opening never connects: an unreachable Redis shows on first use."""
    if not check_session_url(url):
        return MemorySessionStore(ttl_s, max_sessions, max_per_tenant=max_per_tenant)
    return RedisSessionStore(
        url, ttl_s, max_sessions, timeout_s=timeout_s, max_per_tenant=max_per_tenant, breaker_s=breaker_s
    )


def sessions_of(settings) -> SessionStore:
    """The session store the settings describe (``session_*``, ``max_sessions*``)."""
    return open_session_store(
        settings.session_url,
        settings.session_ttl_s,
        settings.max_sessions,
        max_per_tenant=settings.max_sessions_per_key,
        timeout_s=settings.session_timeout_s,
        breaker_s=settings.session_breaker_s,
    )
