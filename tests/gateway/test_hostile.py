"""Hostile input over real HTTP (the gateway under uvicorn, embedded analytic engine): a battery of
bad requests each answered 4xx naming the field, bounded errors, PNG checks before decoding,
Content-Type and CORS, JSON-only answers, the OpenAPI document fuzzed by schemathesis, and the
request model fuzzed with hypothesis."""

import base64
import io
import json
import logging
import math
import re
import socket
import subprocess
import sys
import threading
import time
import zlib
from pathlib import Path

import httpx
import numpy as np
import pytest
from hypothesis import HealthCheck, given
from hypothesis import settings as hsettings
from hypothesis import strategies as st
from PIL import Image
from pydantic import ValidationError

from disk.gateway.app import create_app, decode_frame
from disk.gateway.backends import Backend, EmbeddedBackend
from disk.models import load_world_model
from disk.service import RolloutService
from disk.service_rules import InvalidRequest
from disk.settings import Settings
from disk.world import Scene
from disk_client.errors import MAX_ERROR_CHARS, MAX_PROBLEMS, describe_validation_error
from disk_client.protocol import (
    MAX_BATCH,
    MAX_DIFFUSION_STEPS,
    MAX_POSE_ABS,
    DiskConfig,
    RolloutBody,
    RolloutRequest,
    StepEvent,
    json_value_bound,
)
from disk_client.step import Step
from disk_client.triton import parameters
from gateway_server import Gateway
from hostile_cases import NAN, cases
from sse import sse_events, strict_json

ROLLOUTS = "/v1/rollouts"


def make_gateway(**kw):
    s = Settings(model="analytic", **kw)
    return Gateway(create_app(EmbeddedBackend(RolloutService(load_world_model("analytic").model, settings=s)), s))


@pytest.fixture(scope="module")
def gw():
    with make_gateway() as g:
        yield g


# -- images --------------------------------------------------------------------------------------
def encode(img: Image.Image, fmt: str, **kw) -> bytes:
    buf = io.BytesIO()
    img.save(buf, format=fmt, **kw)
    return buf.getvalue()


def b64(data: bytes) -> str:
    return base64.b64encode(data).decode()


def chunk(kind: bytes, data: bytes) -> bytes:
    return len(data).to_bytes(4, "big") + kind + data + zlib.crc32(kind + data).to_bytes(4, "big")


def png_claiming(w: int, h: int, idat: bytes = zlib.compress(b"\0" * 64)) -> bytes:
    """A tiny PNG whose header claims w x h pixels (a decompression bomb's shape)."""
    ihdr = w.to_bytes(4, "big") + h.to_bytes(4, "big") + bytes([8, 2, 0, 0, 0])
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


FRAMES, POSES = Scene(7).context(index=9, frames=10)
GOOD_FRAMES = [b64(encode(Image.fromarray(f), "PNG")) for f in FRAMES]
RGB = Image.fromarray(FRAMES[0])


def ctx(frame3=None, samples=1, frames=None, poses=None, **extra):
    fr = list(GOOD_FRAMES)
    if frame3 is not None:
        fr[3] = frame3
    c = {"frames": frames if frames is not None else [fr] * samples,
         "poses": poses if poses is not None else [POSES.tolist()] * samples}
    return {"context": {**c, **extra}}


def pose_with(value, count=3):
    p = POSES.tolist()
    p[2] = [value] + [0.0] * (count - 1)
    return [p]


def apng() -> bytes:
    return encode(RGB, "PNG", save_all=True, append_images=[RGB])


