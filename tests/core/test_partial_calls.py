"""Partial network calls for the caching step policies (WorldModel.probe / head / rest / finish and
the async Networks of the same names): on the packaged tiny model, a random-weights tiny variant with
velocity targets and on a small random-weights Epona, ``rest(head(...))`` is the ordinary velocity
call bit for bit (the velocity call is the head then the rest: one code path), ``finish(state,
rest)`` is rest's velocity up to float rounding (``x + (h - x)`` is not ``h`` in float32), the probe
runs no attention and no block; the analytic model refuses them by name; the batcher merges the
partial calls of concurrent rollouts; Triton's per-evaluation networks refuse them.

Tolerances: ``FINISH`` for the rounding of the cached residual (observed up to ~2e-6 on the tiny
vision, whose data target divides by 1 - t); ``MERGED`` for a merged batch against the calls alone
(the CPU's small-row linear kernels are not batch-invariant, see disk.orchestration.batching).
"""

from __future__ import annotations

import dataclasses
import threading

import pytest
import torch
import torch.nn.functional as F
from torch.testing import assert_close

from backend_stub import over_stub
from disk.models.analytic import AnalyticWorldModel
from disk.models.config import get_config
from disk.models.epona.config import EponaConfig
from disk.models.epona.model import build_epona_model
from disk.models.neural import build_neural_model
from disk.models.registry import load_world_model
from disk.orchestration.batching import PHASES, Batcher, BatchingNetworks
from disk.orchestration.rollout import LocalNetworks, Networks, run_sync

FINISH = dict(rtol=1e-5, atol=1e-5)
MERGED = dict(rtol=1e-4, atol=1e-4)
B = 3

# latent grid 4 x 8, VisDiT 2 double + 2 single blocks, TrajDiT 2 double + 1 single (so that the rest
# has a double block too)
SMALL_EPONA = EponaConfig(
    image_size=(128, 256),
    vae_embed_dim=8,
    n_layer=(1, 2, 2),
    n_head=4,
    n_embd=32,
    n_embd_dit=64,
    n_head_dit=4,
    axes_dim_dit=(4, 6, 6),
    n_layer_traj=(2, 1),
    n_embd_dit_traj=32,
    n_head_dit_traj=2,
    axes_dim_dit_traj=(4, 6, 6),
)


@pytest.fixture(autouse=True)
def _threads():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def tiny():
    return load_world_model("tiny").model


@pytest.fixture(scope="module")
def models(tiny):
    velocity = dataclasses.replace(
        get_config("tiny"), vis_target="velocity", vis_residual=False, traj_target="velocity", traj_double=2
    )
    return {
        "tiny": tiny,
        "tiny-velocity": build_neural_model(velocity, seed=3),
        "epona": build_epona_model(SMALL_EPONA, "cpu", seed=1, with_vae=False),
    }


def inputs(model, branch: str, seed: int = 0, b: int = B):
    """Seeded inputs of one evaluation: x, t, cond, pose (None for the trajectory)."""
    g = torch.Generator().manual_seed(seed)
    if hasattr(model, "cond_shapes"):  # Epona: the conditioning is the MST tokens only
        cond = {k: torch.randn(b, *s, generator=g) for k, s in model.cond_shapes().items()}
    else:
        latents = torch.randn(b, model.context_frames, *model.vision_shape, generator=g)
        poses = torch.randn(b, model.context_frames, 3, generator=g) * 0.2 + torch.tensor([1.5, 0.0, 0.0])
        cond = model.condition(latents, poses)
    t = 0.1 + 0.5 * torch.rand(b, generator=g)
    shape = model.trajectory_shape if branch == "trajectory" else model.vision_shape
    x = torch.randn(b, *shape, generator=g)
    pose = None if branch == "trajectory" else 0.3 * torch.rand(b, 3, generator=g)
    return x, t, cond, pose


def velocity(model, branch, x, t, cond, pose):
    if branch == "trajectory":
        return model.trajectory_velocity(x, t, cond)
    return model.vision_velocity(x, t, cond, pose)


def net(model, branch):
    """The branch network (TrunkNetwork) of a neural or Epona model."""
    return model._net(branch)


CASES = [(m, b) for m in ("tiny", "tiny-velocity", "epona") for b in ("trajectory", "vision")]


