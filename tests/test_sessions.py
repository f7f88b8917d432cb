import pytest

from disk.schemas import BranchSummary, SeedState
from disk.sessions import SessionStore


def state(rho):
    s = BranchSummary(compute=50, skip=50, compute_ratio=0.5, safety_ratio=rho)
    return [SeedState(trajectory=s, vision=s)]


def test_ttl_and_bound():
    now = [0.0]
    store = SessionStore(ttl_s=10, max_sessions=2, clock=lambda: now[0])
    store.put("a", state(0.1))
    store.put("b", state(0.2))
    assert store.get("a")[0].beta == 0.1  # "a" is now the most recently used
    store.put("c", state(0.3))  # evicts "b", the least recently used
    assert store.get("b") is None and store.get("a") is not None and len(store) == 2
    now[0] = 10.5
    assert store.get("c") is None  # expired
    with pytest.raises(ValueError):
        SessionStore(ttl_s=0)
