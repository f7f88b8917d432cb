"""The corrector's arithmetic (``DiskConfig.corrector``): how much each skip run's integral moves when
the run is integrated again through the fresh velocity, as coefficients of the velocities involved.

Over a run of skipped steps m between a sample's last computed step and the computed step i, the
sampler integrated the reuse rule's forecast ``P_pred`` (the polynomial of degree q through the q + 1
newest computed velocities). The corrector integrates instead ``P_corr``, the polynomial of the same
degree through the fresh velocity at ``t_i`` and the q newest computed ones: Adams-Bashforth's
predictor, then Adams-Moulton's corrector of the same order (``linear``: the trapezoidal rule), in PEC
mode (no extra evaluation; the fresh velocity stays the one evaluated at the predicted latent). The
shift ``sum_m h_m (P_corr(t_m) - P_pred(t_m))`` is linear in the velocities, so it is returned as one
coefficient per velocity; :class:`~disk.orchestration.controller.BranchController` applies them.
"""

from __future__ import annotations

import numpy as np


def lagrange(nodes: np.ndarray, x: np.ndarray) -> np.ndarray:
    """The Lagrange basis of ``nodes`` [R, N] at the points ``x`` [R, L]: [R, L, N]."""
    n = nodes.shape[1]
    out = np.ones((*x.shape, n))
    for a in range(n):
        for b in range(n):
            if a != b:
                out[..., a] *= (x - nodes[:, None, b]) / (nodes[:, None, a] - nodes[:, None, b])
    return out


def run_coefficients(
    grid: np.ndarray, i: int, t_i: float, last: np.ndarray, nodes: np.ndarray, order: np.ndarray
) -> tuple[np.ndarray, np.ndarray] | None:
    """The corrector's shift at computed step ``i`` (time ``t_i``) of the samples whose last computed step was
    ``last`` [R] (``grid`` [K + 1]: the branch's times; ``nodes`` [R, q + 1]: each sample's computed
    times, newest first; ``order`` [R]: its forecast's degree, -1 where it has computed nothing).

    Returns ``(c_new [R], c_hist [R, q + 1])``: the shift is ``c_new v_i + sum_k c_hist[:, k] v_k``
    (``v_k``: the k-th newest computed velocity), zero for a sample whose step i ends no run; or
    ``None`` where no sample's does."""
    run = i - last - 1
    sel = np.flatnonzero((order >= 0) & (run > 0))
    if not len(sel):
        return None
    c_new = np.zeros(len(last))
    c_hist = np.zeros(nodes.shape)
    for op in np.unique(order[sel]).tolist():
        grp = sel[order[sel] == op]
        m = last[grp][:, None] + 1 + np.arange(int(run[grp].max()))[None, :]  # [R, L]: the skipped steps
        valid = m < i
        m = np.minimum(m, i - 1)
        tm, hm = grid[m], np.where(valid, grid[m + 1] - grid[m], 0.0)
        pred = nodes[grp, : op + 1]  # the forecast's nodes
        corr = np.concatenate([np.full((len(grp), 1), t_i), pred[:, :op]], axis=1)  # the fresh one for the oldest
        lp, lc = lagrange(pred, tm), lagrange(corr, tm)
        c_new[grp] = (hm * lc[..., 0]).sum(axis=1)
        c_hist[grp, : op + 1] = -(hm[..., None] * lp).sum(axis=1)
        c_hist[grp, :op] += (hm[..., None] * lc[..., 1:]).sum(axis=1)
    return c_new, c_hist
