"""Driving sessions (issue 28): pose-controlled steps in the engine, the drive store (memory and a
real Redis), and WebSocket ``/v1/drive`` on a real gateway (uvicorn, the analytic model): a driven
step equals the engine's step with the same plan, a session survives a disconnect and moves
between gateways that share Redis, and every bad message gets an error naming the field while the
connection goes on serving."""

import json
import math

import numpy as np
import pytest
import torch
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from disk.drive_store import MemoryDriveStore, RedisDriveStore, SessionRefused
from disk.driving import Drive, DriveService
from disk.gateway.app import create_app
from disk.gateway.backends import EmbeddedBackend
from disk.models import load_world_model
from disk.orchestration import RolloutEngine, run_sync
from disk.orchestration.trace import build_trace, replay_trace, step_event
from disk.service import RolloutService
from disk.world import scene_contexts
from disk_client.protocol import DiskConfig, DriveOpen
from gateway_server import Gateway, gateway_metric, settings
from redis_server import RedisServer

SMALL = {"diffusion_steps": 12}


@pytest.fixture(scope="module")
def model():
    return load_world_model("analytic").model


def cv_plan(motion, n):
    """The constant-velocity plan of a motion (small yaw: the motion added up)."""
    return [[float(v) * (k + 1) for v in motion] for k in range(n)]


# -- the engine ------------------------------------------------------------------------------------
def engine_state(model, seed=3):
    frames, poses = scene_contexts([seed], model.codec.image_size, model.context_frames)
    return RolloutEngine(model), torch.from_numpy(frames), torch.from_numpy(poses)


def test_a_plan_conditions_the_vision_and_enters_the_window(model):
    engine, frames, poses = engine_state(model)
    config = DiskConfig(**SMALL)
    own = engine.start(frames, poses, [3])
    free = engine.step(own, config)  # the model drives itself
    planned = engine.start(frames, poses, [3])
    plan = torch.tensor([cv_plan([1.5, 0.2, 1.0], model.traj_len)])
    driven = run_sync(engine.astep(planned, config, plan=plan))
    # TrajDiT ran alike (same noise, same context) and is returned beside the plan
    assert torch.equal(driven.trajectory, free.trajectory)
    assert torch.equal(driven.plan, plan)
    # the window took the plan's first pose, not TrajDiT's
    assert torch.allclose(planned.poses[0, -1], plan[0, 0])
    assert not torch.allclose(own.poses[0, -1], plan[0, 0])
    # the vision was conditioned on it: another frame than the free step's
    assert not torch.equal(driven.latents, free.latents)
    # the same plan again gives the same step (the noise is the seed's)
    again = run_sync(engine.astep(engine.start(frames, poses, [3]), config, plan=plan))
    assert torch.equal(again.frames, driven.frames)


def test_without_trajdit_only_the_vision_runs_ungated(model):
    engine, frames, poses = engine_state(model)
    config = DiskConfig(**SMALL)
    plan = torch.tensor([cv_plan([1.5, 0.0, 0.0], model.traj_len)])
    with_traj = run_sync(engine.astep(engine.start(frames, poses, [3]), config, plan=plan))
    state = engine.start(frames, poses, [3])
    alone = run_sync(engine.astep(state, config, plan=plan, predict_trajectory=False))
    assert tuple(alone.trajectory.shape) == (1, 0, 3) and set(alone.records) == {"vision"}
    assert alone.gate == "none" and int(alone.gate_triggers()[0]) == 0
    assert int(alone.evaluations("trajectory")[0]) == 0
    # the documented choice: no trajectory flags reach the vision, and beta is the vision's rho alone
    assert float(alone.beta[0]) == float(alone.records["vision"].safety_ratio()[0])
    assert alone.seed_states()[0].trajectory is None
    ev = step_event(alone, "s")
    assert ev.decisions.trajectory == [""] and ev.evaluations.trajectory == [0]
    # the gate forced vision computes where TrajDiT ran (the analytic model's flags fire): a difference
    assert int(with_traj.gate_triggers()[0]) > 0
    # the trace of vision-only steps replays against the contract (seeding from the vision alone)
    second = run_sync(engine.astep(state, config, plan=plan, predict_trajectory=False))
    report = replay_trace(build_trace(config, [alone, second]))
    assert report.ok and report.decisions == 2 * config.diffusion_steps, report.mismatches
    with pytest.raises(ValueError, match="predict_trajectory"):
        run_sync(engine.astep(state, config, predict_trajectory=False))
    with pytest.raises(ValueError, match="plan: expected shape"):
        run_sync(engine.astep(state, config, plan=plan[:, :3]))


