"""The train / validation split of the world's seeds."""

from __future__ import annotations

# Train / validation split by seed range (half-open ``[lo, hi)``).
SPLITS: dict[str, tuple[int, int]] = {"train": (0, 1_000_000), "val": (1_000_000, 2_000_000)}


def split_seeds(split: str, n: int, offset: int = 0) -> list[int]:
    """``n`` consecutive seeds of ``split`` starting ``offset`` seeds into its range."""
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; valid: {', '.join(SPLITS)}")
    lo, hi = SPLITS[split]
    if n < 0 or offset < 0 or lo + offset + n > hi:
        raise ValueError(f"seeds [{lo + offset}, {lo + offset + n}) leave the {split} range [{lo}, {hi})")
    return list(range(lo + offset, lo + offset + n))


def split_of(seed: int) -> str:
    """The split whose seed range holds ``seed``."""
    for name, (lo, hi) in SPLITS.items():
        if lo <= int(seed) < hi:
            return name
    raise ValueError(f"seed {seed} is in no split ({SPLITS})")
