"""Server-side session state: the last summaries of each session, to seed its next request.

A convenience only: responses carry the summaries and a request may pass them back explicitly
(which wins), so sessions keep working across server instances and restarts. Entries expire
``ttl_s`` after they were last written and at most ``max_sessions`` are kept (the least recently used
go first).

Two stores behind one interface, :class:`SessionStore`:

- :class:`MemorySessionStore`: in the process (the default; one gateway or one Triton server).
- :class:`RedisSessionStore`: in Redis (``session_url = redis://host:port/db``), shared by every
  gateway replica, so a session begun on one continues on another. The summaries are stored as the
  wire model (:class:`~disk.schemas.SeedState` as JSON). When Redis cannot be reached a session
  request fails with :class:`SessionsUnavailable` (the gateway answers 503); requests without a
  session never touch the store.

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

from pydantic import ValidationError

from .schemas import SeedState

log = logging.getLogger(__name__)


class SessionsUnavailable(RuntimeError):
    """The session store cannot be reached; the message says which and why."""


class SessionStore:
    """The interface: ``get`` / ``put`` the summaries of a session (one :class:`SeedState` per sample).

    ``get`` and ``put`` may block on the network (Redis): async callers use ``aget`` / ``aput``."""

    name = "store"

    def __init__(self, ttl_s: float = 600.0, max_sessions: int = 1024) -> None:
        if ttl_s <= 0 or max_sessions < 1:
            raise ValueError("ttl_s must be > 0 and max_sessions >= 1")
        self.ttl_s = float(ttl_s)
        self.max_sessions = int(max_sessions)

    def get(self, session_id: str) -> list[SeedState] | None:
        raise NotImplementedError

    def put(self, session_id: str, states: list[SeedState]) -> None:
        raise NotImplementedError

    def available(self) -> bool:
        """Whether the store answers now (for ``/readyz``; never raises)."""
        return True

    async def aget(self, session_id: str) -> list[SeedState] | None:
        return await asyncio.to_thread(self.get, session_id)

    async def aput(self, session_id: str, states: list[SeedState]) -> None:
        await asyncio.to_thread(self.put, session_id, states)

    def close(self) -> None:
        pass


class MemorySessionStore(SessionStore):
    name = "memory"

    def __init__(self, ttl_s: float = 600.0, max_sessions: int = 1024, clock: Callable[[], float] = time.monotonic):
        super().__init__(ttl_s, max_sessions)
        self._clock = clock
        self._lock = threading.Lock()
        self._items: OrderedDict[str, tuple[float, list[SeedState]]] = OrderedDict()

    def get(self, session_id: str) -> list[SeedState] | None:
        now = self._clock()
        with self._lock:
            item = self._items.get(session_id)
            if item is None:
                return None
            stamp, states = item
            if now - stamp > self.ttl_s:
                del self._items[session_id]
                return None
            self._items.move_to_end(session_id)
            return states

    def put(self, session_id: str, states: list[SeedState]) -> None:
        now = self._clock()
        with self._lock:
            self._items[session_id] = (now, list(states))
            self._items.move_to_end(session_id)
            while len(self._items) > self.max_sessions:
                self._items.popitem(last=False)

    async def aget(self, session_id: str) -> list[SeedState] | None:
        return self.get(session_id)  # no I/O: no thread needed

    async def aput(self, session_id: str, states: list[SeedState]) -> None:
        self.put(session_id, states)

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

_PUT = (
    _CLOCK
    + """
local ttl = tonumber(ARGV[3])
redis.call('SET', KEYS[2], ARGV[2], 'PX', ttl)
redis.call('ZADD', KEYS[1], now, ARGV[1])
redis.call('ZREMRANGEBYSCORE', KEYS[1], '-inf', string.format('%d', tonumber(now) - ttl * 1000))
local over = redis.call('ZCARD', KEYS[1]) - tonumber(ARGV[4])
if over > 0 then
  local gone = redis.call('ZPOPMIN', KEYS[1], over)
  for i = 1, #gone, 2 do redis.call('DEL', ARGV[5] .. gone[i]) end
end
return over
"""
)

_GET = (
    """
local v = redis.call('GET', KEYS[2])
if not v then
  redis.call('ZREM', KEYS[1], ARGV[1])
  return v
end
"""
    + _CLOCK
    + """
redis.call('ZADD', KEYS[1], 'XX', now, ARGV[1])
return v
"""
)


class RedisSessionStore(SessionStore):
    name = "redis"

    def __init__(
        self, url: str, ttl_s: float = 600.0, max_sessions: int = 1024, namespace: str = "disk", timeout_s: float = 2.0
    ) -> None:
        super().__init__(ttl_s, max_sessions)
        import redis
        from redis.backoff import NoBackoff
        from redis.retry import Retry

        self._errors = (redis.exceptions.ConnectionError, redis.exceptions.TimeoutError)
        self._redis = redis.Redis.from_url(
            url,
            socket_connect_timeout=timeout_s,
            socket_timeout=timeout_s,
            retry=Retry(NoBackoff(), 1),
            retry_on_error=[redis.exceptions.ConnectionError],
        )
        kw = self._redis.connection_pool.connection_kwargs
        # where, without any password the URL may hold
        self.where = (
            f"redis://{kw.get('host', '?')}:{kw.get('port', '?')}/{kw.get('db', 0)}"
            if "host" in kw
            else f"redis+unix://{kw.get('path', '?')}"
        )
        self._index = f"{namespace}:{{sessions}}:index"
        self._clock = f"{namespace}:{{sessions}}:clock"
        self._prefix = f"{namespace}:{{sessions}}:s:"
        self._put = self._redis.register_script(_PUT)
        self._get = self._redis.register_script(_GET)

    def _unavailable(self, e: Exception) -> SessionsUnavailable:
        return SessionsUnavailable(
            f"sessions: the session store at {self.where} cannot be reached ({e}); "
            "requests without session_id are not affected"
        )

    def get(self, session_id: str) -> list[SeedState] | None:
        try:
            raw = self._get(keys=[self._index, self._prefix + session_id, self._clock], args=[session_id])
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

    def put(self, session_id: str, states: list[SeedState]) -> None:
        value = json.dumps([s.model_dump(mode="json") for s in states])
        try:
            self._put(
                keys=[self._index, self._prefix + session_id, self._clock],
                args=[session_id, value, max(1, round(self.ttl_s * 1000)), self.max_sessions, self._prefix],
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


def open_session_store(url: str = "", ttl_s: float = 600.0, max_sessions: int = 1024) -> SessionStore:
    """The store that ``session_url`` names: empty for in memory, ``redis://`` / ``rediss://`` /
    ``unix://`` for Redis. Opening never connects: an unreachable Redis shows on first use."""
    if not check_session_url(url):
        return MemorySessionStore(ttl_s, max_sessions)
    return RedisSessionStore(url, ttl_s, max_sessions)