def test_a_drive_round_trips_through_its_bytes(model):
    svc = DriveService(RolloutService(model))
    msg = DriveOpen.model_validate({"type": "open", "seed": 2, "disk": {**SMALL, "policy": "error_control"}})
    drive = svc.start(msg, "a", *svc.context(msg))
    plan = svc.plan(cv_plan([2.0, 0.0, 0.0], model.traj_len))
    run_sync(svc.astep(drive, plan))
    back = Drive.from_bytes(drive.to_bytes(), svc.latent_shape, model.device)
    assert back.session_id == "a" and back.state.step == 1 and back.motions == drive.motions
    assert torch.equal(back.state.latents, drive.state.latents) and torch.equal(back.state.beta, drive.state.beta)
    assert set(back.state.tolerance) == {"trajectory", "vision"}
    a, b = run_sync(svc.astep(drive, plan)), run_sync(svc.astep(back, plan))
    assert torch.equal(a.frames, b.frames)
    for junk in (b"", b"\x08\x00\x00\x00\x00\x00\x00\x00{}", drive.to_bytes()[:100]):
        with pytest.raises(ValueError, match="not a stored drive"):
            Drive.from_bytes(junk, svc.latent_shape, model.device)
    with pytest.raises(ValueError, match="context window"):
        Drive.from_bytes(drive.to_bytes(), (3, *svc.latent_shape[1:]), model.device)


# -- the drive store ---------------------------------------------------------------------------------
def exercise_store(store, tenant="t"):
    store.create("s", tenant, "A", b"one")
    with pytest.raises(SessionRefused) as e:
        store.create("s", tenant, "B", b"x")
    assert e.value.status == 409 and e.value.kind == "session_exists"
    with pytest.raises(SessionRefused) as e:
        store.claim("s", tenant, "B")
    assert e.value.status == 409 and e.value.kind == "session_held" and "drive_lease_s" in str(e.value)
    store.save("s", tenant, "A", b"two")
    assert store.claim("s", tenant, "A") == b"two"
    store.release("s", tenant, "A")
    assert store.claim("s", tenant, "B") == b"two"  # left: another connection takes it up
    with pytest.raises(SessionRefused):
        store.save("s", tenant, "A", b"stale")  # A lost it
    with pytest.raises(SessionRefused) as e:
        store.claim("s", "other", "B")  # another tenant's namespace
    assert e.value.status == 404
    store.delete("s", tenant, "B")
    with pytest.raises(SessionRefused) as e:
        store.claim("s", tenant, "B")
    assert e.value.status == 404 and "unknown or expired" in str(e.value)


def test_memory_store_leases_caps_and_ttl():
    now = [0.0]
    store = MemoryDriveStore(ttl_s=10, max_sessions=3, max_per_tenant=2, lease_s=2, clock=lambda: now[0])
    exercise_store(store)
    store.create("a", "t", "A", b"1")
    store.create("b", "t", "A", b"1")
    with pytest.raises(SessionRefused) as e:
        store.create("c", "t", "A", b"1")
    assert e.value.status == 429 and "max_sessions_per_key 2" in str(e.value)
    store.create("c", "u", "A", b"1")
    with pytest.raises(SessionRefused) as e:
        store.create("d", "v", "A", b"1")
    assert e.value.status == 429 and "max_sessions 3" in str(e.value)
    now[0] = 3.0  # past A's lease: a connection that died without a word leaves the session
    assert store.claim("a", "t", "B") == b"1"
    now[0] = 14.0  # past the TTL of those not written since
    with pytest.raises(SessionRefused) as e:
        store.claim("b", "t", "B")
    assert e.value.status == 404
    assert len(store) == 0


