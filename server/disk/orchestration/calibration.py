"""Calibrations of the calibrated step policies (``fixed``, ``teacache``, ``magcache``).

A calibration is measured once per model on calibration scenes under full compute (policy
``none``), disjoint from the evaluation's scenes, and kept as a small JSON file. Everything in it is
a function of the time t, so one calibration serves every K:

- ``log_norm`` [K_cal]: the mean over samples of ``log mean |u(t_i)|`` (MagCache's magnitude
  ratios, ``gamma_i = exp(L(t_i) - L(t_{i-1}))``, interpolated in t for another grid);
- ``roughness[q]`` [K_cal]: the mean relative size of the velocity's (q+1)-th divided difference in
  t, the constant ``C`` of a forecast of order q erring like ``C tau^(q+1)``; ``fixed`` places its
  steps with the density ``C^(1 / (q + 1))``, the optimal mesh of that error;
- ``teacache`` (models with probes): the degree-4 polynomial that maps the relative L1 change of the
  first block's modulated input between consecutive steps to the relative L1 change of the velocity;
- ``schedules`` (optional): ``fixed``'s searched masks, each for one K, reuse rule and budget: the
  computed steps that a search on the calibration scenes found closest to full compute (see
  :class:`Schedule`). Where one matches a request, ``fixed`` computes those steps; elsewhere it places
  its steps by the density above.

The tiny model's calibration ships with the package (``weights/tiny.calibration.json``, made by
``disk calibrate``); another file is named with the ``calibration`` setting (``DISK_CALIBRATION``).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from functools import lru_cache
from importlib import resources
from pathlib import Path

import numpy as np
import torch

from disk_client.protocol import BRANCHES

FORMAT = 1
ORDERS = (0, 1, 2)
TEACACHE_DEGREE = 4
# calibration scenes: validation seeds from this offset on (the evaluations use the first ones)
CALIBRATION_OFFSET = 900_000


@dataclass
class Schedule:
    """A searched mask of ``fixed``: the computed steps of one (K, reuse order, budget), with the mean
    squared deviation from full compute of the branch's sample on the calibration scenes of the one
    it found and of the best of the density's placements (what ``fixed`` computes without it)."""

    diffusion_steps: int
    reuse_order: int
    steps: list[int]
    density_steps: list[int] = field(default_factory=list)
    density_deviation: float | None = None
    deviation: float | None = None

    @property
    def budget(self) -> int:
        return len(self.steps)

    def as_dict(self) -> dict:
        return {
            "diffusion_steps": self.diffusion_steps,
            "reuse_order": self.reuse_order,
            "steps": self.steps,
            "density_steps": self.density_steps,
            "density_deviation": self.density_deviation,
            "deviation": self.deviation,
        }

    @classmethod
    def from_dict(cls, d: dict) -> Schedule:
        k, steps = int(d["diffusion_steps"]), [int(v) for v in d["steps"]]
        if not steps or steps[0] != 0 or sorted(set(steps)) != steps or steps[-1] >= k:
            raise ValueError(f"schedule: steps must be distinct, ascending, start at 0 and stay < {k}")
        dev = d.get("deviation")
        dens = d.get("density_deviation")
        return cls(
            diffusion_steps=k,
            reuse_order=int(d["reuse_order"]),
            steps=steps,
            density_steps=[int(v) for v in d.get("density_steps", [])],
            density_deviation=None if dens is None else float(dens),
            deviation=None if dev is None else float(dev),
        )


@dataclass
class BranchCalibration:
    """One branch's calibration (see the module docstring)."""

    times: list[float]  # [K_cal] t_i of the calibration's steps
    log_norm: list[float]
    roughness: dict[int, list[float]]
    teacache: list[float] | None = None  # polynomial coefficients, highest power first
    schedules: list[Schedule] = field(default_factory=list)

    def schedule(self, k: int, order: int, budget: int) -> Schedule | None:
        """The searched mask of ``fixed`` for K = ``k``, a reuse rule of ``order`` and ``budget``
        computed steps, or None where the search did not make one."""
        for s in self.schedules:
            if (s.diffusion_steps, s.reuse_order, s.budget) == (k, order, budget):
                return s
        return None

    def with_schedule(self, schedule: Schedule) -> BranchCalibration:
        """A copy with ``schedule`` in place of any for the same (K, order, budget)."""
        key = (schedule.diffusion_steps, schedule.reuse_order, schedule.budget)
        kept = [s for s in self.schedules if (s.diffusion_steps, s.reuse_order, s.budget) != key]
        return replace(self, schedules=[*kept, schedule])

    def density(self, order: int, times: np.ndarray) -> np.ndarray:
        """The computed steps a unit of t deserves at ``times``, for a reuse rule of ``order``: the
        forecast's error in absolute terms (the relative roughness times the velocity's magnitude
        there, over its mean), since what a skipped step costs the sample is ``dt |u - forecast|``."""
        lg = np.asarray(self.log_norm, dtype=np.float64)
        c = np.asarray(self.roughness[order], dtype=np.float64) * np.exp(lg - lg.mean())
        d = np.maximum(c, 1e-12) ** (1.0 / (order + 1))
        return np.interp(np.asarray(times, dtype=np.float64), np.asarray(self.times), d)

    def magnitude_ratios(self, times: np.ndarray) -> np.ndarray:
        """``gamma_i = |u(t_i)| / |u(t_{i-1})|`` for the steps of ``times`` [K + 1] (1 at i = 0)."""
        t = np.asarray(times, dtype=np.float64)[:-1]
        lg = np.interp(t, np.asarray(self.times), np.asarray(self.log_norm))
        return np.concatenate(([1.0], np.exp(np.diff(lg))))

    def as_dict(self) -> dict:
        out: dict = {
            "times": self.times,
            "log_norm": self.log_norm,
            "roughness": {str(q): v for q, v in self.roughness.items()},
        }
        if self.teacache is not None:
            out["teacache"] = self.teacache
        if self.schedules:
            out["schedules"] = [s.as_dict() for s in self.schedules]
        return out

    @classmethod
    def from_dict(cls, d: dict) -> BranchCalibration:
        return cls(
            times=[float(v) for v in d["times"]],
            log_norm=[float(v) for v in d["log_norm"]],
            roughness={int(q): [float(x) for x in v] for q, v in d["roughness"].items()},
            teacache=None if d.get("teacache") is None else [float(v) for v in d["teacache"]],
            schedules=[Schedule.from_dict(v) for v in d.get("schedules", [])],
        )