def http_cases():
    """(body or raw bytes, content type, status, needle) of the HTTP-only battery."""
    big = png_claiming(20000, 20000)
    assert len(big) < 100
    eight_k = encode(Image.new("L", (8000, 8000)), "PNG")
    good = base64.b64decode(GOOD_FRAMES[0])
    corrupt = png_claiming(128, 64, idat=b"\x78\x9c" + b"\xff" * 40)
    out = [
        (ctx(b64(encode(RGB, "JPEG"))), None, 422, "context.frames[0][3]: not a base64 PNG (JPEG"),
        (ctx(b64(encode(RGB, "GIF"))), None, 422, "context.frames[0][3]: not a base64 PNG (GIF"),
        (ctx(b64(encode(RGB, "BMP"))), None, 422, "context.frames[0][3]: not a base64 PNG (BMP"),
        (ctx(b64(encode(RGB, "WEBP"))), None, 422, "context.frames[0][3]: not a base64 PNG (RIFF/WebP"),
        (ctx(b64(big)), None, 422, "context.frames[0][3]: expected 128x64 pixels, got 20000x20000"),
        (ctx(b64(eight_k)), None, 422, "context.frames[0][3]: expected 128x64 pixels, got 8000x8000"),
        (ctx(b64(encode(Image.new("RGB", (32, 32)), "PNG"))), None, 422, "context.frames[0][3]: expected 128x64 pixels, got 32x32"),
        (ctx(b64(good[:60])), None, 422, "context.frames[0][3]: not a base64 PNG"),
        (ctx(b64(good[:20])), None, 422, "context.frames[0][3]: not a base64 PNG (no IHDR"),
        (ctx(b64(corrupt)), None, 422, "context.frames[0][3]: not a base64 PNG (does not decode"),
        (ctx(b64(apng())), None, 422, "context.frames[0][3]: expected one 128x64 frame"),
        (ctx("!!not base64"), None, 422, "context.frames[0][3]: not a base64 PNG (not valid base64)"),
        (ctx(b64(b"hello world")), None, 422, "context.frames[0][3]: not a base64 PNG (not an image"),
        (ctx(5), None, 422, "context.frames[0][3]: Input should be a valid string"),
        (ctx(frames=[GOOD_FRAMES[:3]]), None, 422, "context.frames[0]: expected 10 frames, got 3"),
        (ctx(samples=17), None, 422, "context.frames: at most 16 samples (max_batch), got 17"),
        (ctx(frames=[], poses=[]), None, 422, "context.frames: List should have at least 1 item"),
        (ctx(poses=[POSES.tolist()] * 2), None, 422, "context.poses: expected 1 samples (as context.frames), got 2"),
        (ctx(poses=[POSES.tolist()[:9]]), None, 422, "context.poses[0]: expected 10 frames, got 9"),
        (ctx(poses=pose_with(0.0, 2)), None, 422, "context.poses[0][2]: List should have at least 3 items"),
        (ctx(poses=pose_with(0.0, 4)), None, 422, "context.poses[0][2]: List should have at most 3 items"),
        (ctx(poses=pose_with(NAN)), None, 422, "context.poses[0][2][0]: Input should be a finite number"),
        (ctx(poses=pose_with(1e5)), None, 422, f"context.poses[0][2][0]: Input should be less than or equal to {MAX_POSE_ABS:g}"),
        (ctx(poses=pose_with("1")), None, 422, "context.poses[0][2][0]: Input should be a valid number"),
        (ctx(poses=pose_with(True)), None, 422, "context.poses[0][2][0]: Input should be a valid number"),
        ({"context": {"frames": [GOOD_FRAMES]}}, None, 422, "context.poses: Field required"),
        ({**ctx(), "batch": 1}, None, 422, "context: cannot be combined with batch"),
        ({**ctx(), "scenario": "left_curve"}, None, 422, "context: cannot be combined with scenario"),
        ({**ctx(), "scenario_seed": 3}, None, 422, "context: cannot be combined with scenario_seed"),
        ({**ctx(), "batch": 2, "scenario_seed": 3}, None, 422, "context: cannot be combined with batch, scenario_seed"),
        # the body itself
        (b"{not json", "application/json", 422, "Invalid JSON"),
        (b"[]", "application/json", 422, "Input should be an object"),
        (b'"steps"', "application/json", 422, "Input should be an object"),
        (b"5", "application/json", 422, "Input should be an object"),
        (b"null", "application/json", 422, "Input should be an object"),
        (b"[" * 20000, "application/json", 422, "recursion limit"),
        (b'{"steps": NaN}', "application/json", 422, "steps: Input should be a valid integer"),
        (b'{"disk": {"theta": Infinity}}', "application/json", 422, "disk.theta: Input should be a finite number"),
        (b'{"disk": {"theta": 1e999}}', "application/json", 422, "disk.theta: Input should be a finite number"),
        (b'{"steps": 1' + b"0" * 5000 + b"}", "application/json", 422, "Invalid JSON: number out of range"),
        (b'{"session_id": "\xff\xfe"}', "application/json", 422, "Invalid JSON"),
        (b'{"steps": 1}', "text/plain", 415, "Content-Type: must be application/json, got text/plain"),
        (b'{"steps": 1}', None, 415, "Content-Type: must be application/json, got none"),
        (b"steps=1", "application/x-www-form-urlencoded", 415, "Content-Type: must be application/json"),
        (b"--x\r\n\r\n--x--", "multipart/form-data; boundary=x", 415, "Content-Type: must be application/json"),
        (b'{"steps": 1}', "application/jsonp", 415, "Content-Type: must be application/json"),
        (b" " * (16 * 2**20 + 1), "application/json", 413, f"body: must be <= {16 * 2**20} bytes"),
        (json.dumps({"seed_states": [1] * 5000}).encode(), "application/json", 413, f"body: must hold <= {json_value_bound(16, 10)} JSON values"),
    ]
    return out


