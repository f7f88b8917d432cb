"""Training code: the scene bank, chain-of-forward, a short training run and the sanity evaluation."""

import json
import math

import numpy as np
import pytest
import torch

from disk.models.checkpoint import load_checkpoint
from disk.models.neural import build_neural_model
from disk.training.data import SceneBank, training_seeds
from disk.training.evaluate import constant_velocity, evaluate_one_step
from disk.training.objective import chain_of_forward, compute_loss, encode_frames, sample_t, zero_init_outputs
from disk.training.run import lr_at, side_paths
from disk.training.train import TrainConfig, train
from disk.world import Scene

pytestmark = [pytest.mark.slow]

FRAMES = 24


@pytest.fixture(scope="module")
def bank():
    return SceneBank(training_seeds("train", 2), frames_per_scene=FRAMES, workers=1, offset_seed=3)


def test_seeds_are_split():
    tr, va = training_seeds("train", 5), training_seeds("val", 5)
    assert len(tr) == len(va) == 5 and not set(tr) & set(va)
    assert training_seeds("val", 3, offset=2) == va[2:5]


def test_windows_match_the_scene(bank):
    rng = np.random.default_rng(0)
    b = bank.sample(rng, 5)
    assert tuple(b.frames.shape) == (5, 10, 64, 128, 3) and b.frames.dtype == torch.uint8
    assert tuple(b.poses.shape) == (5, 10, 3) and tuple(b.future.shape) == (5, 15, 3)
    assert tuple(b.target.shape) == (5, 64, 128, 3)
    assert tuple(b.prev_frames.shape) == (5, 10, 64, 128, 3)
    assert b.index.min() >= bank.first_index and b.index.max() <= bank.last_index
    k, j = int(b.scene[0]), int(b.index[0])
    scene = Scene(bank.seeds[k])
    i = bank.scene_index(k, j)
    frames, poses = scene.context(i)
    np.testing.assert_array_equal(b.frames[0].numpy(), frames)
    np.testing.assert_allclose(b.poses[0].numpy(), poses, atol=1e-6)
    np.testing.assert_allclose(b.future[0].numpy(), scene.future_poses(i), atol=1e-6)
    np.testing.assert_allclose(b.prev_future[0].numpy(), scene.future_poses(i - 1), atol=1e-6)
    np.testing.assert_array_equal(b.target[0].numpy(), scene.frames(i + 1, 1)[0])
    np.testing.assert_array_equal(b.prev_frames[0, 1:].numpy(), b.frames[0, :-1].numpy())
    assert bank.nbytes >= bank.frames.nbytes > 0 and "MiB" in bank.memory_report()


def test_bank_is_deterministic(bank):
    again = SceneBank(bank.seeds, frames_per_scene=FRAMES, workers=1, offset_seed=3)
    np.testing.assert_array_equal(again.starts, bank.starts)
    np.testing.assert_array_equal(again.frames, bank.frames)
    a = bank.sample(np.random.default_rng(7), 4)
    c = again.sample(np.random.default_rng(7), 4)
    np.testing.assert_array_equal(a.index, c.index)
    assert torch.equal(a.frames, c.frames) and torch.equal(a.future, c.future)
    d = bank.sample(np.random.default_rng(8), 4)
    assert not (np.array_equal(a.index, d.index) and np.array_equal(a.scene, d.scene))


def test_chain_of_forward_replaces_the_last_frame(bank):
    model = build_neural_model("tiny")
    b = bank.sample(np.random.default_rng(1), 3)
    lat = encode_frames(model, b.frames)
    poses = b.poses.float()
    gen = torch.Generator().manual_seed(0)
    sel = torch.tensor([True, False, True])
    nl, npz = chain_of_forward(model, b, lat, poses, sel, gen)
    assert torch.equal(nl[:, :-1], lat[:, :-1]) and torch.equal(npz[:, :-1], poses[:, :-1])
    assert torch.equal(nl[1], lat[1]) and torch.equal(npz[1], poses[1])
    assert not torch.allclose(nl[0, -1], lat[0, -1]) and not torch.allclose(npz[2, -1], poses[2, -1])
    assert torch.isfinite(nl).all()
    nl2, np2 = chain_of_forward(model, b, lat, poses, torch.zeros(3, dtype=torch.bool), gen)
    assert torch.equal(nl2, lat) and torch.equal(np2, poses)
    # on the latent only: the poses stay the true ones
    nl3, np3 = chain_of_forward(model, b, lat, poses, sel, gen, replace_poses=False)
    assert torch.equal(np3, poses) and not torch.allclose(nl3[0, -1], lat[0, -1])


