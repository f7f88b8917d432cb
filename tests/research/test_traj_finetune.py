"""``disk train-traj``: TrajDiT fine-tuned alone on frozen MST features of a checkpoint."""

import dataclasses
import json

import pytest
import torch

from disk.evaluation.plan import EvalConfig, val_seeds
from disk.models.checkpoint import load_checkpoint
from disk.models.registry import packaged_checkpoint
from disk.training.data import SceneBank, training_seeds
from disk.training.traj_finetune import (
    TrajFinetuneConfig,
    _parser,
    finetune,
    open_loop_ratios,
    selection_features,
)

SMALL = dict(
    select_scenes=2,
    select_windows=2,
    select_draws=1,
    diffusion_steps=4,
    batch_size=8,
    threads=1,
    progress=False,
    checkpoint_minutes=0.0,
    lr=1e-3,
    warmup_steps=1,
)


@pytest.fixture(scope="module")
def shipped():
    path = packaged_checkpoint("tiny")
    if path is None:
        pytest.skip("no packaged tiny checkpoint")
    return path


@pytest.fixture(scope="module")
def bank_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("bank") / "bank.pt"
    SceneBank(training_seeds("train", 2), frames_per_scene=16, workers=1, offset_seed=3).save(path)
    return path


def test_selection_is_disjoint_from_the_reported_scenes():
    cfg = TrajFinetuneConfig()
    assert not set(val_seeds(cfg.select_scenes, cfg.select_offset)) & set(val_seeds(EvalConfig().scenes))


def test_no_correction_is_constant_velocity(shipped):
    """A TrajDiT whose head outputs no correction samples the constant-velocity poses: its L2 ratio
    to constant velocity is 1 at every horizon (the sampler lands on the predicted data)."""
    model = load_checkpoint(shipped)
    sel = selection_features(model, TrajFinetuneConfig(**SMALL))
    with torch.no_grad():
        model.traj.final.linear.weight.zero_()
        model.traj.final.linear.bias.zero_()
    r = open_loop_ratios(model, sel, steps=4, draws=1)
    for k in ("1s", "2s", "3s"):
        assert r[k] == pytest.approx(1.0, abs=1e-4)


@pytest.mark.slow
def test_finetune_changes_only_trajdit_and_resumes(shipped, bank_path, tmp_path):
    out = tmp_path / "ft.safetensors"
    cfg = TrajFinetuneConfig(init=str(shipped), out=str(out), bank=str(bank_path), steps=4, eval_every=2, **SMALL)
    finetune(cfg)
    rec = json.loads(out.with_suffix(".traj.json").read_text())
    assert rec["steps"] == 4 and [h["step"] for h in rec["history"]] == [0, 2, 4]
    assert rec["best_step"] in (0, 2, 4)
    best = min(rec["history"], key=lambda h: h["ratios"]["score"])
    assert rec["best"] == best["ratios"]
    a, b = load_checkpoint(shipped), load_checkpoint(out)
    assert a.config == b.config
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    for k in sa:
        if not k.startswith("traj."):
            assert torch.equal(sa[k], sb[k]), k
    if rec["best_step"]:
        assert any(not torch.equal(sa[k], sb[k]) for k in sa if k.startswith("traj."))
    # the run continues where it stopped, on the cached features
    finetune(TrajFinetuneConfig(**{**cfg.to_dict(), "steps": 6, "resume": True}))
    rec2 = json.loads(out.with_suffix(".traj.json").read_text())
    assert rec2["steps"] == 6 and [h["step"] for h in rec2["history"]] == [0, 2, 4, 6]
    assert rec2["history"][:3] == rec["history"]


def test_flags_are_the_config_fields():
    p = _parser()
    dests = {a.dest for a in p._actions if a.dest != "help"}
    assert dests == {f for f in TrajFinetuneConfig.__dataclass_fields__}
    a = p.parse_args(["--init", "x", "--out", "y", "--no-progress", "--lr", "1e-3"])
    cfg = TrajFinetuneConfig(**vars(a))
    assert (cfg.init, cfg.progress, cfg.lr) == ("x", False, 1e-3)
    with pytest.raises(SystemExit):
        p.parse_args(["--batch-size", "many"])


