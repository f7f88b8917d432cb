"""A child process that renders scenario contexts (:func:`~disk.world.contexts.scene_contexts`).

The synthetic world is numpy driven from Python: it holds the GIL most of the time. Rendered in a
thread of a serving process, it makes that process's torch calls wait for the GIL between their
kernels. Measured on the 2-core machine (tiny model, a batch-4 VisDiT forward, medians): at 1 torch
thread 75 ms alone, 161 ms beside a render thread, 88 ms beside this child. At 2 torch threads
the child helps no more than a thread (54 ms alone, 222-225 ms beside either): on 2 cores it takes
a core from OpenMP's team, whose every parallel region then waits for the thread it displaced.

:class:`RenderWorker` is the server's side: one child (``python -m disk.world.worker``, which
imports only the world and numpy), one request at a time over its stdin and stdout (pickles of the
arguments and of the arrays, between our own two processes). A child that died is started again
once for the request; if that fails too, the request renders in the caller's process, so a broken
worker costs speed, never a request. A child that does not answer within ``timeout_s`` (hung,
stopped) is killed and started again once for the request; if the new one does not answer either,
the request fails with :class:`RenderTimeout` (the gateway answers 503), and the next request
starts a fresh child: a hang costs that request, never the requests after it.

The answers are framed (an 8-byte length, then the pickle), so that the server reads them with a
deadline.

:class:`RenderPool` keeps several such children (the setting ``render_workers``): a batched engine's
rollouts end together and their clients come back together, and rendered one after another the
last of them joined the batch a render or three late. Measured (4 users, ``disk``, BENCHMARKS.md):
with two children 8-33 % fewer TrajDiT calls (more newcomers merged), stream times within the
machine's swing; with many users one child would cap new requests at its render rate.
"""

from __future__ import annotations

import os
import pickle
import queue
import select
import subprocess
import sys
import threading
import time
from typing import Any

import numpy as np

from ..logs import get_logger

log = get_logger("disk.world.worker")


HEADER = 8  # bytes of an answer's length, little-endian


class RenderTimeout(RuntimeError):
    """The render child did not answer in time, twice (see the module)."""


class RenderWorker:
    """Renders :func:`scene_contexts` in a child process (see the module); ``timeout_s``: how long
    one answer may take (the setting ``render_timeout_s``, whose default it takes); ``command``: the child's command line."""

    def __init__(self, timeout_s: float | None = None, command: list[str] | None = None) -> None:
        if timeout_s is None:  # the setting's default (imported here: the child does not need settings)
            from ..settings import Settings

            timeout_s = Settings.model_fields["render_timeout_s"].default
        self.timeout_s = float(timeout_s)
        self.command = command or [sys.executable, "-m", "disk.world.worker"]
        self._proc: subprocess.Popen | None = None
        self._lock = threading.Lock()  # one request at a time on the pipe

    def _start(self) -> subprocess.Popen:
        # the child finds the package where this process does (a server may have set sys.path itself)
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
        return subprocess.Popen(self.command, stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env)

    def _ask(self, args: tuple) -> tuple[bool, Any]:
        if self._proc is None or self._proc.poll() is not None:
            self._proc = self._start()
        assert self._proc.stdin is not None and self._proc.stdout is not None
        pickle.dump(args, self._proc.stdin, protocol=pickle.HIGHEST_PROTOCOL)
        self._proc.stdin.flush()
        deadline = time.monotonic() + self.timeout_s
        fd = self._proc.stdout.fileno()
        size = int.from_bytes(_read(fd, HEADER, deadline), "little")
        return pickle.loads(_read(fd, size, deadline))

    def render(
        self, seeds: list[int], image_size: tuple[int, int], frames: int, scenario: str | None
    ) -> tuple[np.ndarray, np.ndarray]:
        """``scene_contexts(seeds, image_size, frames, scenario)``, rendered in the child; its
        ``ValueError`` (an unknown scenario) is raised here."""
        from .contexts import scene_contexts

        args = ([int(s) for s in seeds], (int(image_size[0]), int(image_size[1])), int(frames), scenario)
        with self._lock:
            timeouts = 0
            for attempt in (1, 2):
                try:
                    ok, value = self._ask(args)
                    break
                except (OSError, EOFError, pickle.UnpicklingError, TimeoutError) as e:
                    self._stop()
                    timeouts += isinstance(e, TimeoutError)
                    log.warning("render worker failed", attempt=attempt, error=repr(e)[:200])
            else:
                if timeouts == 2:
                    raise RenderTimeout(
                        f"the scenario render did not answer within {self.timeout_s:g} s (render_timeout_s), twice"
                    )
                return scene_contexts(*args)
        if not ok:
            raise ValueError(value)
        return value

    def _stop(self) -> None:
        proc, self._proc = self._proc, None
        if proc is None:
            return
        for stream in (proc.stdin, proc.stdout):
            if stream is not None:
                stream.close()
        if proc.poll() is None:
            proc.kill()
        proc.wait()

    def close(self) -> None:
        """End the child (it also ends by itself when this process's end of the pipe closes)."""
        with self._lock:
            self._stop()


