"""``fixed``'s searched masks: the search (disk.evaluation.calibrate.search_schedule), the file that
keeps them (disk.orchestration.calibration.Schedule) and the policy that computes them."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from disk.models.schedule import time_grid
from disk.orchestration import BranchController
from disk.orchestration.calibration import BranchCalibration, Calibration, Schedule, load_calibration
from disk_client.protocol import DiskConfig


def _cal(k: int, schedules=()) -> BranchCalibration:
    t = time_grid(k, 64).tolist()[:-1]
    return BranchCalibration(
        times=t, log_norm=[0.0] * k, roughness={q: [1.0] * k for q in (0, 1, 2)}, schedules=list(schedules)
    )


def _decisions(config: DiskConfig, cal: BranchCalibration) -> list[int]:
    k = config.diffusion_steps
    ctrl = BranchController(
        config, torch.full((2,), 3), torch.full((2,), 0.01, dtype=torch.float64), 2, grid=time_grid(k, 64),
        calibration=cal,
    )
    x = torch.zeros(2, 3)
    for i in range(k):
        m = ctrl.decide(i)
        t = float(ctrl.times[i])
        ctrl.velocity(t, m, torch.from_numpy(np.flatnonzero(m)), torch.ones(int(m.sum()), 3) if m.any() else None)
        ctrl.observe(i, x, x)
    assert (ctrl.decisions[:, 0] == ctrl.decisions[:, 1]).all()
    return np.flatnonzero(ctrl.decisions[:, 0]).tolist()


def test_the_search_reaches_the_optimum_of_a_separable_deviation_and_never_moves_step_0():
    from disk.evaluation.calibrate import search_schedule

    target = [0, 17, 44, 45, 71, 98]

    def deviation(steps):
        assert steps[0] == 0 and steps == sorted(set(steps)) and steps[-1] < 100
        return float(sum((a - b) ** 2 for a, b in zip(steps, target)))

    steps, dev, start, start_dev, tried = search_schedule(deviation, 100, [[0, 1, 2, 3, 4, 5], [0, 50, 60, 70, 80, 90]])
    assert steps == target and dev == 0.0
    assert start == [0, 50, 60, 70, 80, 90] and start_dev == deviation(start)  # the better start
    assert tried > 2
    # with no time the best start comes back unmoved
    steps, dev, start, _, tried = search_schedule(deviation, 100, [[0, 1, 2, 3, 4, 5]], seconds=0.0)
    assert steps == start == [0, 1, 2, 3, 4, 5] and tried == 1


def test_fixed_computes_the_searched_mask_where_one_matches_and_places_by_density_elsewhere():
    k = 20
    mask = [0, 3, 9, 15, 19]
    cal = _cal(k, [Schedule(k, 1, mask)])
    searched = DiskConfig(policy="fixed", diffusion_steps=k, budget=5, reuse="linear")
    assert _decisions(searched, cal) == mask
    # another reuse rule, budget or K, or the request's own keeps: the density's placement
    for other in (
        DiskConfig(policy="fixed", diffusion_steps=k, budget=5, reuse="taylor2"),
        DiskConfig(policy="fixed", diffusion_steps=k, budget=6, reuse="linear"),
        DiskConfig(policy="fixed", diffusion_steps=k, budget=5, reuse="linear", keep_first=2),
    ):
        got = _decisions(other, cal)
        assert len(got) == other.budget and got != mask


def test_a_schedule_round_trips_and_a_malformed_one_is_refused(tmp_path):
    k = 10
    cal = Calibration("analytic", {b: _cal(k, [Schedule(k, 1, [0, 4, 9], [0, 1, 9], 2.0, 0.5)]) for b in
                                   ("trajectory", "vision")})
    path = tmp_path / "c.json"
    path.write_text(cal.to_json())
    back = load_calibration("analytic", str(path))
    assert back is not None
    s = back.branches["vision"].schedule(k, 1, 3)
    assert s is not None and s.steps == [0, 4, 9] and s.density_deviation == 2.0 and s.deviation == 0.5
    assert back.branches["vision"].schedule(k, 2, 3) is None
    for steps in ([1, 4, 9], [0, 4, 4], [0, 9, 4], [0, 4, 10], []):
        d = json.loads(cal.to_json())
        d["branches"]["vision"]["schedules"][0]["steps"] = steps
        bad = tmp_path / "bad.json"
        bad.write_text(json.dumps(d))
        with pytest.raises(ValueError, match="not a calibration file.*schedule"):
            load_calibration("analytic", str(bad))


def test_disk_calibrate_searches_the_masks_and_fixed_then_computes_them(tmp_path, monkeypatch, capsys):
    from disk.cli import main

    base = tmp_path / "analytic.calibration.json"
    assert main(["calibrate", "--model", "analytic", "--policy", "magcache", "--scenes", "1", "--steps", "1",
                 "--diffusion-steps", "8", "--out", str(base)]) == 0
    out = tmp_path / "searched.json"
    assert main(["calibrate", "--model", "analytic", "--policy", "fixed", "--scenes", "2", "--steps", "1",
                 "--diffusion-steps", "8", "--from", str(base), "--search-budgets", "3,4",
                 "--search-seconds", "20", "--out", str(out)]) == 0
    cal = load_calibration("analytic", str(out))
    assert cal is not None
    assert cal.meta["searches"][-1]["budgets"] == [3, 4] and cal.meta["searches"][-1]["samples"] == 2
    assert cal.meta["scenes"] == [1_900_000]  # the measurements kept from --from
    for b in ("trajectory", "vision"):
        for n in (3, 4):
            s = cal.branches[b].schedule(8, 1, n)
            assert s is not None and s.steps[0] == 0 and len(s.steps) == n
            assert s.deviation is not None and s.density_deviation is not None
            assert s.deviation <= s.density_deviation
    # the policy reads it: a rollout of the analytic model computes the searched steps
    from disk.models import load_world_model
    from disk.orchestration import RolloutEngine
    from disk.world import make_scenes, split_seeds, stacked_context

    monkeypatch.setattr("disk.orchestration.rollout.calibration_of", lambda m: cal)
    model = load_world_model("analytic", None, "cpu").model
    seeds = split_seeds("val", 1)
    frames, poses = stacked_context(make_scenes(seeds, model.codec.image_size), model.context_frames - 1,
                                    model.context_frames)
    from disk.orchestration.trace import build_trace, replay_trace

    eng = RolloutEngine(model)
    config = DiskConfig(policy="fixed", diffusion_steps=8, budget=4, reuse="linear")
    r = eng.step(eng.start(torch.from_numpy(frames), torch.from_numpy(poses), seeds), config)
    for b in ("trajectory", "vision"):
        s = cal.branches[b].schedule(8, 1, 4)
        assert s is not None
        assert np.flatnonzero(r.records[b].decisions[:, 0].numpy()).tolist() == s.steps
    # its trace replays against the searched calibration, and not against one with another mask
    trace = build_trace(config, [r], 0)
    assert replay_trace(trace, cal).ok
    vis = cal.branches["vision"]
    other = [0, 1, 2, 3] if vis.schedule(8, 1, 4).steps != [0, 1, 2, 3] else [0, 1, 2, 4]  # type: ignore[union-attr]
    wrong = Calibration(cal.model, {**cal.branches, "vision": vis.with_schedule(Schedule(8, 1, other))})
    assert not replay_trace(trace, wrong).ok
    # bad search settings are refused naming the flag
    for flags, msg in (
        (["--search-budgets", "3,x"], "--search-budgets"),
        (["--search-budgets", "9"], "search_budgets"),
        (["--policy", "magcache", "--search-budgets", "3"], "only policy fixed"),
        (["--search-seconds", "0"], "--search-seconds"),
        (["--from", str(tmp_path / "missing.json")], "--from"),
    ):
        args = ["calibrate", "--model", "analytic", "--diffusion-steps", "8", "--out", str(tmp_path / "x.json")]
        with pytest.raises(SystemExit):
            main([*args, *flags])
        assert msg in capsys.readouterr().err


def test_a_smaller_budget_starts_from_the_larger_mask_less_one_step_and_from_its_own():
    from disk.evaluation.calibrate import density_starts, schedule_starts

    k = 20
    times = np.asarray(time_grid(k, 64).tolist()[:-1])
    cal = _cal(k, [Schedule(k, 1, [0, 5, 11, 19]), Schedule(k, 1, [0, 6, 19])])
    starts = schedule_starts(cal, times, k, 1, 3)
    for v in ([0, 11, 19], [0, 5, 19], [0, 5, 11], [0, 6, 19], *density_starts(cal, times, 3)):
        assert v in starts
    assert all(len(v) == 3 and v[0] == 0 for v in starts)
    assert schedule_starts(_cal(k), times, k, 1, 3) == density_starts(_cal(k), times, 3)
