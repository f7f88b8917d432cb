"""Epona end to end: a checkpoint in Epona's own layout (written here from the reference modules at a
reduced width, random weights), converted by ``disk convert-epona``, loaded by ``load_world_model``,
gives the reference's outputs: the MST features, and one whole rollout step under policy ``none``
with the same noise against the reference's ``step_eval`` (trajectory and frame latent)."""

from __future__ import annotations

import dataclasses
import types

import pytest
import torch

from disk.models import load_world_model
from disk.models.epona.checkpoint import convert_epona, read_epona_state_dict
from disk.models.epona.config import SMALL, EponaConfig, read_epona_config
from disk.models.epona.convert import main as convert_main
from disk.models.epona.model import EponaWorldModel
from disk.orchestration import RolloutEngine
from disk.orchestration.rollout import initial_noise
from disk_client.protocol import DiskConfig
from epona_ref import no_cuda, reference

K = 6  # diffusion steps of the rollout-step test (the reference's num_sampling_steps)


def write_config(path, cfg: EponaConfig) -> None:
    """An Epona config file (plain assignments, as configs/dit_config_dcae_*.py) for ``cfg``."""
    lines = ["# Epona config at a reduced width (written by the test)", "seed=1234", "outdir='exp'"]
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        lines.append(f"{f.name}={list(v) if isinstance(v, tuple) else v!r}")
    path.write_text("\n".join(lines) + "\n")


def reference_args(cfg: EponaConfig) -> types.SimpleNamespace:
    """The ``args`` Epona's TrainTransformersDiT reads."""
    d = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)}
    d = {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}
    d.update(pkeep=0.7, batch_size=1, lambda_yaw_pose=1.0, num_sampling_steps=K, drop_feature=0, mask_data=0)
    return types.SimpleNamespace(**d)


@pytest.fixture(scope="module")
def ref():
    """The reference world model (MST + VisDiT + TrajDiT) at the reduced width, seeded."""
    mod = reference("models.model")
    sampling = reference("models.modules.sampling")
    orig = sampling.prepare_ids

    def prepare_ids_cpu(*a, **k):  # the reference moves its ids to "cuda"
        return orig(*a, **{**k, "device": "cpu"})

    mod.prepare_ids = prepare_ids_cpu
    torch.manual_seed(0)
    with no_cuda():
        m = mod.TrainTransformersDiT(reference_args(SMALL), condition_frames=SMALL.condition_frames)
    # default inits leave some layers at zero (adaLN, final layers): give every weight a value
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for p in m.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * 0.2)
    return m.eval()


@pytest.fixture(scope="module")
def epona_files(ref, tmp_path_factory):
    """The reference's weights saved in Epona's release layout, and its config file."""
    d = tmp_path_factory.mktemp("epona")
    sd = {}
    for prefix, net in (("module.model.", ref.model), ("module.dit.", ref.dit), ("module.traj_dit.", ref.traj_dit)):
        sd.update({prefix + k: v.clone() for k, v in net.state_dict().items()})
    torch.save({"model_state_dict": sd, "epoch": 3}, d / "epona.pkl")
    write_config(d / "config.py", SMALL)
    return d


def test_config_file_round_trip(epona_files):
    assert read_epona_config(epona_files / "config.py") == SMALL


def test_convert_cli_and_load(epona_files, tmp_path, capsys):
    out = tmp_path / "ckpt"
    assert convert_main(["--checkpoint", str(epona_files / "epona.pkl"), "--config",
                         str(epona_files / "config.py"), "--out", str(out)]) == 0
    assert "wrote" in capsys.readouterr().out
    loaded = load_world_model("tiny", checkpoint=out)  # the checkpoint says what it holds
    assert isinstance(loaded.model, EponaWorldModel) and not loaded.random_weights
    assert loaded.model.config == SMALL and not loaded.model.has_vae
    with pytest.raises(ValueError, match="no DC-AE"):
        loaded.model.codec.decode(torch.zeros(1, SMALL.img_token_size, SMALL.vae_emb_dim))


