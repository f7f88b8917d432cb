"""Locust users that stream DISK rollouts from the gateway.

Each task POSTs ``/v1/rollouts`` and reads the Server-Sent Events; it records two entries of its own:
``time to first frame`` and ``whole stream`` (request type ``SSE``). Settings come from environment
variables: ``DISK_LT_STEPS`` (rollout steps, 3), ``DISK_LT_POLICY`` (disk), ``DISK_LT_K`` (100),
``DISK_LT_API_KEY``, and ``DISK_LT_RECORD``: a file that gets one JSON line per stream (its exact
durations: locust's own percentiles come from a histogram that rounds a time above 10 s to whole
seconds, above 1 s to tenths).
"""

import json
import os
import random
import time

from locust import HttpUser, between, events, task

STEPS = int(os.environ.get("DISK_LT_STEPS", "3"))
POLICY = os.environ.get("DISK_LT_POLICY", "disk")
K = int(os.environ.get("DISK_LT_K", "100"))
KEY = os.environ.get("DISK_LT_API_KEY")
RECORD = os.environ.get("DISK_LT_RECORD")


def sse_events(lines):
    """``(event, data)`` of each Server-Sent Event of a stream's lines (LF or CRLF: ``iter_lines``
    splits both); comments (keep-alive pings) and ``id:`` lines are skipped."""
    event, data = "message", []
    for line in lines:
        if not line:
            if data:
                yield event, "\n".join(data)
            event, data = "message", []
        elif not line.startswith(":"):
            field, _, value = line.partition(":")
            value = value[1:] if value.startswith(" ") else value
            if field == "event":
                event = value
            elif field == "data":
                data.append(value)
    if data:
        yield event, "\n".join(data)


class RolloutUser(HttpUser):
    wait_time = between(0.0, 0.2)

    @task
    def rollout(self):
        body = {
            "steps": STEPS,
            "seed": random.randrange(10_000),
            "scenario_seed": 1_000_000 + random.randrange(1000),
            "disk": {"policy": POLICY, "diffusion_steps": K},
        }
        headers = {"Authorization": f"Bearer {KEY}"} if KEY else {}
        t0 = time.perf_counter()
        first = None
        frames = 0
        error = None
        try:
            with self.client.post(
                "/v1/rollouts", json=body, headers=headers, stream=True, catch_response=True, name="/v1/rollouts"
            ) as r:
                if r.status_code != 200:
                    error = f"HTTP {r.status_code}: {r.text[:200]}"
                    r.failure(error)
                else:
                    for event, data in sse_events(r.iter_lines(decode_unicode=True)):
                        if event == "frame":
                            frames += 1
                            if first is None:
                                first = time.perf_counter() - t0
                        elif event == "error":
                            error = json.loads(data)["message"]
                    if error is None and frames != STEPS:
                        error = f"{frames} frames, expected {STEPS}"
                    if error:
                        r.failure(error)
                    else:
                        r.success()
        except Exception as e:  # noqa: BLE001
            error = str(e) or type(e).__name__
        total = time.perf_counter() - t0
        if RECORD:
            line = {"end": time.time(), "total_s": total, "first_s": first, "frames": frames, "error": error}
            with open(RECORD, "a") as f:
                f.write(json.dumps(line) + "\n")
        fire = events.request.fire
        fire(
            request_type="SSE",
            name="time to first frame",
            response_time=1000 * (first if first is not None else total),
            response_length=0,
            exception=None if first is not None else RuntimeError(error or "no frame"),
            context={},
        )
        fire(
            request_type="SSE",
            name="whole stream",
            response_time=1000 * total,
            response_length=frames,
            exception=RuntimeError(error) if error else None,
            context={},
        )