def post(url, body, content_type="application/json", **kw):
    """POST a body: bytes as they are, else as JSON (NaN and Infinity written as Python writes them)."""
    if not isinstance(body, bytes):
        body = json.dumps(body).encode()
    headers = {} if content_type is None else {"content-type": content_type}
    return httpx.post(url + ROLLOUTS, content=body, headers=headers, timeout=60, **kw)


GOOD = {"steps": 2, "seed": 3, "batch": 2, "stream": False, "trace": True, "disk": {"diffusion_steps": 20, "theta": 0.05}}


def without_timings(doc):
    for s in doc["steps"]:
        s.pop("timings")
    return doc


def check_error(r, status, needle, limit=None) -> list[str]:
    problems = []
    if r.status_code != status:
        problems.append(f"status {r.status_code} != {status}: {r.text[:300]}")
        return problems
    try:
        err = strict_json(r.text)["error"]
    except (ValueError, KeyError, TypeError) as e:
        return [f"not a JSON error ({e}): {r.text[:200]}"]
    msg = err["message"]
    if needle not in msg:
        problems.append(f"{needle!r} not in {msg[:300]!r}")
    if limit is not None and limit not in msg:
        problems.append(f"limit {limit!r} not in {msg[:300]!r}")
    if re.search(r"[a-z_]\.\d", msg):  # one way to write paths: context.frames[0][3], never frames.0.3
        problems.append(f"a path written with dots for indices: {msg[:200]!r}")
    if len(msg) > MAX_ERROR_CHARS:
        problems.append(f"message of {len(msg)} characters")
    return problems


@pytest.mark.slow
def test_battery_of_bad_requests_over_http(gw):
    before = post(gw.url, GOOD)
    assert before.status_code == 200, before.text
    battery = [(c.body, None, c.status, c.needle, c.limit) for c in cases() if c.only != "grpc"]
    battery += [(b, t, s, n, None) for b, t, s, n in http_cases()]
    assert len(battery) >= 100
    failures = []
    for body, ctype, status, needle, limit in battery:
        if isinstance(body, dict):
            r = post(gw.url, {"steps": 1, **body} if "steps" not in body else body)
        else:
            r = post(gw.url, body, ctype)
        failures += [f"{needle}: {p}" for p in check_error(r, status, needle, limit)]
    assert not failures, f"{len(failures)} of {len(battery)} failed:\n" + "\n".join(failures[:40])
    # the service is healthy after, and rolls out exactly as before
    assert httpx.get(gw.url + "/healthz").json() == {"status": "ok"}
    assert httpx.get(gw.url + "/readyz").status_code == 200
    after = post(gw.url, GOOD)
    assert after.status_code == 200
    assert without_timings(strict_json(after.text)) == without_timings(strict_json(before.text))
    # and a client context (the same frames as PNG) still works
    ok = post(gw.url, {**ctx(), "steps": 1, "stream": False, "scenario": None})  # a null is no conflict
    assert ok.status_code == 200, ok.text


