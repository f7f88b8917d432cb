"""The live viewer page in a real headless browser (Debian's chromium, driven over the Chrome
DevTools protocol): frames arrive, the skip patterns fill in, and a screenshot is taken."""

import base64
import json
import shutil
import subprocess
import time

import httpx
import pytest

from gateway_server import Gateway, embedded_backend, free_port, settings

from disk.gateway.app import create_app

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (make test installs it)"),
]

FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--window-size=1100,720"]


class Browser:
    """A headless chromium and one page of it, over CDP."""

    def __init__(self, tmp_path):
        from websockets.sync.client import connect

        self.port = free_port()
        self.proc = subprocess.Popen([CHROMIUM, *FLAGS, f"--remote-debugging-port={self.port}",
                                      f"--user-data-dir={tmp_path / 'profile'}", "about:blank"],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.time() + 30
        while True:
            try:
                pages = httpx.get(f"http://127.0.0.1:{self.port}/json/list", timeout=2).json()
                ws = next(p["webSocketDebuggerUrl"] for p in pages if p["type"] == "page")
                break
            except Exception:  # noqa: BLE001 - not up yet
                assert time.time() < deadline, "chromium did not start"
                time.sleep(0.2)
        self._ws = connect(ws, max_size=2**26)
        self.ws = self._ws.__enter__()
        self.n = 0

    def call(self, method, **params):
        self.n += 1
        self.ws.send(json.dumps({"id": self.n, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv())
            if msg.get("id") == self.n:
                return msg.get("result", {})

    def eval(self, expr):
        return self.call("Runtime.evaluate", expression=expr, returnByValue=True)["result"].get("value")

    def close(self):
        self._ws.__exit__(None, None, None)
        self.proc.terminate()
        self.proc.wait(10)


def test_viewer_streams_frames_in_a_real_browser(tmp_path):
    s = settings()
    with Gateway(create_app(embedded_backend(s), s)) as g:
        b = Browser(tmp_path)
        try:
            b.call("Page.navigate", url=g.url + "/?autostart=1&steps=3&diffusion_steps=50&scenario=left_curve")
            deadline = time.time() + 60
            while b.eval("document.body.dataset.done") != "1" or b.eval("document.body.dataset.drawn") != "3":
                assert time.time() < deadline, b.eval("document.body.innerText")
                time.sleep(0.2)
            assert b.eval("document.body.dataset.frames") == "3"
            stats = b.eval("document.getElementById('stats').innerText")
            assert "rollout step 3" in stats and "of network evaluations saved" in stats
            assert b.eval("document.getElementById('error').innerText") == ""
            # the frame canvas holds the decoded frame (not black), the pattern rows are drawn
            lit = b.eval("(() => { const d = document.getElementById('frame').getContext('2d').getImageData(0, 0, 512, 256).data;"
                         " let s = 0; for (let i = 0; i < d.length; i += 4) s += d[i] + d[i+1] + d[i+2]; return s / (d.length / 4); })()")
            assert lit > 30
            # the predicted trajectory is drawn over the frame (the viewer's line colour)
            red = b.eval("(() => { const d = document.getElementById('frame').getContext('2d').getImageData(0, 0, 512, 256).data;"
                         " let n = 0; for (let i = 0; i < d.length; i += 4) n += (d[i] == 255 && d[i+1] == 45 && d[i+2] == 45); return n; })()")
            assert red > 20, b.eval("JSON.stringify(lastEvent.trajectory[0])")
            assert b.eval("document.querySelector('[name=scenario]').value") == "left_curve"
            # the page's SSE reader skips keep-alive comments and reads CRLF-framed events
            assert b.eval("sseEvent(': ping')") is None
            assert b.eval("JSON.stringify(sseEvent(': ping\\nid: 4\\nevent: frame\\ndata: {\\\"step\\\": 4}'))") == '["frame",{"step":4}]'
            crlf = "JSON.stringify(sseEvents(': ping\\r\\n\\r\\nevent: summary\\r\\ndata: {}\\r\\n\\r\\nevent: fr'))"
            assert b.eval(crlf) == '[[["summary",{}]],"event: fr"]'
            # the skip patterns fill in row by row: one row per rollout step, each drawn
            rows = b.eval("(() => { const cv = document.getElementById('vis'), g = cv.getContext('2d'), out = [];"
                          " for (let r = 0; r < 3; r++) { const d = g.getImageData(0, r * rowHeight, cv.width, rowHeight).data;"
                          " let n = 0; for (let i = 3; i < d.length; i += 4) n += d[i] > 0; out.push(n); } return out; })()")
            assert all(n > 100 for n in rows), rows
            # the computed cells match the streamed decisions of the last step
            want = b.eval("lastEvent.decisions.vision[0]")
            got = b.eval("(() => { const cv = document.getElementById('vis'), g = cv.getContext('2d'), k = lastEvent.decisions.vision[0].length;"
                         " let s = ''; for (let i = 0; i < k; i++) { const x = Math.floor((i + 0.5) * cv.width / k);"
                         " s += g.getImageData(x, 2 * rowHeight + Math.floor(rowHeight / 2), 1, 1).data[3] > 0 ? 'C' : 'S'; } return s; })()")
            assert got == want
            png = base64.b64decode(b.call("Page.captureScreenshot", format="png")["data"])
            (tmp_path / "viewer.png").write_bytes(png)
            assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
        finally:
            b.close()


def test_viewer_stop_button_cancels_and_api_key_field(tmp_path):
    s = settings(api_keys="secret")
    backend = embedded_backend(s)
    with Gateway(create_app(backend, s)) as g:
        b = Browser(tmp_path)
        try:
            b.call("Page.navigate", url=g.url + "/?steps=200")
            deadline = time.time() + 30
            while b.eval("document.querySelectorAll('[name=scenario] option').length") in (None, 1):
                assert time.time() < deadline, "the scenario list did not load"
                time.sleep(0.1)
            # without the key: the error is shown, nothing streams
            b.eval("document.getElementById('start').click()")
            deadline = time.time() + 30
            while "401" not in (b.eval("document.getElementById('error').innerText") or ""):
                assert time.time() < deadline, b.eval("document.getElementById('error').innerText")
                time.sleep(0.1)
            b.eval("document.querySelector('[name=api_key]').value = 'secret'; document.getElementById('start').click()")
            deadline = time.time() + 60
            while int(b.eval("document.body.dataset.frames || 0")) < 2:
                assert time.time() < deadline, b.eval("document.body.innerText")
                time.sleep(0.1)
            b.eval("document.getElementById('stop').click()")
            deadline = time.time() + 20
            while b.eval("document.body.dataset.stopped") != "1" or "disk_gateway_active_rollouts 0.0" not in httpx.get(g.url + "/metrics").text:
                assert time.time() < deadline, "the rollout was not stopped"
                time.sleep(0.1)
            assert int(b.eval("document.body.dataset.frames")) < 200
            assert 'disk_gateway_errors_total{kind="disconnected"} 1.0' in httpx.get(g.url + "/metrics").text
        finally:
            b.close()
