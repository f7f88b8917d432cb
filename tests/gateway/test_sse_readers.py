"""The load test's SSE reader and the tests' one read what sse-starlette writes: keep-alive comments,
``id:`` lines, CRLF or LF framing, multi-line data."""

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest
from sse import sse_events

ROOT = Path(__file__).resolve().parents[2]
STREAM = ": ping\r\n\r\nid: 0\r\nevent: frame\r\ndata: {\"step\": 0}\r\n\r\n: ping\n\nevent: summary\ndata: {\"steps\":\ndata: 1}\n\n"
WANT = [("frame", {"step": 0}), ("summary", {"steps": 1})]


def test_the_tests_reader():
    assert sse_events(STREAM) == WANT


def test_the_locustfiles_reader():
    # in a process of its own: importing locust patches the standard library (gevent)
    if importlib.util.find_spec("locust") is None:
        pytest.skip("locust is not installed (.[dev])")
    script = (
        "import importlib.util, json, sys\n"
        f"spec = importlib.util.spec_from_file_location('locustfile', {str(ROOT / 'loadtest' / 'locustfile.py')!r})\n"
        "mod = importlib.util.module_from_spec(spec); spec.loader.exec_module(mod)\n"
        "lines = sys.stdin.read().replace('\\r\\n', '\\n').split('\\n')  # what requests' iter_lines yields\n"
        "print(json.dumps([(e, json.loads(d)) for e, d in mod.sse_events(lines)]))\n"
    )
    p = subprocess.run([sys.executable, "-c", script], input=STREAM, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    assert [tuple(x) for x in json.loads(p.stdout.strip().splitlines()[-1])] == WANT