def test_extending_trajdit_with_motions_keeps_what_it_computes(shipped):
    from disk.models.neural import build_neural_model
    from disk.training.traj_finetune import with_motion

    shipped_cfg = load_checkpoint(shipped).config
    model = build_neural_model(dataclasses.replace(shipped_cfg, traj_motion=0), "cpu", 0)  # no motion input
    ext = with_motion(model, 4)
    assert ext.config.traj_motion == 4 and model.config.traj_motion == 0
    gen = torch.Generator().manual_seed(0)
    lat = torch.randn(2, model.context_frames, *model.vision_shape, generator=gen)
    pos = torch.tensor([2.0, 0.0, 0.5]) + 0.05 * torch.randn(2, model.context_frames, 3, generator=gen)
    c0, c1 = model.condition(lat, pos), ext.condition(lat, pos)
    assert "motion" not in c0 and tuple(c1["motion"].shape) == (2, 4, 3)
    x, t = torch.randn(2, model.traj_len, 3, generator=gen), torch.tensor([0.2, 0.8])
    assert torch.equal(model.trajectory_velocity(x, t, c0), ext.trajectory_velocity(x, t, c1))
    with pytest.raises(ValueError, match="motion must be"):
        ext.traj(x, t, c1["ctx"], c1["prior"], None)
    with pytest.raises(ValueError, match="already reads"):
        with_motion(ext, 2)
    assert with_motion(ext, 0) is ext and with_motion(ext, 4) is ext


def test_motion_features_known_answer():
    from disk.models.config import get_config
    from disk.models.poses import MOTION_CENTER, MOTION_CHANGE_UNIT, MOTION_UNIT, motion_features

    steady = torch.tensor(MOTION_CENTER).repeat(1, 3, 1)  # [1, 3, 3]
    assert torch.equal(motion_features(steady), torch.zeros(1, 3, 3))
    accel = torch.tensor([[[2.0, 0.0, 0.0], [2.1, 0.0, 0.2], [2.2, 0.0, 0.4]]])
    f = motion_features(accel)
    assert f[0, 0].tolist() == pytest.approx([(2.2 - MOTION_CENTER[0]) / MOTION_UNIT[0], 0.0, 0.4 / MOTION_UNIT[2]])
    for k in (1, 2):  # the mean change per frame, k frames back: 0.1 m and 0.2 deg
        want = [0.1 / MOTION_CHANGE_UNIT[0], 0.0, 0.2 / MOTION_CHANGE_UNIT[2]]
        assert f[0, k].tolist() == pytest.approx(want, rel=1e-5)  # float32
    tiny = get_config("tiny")
    with pytest.raises(ValueError, match="cv_residual"):
        dataclasses.replace(tiny, traj_target="velocity", traj_motion=2)
    with pytest.raises(ValueError, match="traj_motion must be in"):
        dataclasses.replace(tiny, traj_motion=tiny.context_frames + 1)


@pytest.mark.slow
def test_motion_noise_is_measured_and_recorded(shipped, bank_path, tmp_path):
    """``motion_noise``: the context motions get noise of the size of init's own first-pose error,
    measured on the selection windows, in training and in the selection; the record says its std."""
    out = tmp_path / "noisy.safetensors"
    finetune(TrajFinetuneConfig(init=str(shipped), out=str(out), bank=str(bank_path), steps=2, eval_every=2,
                                traj_motion=4, motion_noise=1.0, **SMALL))
    rec = json.loads(out.with_suffix(".traj.json").read_text())
    std = rec["motion_noise_std"]
    assert len(std) == 3 and all(v > 0 for v in std)
    assert load_checkpoint(out).config.traj_motion == 4


@pytest.mark.slow
def test_uniform_motion_noise_scores_clean_and_noisy_motions(shipped, bank_path, tmp_path):
    """``noise_uniform``: the selection scores the clean and the noisy motions, and its score is the
    mean of the two (both recorded at every evaluation); it needs ``motion_noise``."""
    out = tmp_path / "mixed.safetensors"
    finetune(TrajFinetuneConfig(init=str(shipped), out=str(out), bank=str(bank_path), steps=2, eval_every=2,
                                traj_motion=4, motion_noise=1.0, noise_uniform=True, **SMALL))
    rec = json.loads(out.with_suffix(".traj.json").read_text())
    for h in rec["history"]:
        r = h["ratios"]
        assert {"clean 1s", "noisy 3s", "clean score", "noisy score"} <= set(r)
        assert r["score"] == pytest.approx((r["clean score"] + r["noisy score"]) / 2)
    # the initial weights read the motions: noise on them changes what they sample
    assert rec["history"][0]["ratios"]["clean score"] != rec["history"][0]["ratios"]["noisy score"]
    with pytest.raises(ValueError, match="--noise-uniform needs --motion-noise"):
        finetune(TrajFinetuneConfig(init=str(shipped), out=str(out), bank=str(bank_path), steps=1,
                                    noise_uniform=True, **SMALL))