def test_fine_tune_starts_from_the_checkpoint(bank, tmp_path):
    """``init``: the run starts from the checkpoint's weights (its validation loss at step 0 is the
    checkpoint's), keeps its config and changes the weights."""
    base = tmp_path / "base.safetensors"
    common = dict(steps=3, batch_size=2, lr=1e-3, warmup_steps=1, val_scenes=0, val_windows=2, val_every=3,
                  log_every=3, ema_decay=0.0, eval_at_end=False, progress=False, checkpoint_every=0,
                  checkpoint_minutes=0)
    train(TrainConfig(out=str(base), zero_init_out=False, **common), bank=bank)
    ft = tmp_path / "ft.safetensors"
    train(TrainConfig(out=str(ft), init=str(base), cof_prob=1.0, cof_start=0.0, cof_poses=False, **common), bank=bank)
    rb = json.loads(side_paths(base)["json"].read_text())
    rf = json.loads(side_paths(ft)["json"].read_text())
    assert rf["val_history"][0]["loss"] == pytest.approx(rb["val_history"][-1]["loss"], rel=1e-5)
    assert rf["model_config"] == rb["model_config"]
    a, b = load_checkpoint(base).state_dict(), load_checkpoint(ft).state_dict()
    assert any(not torch.equal(a[k], b[k]) for k in a if not k.startswith("codec."))


def test_schedule_and_times():
    cfg = TrainConfig(lr=1e-3, warmup_steps=10, min_lr_ratio=0.1)
    assert lr_at(cfg, 0, 0.0) == pytest.approx(1e-4)
    assert lr_at(cfg, 10, 0.0) == pytest.approx(1e-3)
    assert lr_at(cfg, 10, 1.0) == pytest.approx(1e-4)
    t = sample_t(4000, 128, torch.Generator().manual_seed(0))
    assert float(t.min()) >= 0.0 and float(t.max()) <= 1.0
    assert 0.3 < float(t.mean()) < 0.5  # shifted towards the noise end like the sampler's grid


def test_short_training_run(bank, tmp_path):
    torch.manual_seed(0)
    out = tmp_path / "tiny.safetensors"
    # heads not zeroed: the residual heads would start at the baselines' loss, which 30 steps need
    # not beat; from a random head the loss must fall
    cfg = TrainConfig(out=str(out), steps=30, batch_size=4, lr=1e-3, warmup_steps=5,
                      val_scenes=0, val_windows=4, val_every=30, log_every=10, ema_decay=0.99,
                      cof_prob=0.5, cof_start=0.3, eval_at_end=False, progress=False,
                      checkpoint_every=0, checkpoint_minutes=0, zero_init_out=False)
    path = train(cfg, bank=bank)
    assert path == out and out.is_file()
    rec = json.loads(side_paths(out)["json"].read_text())
    assert rec["steps_done"] == 30 and rec["finished"] and len(rec["history"]) == 3
    assert any(h["cof_frac"] > 0 for h in rec["history"])
    assert side_paths(out)["png"].is_file()
    val = rec["val_history"]
    assert val[0]["step"] == 0 and val[-1]["step"] == 30
    assert val[-1]["loss"] < val[0]["loss"]
    assert all(math.isfinite(h["loss"]) for h in rec["history"])

    trained = load_checkpoint(out)
    init = build_neural_model("tiny")
    lat = torch.randn(1, 10, *init.vision_shape)
    poses = torch.tensor([[1.6, 0.0, 0.1]]).repeat(1, 10, 1)
    x = torch.randn(1, *init.vision_shape)
    t = torch.tensor([0.5])
    pose = torch.tensor([[0.0, 0.0, 0.0]])
    v1 = trained.vision_velocity(x, t, trained.condition(lat, poses), pose)
    v0 = init.vision_velocity(x, t, init.condition(lat, poses), pose)
    assert torch.isfinite(v1).all() and not torch.allclose(v0, v1)

    # reproducible: the same config gives the same weights
    out2 = tmp_path / "again.safetensors"
    short = dict(cfg.__dict__, out=str(out2), steps=4, val_every=0)
    out3 = tmp_path / "again2.safetensors"
    train(TrainConfig(**short), bank=bank)
    train(TrainConfig(**dict(short, out=str(out3))), bank=bank)
    a, b = load_checkpoint(out2).state_dict(), load_checkpoint(out3).state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_loss_is_finite_with_zero_init(bank):
    model = build_neural_model("tiny")
    zero_init_outputs(model)
    b = bank.sample(np.random.default_rng(2), 2)
    out = compute_loss(model, b, torch.Generator().manual_seed(0))
    assert all(torch.isfinite(v) for v in out.values())


