"""Locust users for the loopback cluster test (tests/test_cluster.py).

Every user holds one session and streams its rollouts from the gateways in turn (the session begun on
one continues on the other). Each rollout is checked as it is read and written as one JSON line to
``DISK_CLUSTER_LOG``: how the stream ended (``summary``, ``error`` event, ``cut`` without either,
``http`` status), whether any line was not valid SSE / JSON (``garbled``), the step numbers, the
first step's theta and the last step's beta per sample (for the test's check of the seeding).
Settings: ``DISK_CLUSTER_GATEWAYS`` (comma-separated URLs), ``DISK_CLUSTER_STEPS``, ``DISK_CLUSTER_K``.
"""

import itertools
import json
import os
import time
import uuid

from locust import HttpUser, between, task

GATEWAYS = os.environ["DISK_CLUSTER_GATEWAYS"].split(",")
LOG = os.environ["DISK_CLUSTER_LOG"]
STEPS = int(os.environ.get("DISK_CLUSTER_STEPS", "8"))
K = int(os.environ.get("DISK_CLUSTER_K", "30"))
_users = itertools.count()


class SessionUser(HttpUser):
    wait_time = between(0.0, 0.1)

    def on_start(self):
        self.number = next(_users)
        self.session = f"user{self.number}-{uuid.uuid4().hex[:8]}"
        self.turn = itertools.cycle(GATEWAYS[self.number % len(GATEWAYS):] + GATEWAYS[:self.number % len(GATEWAYS)])

    @task
    def rollout(self):
        gateway = next(self.turn)
        body = {"steps": STEPS, "seed": self.number, "scenario_seed": 1_000_000 + self.number,
                "session_id": self.session, "disk": {"diffusion_steps": K}}
        rec = {"user": self.number, "session": self.session, "gateway": gateway, "t_start": time.time(),
               "status": None, "end": "cut", "garbled": [], "steps": [], "first_theta": None, "last_beta": None}
        try:
            with self.client.post(gateway + "/v1/rollouts", json=body, stream=True, catch_response=True,
                                  name="/v1/rollouts", timeout=120) as r:
                rec["status"] = r.status_code
                if r.status_code != 200:
                    rec["end"] = "http"
                    rec["error"] = (r.text or repr(getattr(r, "error", None)))[:300]
                    r.failure(f"HTTP {r.status_code}")
                else:
                    self._read(r, rec)
                    if rec["end"] == "summary" and not rec["garbled"]:
                        r.success()
                    else:
                        r.failure(f"{rec['end']}: {rec.get('error') or rec['garbled'][:1]}")
        except Exception as e:  # noqa: BLE001 - the connection itself broke: recorded as a cut stream
            rec["exception"] = repr(e)
        rec["t_end"] = time.time()
        with open(LOG, "a") as f:
            f.write(json.dumps(rec) + "\n")

    @staticmethod
    def _read(r, rec):
        event = None
        for line in r.iter_lines(decode_unicode=True):
            if not line:
                event = None
                continue
            if line.startswith(":"):  # an SSE comment (the gateway's keep-alive ping)
                continue
            if line.startswith("id: ") and line[4:].isdigit():
                continue
            if line.startswith("event: ") and event is None:
                event = line[7:]
                continue
            if not (line.startswith("data: ") and event in ("frame", "summary", "error")):
                rec["garbled"].append(line[:80])
                continue
            try:
                doc = json.loads(line[6:])
            except ValueError:
                rec["garbled"].append(line[:80])
                continue
            if event == "frame":
                if len(doc.get("frames", [])) != 1 or len(doc.get("trajectory", [])) != 1:
                    rec["garbled"].append(f"frame {doc.get('step')}: {len(doc.get('frames', []))} frames")
                rec["steps"].append(doc["step"])
                rec.setdefault("t_first", time.time())
                if rec["first_theta"] is None:
                    rec["first_theta"] = doc["theta"]
                rec["last_beta"] = doc["beta"]
            elif event == "summary":
                rec["end"] = "summary"
                rec["summary_steps"] = doc["steps"]
            else:
                rec["end"] = "error"
                rec["error_kind"] = doc.get("kind")
                rec["steps_streamed"] = doc.get("steps_streamed")
                rec["error"] = doc.get("message", "")[:300]