def test_mst_features_match_the_reference(ref, epona_files, tmp_path):
    convert_epona(epona_files / "epona.pkl", epona_files / "config.py", tmp_path / "c")
    model = load_world_model("epona", checkpoint=tmp_path / "c").model
    g = torch.Generator().manual_seed(2)
    b, t = 2, SMALL.condition_frames
    latents = torch.randn(b, t, SMALL.img_token_size, SMALL.vae_emb_dim, generator=g)
    poses = torch.stack([torch.rand(b, t, generator=g) * 6, torch.randn(b, t, generator=g) * 0.2,
                         torch.randn(b, t, generator=g) * 2], dim=-1)
    ours = model.condition(latents, poses)["ctx"]
    padded = torch.cat([poses, torch.zeros(b, 1, 3)], dim=1)
    pose_idx, yaw_idx = model.pose_indices(padded)
    with no_cuda(), torch.no_grad():
        theirs, _ = ref.model.evaluate(latents, pose_idx, yaw_idx, sample_last=True)
    torch.testing.assert_close(ours, theirs.reshape(ours.shape), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("problem", ["missing", "unexpected", "shape", "foreign", "no_traj"])
def test_bad_checkpoints_are_refused_naming_the_keys(epona_files, tmp_path, problem):
    sd = torch.load(epona_files / "epona.pkl", weights_only=True)["model_state_dict"]
    key = next(k for k in sd if k.startswith("module.dit.") and k.endswith("weight"))
    if problem == "missing":
        del sd[key]
        needle = "1 missing keys: " + key[len("module."):]
    elif problem == "unexpected":
        sd["module.dit.extra.weight"] = torch.zeros(2)
        needle = "1 unexpected keys: dit.extra.weight"
    elif problem == "shape":
        sd[key] = torch.zeros(3, 3)
        needle = "1 keys of the wrong shape: " + key[len("module."):]
    elif problem == "foreign":
        sd["module.discriminator.w"] = torch.zeros(1)
        needle = "outside Epona's networks"
    else:
        sd = {k: v for k, v in sd.items() if not k.startswith("module.traj_dit.")}
        needle = "no TrajDiT"
    torch.save({"model_state_dict": sd}, tmp_path / "bad.pkl")
    with pytest.raises(ValueError, match=needle.replace(".", r"\.").replace("(", r"\(")):
        convert_epona(tmp_path / "bad.pkl", epona_files / "config.py", tmp_path / "out")
    assert not (tmp_path / "out" / "model.safetensors").exists()


def test_a_config_of_another_width_is_refused(epona_files, tmp_path):
    write_config(tmp_path / "wide.py", dataclasses.replace(SMALL, n_embd=128))
    with pytest.raises(ValueError, match="wrong shape"):
        convert_epona(epona_files / "epona.pkl", tmp_path / "wide.py", tmp_path / "out")


def test_read_state_dict_accepts_files_saved_without_ddp(ref, tmp_path):
    torch.save({"model_state_dict": {"dit." + k: v for k, v in ref.dit.state_dict().items()}
                | {"model." + k: v for k, v in ref.model.state_dict().items()}
                | {"traj_dit." + k: v for k, v in ref.traj_dit.state_dict().items()}}, tmp_path / "x.pkl")
    sd = read_epona_state_dict(tmp_path / "x.pkl")
    assert set(k.split(".", 1)[0] for k in sd) == {"model", "dit", "traj_dit"}


def test_a_triton_process_loads_only_its_networks(epona_files, tmp_path):
    from disk.models.epona.checkpoint import load_epona_checkpoint
    from disk.triton.protocol import PARTS

    convert_epona(epona_files / "epona.pkl", epona_files / "config.py", tmp_path / "c")
    full = load_epona_checkpoint(tmp_path / "c")
    g = torch.Generator().manual_seed(3)
    ctx = {"ctx": torch.randn(2, SMALL.total_token_size, SMALL.n_embd, generator=g)}
    x_t = torch.randn(2, SMALL.traj_len, 3, generator=g)
    x_v = torch.randn(2, SMALL.img_token_size, SMALL.vae_emb_dim, generator=g)
    t, pose = torch.tensor([0.2, 0.7]), torch.tensor([[0.1, 0.0, 0.05], [-0.2, 0.01, 0.0]])
    vis = load_epona_checkpoint(tmp_path / "c", parts=PARTS["vision"])
    torch.testing.assert_close(vis.vision_velocity(x_v, t, ctx, pose), full.vision_velocity(x_v, t, ctx, pose), rtol=0, atol=0)
    assert vis.stt.img_projector[0].weight.is_meta and not vis.stt.yaw_projector[0].weight.is_meta
    assert vis.traj_dit.traj_in.weight.is_meta
    traj = load_epona_checkpoint(tmp_path / "c", parts=PARTS["trajectory"])
    torch.testing.assert_close(traj.trajectory_velocity(x_t, t, ctx), full.trajectory_velocity(x_t, t, ctx), rtol=0, atol=0)
    assert all(p.is_meta for p in traj.dit.parameters())
    with pytest.raises(ValueError, match="parts: unknown"):
        load_epona_checkpoint(tmp_path / "c", parts=("decoder",))
    orchestrator = load_epona_checkpoint(tmp_path / "c", parts=PARTS["rollout"])  # converted without --vae
    with pytest.raises(ValueError, match="no DC-AE"):
        orchestrator.codec.decode(x_v)


@pytest.fixture(scope="module")
def converted_with_vae(epona_files, tmp_path_factory):
    """The reference world model plus a DC-AE at the reduced width (random weights, saved as Epona's
    fine-tuned DC-AE file, ``{"model": state_dict}``), converted."""
    from disk.models.epona.dcae import EponaDCAE

    d = tmp_path_factory.mktemp("withvae")
    torch.manual_seed(4)
    dcae = EponaDCAE(widths=SMALL.dcae_widths, encoder_depths=SMALL.dcae_encoder_depths,
                     decoder_depths=SMALL.dcae_decoder_depths, temporal_frames=SMALL.temporal_patch_size)
    torch.save({"model": dcae.state_dict()}, d / "dcae.pth")
    assert convert_main(["--checkpoint", str(epona_files / "epona.pkl"), "--config", str(epona_files / "config.py"),
                         "--vae", str(d / "dcae.pth"), "--out", str(d / "ckpt")]) == 0
    return d / "ckpt"


def test_one_rollout_step_matches_the_reference_step_eval(ref, converted_with_vae, monkeypatch):
    """Policy ``none`` on our engine against Epona's ``step_eval`` (self-predicted pose), same noise."""
    model = load_world_model("epona", checkpoint=converted_with_vae).model
    assert model.has_vae
    g = torch.Generator().manual_seed(5)
    b, t = 2, SMALL.condition_frames
    latents = torch.randn(b, t, SMALL.img_token_size, SMALL.vae_emb_dim, generator=g)
    poses = torch.stack([2 + torch.rand(b, t, generator=g), torch.randn(b, t, generator=g) * 0.1,
                         torch.randn(b, t, generator=g)], dim=-1)
    seeds = [11, 12]
    engine = RolloutEngine(model)
    state = engine.start_from_latents(latents, poses, seeds)
    result = engine.step(state, DiskConfig(policy="none", diffusion_steps=K))

    noise = [torch.stack([initial_noise(s, 0, "trajectory", model.trajectory_shape) for s in seeds]),
             torch.stack([initial_noise(s, 0, "vision", model.vision_shape) for s in seeds])]
    real_randn = torch.randn
    monkeypatch.setattr(torch, "randn", lambda *shape, **kw: noise.pop(0) if noise else real_randn(*shape, **kw))
    padded = torch.cat([poses, torch.zeros(b, 1, 3)], dim=1)
    with no_cuda():
        traj, lat = ref.step_eval(latents, padded[..., :2], padded[..., 2:], sample_last=True, self_pred_traj=True)
    monkeypatch.setattr(torch, "randn", real_randn)
    assert not noise  # both draws were ours
    torch.testing.assert_close(result.trajectory, traj, rtol=1e-5, atol=1e-5)
    # the latent within 1e-5 of its largest entry: float32 kernels differ by CPU (oneDNN's GEMM on
    # AVX-512 sums in another order than on AVX2: measured 5.9e-5 against 5.2e-6 on latents of
    # magnitude up to 12.4 after the K steps); a wrong operation would be off by orders more
    want = lat.reshape(result.latents.shape)
    torch.testing.assert_close(result.latents, want, rtol=1e-5, atol=1e-5 * float(want.abs().max()))
    # the frame is our DC-AE's decode of that latent; the next window holds the latent and the first pose
    torch.testing.assert_close(state.latents[:, -1], result.latents)
    torch.testing.assert_close(state.poses[:, -1], result.trajectory[:, 0])
    assert result.frames.shape == (b, *SMALL.image_size, 3)