def test_evaluate_one_step_reports_metrics():
    model = build_neural_model("tiny")
    res = evaluate_one_step(model, [Scene(training_seeds("val", 1)[0])], indices=(12,), diffusion_steps=2)
    for k in ("frame_mse", "frame_psnr", "copy_last_mse", "other_scene_mse", "traj_l2_1s",
              "traj_l2_3s", "cv_l2_3s"):
        assert k in res and math.isfinite(res[k])
    cv = constant_velocity(np.array([[2.0, 0.0, 0.0]]), 15)
    np.testing.assert_allclose(cv[0, :, 0], 2.0 * np.arange(1, 16))


def test_codec_training_embeds_and_resumes(bank, tmp_path):
    from disk.training.codec import CodecConfig, load_codec, psnr_of, train_codec
    from disk.training.train import embed_codec

    frames = bank.frames.reshape(-1, *bank.frames.shape[2:])
    cfg = CodecConfig(out=str(tmp_path / "codec.safetensors"), steps=12, minutes=None, batch_size=4,
                      lr=2e-3, warmup_steps=2, val_every=0, log_every=4, progress=False)
    before = psnr_of(load_codec_or_new(cfg), frames[:8])
    codec = train_codec(cfg, bank=bank, val_frames=frames[:8])
    loaded = load_codec(cfg.out)
    assert psnr_of(loaded, frames[:8]) > before + 1.0  # it learns
    x = torch.from_numpy(frames[:3]).permute(0, 3, 1, 2).float() / 255.0
    torch.testing.assert_close(loaded.encode(x), codec.encode(x))
    # the latent is normalised over training frames
    lat = loaded.encode(torch.from_numpy(frames[::4]).permute(0, 3, 1, 2).float() / 255.0)
    assert 0.5 < float(lat.std()) < 1.5 and abs(float(lat.mean())) < 0.5
    # resuming a finished run of 12 steps with 16 continues at step 12
    train_codec(CodecConfig(**dict(cfg.__dict__, steps=16, resume=True)), bank=bank, val_frames=frames[:8])
    rec = json.loads((tmp_path / "codec.json").read_text())
    assert rec["steps_done"] == 16
    # the world model takes it in, and its checkpoint carries the codec's weights
    model = build_neural_model("tiny")
    embed_codec(model, cfg.out)
    torch.testing.assert_close(model.codec.encode(x), load_codec(cfg.out).encode(x))
    from disk.models.checkpoint import save_checkpoint

    save_checkpoint(model, tmp_path / "m.safetensors")
    again = load_checkpoint(tmp_path / "m.safetensors")
    assert any(k.startswith("codec.") for k in again.state_dict())
    torch.testing.assert_close(again.codec.decode(again.codec.encode(x)), model.codec.decode(model.codec.encode(x)))
    wrong = CodecConfig(**dict(cfg.__dict__, out=str(tmp_path / "c8.safetensors"), channels=8, steps=1))
    train_codec(wrong, bank=bank, val_frames=frames[:2])
    with pytest.raises(ValueError, match="sizes"):
        embed_codec(build_neural_model("tiny"), wrong.out)


