"""Reading Server-Sent Events streams in tests: a finished stream's events (keep-alive comments left
out, CRLF or LF, several ``data:`` lines joined with newlines, as the SSE specification reads them),
checked strictly as a rollout's (strict JSON, frames in order, one closing event), and a rollout
streamed from a gateway in a thread of its own."""

import json
import threading

import httpx


def sse_blocks(text):
    """The events of an SSE stream as field dicts (``event``, ``data``, ``id``)."""
    out = []
    for block in text.replace("\r\n", "\n").strip().split("\n\n"):
        fields = {}
        for line in block.splitlines():
            if not line or line.startswith(":"):
                continue
            name, _, value = line.partition(":")
            value = value[1:] if value.startswith(" ") else value
            fields[name] = fields[name] + "\n" + value if name == "data" and name in fields else value
        if "data" in fields:
            out.append(fields)
    return out


def sse_events(text, loads=json.loads):
    """``(event, data)`` of each event, the data parsed by ``loads``."""
    return [(b.get("event", "message"), loads(b["data"])) for b in sse_blocks(text)]


def strict_json(text):
    def refuse(constant):
        raise ValueError(f"not strict JSON: {constant}")

    return json.loads(text, parse_constant=refuse)


def strict_events(text):
    """The SSE events of a finished stream: each strict JSON (no NaN / Infinity), the frames' steps
    0, 1, ... in order, and one closing event (summary or error) with nothing after it."""
    events = sse_events(text, strict_json)
    kinds = [e for e, _ in events]
    assert kinds[-1] in ("summary", "error") and set(kinds[:-1]) <= {"frame"}, kinds
    assert [d["step"] for e, d in events if e == "frame"] == list(range(len(kinds) - 1)), kinds
    return events


class Stream(threading.Thread):
    """A streamed rollout read in a thread of its own; ``started`` is set at its first frame."""

    def __init__(self, url, body, barrier=None, hold=None):
        super().__init__(daemon=True)
        self.url, self.body, self.barrier, self.hold = url, body, barrier, hold
        self.started = threading.Event()
        self.text, self.status, self.failure = None, None, None

    def run(self):
        try:
            if self.barrier is not None:
                self.barrier.wait(10)
            with httpx.stream("POST", self.url + "/v1/rollouts", json=self.body, timeout=60) as r:
                self.status, lines = r.status_code, []
                for line in r.iter_lines():
                    lines.append(line)
                    if line.startswith("data:") and lines[-2:-1] == ["event: frame"] and not self.started.is_set():
                        self.started.set()
                        if self.hold is not None:
                            # the stream stays open until ``hold`` is set, then the client goes away
                            self.hold.wait(60)
                            break
                self.text = "\n".join(lines)
        except Exception as e:  # noqa: BLE001 - reported by events()
            self.failure = e
        finally:
            self.started.set()

    def events(self, timeout=60):
        self.join(timeout)
        assert not self.is_alive() and self.failure is None and self.status == 200, (self.status, self.failure)
        return strict_events(self.text)
