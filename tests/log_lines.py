"""Test helper: the JSON log lines a test captures (from the gateway, the orchestrator's forwarded log)."""

import io
import json
import threading
import time


class Lines(io.StringIO):
    """The JSON log lines written so far (written from several threads)."""

    def __init__(self):
        super().__init__()
        self.lock = threading.Lock()

    def write(self, s):
        with self.lock:
            return super().write(s)

    def records(self):
        with self.lock:
            text = self.getvalue()
        return [json.loads(line) for line in text.splitlines() if line.strip()]

    def of(self, request_id):
        return [r for r in self.records() if r.get("request_id") == request_id]

    def request_done(self, request_id, timeout=10):
        """The lines of a request once its last (the ``request`` line) is written: a client may
        have read the whole answer a moment before."""
        deadline = time.time() + timeout
        while not any(x["event"] == "request" for x in self.of(request_id)):
            assert time.time() < deadline, f"no request line for {request_id}: {self.of(request_id)}"
            time.sleep(0.05)
        return self.of(request_id)