@pytest.mark.parametrize(("name", "branch"), CASES)
def test_rest_of_head_is_the_velocity_call_and_finish_is_rest(models, name, branch):
    model = models[name]
    assert model.supports_probes
    x, t, cond, pose = inputs(model, branch)
    v = velocity(model, branch, x, t, cond, pose)
    state = model.head(branch, x, t, cond, pose)
    for k in ("x", "ctx", "vec", "residual"):
        assert state[k].shape[0] == B, k
    assert all(v_.shape[0] == B for v_ in state.values()), {k: tuple(v_.shape) for k, v_ in state.items()}
    w = net(model, branch).width if name == "epona" else state["x"].shape[-1]
    assert tuple(state["x"].shape) == (B, x.shape[1], w) and state["residual"].dtype == torch.float32
    rest = model.rest(branch, state)
    assert set(rest) == {"velocity", "rest"}
    assert rest["velocity"].dtype == torch.float32 and rest["velocity"].shape == v.shape
    assert torch.equal(rest["velocity"], v), (rest["velocity"] - v).abs().max()
    assert rest["rest"].shape == state["x"].shape and rest["rest"].dtype == torch.float32
    assert bool(rest["rest"].abs().max() > 0) and bool(state["residual"].abs().max() > 0)
    fin = model.finish(branch, state, rest["rest"])
    assert fin.dtype == torch.float32
    assert_close(fin, rest["velocity"], **FINISH)
    # a stale residual gives another velocity: finish does read it
    assert not torch.allclose(model.finish(branch, state, torch.zeros_like(rest["rest"])), fin)


@pytest.mark.parametrize(("name", "branch"), CASES)
def test_the_probe_is_the_first_blocks_modulated_input_and_runs_no_attention(models, name, branch, monkeypatch):
    model = models[name]
    x, t, cond, pose = inputs(model, branch)
    network = net(model, branch)
    blocks = [*network.double_blocks, *network.single_blocks, network.final_layer_module()]
    ran: list[str] = []
    hooks = [blk.register_forward_hook(lambda m, i, o: ran.append(type(m).__name__)) for blk in blocks]
    attended: list[int] = []
    sdpa = F.scaled_dot_product_attention

    def counting(*a, **k):
        attended.append(1)
        return sdpa(*a, **k)

    monkeypatch.setattr(F, "scaled_dot_product_attention", counting)
    try:
        p = model.probe(branch, x, t, cond, pose)
        assert ran == [] and attended == []
        assert p.dtype == torch.float32
        state = model.head(branch, x, t, cond, pose)
        assert len(ran) == 1 and len(attended) == 1  # the head: the first double block, one attention
    finally:
        for h in hooks:
            h.remove()
    assert tuple(p.shape) == tuple(state["x"].shape)
    assert tuple(p.shape[:2]) == (B, x.shape[1])
    # the probe is what the first block's qkv projection reads from the x stream: capture it there
    first = network.double_blocks[0]
    qkv = first.img.qkv if hasattr(first, "img") else first.img_attn.qkv
    seen: list[torch.Tensor] = []
    hook = qkv.register_forward_hook(lambda m, i, o: seen.append(i[0].float()))
    try:
        model.head(branch, x, t, cond, pose)
    finally:
        hook.remove()
    assert torch.equal(seen[0], p)
    # it depends on t
    assert not torch.allclose(model.probe(branch, x, t * 0.5, cond, pose), p)


def test_the_analytic_model_refuses_the_partial_calls_by_name():
    model = AnalyticWorldModel()
    assert not model.supports_probes
    x, t = torch.zeros(1, *model.trajectory_shape), torch.zeros(1)
    cond: dict = {}
    with pytest.raises(ValueError, match=r"policy teacache: model analytic has no transformer blocks to probe "
                       r"\(policies that need probes: teacache, first_block\)"):
        model.probe("trajectory", x, t, cond)
    for call in (
        lambda: model.head("trajectory", x, t, cond),
        lambda: model.rest("trajectory", {}),
        lambda: model.finish("trajectory", {}, x),
    ):
        with pytest.raises(ValueError, match="policy first_block: model analytic has no transformer blocks"):
            call()
    with pytest.raises(ValueError, match="policy teacache: model analytic"):
        run_sync(LocalNetworks(model).probe("trajectory", x, t, cond))


def test_bad_branches_poses_and_states_are_named(tiny):
    x, t, cond, pose = inputs(tiny, "vision")
    with pytest.raises(ValueError, match="branch: one of trajectory, vision, got 'audio'"):
        tiny.head("audio", x, t, cond, pose)
    with pytest.raises(ValueError, match="pose: the vision branch needs the first predicted pose"):
        tiny.probe("vision", x, t, cond)
    with pytest.raises(ValueError, match=r"x must be \[b, 15, 3\]"):
        tiny.head("trajectory", x, t, cond)  # the model's own input checks
    state = tiny.head("vision", x, t, cond, pose)
    with pytest.raises(ValueError, match="state: no 'vec'"):
        tiny.rest("vision", {k: v for k, v in state.items() if k != "vec"})
    with pytest.raises(ValueError, match=r"rest must be \[3, 128, 128\]"):
        tiny.finish("vision", state, torch.zeros(3, 5))