def test_decoding_starts_only_after_the_header_names_the_frame_size(monkeypatch):
    import PIL.Image

    def no_decoding(*a, **kw):
        raise AssertionError("decoded")

    monkeypatch.setattr(PIL.Image, "open", no_decoding)
    for w, h in ((20000, 20000), (8000, 8000), (64, 128), (129, 64)):
        with pytest.raises(InvalidRequest, match=rf"context.frames\[0\]\[1\]: expected 128x64 pixels, got {w}x{h}"):
            decode_frame(b64(png_claiming(w, h)), "context.frames[0][1]", (64, 128))


def test_errors_are_bounded_and_counted(gw):
    # within the body's bounds, every entry of a full context of the wrong type: 640 problems
    body = {"context": {"frames": [[1] * 10] * 16, "poses": [[["a", "b", "c"]] * 10] * 16}}
    t0 = time.perf_counter()
    r = post(gw.url, body)
    assert r.status_code == 422
    msg = r.json()["error"]["message"]
    assert msg.startswith("context.frames[0][0]: Input should be a valid string (got 1)")
    assert msg.count("; ") == MAX_PROBLEMS and msg.endswith(f"... and {640 - MAX_PROBLEMS} more problems (640 in all)")
    assert len(msg) <= MAX_ERROR_CHARS and time.perf_counter() - t0 < 10
    # 700 000 unknown keys (15 MB): refused by the body's bound on JSON values before any parsing
    r = post(gw.url, json.dumps({f"k{i}": i for i in range(700_000)}).encode())
    assert r.status_code == 413 and "JSON values" in r.json()["error"]["message"]
    # a few thousand unknown keys within the bound: one problem, naming some of them
    r = post(gw.url, {f"k{i}": i for i in range(1500)})
    assert r.status_code == 422 and len(r.text) < 2000
    assert "unknown fields 'k0', 'k1'" in r.text and f"and {1500 - MAX_PROBLEMS} more" in r.text
    # a huge value is shown cut short
    r = post(gw.url, {"session_id": "x" * 1_000_000})
    assert r.status_code == 422 and len(r.text) < 400 and "session_id: String should have at most 128" in r.text


def test_health_answers_while_a_large_body_is_validated(gw, monkeypatch):
    # validation is held until /healthz has answered: were it run on the event loop, health could
    # not answer and this would time out
    entered, release = threading.Event(), threading.Event()
    original = RolloutBody.model_validate_json

    def held(*a, **kw):
        entered.set()
        release.wait(30)
        return original(*a, **kw)

    monkeypatch.setattr(RolloutBody, "model_validate_json", held)
    junk = {"context": {"frames": [[b64(b"\0" * 70_000)] * 10] * 16, "poses": [[[0, 0, 0]] * 10] * 16}}
    raw = json.dumps(junk).encode()
    assert len(raw) > 14e6
    answers = []
    sender = threading.Thread(target=lambda: answers.append(post(gw.url, raw)))
    sender.start()
    try:
        assert entered.wait(60), "validation never started"
        assert httpx.get(gw.url + "/healthz", timeout=10).json() == {"status": "ok"}
    finally:
        release.set()
        sender.join(60)
    assert answers[0].status_code == 422
    assert answers[0].json()["error"]["message"].startswith("context.frames[0][0]: not a base64 PNG")


