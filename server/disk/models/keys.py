"""Checking a state dict against the networks it is meant for, naming every problem.

Every loader of weights (our checkpoints, Epona's world models, DC-AE files) checks the keys and
shapes it read against what the networks expect before loading anything, so a file never loads
partially: the error lists the missing, unexpected and mis-shaped keys (a few of each, then a count).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence

LIST_LIMIT = 8  # keys named per kind of problem (then a count)


def listing(keys: Iterable[str], limit: int = LIST_LIMIT) -> str:
    keys = sorted(keys)
    shown = ", ".join(keys[:limit])
    return shown + (f", ... ({len(keys) - limit} more)" if len(keys) > limit else "")


def check_state_dict(
    tensors: Mapping, expected: Mapping[str, Sequence[int]], what: str, may_lack: Sequence[str] = ()
) -> None:
    """Raises ``ValueError`` (``what`` does not match ...) naming the missing, unexpected and
    mis-shaped keys of ``tensors`` (anything with a ``.shape``) against ``expected`` (key -> shape).
    Keys ending in one of ``may_lack`` may be absent."""
    missing = {k for k in expected if k not in tensors and not (may_lack and k.endswith(tuple(may_lack)))}
    unexpected = set(tensors) - set(expected)
    wrong = [
        f"{k} (file {list(tensors[k].shape)}, model {list(expected[k])})"
        for k in set(expected) & set(tensors)
        if tuple(tensors[k].shape) != tuple(expected[k])
    ]
    problems = []
    if missing:
        problems.append(f"{len(missing)} missing keys: {listing(missing)}")
    if unexpected:
        problems.append(f"{len(unexpected)} unexpected keys: {listing(unexpected)}")
    if wrong:
        problems.append(f"{len(wrong)} keys of the wrong shape: {listing(wrong)}")
    if problems:
        raise ValueError(f"{what} does not match its configuration: " + "; ".join(problems))