class RenderPool:
    """``size`` :class:`RenderWorker` children (each started at its first request); a request renders
    in whichever is free, so requests that arrive together render side by side. ``timeout_s`` and
    ``command`` as for :class:`RenderWorker`, each child on its own."""

    def __init__(self, size: int, timeout_s: float | None = None, command: list[str] | None = None) -> None:
        if size < 1:
            raise ValueError(f"size: must be >= 1 (got {size})")
        self.workers = [RenderWorker(timeout_s, command) for _ in range(size)]
        self._free: queue.SimpleQueue[RenderWorker] = queue.SimpleQueue()
        for w in self.workers:
            self._free.put(w)

    @property
    def size(self) -> int:
        return len(self.workers)

    def render(
        self, seeds: list[int], image_size: tuple[int, int], frames: int, scenario: str | None
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`RenderWorker.render` in a free child (waiting for one where all are busy)."""
        w = self._free.get()
        try:
            return w.render(seeds, image_size, frames, scenario)
        finally:
            self._free.put(w)

    def close(self) -> None:
        for w in self.workers:
            w.close()


def _read(fd: int, n: int, deadline: float) -> bytes:
    """Exactly ``n`` bytes from the pipe ``fd`` before ``deadline`` (``time.monotonic``): TimeoutError
    after it, EOFError where the pipe closed."""
    chunks, got = [], 0
    while got < n:
        left = deadline - time.monotonic()
        if left <= 0 or not select.select([fd], [], [], left)[0]:
            raise TimeoutError(f"no answer from the render child after {n - got} of {n} bytes")
        chunk = os.read(fd, min(n - got, 1 << 20))
        if not chunk:
            raise EOFError("the render child closed its pipe")
        chunks.append(chunk)
        got += len(chunk)
    return b"".join(chunks)


def main() -> None:
    """The child: a request per pickle on stdin, ``(True, (frames, poses))`` or ``(False, message)``
    per framed pickle on stdout, until stdin closes."""
    from .contexts import scene_contexts

    requests, answers = sys.stdin.buffer, sys.stdout.buffer
    sys.stdout = sys.stderr  # whatever prints goes to the log, not into the answers
    while True:
        try:
            args = pickle.load(requests)
        except EOFError:
            return
        try:
            answer: tuple[bool, Any] = (True, scene_contexts(*args))
        except ValueError as e:
            answer = (False, str(e))
        data = pickle.dumps(answer, protocol=pickle.HIGHEST_PROTOCOL)
        answers.write(len(data).to_bytes(HEADER, "little"))
        answers.write(data)
        answers.flush()


if __name__ == "__main__":
    main()
