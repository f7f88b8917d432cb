"""Server-side session state: the last summaries of each session, to seed its next request.

A convenience only: responses carry the summaries and a request may pass them back explicitly
(which wins), so sessions keep working across server instances and restarts. Entries expire after
``ttl_s`` and at most ``max_sessions`` are kept (the least recently used go first).
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from typing import Callable, Optional

from .schemas import SeedState


class SessionStore:
    def __init__(self, ttl_s: float = 600.0, max_sessions: int = 1024, clock: Callable[[], float] = time.monotonic):
        if ttl_s <= 0 or max_sessions < 1:
            raise ValueError("ttl_s must be > 0 and max_sessions >= 1")
        self.ttl_s = ttl_s
        self.max_sessions = max_sessions
        self._clock = clock
        self._lock = threading.Lock()
        self._items: "OrderedDict[str, tuple[float, list[SeedState]]]" = OrderedDict()

    def get(self, session_id: str) -> Optional[list[SeedState]]:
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

    def __len__(self) -> int:
        with self._lock:
            return len(self._items)
