"""The COND cache's bookkeeping on its own (no Triton): hits, misses, LRU order, the byte bound."""

import pytest
import torch
from disk.triton.condcache import CondCache, SentKeys, key_list, new_keys


def rows(n, d=8, start=0.0):
    return torch.arange(n * d, dtype=torch.float32).reshape(n, d) + start


def test_keys_name_each_sample_and_survive_gathering():
    k = new_keys(3)
    assert k.dtype == torch.int64 and k.shape == (3, 2)
    assert len({a for a, _ in key_list(k)}) == 1 and [b for _, b in key_list(k)] == [0, 1, 2]
    assert key_list(k.index_select(0, torch.tensor([2, 0]))) == [key_list(k)[2], key_list(k)[0]]
    assert key_list(new_keys(1))[0][0] != key_list(new_keys(1))[0][0]  # a fresh id per conditioning


def test_hit_returns_the_rows_stored_and_a_copy_of_the_request_buffer():
    c = CondCache(1 << 20)
    keys = key_list(new_keys(3))
    buf = rows(3)
    c.put(keys, buf)
    buf.zero_()  # Triton reuses the request's buffer: the cache must not alias it
    assert torch.equal(c.get(keys), rows(3))
    assert torch.equal(c.get([keys[2], keys[0]]), rows(3)[[2, 0]])
    assert torch.equal(c.get([keys[1]]), rows(3)[1:2])
    assert c.hits == 3 and c.misses == 0


def test_a_missing_key_is_a_miss_and_nothing_partial_comes_back():
    c = CondCache(1 << 20)
    keys = key_list(new_keys(2))
    c.put(keys[:1], rows(1))
    assert c.get(keys) is None and c.get([keys[1]]) is None
    assert c.misses == 2
    with pytest.raises(ValueError, match="CKEY"):
        c.put(keys, rows(1))


def test_bounded_in_bytes_least_recently_used_out():
    row_bytes = 8 * 4
    c = CondCache(3 * row_bytes)
    a, b, d = (key_list(new_keys(1)) for _ in range(3))
    c.put(a, rows(1, start=1)); c.put(b, rows(1, start=2)); c.put(d, rows(1, start=3))
    assert len(c) == 3 and c.bytes == 3 * row_bytes
    assert c.get(a) is not None  # a is now the most recent: b goes first
    e = key_list(new_keys(1))
    c.put(e, rows(1, start=4))
    assert len(c) == 3 and c.bytes <= c.max_bytes and c.evictions == 1
    assert c.get(b) is None and c.get(a) is not None and c.get(e) is not None
    for _ in range(100):  # stays bounded
        c.put(key_list(new_keys(2)), rows(2))
    assert c.bytes <= c.max_bytes and len(c) == 3
    # storing a key again replaces it without double counting
    c.put(e, rows(1, start=9)); c.put(e, rows(1, start=9))
    assert c.bytes <= c.max_bytes and torch.equal(c.get(e), rows(1, start=9))


def test_a_cache_smaller_than_a_row_holds_nothing_and_says_so():
    c = CondCache(4)
    k = key_list(new_keys(1))
    c.put(k, rows(1))
    assert len(c) == 0 and c.bytes == 0 and c.get(k) is None
    with pytest.raises(ValueError, match="cond_cache_mb"):
        CondCache(-1)


def test_sent_keys_per_model_bounded():
    s = SentKeys(max_keys=4)
    k = key_list(new_keys(2))
    assert not s.all_sent("trajdit", k)
    s.mark("trajdit", k)
    assert s.all_sent("trajdit", k) and not s.all_sent("visdit", k)
    s.mark("visdit", key_list(new_keys(3)))
    assert len(s._sent) == 4 and not s.all_sent("trajdit", k)