@pytest.mark.redis
def test_redis_store_leases_caps_and_ttl():
    with RedisServer() as r:
        store = RedisDriveStore(r.url, 0.6, 3, 2, lease_s=0.2, namespace="dt")
        exercise_store(store)
        store.create("a", "t", "A", b"1")
        store.create("b", "t", "A", b"1")
        with pytest.raises(SessionRefused) as e:
            store.create("c", "t", "A", b"1")
        assert e.value.status == 429 and "max_sessions_per_key 2" in str(e.value)
        import time

        time.sleep(0.3)  # past A's lease
        assert store.claim("a", "t", "B") == b"1"
        time.sleep(0.7)  # past the TTL
        with pytest.raises(SessionRefused) as e:
            store.claim("b", "t", "B")
        assert e.value.status == 404
        store.create("c", "t", "A", b"1")  # the expired ones left the tenant's count
        store.close()


# -- WebSocket /v1/drive ---------------------------------------------------------------------------
def serve(model, **kw):
    s = settings(**kw)
    backend = EmbeddedBackend(RolloutService(model, settings=s))
    return Gateway(create_app(backend, s, model.codec.image_size, model.context_frames), s)


def ws_url(gw):
    return gw.url.replace("http://", "ws://") + "/v1/drive"


def ask(ws, msg):
    ws.send(msg if isinstance(msg, (str, bytes)) else json.dumps(msg))
    return json.loads(ws.recv(timeout=60))


@pytest.fixture(scope="module")
def gw(model):
    with serve(model) as g:
        yield g


def open_msg(**kw):
    return {"type": "open", "seed": 5, "disk": SMALL, **kw}


@pytest.mark.slow
def test_a_driven_step_is_the_engines_step_with_the_plan(gw, model):
    with connect(ws_url(gw)) as ws:
        opened = ask(ws, open_msg())
        assert opened["type"] == "opened" and opened["step"] == 0 and opened["traj_len"] == model.traj_len
        assert opened["scored"] is True and len(opened["pose_range"]) == 3
        events = []
        for _ in range(3):
            plan = cv_plan(opened["motion"] if not events else events[-1]["plan"][0], model.traj_len)
            events.append(ask(ws, {"type": "step", "plan": plan}))
        closed = ask(ws, {"type": "close"})
    assert [e["step"] for e in events] == [0, 1, 2] and all(e["type"] == "frame" for e in events)
    assert all(len(e["frames"]) == 1 and len(e["trajectory"][0]) == model.traj_len for e in events)
    # the same drive in process, plan by plan
    svc = DriveService(RolloutService(model))
    msg = DriveOpen.model_validate(open_msg())
    drive = svc.start(msg, "x", *svc.context(msg))
    from disk.gateway.rollouts import png_b64

    for e in events:
        r = run_sync(svc.astep(drive, svc.plan(e["plan"])))
        assert png_b64(r.frames[0].numpy()) == e["frames"][0]
        assert np.allclose(r.trajectory.numpy(), e["trajectory"], atol=1e-6)
        assert e["evaluations"]["vision"] == r.evaluations("vision").tolist()
    assert closed["type"] == "closed" and closed["steps"] == 3 and len(closed["path"]) == 3
    score = closed["score"]
    assert score == svc.score(drive).model_dump() and score["scored_steps"] == 3
    assert 0 <= score["pdms"] <= 1 and score["no_collision"] in (0.0, 1.0)


@pytest.mark.slow
def test_trajdit_off_returns_no_prediction(gw, model):
    with connect(ws_url(gw)) as ws:
        opened = ask(ws, open_msg(predict_trajectory=False))
        ev = ask(ws, {"type": "step", "plan": cv_plan(opened["motion"], model.traj_len)})
        assert "trajectory" not in ev and ev["evaluations"]["trajectory"] == [0]
        assert ev["decisions"]["trajectory"] == [""] and ev["gate_triggers"] == [0]
        assert "trajectory" not in ev["seed_states"][0]
        ev = ask(ws, {"type": "step", "plan": cv_plan(opened["motion"], model.traj_len)})
        assert ev["step"] == 1
        ask(ws, {"type": "close"})


