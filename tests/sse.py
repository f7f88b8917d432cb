"""Reading a finished Server-Sent Events stream in tests: keep-alive comments left out, CRLF or LF,
several ``data:`` lines joined with newlines (as the SSE specification reads them)."""

import json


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