def test_content_type_and_cors(gw):
    ok = httpx.post(gw.url + ROLLOUTS, content=b'{"stream": false}', timeout=60,
                    headers={"content-type": "application/json; charset=utf-8"})
    assert ok.status_code == 200
    # CORS is off by default: no allow-origin header, and the preflight of a JSON POST fails
    origin = {"Origin": "https://elsewhere.example"}
    assert "access-control-allow-origin" not in httpx.get(gw.url + "/healthz", headers=origin).headers
    pre = httpx.options(gw.url + ROLLOUTS, headers={**origin, "Access-Control-Request-Method": "POST",
                                                    "Access-Control-Request-Headers": "content-type"})
    assert pre.status_code >= 400 and "access-control-allow-origin" not in pre.headers
    with make_gateway(cors_origins="https://viewer.example, https://other.example") as g:
        pre = httpx.options(g.url + ROLLOUTS, headers={"Origin": "https://viewer.example", "Access-Control-Request-Method": "POST",
                                                       "Access-Control-Request-Headers": "content-type"})
        assert pre.status_code == 200 and pre.headers["access-control-allow-origin"] == "https://viewer.example"
        r = httpx.get(g.url + "/healthz", headers={"Origin": "https://other.example"})
        assert r.headers["access-control-allow-origin"] == "https://other.example"
        bad = httpx.options(g.url + ROLLOUTS, headers={**origin, "Access-Control-Request-Method": "POST"})
        assert bad.status_code == 400 and "access-control-allow-origin" not in bad.headers


def test_extreme_valid_settings_answer_json_only(gw):
    top = {"trajectory": {"compute": 100, "skip": 0, "compute_ratio": 1.0, "safety_ratio": 1.0}}
    top["vision"] = top["trajectory"]
    body = {"steps": 2, "seed_states": [top], "trace": True,
            "disk": {"theta": 10, "gamma": 10, "lambda": 100, "eps": 1, "max_skips": 1000}}
    r = post(gw.url, body)
    events = [data for _, data in sse_events(r.text, strict_json)]
    assert len(events) == 3 and events[0]["theta"] == [10 * (1 + 100 * 1.0)] and events[0]["warmup"] == [1000]
    with httpx.stream("POST", gw.url + ROLLOUTS, json=body, headers={"Accept": "application/x-ndjson"}, timeout=60) as r:
        assert [strict_json(x)["event"] for x in r.iter_lines() if x] == ["frame", "frame", "summary"]
    assert strict_json(post(gw.url, {**body, "stream": False}).text)["summary"]["steps"] == 2


class NaNBackend(Backend):
    """A backend whose model went numerically wrong: its poses are NaN."""

    name = "nan"

    async def ready(self):
        return True

    async def stream(self, req, frames, poses, cancelled, tenant=""):
        z = [0]
        info = {"step": 0, "batch": 1, "seed_states": [], "evaluations": {"trajectory": z, "vision": z}, "gate_triggers": z,
                "decisions": {"trajectory": ["S"], "vision": ["S"]},
                "warmup": [3], "theta": [0.01], "beta": [0.0], "timings": {}}
        yield Step(np.zeros((1, 64, 128, 3), np.uint8), np.full((1, 15, 3), np.nan, np.float32),
                   StepEvent.model_validate(info))


def test_a_value_that_is_not_finite_never_reaches_an_answer():
    s = Settings(model="analytic")
    with Gateway(create_app(NaNBackend(), s)) as g:
        r = post(g.url, {})
        events = [data for _, data in sse_events(r.text, strict_json)]
        assert events[-1]["kind"] == "internal" and "JSON" in events[-1]["message"]
        r = post(g.url, {"stream": False})
        assert r.status_code == 500 and strict_json(r.text)["error"]["kind"] == "internal"


