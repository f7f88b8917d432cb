"""The live viewer page in a real headless browser (Debian's chromium, driven over the Chrome
DevTools protocol): frames arrive, the skip patterns fill in, and a screenshot is taken."""

import base64
import json
import shutil
import subprocess
import time

import httpx
import pytest

from test_gateway import Gateway, embedded_backend, free_port, settings

from disk.gateway.app import create_app

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (make test installs it)")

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
        self.ws = connect(ws, max_size=2**26)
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
        self.ws.close()
        self.proc.terminate()
        self.proc.wait(10)


def test_viewer_streams_frames_in_a_real_browser(tmp_path):
    s = settings()
    with Gateway(create_app(embedded_backend(s), s)) as g:
        b = Browser(tmp_path)
        try:
            b.call("Page.navigate", url=g.url + "/?autostart=1&steps=3&diffusion_steps=50")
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
            assert red > 20, b.eval("JSON.stringify(lastEvent.poses[0])")
            filled = b.eval("(() => { const d = document.getElementById('vis').getContext('2d').getImageData(0, 0, 800, 22).data;"
                            " let n = 0; for (let i = 3; i < d.length; i += 4) n += d[i] > 0; return n; })()")
            assert filled > 100
            png = base64.b64decode(b.call("Page.captureScreenshot", format="png")["data"])
            (tmp_path / "viewer.png").write_bytes(png)
            assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
        finally:
            b.close()