@dataclass
class Calibration:
    model: str
    branches: dict[str, BranchCalibration]
    meta: dict = field(default_factory=dict)

    def to_json(self) -> str:
        return json.dumps(
            {
                "format": FORMAT,
                "model": self.model,
                "meta": self.meta,
                "branches": {b: c.as_dict() for b, c in self.branches.items()},
            },
            indent=1,
        )

    @classmethod
    def from_json(cls, text: str, source: str = "calibration") -> Calibration:
        try:
            d = json.loads(text)
            if d.get("format") != FORMAT:
                raise ValueError(f"format {d.get('format')!r}, expected {FORMAT}")
            return cls(
                model=str(d["model"]),
                branches={b: BranchCalibration.from_dict(d["branches"][b]) for b in BRANCHES},
                meta=dict(d.get("meta", {})),
            )
        except (KeyError, TypeError, ValueError, json.JSONDecodeError) as e:
            raise ValueError(f"{source}: not a calibration file ({e})") from e


def packaged_path(model: str) -> Path | None:
    """The calibration shipped for ``model`` (None when none is)."""
    p = Path(str(resources.files("disk") / "weights" / f"{model}.calibration.json"))
    return p if p.is_file() else None


@lru_cache(maxsize=8)
def _read(path: str) -> Calibration:
    return Calibration.from_json(Path(path).read_text(), source=path)


def load_calibration(model: str, path: str | None = None) -> Calibration | None:
    """The calibration of ``model``: the file ``path`` (the ``calibration`` setting) where given, else
    the packaged one, else None. A file made for another model is refused."""
    where = path or packaged_path(model)
    if where is None:
        return None
    cal = _read(str(where))
    if cal.model != model:
        raise ValueError(f"calibration: {where} was made for model {cal.model!r}, not {model!r}")
    return cal


def calibration_key(model) -> str:
    """The name a model's calibration goes by: ``tiny`` for the neural tiny model (whatever its
    checkpoint), ``analytic``, ``epona``."""
    return str(getattr(model, "name", "")).removeprefix("neural-")


def calibration_of(model) -> Calibration | None:
    """The calibration of ``model``: the ``calibration`` setting's file, else the packaged one."""
    from ..settings import get_settings

    return load_calibration(calibration_key(model), get_settings().calibration)


# -- making one ---------------------------------------------------------------------------------
def _rel_l1(a: torch.Tensor, b: torch.Tensor) -> np.ndarray:
    """Per sample ``mean |a - b| / mean |b|`` (float64, unrounded: a fit's input)."""
    from .controller import _l1

    return _l1(a, b) / np.maximum(_l1(b), 1e-30)


def branch_calibration(
    times: np.ndarray, velocities: list[torch.Tensor], probes: list[torch.Tensor] | None
) -> BranchCalibration:
    """A branch's calibration from full-compute sampling: ``times`` [K], ``velocities``: per step
    [N, ...] (N samples), ``probes``: per step the first block's modulated input, or None."""
    k = len(times)
    t = np.asarray(times, dtype=np.float64)
    u = torch.stack([v.double() for v in velocities])  # [K, N, ...]
    n = u.shape[1]
    flat = u.reshape(k, n, -1)
    scale = flat.abs().mean(-1).clamp_min(1e-30)  # [K, N]
    log_norm = scale.log().mean(1).cpu().numpy()
    roughness: dict[int, list[float]] = {}
    for q in ORDERS:
        dd = flat  # divided differences of order q + 1, each placed at the mean t of its points
        tt = [t]
        for m in range(1, q + 2):
            span = torch.from_numpy(t[m:] - t[:-m]).reshape(-1, 1, 1)
            dd = (dd[1:] - dd[:-1]) / span
            tt.append((tt[-1][1:] + tt[-1][:-1]) / 2)
        size = (dd.abs().mean(-1) / scale[: dd.shape[0]]).mean(1).cpu().numpy() * math.factorial(q + 1)
        roughness[q] = np.interp(t, tt[-1], size).tolist()
    poly = None
    if probes is not None:
        xs, ys = [], []
        for i in range(1, k):
            xs.append(_rel_l1(probes[i], probes[i - 1]))
            ys.append(_rel_l1(velocities[i], velocities[i - 1]))
        x, y = np.concatenate(xs), np.concatenate(ys)
        poly = np.polyfit(x, y, TEACACHE_DEGREE).tolist()
    return BranchCalibration(times=t.tolist(), log_norm=log_norm.tolist(), roughness=roughness, teacache=poly)