def load_codec_or_new(cfg):
    from disk.models.codec import ConvCodec

    torch.manual_seed(cfg.seed)
    return ConvCodec(tuple(cfg.image_size), cfg.downsample, cfg.channels, cfg.widths)


def test_training_resumes_where_it_stopped(bank, tmp_path):
    """6 steps in one go and 3 + 3 with --resume give the same weights (state: weights, EMA,
    optimizer, RNGs)."""
    base = dict(steps=6, batch_size=2, lr=1e-3, warmup_steps=2, val_scenes=0, val_windows=2,
                val_every=0, log_every=3, ema_decay=0.9, cof_prob=0.5, cof_start=0.3, draws=2,
                eval_at_end=False, progress=False, checkpoint_every=0, checkpoint_minutes=0)
    one = TrainConfig(out=str(tmp_path / "a" / "m.safetensors"), state_dir=str(tmp_path / "a"), **base)
    train(one, bank=bank)
    two = TrainConfig(**dict(one.__dict__, out=str(tmp_path / "b" / "m.safetensors"),
                             state_dir=str(tmp_path / "b"), segment_steps=3))
    train(two, bank=bank)
    assert json.loads(side_paths(tmp_path / "b" / "m.safetensors")["json"].read_text())["steps_done"] == 3
    train(TrainConfig(**dict(two.__dict__, segment_steps=None, resume=True)), bank=bank)
    a = load_checkpoint(tmp_path / "a" / "m.safetensors").state_dict()
    b = load_checkpoint(tmp_path / "b" / "m.safetensors").state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    rec = json.loads(side_paths(tmp_path / "b" / "m.safetensors")["json"].read_text())
    assert rec["steps_done"] == 6 and len(rec["segments"]) == 2


def test_decoder_fine_tune_keeps_the_latent_and_swaps_in(bank, tmp_path):
    from disk.models.checkpoint import save_checkpoint
    from disk.training.codec import CodecConfig, load_codec, swap_decoder, train_codec
    from disk.training.train import embed_codec

    frames = bank.frames.reshape(-1, *bank.frames.shape[2:])
    base = CodecConfig(out=str(tmp_path / "c.safetensors"), steps=3, minutes=None, batch_size=2,
                       val_every=0, progress=False)
    train_codec(base, bank=bank, val_frames=frames[:2])
    ft = CodecConfig(**dict(base.__dict__, out=str(tmp_path / "ft.safetensors"), init=base.out,
                            decoder_only=True, steps=3, lr=1e-2))
    train_codec(ft, bank=bank, val_frames=frames[:2])
    a, b = load_codec(base.out).net.state_dict(), load_codec(ft.out).net.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a if not k.startswith("decoder."))
    assert not all(torch.equal(a[k], b[k]) for k in a if k.startswith("decoder."))
    model = build_neural_model("tiny")
    embed_codec(model, base.out)
    save_checkpoint(model, tmp_path / "m.safetensors")
    swap_decoder(tmp_path / "m.safetensors", ft.out, tmp_path / "m2.safetensors")
    m2 = load_checkpoint(tmp_path / "m2.safetensors")
    x = torch.from_numpy(frames[:2]).permute(0, 3, 1, 2).float() / 255.0
    torch.testing.assert_close(m2.codec.encode(x), model.codec.encode(x))
    torch.testing.assert_close(m2.codec.decode(m2.codec.encode(x)), load_codec(ft.out).decode(model.codec.encode(x)))
    # a codec with another encoder would change the latent: refused
    other = CodecConfig(**dict(base.__dict__, out=str(tmp_path / "o.safetensors"), seed=1))
    train_codec(other, bank=bank, val_frames=frames[:2])
    with pytest.raises(ValueError, match="changes the latent"):
        swap_decoder(tmp_path / "m.safetensors", other.out, tmp_path / "m3.safetensors")
