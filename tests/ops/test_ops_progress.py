"""`disk rollout`'s progress bar (tqdm): drawn on stderr when stderr is a terminal, absent when it is
not (a pipe, a log file), and never on stdout, which keeps the summary."""

import fcntl
import os
import pty
import struct
import subprocess
import sys
import termios
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def rollout(tmp_path: Path, tty: bool) -> tuple[str, str]:
    cmd = [sys.executable, "-m", "disk", "rollout", "--model", "analytic", "--steps", "3", "--diffusion-steps", "4",
           "--seed", "1", "--no-video", "--out", str(tmp_path / ("tty" if tty else "pipe"))]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT / "server"), str(ROOT / "client")]),
           "OMP_NUM_THREADS": "1"}
    if not tty:
        r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300, check=False)
        assert r.returncode == 0, r.stderr
        return r.stdout, r.stderr
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 120, 0, 0))  # a 120-column terminal
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=slave, stdin=subprocess.DEVNULL, env=env, text=True)
    os.close(slave)
    chunks = []
    while True:
        try:
            data = os.read(master, 4096)
        except OSError:  # EIO: the child closed the terminal
            break
        if not data:
            break
        chunks.append(data)
    os.close(master)
    out = p.stdout.read()
    assert p.wait(300) == 0, b"".join(chunks).decode(errors="replace")
    return out, b"".join(chunks).decode(errors="replace")


@pytest.mark.slow
def test_rollout_progress_on_a_terminal_only(tmp_path):
    out, err = rollout(tmp_path, tty=True)
    assert "rollout: 100%" in err and "3/3" in err, err
    assert "rollout:" not in out and "wrote " in out
    out, err = rollout(tmp_path, tty=False)
    assert "rollout:" not in err and "3/3" not in err, err
    assert "rollout:" not in out and "wrote " in out
