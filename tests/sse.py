"""Reading a finished Server-Sent Events stream in tests: keep-alive comments left out, CRLF or LF."""

import json


def sse_blocks(text):
    """The events of an SSE stream as field dicts (``event``, ``data``, ``id``)."""
    out = []
    for block in text.replace("\r\n", "\n").strip().split("\n\n"):
        fields = dict(line.split(": ", 1) for line in block.splitlines() if line and not line.startswith(":"))
        if fields:
            out.append(fields)
    return out


def sse_events(text, loads=json.loads):
    """``(event, data)`` of each event, the data parsed by ``loads``."""
    return [(b["event"], loads(b["data"])) for b in sse_blocks(text)]
