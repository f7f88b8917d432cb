"""The gateway's contract beyond rollouts (issue 29): one error shape for every status, what stays
public under API keys, /metrics behind its own key, tenants apart in the session store, and an
OpenAPI document with its security schemes, headers and examples."""

import httpx
import pytest

from disk.gateway.app import PUBLIC_ROUTES, create_app
from disk_client.protocol import RolloutBody
from gateway_server import Gateway, embedded_backend, settings


@pytest.fixture(scope="module")
def keyed():
    s = settings(api_keys="ka,kb", metrics_key="scrape-me", max_concurrency=2)
    with Gateway(create_app(embedded_backend(s), s)) as g:
        yield g


def test_every_status_answers_in_the_one_error_shape(keyed):
    for method, path, status, kind in (
        ("GET", "/nowhere", 404, "not_found"),
        ("DELETE", "/v1/rollouts", 405, "method_not_allowed"),
        ("GET", "/v1/rollouts", 405, "method_not_allowed"),
        ("POST", "/v1/rollouts", 401, "unauthorized"),
    ):
        r = httpx.request(method, keyed.url + path, json={"steps": 1})
        assert r.status_code == status and r.headers["content-type"] == "application/json", (path, r.text)
        err = r.json()["error"]
        assert err["kind"] == kind and err["message"], err
        assert "x-request-id" in r.headers


def test_public_routes_answer_without_a_key_and_metrics_wants_its_own(keyed):
    app_paths = {r.path for r in keyed.server.config.app.routes}
    # the keyed routes: /v1/rollouts (above) and WebSocket /v1/drive (test_drive: 401, then closed)
    assert set(PUBLIC_ROUTES) | {"/v1/rollouts", "/v1/drive"} >= app_paths - {"/docs/oauth2-redirect", "/redoc"}
    for path in PUBLIC_ROUTES:
        if path == "/metrics":
            continue
        assert httpx.get(keyed.url + path).status_code == 200, path
    assert httpx.get(keyed.url + "/metrics").status_code == 401
    assert httpx.get(keyed.url + "/metrics", headers={"Authorization": "Bearer ka"}).status_code == 401
    ok = httpx.get(keyed.url + "/metrics", headers={"Authorization": "Bearer scrape-me"})
    assert ok.status_code == 200 and "disk_gateway_active_rollouts" in ok.text


@pytest.mark.slow
def test_one_keys_session_never_reaches_another_keys_state(keyed):
    def run(key, **body):
        r = httpx.post(
            keyed.url + "/v1/rollouts",
            json={"steps": 2, "stream": False, "seed": 3, **body},
            headers={"X-API-Key": key},
            timeout=60,
        )
        assert r.status_code == 200, r.text
        return r.json()["steps"]

    unseeded = run("kb", session_id="fresh")[0]["theta"]
    a = run("ka", session_id="shared-name")
    a_next = run("ka", session_id="shared-name")[0]["theta"]
    assert a_next != unseeded  # A's second request is seeded from A's first
    b = run("kb", session_id="shared-name")  # B names A's id: B starts its own session, unseeded
    assert b[0]["theta"] == unseeded and b[0]["session_id"] == "shared-name"
    assert run("ka", session_id="shared-name")[0]["theta"] != unseeded  # and A's state is A's still
    assert a[0]["session_id"] == "shared-name"


def test_openapi_carries_security_headers_and_examples_that_validate(keyed):
    from openapi_spec_validator import validate

    api = httpx.get(keyed.url + "/openapi.json").json()
    validate(api)
    assert set(api["components"]["securitySchemes"]) == {"bearer", "apiKey"}
    post = api["paths"]["/v1/rollouts"]["post"]
    assert post["security"] == [{"bearer": []}, {"apiKey": []}]
    assert api["paths"]["/metrics"]["get"]["security"] == [{"bearer": []}]
    assert "security" not in api["paths"]["/healthz"]["get"]
    for status in ("429", "503"):
        assert "Retry-After" in post["responses"][status]["headers"]
    assert all("X-Request-ID" in a["headers"] for a in post["responses"].values())
    assert any(p["name"] == "X-Request-ID" and p["in"] == "header" for p in post["parameters"])
    examples = post["requestBody"]["content"]["application/json"]["examples"]
    assert examples
    for name, example in examples.items():  # each example is a request this server accepts
        RolloutBody.model_validate(example["value"], context={"max_rollout_steps": 200, "max_batch": 16})
        r = httpx.post(
            keyed.url + "/v1/rollouts",
            json={**example["value"], "steps": 1, "stream": False},
            headers={"X-API-Key": "ka"},
            timeout=60,
        )
        assert r.status_code == 200, (name, r.text)