@pytest.mark.slow
def test_bad_messages_are_named_and_the_connection_goes_on(gw, model):
    n = model.traj_len
    with connect(ws_url(gw)) as ws:
        e = ask(ws, {"type": "step", "plan": cv_plan([1, 0, 0], n)})
        assert (e["type"], e["status"], e["error"]["kind"]) == ("error", 409, "no_session")
        opened = ask(ws, open_msg())
        cases = [
            ({"type": "step", "plan": cv_plan([1, 0, 0], n - 1)}, 422, f"expected {n} poses"),
            ({"type": "step", "plan": [[1, 2]] * n}, 422, "plan[0]: List should have at least 3"),
            ('{"type": "step", "plan": [[1, 0, NaN]]}', 422, "finite"),
            ('{"type": "step", "plan": [[1, 0, Infinity]]}', 422, "finite"),
            ({"type": "step", "plan": [[1, 0, 500]] * n}, 422, "less than or equal to 200"),
            ({"type": "step", "plan": [[-3, 0, 0]] * n}, 422, "plan[0]: x must be within [0, 50]"),
            ({"type": "step", "plan": [[1, 0, 30]] * n}, 422, "plan[0]: yaw must be within [-12, 12]"),
            ({"type": "step", "plan": [["1", 0, 0]] * n}, 422, "plan[0][0]"),
            ({"type": "step", "plan": cv_plan([1, 0, 0], n), "extra": 1}, 422, "unknown field"),
            ({"type": "fly"}, 422, "type: one of open, attach, step, close"),
            ([1, 2], 422, "type: one of"),
            ("{", 400, "not JSON"),
            (b"\x00\x01", 400, "JSON text frames only"),
            (open_msg(), 409, "this connection holds"),
            ({"type": "open", "disk": {"theta": -1}}, 422, "disk.theta"),
        ]
        for msg, status, text in cases:
            e = ask(ws, msg)
            assert e["type"] == "error" and e["status"] == status and text in e["error"]["message"], (msg, e)
        ev = ask(ws, {"type": "step", "plan": cv_plan(opened["motion"], n)})
        assert ev["type"] == "frame" and ev["step"] == 0  # nothing refused advanced the session
        ask(ws, {"type": "close"})
        e = ask(ws, {"type": "open", "seed": 1, "scenario": "no-such-scene", "disk": SMALL})
        assert e["status"] == 422 and "scenario" in e["error"]["message"]


@pytest.mark.slow
def test_a_session_survives_a_disconnect_and_is_held_by_one_connection(gw, model):
    n = model.traj_len
    plan = cv_plan([2.0, 0.0, 0.0], n)
    with connect(ws_url(gw)) as ws:
        sid = ask(ws, open_msg(session_id="kept"))["session_id"]
        first = ask(ws, {"type": "step", "plan": plan})
        with connect(ws_url(gw)) as other:
            e = ask(other, {"type": "attach", "session_id": sid})
            assert e["status"] == 409 and e["error"]["kind"] == "session_held"
    # the first connection went away between steps: the session is kept, and the next takes it up
    with connect(ws_url(gw)) as ws:
        opened = ask(ws, {"type": "attach", "session_id": sid})
        assert opened["step"] == 1 and opened["motion"] == pytest.approx(plan[0])
        second = ask(ws, {"type": "step", "plan": plan})
        ask(ws, {"type": "close"})
        e = ask(ws, {"type": "attach", "session_id": sid})
        assert e["status"] == 404 and e["error"]["kind"] == "unknown_session"
    # the same two steps on one connection
    with connect(ws_url(gw)) as ws:
        ask(ws, open_msg(session_id="straight"))
        a, b = ask(ws, {"type": "step", "plan": plan}), ask(ws, {"type": "step", "plan": plan})
        ask(ws, {"type": "close"})
    assert (a["frames"], b["frames"]) == (first["frames"], second["frames"])
    assert b["theta"] == second["theta"] and b["warmup"] == second["warmup"]  # the seeding went on too
    assert gateway_metric(gw, "disk_gateway_drive_step_seconds_count") >= 4
    assert gateway_metric(gw, "disk_gateway_drive_messages_total", type="attach", outcome="refused") >= 2