def test_openapi_is_true_to_the_answers(gw):
    api = httpx.get(gw.url + "/openapi.json").json()
    assert set(api["paths"]["/metrics"]["get"]["responses"]["200"]["content"]) == {"text/plain"}
    assert httpx.get(gw.url + "/metrics").headers["content-type"].startswith("text/plain")
    op = api["paths"][ROLLOUTS]["post"]
    assert {"401", "413", "415", "422", "429", "502", "503"} <= set(op["responses"])
    props = api["components"]["schemas"]["RolloutBody"]["properties"]
    assert props["steps"]["maximum"] == 200 and props["batch"]["maximum"] == 16
    assert api["components"]["schemas"]["DiskConfig"]["additionalProperties"] is False


def test_a_client_that_disconnects_mid_body_is_logged_as_such(gw, caplog):
    seen = []

    class Catch(logging.Handler):
        def emit(self, record):
            seen.append(record.getMessage() + (" EXC" if record.exc_info else ""))

    handler = Catch()
    logging.getLogger("uvicorn.error").addHandler(handler)
    caplog.set_level(logging.INFO, logger="disk.gateway")
    try:
        with socket.create_connection(("127.0.0.1", gw.port)) as s:
            s.sendall(b"POST /v1/rollouts HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                      b"Content-Length: 100000\r\n\r\n{\"steps\": 1, ")
            time.sleep(0.3)
        deadline = time.time() + 10
        while not any("mid-body" in r.getMessage() for r in caplog.records):
            assert time.time() < deadline, [r.getMessage() for r in caplog.records]
            time.sleep(0.05)
    finally:
        logging.getLogger("uvicorn.error").removeHandler(handler)
    msg = next(r.getMessage() for r in caplog.records if "mid-body" in r.getMessage())
    assert msg.startswith("client disconnected mid-body after 13 bytes (of 100000)")
    assert not [m for m in seen if "Exception" in m or "EXC" in m], seen
    assert httpx.get(gw.url + "/healthz").status_code == 200


# -- schemathesis against the OpenAPI document -------------------------------------------------
@pytest.mark.slow
def test_schemathesis_finds_nothing_against_the_openapi_document(tmp_path):
    exe = Path(sys.executable).parent / "schemathesis"
    if not exe.exists():
        pytest.skip("schemathesis is not installed (.[dev])")
    # small limits keep every valid rollout short (analytic engine, at most 2 steps of 2 samples)
    with make_gateway(max_rollout_steps=2, max_batch=2, max_concurrency=4) as g:
        p = subprocess.run(
            [str(exe), "run", g.url + "/openapi.json", "--checks",
             "not_a_server_error,status_code_conformance,content_type_conformance,response_schema_conformance,"
             "negative_data_rejection", "--max-time", "45", "--workers", "1", "--seed", "1",
             "--request-timeout", "30", "--report-dir", str(tmp_path)],
            capture_output=True, text=True, timeout=240, cwd=tmp_path,
        )
        assert httpx.get(g.url + "/healthz").status_code == 200
    tail = p.stdout[-4000:]
    assert p.returncode == 0, tail
    m = re.search(r"(\d+) generated, (\d+) passed", tail)
    assert m and int(m.group(1)) >= 20 and m.group(1) == m.group(2), tail


# -- hypothesis: the request model --------------------------------------------------------------
KEYS = sorted(set(RolloutBody.model_fields) | {"lambda", "warp"})
DISK_KEYS = sorted(set(DiskConfig.model_fields) | {"lambda", "warp"})
leaf = st.one_of(st.none(), st.booleans(), st.integers(-2**63, 2**63), st.floats(allow_nan=True, allow_infinity=True),
                 st.text(max_size=8), st.sampled_from(["disk", "none", "uniform", "hold", "linear", "left_curve", "0.5"]))
json_values = st.recursive(leaf, lambda kids: st.one_of(st.lists(kids, max_size=4),
                                                        st.dictionaries(st.text(max_size=6), kids, max_size=4)), max_leaves=12)
summaries = st.fixed_dictionaries({"compute": st.integers(-2, 1002), "skip": st.integers(-2, 1002),
                                   "compute_ratio": st.floats(-0.5, 1.5), "safety_ratio": st.floats(allow_nan=True)})
bodies = st.fixed_dictionaries({}, optional={
    **{k: json_values for k in KEYS},
    "steps": st.one_of(st.integers(-5, 20_000), json_values),
    "seed_states": st.lists(st.fixed_dictionaries({"trajectory": summaries, "vision": summaries}), max_size=3),
    "disk": st.fixed_dictionaries({}, optional={k: st.one_of(st.integers(-5, 1500), st.floats(-5, 200), json_values)
                                                for k in DISK_KEYS}),
})


def check_valid(req: RolloutRequest) -> None:
    """The invariants every accepted request holds."""
    d = req.disk
    for name in ("steps", "seed", "batch", "start_step", "trace_sample"):
        v = getattr(req, name)
        assert type(v) is int and v >= 0
    assert 1 <= req.steps <= 10_000 and 1 <= req.batch <= MAX_BATCH
    assert 1 <= d.diffusion_steps <= MAX_DIFFUSION_STEPS and 0 <= d.warmup <= d.diffusion_steps
    assert d.uniform_steps is None or 1 <= d.uniform_steps <= d.diffusion_steps
    for x, hi in ((d.theta, 10), (d.eps, 1), (d.gamma, 10), (d.lambda_, 100)):
        assert type(x) is float and math.isfinite(x) and 0 <= x <= hi
    for s in req.seed_states or ():
        for b in (s.trajectory, s.vision):
            assert b.compute + b.skip == d.diffusion_steps and 0 <= b.compute
            assert 0 <= b.compute_ratio <= 1 and 0 <= b.safety_ratio <= 1
    assert type(req.trace) is bool
    json.dumps(req.model_dump(by_alias=True), allow_nan=False)


@pytest.mark.slow
@hsettings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(bodies)
def test_the_request_model_accepts_only_bounded_strict_requests(body):
    try:
        req = RolloutBody.model_validate_json(json.dumps(body))
    except ValidationError as e:
        msg = describe_validation_error(e, flat=False)
        assert msg and len(msg) <= MAX_ERROR_CHARS
        assert not re.search(r"[a-z_]\.\d", msg), msg
        return
    check_valid(req)
    # the same request over the flat transport (Triton's parameters) is the same request
    flat = {k: v for k, v in req.model_dump(exclude={"disk", "context", "stream"}, exclude_unset=True).items()}
    flat.update(req.disk.model_dump(by_alias=True, exclude_none=True))
    wire = json.loads(json.dumps(parameters(flat)))
    again = RolloutRequest.from_flat(wire)
    assert again.disk == req.disk and again.seed_states == req.seed_states and again.steps == req.steps


finite = st.floats(allow_nan=False, allow_infinity=False)


@hsettings(max_examples=200, deadline=None)
@given(k=st.integers(1, MAX_DIFFUSION_STEPS), w=st.integers(0, 2000), theta=st.one_of(finite, st.floats()),
       ratio=st.floats(), compute=st.integers(-10, 2000))
def test_limits_hold_on_the_wire(k, w, theta, ratio, compute):
    summ = {"compute": compute, "skip": k - compute, "compute_ratio": 0.5, "safety_ratio": ratio}
    body = {"disk": {"diffusion_steps": k, "warmup": w, "theta": theta},
            "seed_states": [{"trajectory": summ, "vision": summ}]}
    ok = w <= k and math.isfinite(theta) and 0 <= theta <= 10 and 0 <= ratio <= 1 and 0 <= compute <= k
    for validate in (lambda: RolloutBody.model_validate_json(json.dumps(body)),
                     lambda: RolloutRequest.from_flat(json.loads(json.dumps(parameters(
                         {"diffusion_steps": k, "warmup": w, "theta": theta, "seed_states": body["seed_states"]}))))):
        try:
            check_valid(validate())
            assert ok, body
        except ValidationError as e:
            assert not ok, describe_validation_error(e)