def test_local_networks_make_the_models_partial_calls(tiny):
    nets = LocalNetworks(tiny)
    for branch in ("trajectory", "vision"):
        x, t, cond, pose = inputs(tiny, branch, seed=4)
        assert torch.equal(run_sync(nets.probe(branch, x, t, cond, pose)), tiny.probe(branch, x, t, cond, pose))
        state = run_sync(nets.head(branch, x, t, cond, pose))
        ref = tiny.head(branch, x, t, cond, pose)
        assert set(state) == set(ref) and all(torch.equal(state[k], ref[k]) for k in ref)
        rest = run_sync(nets.rest(branch, state))
        assert torch.equal(rest["velocity"], velocity(tiny, branch, x, t, cond, pose))
        assert torch.equal(run_sync(nets.finish(branch, state, rest["rest"])), tiny.finish(branch, state, rest["rest"]))
    with pytest.raises(NotImplementedError):
        run_sync(Networks().head("trajectory", x, t, cond))


def test_phases_place_each_branchs_partial_calls_with_it():
    assert PHASES == (
        "condition",
        "trajectory.probe", "trajectory.head", "trajectory.rest", "trajectory.finish", "trajectory",
        "vision.probe", "vision.head", "vision.rest", "vision.finish", "vision",
        "decode",
    )  # fmt: skip


class Collector:
    def __init__(self) -> None:
        self.items: list = []
        self.end: list = []
        self.done = threading.Event()

    def __call__(self, kind, value) -> None:
        if kind == "item":
            self.items.append(value)
        else:
            self.end.append((kind, value))
            self.done.set()


async def partial_rollout(nets: Networks, branch: str, x, t, cond, pose):
    """A stand-in for a caching sampler's step: probe, head, rest and finish of one branch."""
    p = await nets.probe(branch, x, t, cond, pose)
    state = await nets.head(branch, x, t, cond, pose)
    rest = await nets.rest(branch, state)
    fin = await nets.finish(branch, state, rest["rest"])
    yield {"probe": p, "state": state, "rest": rest, "finish": fin}


def test_the_batcher_merges_concurrent_partial_calls_of_a_branch(tiny):
    nets = BatchingNetworks(LocalNetworks(tiny))
    jobs = [("trajectory", 1, 2), ("trajectory", 2, 1), ("vision", 3, 2), ("vision", 4, 3)]
    ins = [inputs(tiny, branch, seed=s, b=b) for branch, s, b in jobs]
    batcher = Batcher(name="disk-engine-partial-test")
    hold = threading.Event()
    try:
        batcher.submit(hold.wait)  # the four start in the same round
        cs = [Collector() for _ in jobs]
        for (branch, _, _), args, c in zip(jobs, ins, cs):
            batcher.add(partial_rollout(nets, branch, *args), c)
        hold.set()
        for c in cs:
            assert c.done.wait(120)
    finally:
        hold.set()
        batcher.shutdown()
    st = batcher.stats
    for branch, n in (("trajectory", 3), ("vision", 5)):
        for call in ("probe", "head", "rest", "finish"):
            kind = f"{branch}.{call}"
            assert (st.calls[kind], st.merged[kind], st.samples[kind]) == (1, 2, n), kind
        assert st.calls[branch] == 0
    for (branch, _, _), (x, t, cond, pose), c in zip(jobs, ins, cs):
        assert c.end == [("end", None)], c.end
        (got,) = c.items
        assert_close(got["probe"], tiny.probe(branch, x, t, cond, pose), **MERGED)
        alone = tiny.head(branch, x, t, cond, pose)
        assert set(got["state"]) == set(alone)
        for k in alone:
            assert_close(got["state"][k], alone[k], **MERGED)
        v = velocity(tiny, branch, x, t, cond, pose)
        assert_close(got["rest"]["velocity"], v, **MERGED)
        assert_close(got["finish"], v, **MERGED)


def test_a_bad_branch_fails_only_its_own_rollout(tiny):
    nets = BatchingNetworks(LocalNetworks(tiny))
    x, t, cond, pose = inputs(tiny, "trajectory", seed=6, b=1)
    batcher = Batcher(name="disk-engine-partial-test")
    try:
        bad, good = Collector(), Collector()
        batcher.add(partial_rollout(nets, "audio", x, t, cond, pose), bad)
        batcher.add(partial_rollout(nets, "trajectory", x, t, cond, pose), good)
        assert bad.done.wait(60) and good.done.wait(60)
    finally:
        batcher.shutdown()
    ((kind, err),) = bad.end
    assert kind == "error" and "branch: one of trajectory, vision, got 'audio'" in str(err)
    assert good.end == [("end", None)] and len(good.items) == 1


def test_triton_per_evaluation_networks_refuse_the_partial_calls(tiny):
    with over_stub("disk.triton.networks") as networks:
        nets = networks.TritonNetworks(tiny, "per_evaluation")
        x, t, cond, pose = inputs(tiny, "vision", b=1)
        calls = {
            "probe": nets.probe("vision", x, t, cond, pose),
            "head": nets.head("vision", x, t, cond, pose),
            "rest": nets.rest("vision", {}),
            "finish": nets.finish("vision", {}, x),
        }
        for name, coro in calls.items():
            with pytest.raises(ValueError, match=f"{name}: policies teacache and first_block need triton_sampling "
                               r"per_branch \(the branch model samples in process\)") as e:
                run_sync(coro)
            assert isinstance(e.value, networks.BackendError)
