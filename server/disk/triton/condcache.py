"""The packed MST conditioning, sent once per rollout step to each network model process.

A conditioning result is named where it is made (the orchestrator's ``condition`` call) by a random
63-bit id; each sample of it by the row ``[id, sample]`` of an int64 key tensor that travels inside the
conditioning dict, so it follows the samples through the engine's sub-batching (``gather_cond``) and
through any concatenation of several rollouts' conditionings.

- :class:`CondCache` (in the ``trajdit`` / ``visdit`` processes): rows of packed conditioning by key,
  least recently used first out, bounded in bytes. A request that names only keys it does not hold
  gets a :data:`disk.triton.protocol.COND_MISS` error and nothing is evaluated.
- :class:`SentKeys` (in the orchestrator): which keys it has already sent to which model; a key it
  believes sent but that the model no longer holds (evicted, restarted, another instance) costs one
  miss and one resend with the tensor.

Pure torch: no Triton import, so the bookkeeping is tested on its own.
"""

from __future__ import annotations

import secrets
from collections import OrderedDict
from collections.abc import Iterable

import torch

Key = tuple[int, int]


def new_keys(batch: int, device: torch.device | str = "cpu") -> torch.Tensor:
    """The int64 key rows ``[id, sample]`` of one fresh conditioning result of ``batch`` samples."""
    cid = secrets.randbits(63)
    return torch.stack([torch.full((batch,), cid, dtype=torch.int64), torch.arange(batch, dtype=torch.int64)], 1).to(
        device
    )


def key_list(keys: torch.Tensor) -> list[Key]:
    return [(int(a), int(b)) for a, b in keys.tolist()]


class CondCache:
    """Packed conditioning rows ``[D]`` by key, LRU, at most ``max_bytes`` held."""

    def __init__(self, max_bytes: int) -> None:
        if max_bytes < 0:
            raise ValueError(f"cond_cache_mb: must be >= 0, got {max_bytes / 2**20}")
        self.max_bytes = int(max_bytes)
        self.bytes = 0
        self._rows: OrderedDict[Key, torch.Tensor] = OrderedDict()
        self.hits = self.misses = self.stores = self.evictions = 0

    def __len__(self) -> int:
        return len(self._rows)

    def __contains__(self, key: Key) -> bool:
        return key in self._rows

    def put(self, keys: list[Key], packed: torch.Tensor) -> None:
        """Keep the rows of ``packed`` [n, D] (copied once: the request's buffer is Triton's)."""
        if len(keys) != packed.shape[0]:
            raise ValueError(f"CKEY: {len(keys)} keys for {packed.shape[0]} COND rows")
        own = packed.detach().clone()
        for key, row in zip(keys, own.unbind(0)):
            old = self._rows.pop(key, None)
            if old is not None:
                self.bytes -= old.numel() * old.element_size()
            self._rows[key] = row
            self.bytes += row.numel() * row.element_size()
            self.stores += 1
        while self.bytes > self.max_bytes and self._rows:
            _, row = self._rows.popitem(last=False)
            self.bytes -= row.numel() * row.element_size()
            self.evictions += 1

    def get(self, keys: list[Key]) -> torch.Tensor | None:
        """The rows of ``keys`` as one [n, D] tensor (a view for one key), or None if any is missing."""
        rows = []
        for key in keys:
            row = self._rows.get(key)
            if row is None:
                self.misses += 1
                return None
            rows.append(row)
        for key in keys:
            self._rows.move_to_end(key)
        self.hits += 1
        return rows[0].unsqueeze(0) if len(rows) == 1 else torch.stack(rows)


class SentKeys:
    """The orchestrator's record of which conditioning keys each model was sent (bounded, LRU)."""

    def __init__(self, max_keys: int = 65536) -> None:
        self.max_keys = max_keys
        self._sent: OrderedDict[tuple[str, Key], None] = OrderedDict()

    def all_sent(self, model: str, keys: Iterable[Key]) -> bool:
        return all((model, k) in self._sent for k in keys)

    def mark(self, model: str, keys: Iterable[Key]) -> None:
        for k in keys:
            self._sent[(model, k)] = None
            self._sent.move_to_end((model, k))
        while len(self._sent) > self.max_keys:
            self._sent.popitem(last=False)