@pytest.mark.slow
def test_keys_caps_and_a_full_gateway(model):
    with serve(model, api_keys="k1,k2", max_sessions_per_key=1, max_drive_connections=2) as gw:
        with connect(ws_url(gw)) as ws:
            e = json.loads(ws.recv(timeout=10))
            assert e["status"] == 401
            with pytest.raises(ConnectionClosed) as closed:
                ws.recv(timeout=10)
            assert closed.value.rcvd.code == 1008
        k1 = {"Authorization": "Bearer k1"}
        with connect(ws_url(gw), additional_headers=k1) as a, connect(ws_url(gw), additional_headers=k1) as b:
            sid = ask(a, open_msg())["session_id"]
            e = ask(b, open_msg())  # k1 has its one session
            assert e["status"] == 429 and "max_sessions_per_key 1" in e["error"]["message"]
            with connect(ws_url(gw), additional_headers={"X-API-Key": "k2"}) as c:
                e = json.loads(c.recv(timeout=10))  # a third connection: the gateway holds 2
                assert e["status"] == 429 and "max_drive_connections 2" in e["error"]["message"]
        with connect(ws_url(gw), additional_headers={"X-API-Key": "k2"}) as c:
            e = ask(c, {"type": "attach", "session_id": sid})  # k1's session is not in k2's namespace
            assert e["status"] == 404


@pytest.mark.slow
@pytest.mark.redis
def test_a_session_moves_between_gateways_that_share_redis(model):
    n = model.traj_len
    plan = cv_plan([2.0, 0.1, 0.5], n)
    with RedisServer() as r, serve(model, session_url=r.url) as g1, serve(model, session_url=r.url) as g2:
        with connect(ws_url(g1)) as ws:
            sid = ask(ws, open_msg())["session_id"]
            first = ask(ws, {"type": "step", "plan": plan})
        with connect(ws_url(g2)) as ws:
            assert ask(ws, {"type": "attach", "session_id": sid})["step"] == 1
            second = ask(ws, {"type": "step", "plan": plan})
            closed = ask(ws, {"type": "close"})
        assert closed["steps"] == 2 and closed["score"]["scored_steps"] == 2
        with connect(ws_url(g1)) as ws:
            ask(ws, open_msg(session_id="one-gateway"))
            a, b = ask(ws, {"type": "step", "plan": plan}), ask(ws, {"type": "step", "plan": plan})
        assert (a["frames"], b["frames"]) == (first["frames"], second["frames"])
        r.stop()  # Redis gone: a clear 503, and the gateway goes on
        with connect(ws_url(g1)) as ws:
            e = ask(ws, open_msg())
            assert e["status"] == 503 and e["error"]["kind"] == "sessions"
            assert not math.isnan(gateway_metric(g1, "disk_gateway_drive_connections"))


@pytest.mark.slow
def test_a_message_past_max_body_bytes_closes_the_connection_alone(model):
    with serve(model, max_body_bytes=4096) as gw:
        with connect(ws_url(gw)) as ws:
            ws.send(json.dumps({"type": "step", "plan": [[1.0, 0.0, 0.0]] * 40, "pad": "x" * 5000}))
            with pytest.raises(ConnectionClosed) as closed:
                ws.recv(timeout=10)
            assert closed.value.rcvd.code == 1009  # message too big: the WebSocket layer's limit
        with connect(ws_url(gw)) as ws:  # the gateway goes on serving
            opened = ask(ws, open_msg())
            assert ask(ws, {"type": "step", "plan": cv_plan(opened["motion"], model.traj_len)})["type"] == "frame"


@pytest.mark.slow
def test_a_step_longer_than_the_lease_keeps_it(model):
    """A step that outlasts drive_lease_s renews the lease while it runs: another connection is
    refused 409 meanwhile, and the step is kept."""
    import threading
    import time

    s = settings(drive_lease_s=0.3)
    backend = EmbeddedBackend(RolloutService(model, settings=s))
    net = backend.service.engine.networks
    original = net.condition

    async def slow(latents, poses):
        time.sleep(1.2)  # four leases
        return await original(latents, poses)

    with Gateway(create_app(backend, s, model.codec.image_size, model.context_frames), s) as gw:
        with connect(ws_url(gw)) as ws:
            sid = ask(ws, open_msg())["session_id"]
            net.condition = slow
            seen = []

            def other():
                time.sleep(0.7)  # mid-step, past the lease the step started with
                with connect(ws_url(gw)) as c:
                    seen.append(ask(c, {"type": "attach", "session_id": sid}))

            t = threading.Thread(target=other)
            t.start()
            ev = ask(ws, {"type": "step", "plan": cv_plan([2.0, 0.0, 0.0], model.traj_len)})
            t.join(30)
            net.condition = original
            assert ev["type"] == "frame", ev
            assert seen and seen[0]["status"] == 409 and seen[0]["error"]["kind"] == "session_held"
            assert ask(ws, {"type": "close"})["steps"] == 1
