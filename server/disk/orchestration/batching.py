"""Continuous batching of concurrent rollouts in the embedded engine.

Concurrent rollouts advance together, and at each diffusion step one network call evaluates the
computing samples of all of them. Nothing of a rollout is implemented twice: every rollout runs the
engine's own coroutines (:meth:`RolloutEngine.astep` through :meth:`RolloutService.astream`: the
controller, the sampler and the rollout loop as they are), with :class:`BatchingNetworks` as its
:class:`Networks`. Its calls do not evaluate anything: each suspends the rollout's coroutine and
hands the call to the :class:`Batcher`, which drives all rollouts' coroutines on its one engine
thread. Once every active rollout waits on a network call, the batcher merges the waiting calls of
one network (their inputs concatenated along the batch dimension, the conditioning key by key),
evaluates them in one call of the wrapped networks, splits the result back and resumes each
rollout with its own part. A rollout whose step skips every sample issues no call, as alone.

Scheduling:

- **Joining.** A new rollout joins at the next round, at the start of its first rollout step, and
  a rollout that ends a step starts its next one at once. Of the networks that have calls waiting,
  the earliest in a step's order (MST, TrajDiT, VisDiT, decoder; :data:`PHASES`) runs, and the calls
  of the later ones wait (a branch's partial calls, which the caching policies make: probe, head,
  rest, finish, come just before its whole evaluations, and merge only with the same call of the
  same branch): a newcomer's MST and TrajDiT calls run while the others' VisDiT calls wait, and then
  its VisDiT calls merge with theirs; a rollout whose DISK decisions skipped ahead waits for the
  others and its later calls merge with theirs. So rollouts that start together stay in step (a
  step of the batch costs ``1 + max_r traj_calls_r + max_r vis_calls_r + 1`` network calls), and
  a newcomer catches up within its first step.
- **Fairness.** The phase order lets a newcomer catch up, but it would also let a heavy rollout
  hold the others' calls for as long as it stays in one phase (issue 29: a 2-step K = 4 rollout
  beside one batch-16 K = 1000 ``none`` rollout waited for all 1000 of its TrajDiT calls, 6.5 s
  against 0.03 s alone). So a call that has waited :data:`MAX_WAIT_ROUNDS` rounds runs next,
  whatever its phase (the longest-waiting first): each call of a rollout waits at most that many
  merged calls of the others. A newcomer's catch-up (about 30 TrajDiT calls at K = 100 under DISK)
  fits in the bound, so rollouts that start at different times still fall into step.
- **Mixed settings.** Each rollout keeps its own controllers and its own per-sample times ``t``, so
  rollouts with different policies, theta, C_max, gates or diffusion steps K share a batch; nothing
  needs to match but the networks (calls merge only when they go to the same wrapped
  :class:`Networks`). A rollout with smaller K reaches the end of its branch sooner and waits
  for the others at the next network (its step takes as long as the longest in the batch).
- **Leaving.** A rollout that ends, fails or is cancelled (its ``cancelled`` callback, polled by
  the sampler between diffusion steps) leaves at once; the others go on. A merged call that fails
  is retried call by call, so only the rollout whose input fails gets the error.
- **Other engine work** (:meth:`Batcher.submit`: building the service, preparing a request, which
  encode frames) runs on the same thread between two merged calls: every torch call stays on one
  thread (see :class:`~disk.gateway.backends.EmbeddedBackend` for why).
- **Sharing the cores** (:meth:`Batcher.share_cores`): while other work of the server is busy on
  a core (the gateway's world render, in a child process or a thread), the engine computes on one
  torch thread fewer. On 2 cores an OpenMP team of 2 waits at the end of every parallel region for
  the thread the render displaced: a batch-4 VisDiT forward took 225 ms at 2 threads beside a render
  in a child process, 88 ms at 1 thread (54 and 75 ms alone). The count is chosen before each merged
  call and each submitted job; the gateway's embedded backend asks for it with batching on only (a
  serial engine's rollout step is one job, seconds long, where a render takes a fraction of one).
- **A bound on a merged call** (``max_batch``): the waiting calls of one network are evaluated in
  calls of at most that many samples (in the order they wait; a call larger than the bound runs on
  its own), so that one network call's memory stays bounded however many rollouts join.
- **Flow control**: a rollout added with a ``window`` has at most that many results handed to its
  ``emit`` and not yet taken (:meth:`Batcher.taken`, called by its reader): past it the rollout
  pauses at its next rollout-step boundary, holding only its state, and the batch goes on without
  it; it resumes at the next round after its reader took a result. A reader that goes away calls
  :meth:`Batcher.drop`, which ends a paused rollout at once (it polls no ``cancelled`` while it does
  not run). Without a window a client that does not read would make the gateway buffer every step
  of its rollout (issue 29: 4 such clients took its memory from 0.5 to 4.2 GB).

Equality with a rollout run alone: the merged call evaluates the same per-sample inputs, but the
CPU's matrix kernels are not batch-invariant: a 2-D ``linear`` of one or two rows (the timestep
embedding and the adaLN modulation, ``[B, C]`` inputs) takes another kernel path than one of more
rows, and its float32 sums come out in another order. On the tiny model the first difference is in
TrajDiT's ``time_in.mlp.in_layer`` (~7e-7), and a velocity differs from the one evaluated alone by
up to ~2e-6. A rollout's decisions come out the same in the tests; its latents, trajectories and
frames agree within the tolerance stated in ``tests/core/test_batching.py``. (DISK's own sub-batch
evaluation has the same property: a sub-batch of the computing samples is not bit-identical to
evaluating the whole batch.)
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections import Counter, deque
from collections.abc import AsyncIterator, Awaitable, Callable
from concurrent.futures import Executor, Future
from dataclasses import dataclass, field
from typing import Any, TypeVar, cast

import torch

from disk_client.protocol import BRANCHES

from ..models.base import Cond, State
from .rollout import Networks, run_sync

log = logging.getLogger("disk.orchestration.batching")
T = TypeVar("T")

# the partial calls of a branch network (the step policies that cache), in a diffusion step's order
PARTIAL_CALLS = ("probe", "head", "rest", "finish")
# the most rounds a waiting call lets calls of earlier phases go first (see Fairness)
MAX_WAIT_ROUNDS = 32
# the order of the networks within a rollout step; of the calls waiting, the earliest runs first. A
# branch's partial calls ("<branch>.<call>") come with the branch, before its whole evaluations.
PHASES = (
    "condition",
    *(f"trajectory.{c}" for c in PARTIAL_CALLS),
    "trajectory",
    *(f"vision.{c}" for c in PARTIAL_CALLS),
    "vision",
    "decode",
)


def _batch_size(args: tuple) -> int:
    """The batch of a call: the first dimension of its first tensor argument (a dict's first value)."""
    for a in args:
        if isinstance(a, dict):
            a = next(iter(a.values()), None)
        if isinstance(a, torch.Tensor):
            return int(a.shape[0])
    raise ValueError("a network call needs a batch-first tensor argument")


class _Call:
    """One rollout's call of one network, waiting to be merged. Awaiting it suspends the rollout's
    coroutine up to the batcher, which resumes it with the result (or throws the error into it).
    ``kind`` is what merges (a phase of :data:`PHASES`), ``method`` the :class:`Networks` method
    that evaluates it (default: ``kind``)."""

    __slots__ = ("networks", "kind", "method", "args", "n")

    def __init__(self, networks: Networks, kind: str, args: tuple, method: str | None = None) -> None:
        self.networks, self.kind, self.args = networks, kind, args
        self.method = method or kind
        self.n = _batch_size(args)

    def __await__(self):
        return (yield self)


def _partial(networks: Networks, branch: str, call: str, args: tuple) -> _Call:
    """A partial call of a branch network: kind ``"<branch>.<call>"``, so that only calls of the same
    branch merge; ``args`` start with the branch, passed on as it is."""
    if branch not in BRANCHES:
        raise ValueError(f"branch: one of {', '.join(BRANCHES)}, got {branch!r}")
    return _Call(networks, f"{branch}.{call}", (branch, *args), method=call)


class BatchingNetworks(Networks):
    """The :class:`Networks` of a rollout driven by a :class:`Batcher`: every call is handed to the
    batcher, which evaluates it merged with other rollouts' calls on ``inner``."""

    def __init__(self, inner: Networks) -> None:
        self.inner = inner

    @property
    def can_probe(self) -> bool:
        return self.inner.can_probe

    def calibration(self, branch: str):
        return self.inner.calibration(branch)

    async def condition(self, latents: torch.Tensor, poses: torch.Tensor) -> Cond:
        return await _Call(self.inner, "condition", (latents, poses))

    async def trajectory(self, x: torch.Tensor, t: torch.Tensor, cond: Cond) -> torch.Tensor:
        return await _Call(self.inner, "trajectory", (x, t, cond))

    async def vision(self, x: torch.Tensor, t: torch.Tensor, cond: Cond, pose: torch.Tensor) -> torch.Tensor:
        return await _Call(self.inner, "vision", (x, t, cond, pose))

    async def decode(self, latents: torch.Tensor) -> torch.Tensor:
        return await _Call(self.inner, "decode", (latents,))

    async def probe(
        self, branch: str, x: torch.Tensor, t: torch.Tensor, cond: Cond, pose: torch.Tensor | None = None
    ) -> torch.Tensor:
        return await _partial(self.inner, branch, "probe", (x, t, cond, pose))

    async def head(
        self, branch: str, x: torch.Tensor, t: torch.Tensor, cond: Cond, pose: torch.Tensor | None = None
    ) -> State:
        return await _partial(self.inner, branch, "head", (x, t, cond, pose))

    async def rest(self, branch: str, state: State) -> State:
        return await _partial(self.inner, branch, "rest", (state,))

    async def finish(self, branch: str, state: State, rest: torch.Tensor) -> torch.Tensor:
        return await _partial(self.inner, branch, "finish", (state, rest))


def _cat(parts: list) -> Any:
    """Concatenate the same argument of several calls along the batch dimension (a dict key by key);
    an argument that is not a tensor (the branch of a partial call, a trajectory's ``pose`` None) is
    the same in every merged call and passed on as it is."""
    first = parts[0]
    if isinstance(first, dict):
        return {k: torch.cat([p[k] for p in parts]) for k in first}
    if isinstance(first, torch.Tensor):
        return torch.cat(parts)
    if any(p != first for p in parts):
        raise ValueError(f"merged calls disagree on a non-tensor argument: {sorted(set(map(repr, parts)))}")
    return first


def _split(value: Any, sizes: list[int]) -> list:
    if isinstance(value, dict):
        pieces = {k: v.split(sizes) for k, v in value.items()}
        return [{k: pieces[k][j] for k in value} for j in range(len(sizes))]
    return list(value.split(sizes))


def _evaluate(calls: list[_Call]) -> list:
    """Evaluate calls of one network as one call; each call's part of the result, in order."""
    first = calls[0]
    fn = getattr(first.networks, first.method)
    if len(calls) == 1:
        return [run_sync(fn(*first.args))]
    args = [_cat([c.args[j] for c in calls]) for j in range(len(first.args))]
    return _split(run_sync(fn(*args)), [c.n for c in calls])


@dataclass
class BatchStats:
    """What the batcher did: merged network calls per network, the rollout calls they merged, the
    samples they evaluated, and where the engine thread's time went.

    ``sizes[kind]``: how many network calls evaluated how many samples (the histogram of merged
    batch sizes); ``network_s`` and ``seconds[kind]``: time in the network calls (all, and per
    network); ``jobs_s``: time in submitted work (building the service, preparing requests: the
    context encode, which is not batched); ``idle_s``: time with nothing to do."""

    calls: dict[str, int] = field(default_factory=lambda: dict.fromkeys(PHASES, 0))
    merged: dict[str, int] = field(default_factory=lambda: dict.fromkeys(PHASES, 0))
    samples: dict[str, int] = field(default_factory=lambda: dict.fromkeys(PHASES, 0))
    sizes: dict[str, Counter] = field(default_factory=lambda: {k: Counter() for k in PHASES})
    seconds: dict[str, float] = field(default_factory=lambda: dict.fromkeys(PHASES, 0.0))
    network_s: float = 0.0
    jobs: int = 0
    jobs_s: float = 0.0
    idle_s: float = 0.0

    def count(self, kind: str, calls: list[_Call], seconds: float) -> int:
        """One network call of ``kind`` that evaluated ``calls`` merged."""
        self.calls[kind] += 1
        self.merged[kind] += len(calls)
        n = sum(c.n for c in calls)
        self.samples[kind] += n
        self.sizes[kind][n] += 1
        self.seconds[kind] += seconds
        return n

    def summary(self) -> dict:
        """A JSON-able summary (the gateway logs it when the engine stops)."""
        return {
            "calls": dict(self.calls),
            "merged": dict(self.merged),
            "samples": dict(self.samples),
            "sizes": {k: {str(n): c for n, c in sorted(v.items())} for k, v in self.sizes.items()},
            "seconds": {k: round(v, 3) for k, v in self.seconds.items()},
            "network_s": round(self.network_s, 3),
            "jobs": self.jobs,
            "jobs_s": round(self.jobs_s, 3),
            "idle_s": round(self.idle_s, 3),
        }


class Rollout:
    """A rollout in the batcher: an async generator of results driven on the engine thread. Every
    result goes to ``emit("item", value)``; the end to ``emit("end", None)``; a failure to
    ``emit("error", exc)``. ``emit`` is called on the engine thread."""

    def __init__(self, agen: AsyncIterator, emit: Callable[[str, Any], None], window: int | None = None) -> None:
        if window is not None and window < 1:
            raise ValueError(f"window: must be >= 1 (got {window})")
        self.agen = agen
        self.emit = emit
        self.step: Any = None  # the awaitable of the rollout step in progress; None at a boundary
        self.call: _Call | None = None  # the network call it waits on
        self.done = False
        self.waited = 0  # rounds its call has waited (see Fairness)
        self.window = window  # results handed to emit and not yet taken, at most (None: no bound)
        self.unread = 0  # guarded by the batcher's lock
        self.dropped = False  # its reader went away (the batcher's lock)

    @property
    def paused(self) -> bool:
        """At a boundary with its window full: it waits for its reader (read under the batcher's lock)."""
        return self.step is None and not self.dropped and self.window is not None and self.unread >= self.window

    def _advance(self, send=None, throw: BaseException | None = None) -> None:
        """Run the rollout's coroutine until it waits on a network call, ends its step or ends."""
        assert self.step is not None
        self.call, self.waited = None, 0
        try:
            got = self.step.throw(throw) if throw is not None else self.step.send(send)
        except StopIteration as stop:
            self.step = None
            self.emit("item", stop.value)
            return
        except StopAsyncIteration:
            self._finish("end", None)
            return
        except BaseException as e:  # noqa: BLE001 - the rollout fails; the others go on
            self._finish("error", e)
            return
        if not isinstance(got, _Call):
            self._finish(
                "error", RuntimeError(f"the rollout awaited {type(got).__name__}, not a network call of the batcher")
            )
            return
        self.call = got

    def begin_step(self) -> None:
        self.step = self.agen.__anext__()
        self._advance()

    def _finish(self, kind: str, value: Any) -> None:
        self.done, self.step, self.call = True, None, None
        self.emit(kind, value)

    def close(self) -> None:
        """End the rollout at a boundary: its generator closed (nothing in it awaits a network call
        when it closes at a ``yield``), its reader told ``end``."""
        aclose = getattr(self.agen, "aclose", None)
        with contextlib.suppress(Exception):  # a generator that fails to close still ends here
            if aclose is not None:
                run_sync(aclose())
        self._finish("end", None)


async def once(awaitable: Awaitable[T]) -> AsyncIterator[T]:
    """A single awaitable as a rollout of one result (:meth:`Batcher.add`): a branch model's sampling
    request, or one evaluation, joins the batch like a rollout step."""
    yield await awaitable


class Batcher(Executor):
    """The engine thread of the embedded backend, batching the network calls of its rollouts.

    As an :class:`~concurrent.futures.Executor` it runs submitted functions on that thread (so
    ``loop.run_in_executor(batcher, ...)`` works); :meth:`add` gives it a rollout to drive."""

    def __init__(
        self,
        name: str = "disk-engine",
        *,
        max_batch: int | None = None,
        threads: Callable[[], int] | None = None,
        observe: Callable[[str, int, float], None] | None = None,
    ) -> None:
        """``max_batch``: the most samples one merged call evaluates (None: no bound); ``threads``:
        asked before each merged call and job, the torch threads to compute it with (0: leave the
        count as it is; :meth:`share_cores` takes precedence); ``observe(kind, samples, seconds)``:
        called on the engine thread after each network call (metrics)."""
        if max_batch is not None and max_batch < 1:
            raise ValueError(f"max_batch: must be >= 1 (got {max_batch})")
        self.max_batch = max_batch
        self._want_threads = threads
        self._observe = observe
        self._cv = threading.Condition()
        self._jobs: deque = deque()
        self._new: deque = deque()
        self._rollouts: list[Rollout] = []
        self._shutdown = False
        self._busy: Callable[[], bool] | None = None  # see share_cores
        self._threads = 0
        self.stats = BatchStats()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    # -- the Executor interface ---------------------------------------------------------------
    def submit(self, fn, /, *args, **kwargs) -> Future:
        fut: Future = Future()
        with self._cv:
            if self._shutdown:
                raise RuntimeError("the batcher is shut down")
            self._jobs.append((fut, fn, args, kwargs))
            self._cv.notify()
        return fut

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        with self._cv:
            self._shutdown = True
            if cancel_futures:
                while self._jobs:
                    self._jobs.popleft()[0].cancel()
            self._cv.notify()
        if wait and threading.current_thread() is not self._thread:
            self._thread.join()

    def share_cores(self, busy: Callable[[], bool]) -> None:
        """From now on, compute on one torch thread fewer than the engine thread's own (at least
        one) whenever ``busy()`` says other work of the server holds a core. The engine thread's
        own count is the one it has at its next call or job (work submitted before, such as
        building its service, may set it)."""
        self._threads, self._busy = 0, busy

    def _pick_threads(self) -> None:
        if self._busy is None:
            n = self._want_threads() if self._want_threads is not None else 0
            if n and torch.get_num_threads() != n:
                torch.set_num_threads(n)
            return
        if not self._threads:
            self._threads = torch.get_num_threads()
        if self._threads <= 1:
            return
        want = self._threads - 1 if self._busy() else self._threads
        if torch.get_num_threads() != want:
            torch.set_num_threads(want)

    # -- rollouts -----------------------------------------------------------------------------
    def add(self, agen: AsyncIterator, emit: Callable[[str, Any], None], window: int | None = None) -> Rollout:
        """Drive ``agen`` (e.g. :meth:`RolloutService.astream` of a service whose engine has
        :class:`BatchingNetworks`): it joins the batch at the next round. With ``window``, at most
        that many of its results wait for :meth:`taken` (see the module's flow control)."""

        def counted(kind: str, value: Any) -> None:
            if kind == "item":
                with self._cv:
                    r.unread += 1
            emit(kind, value)

        r = Rollout(agen, counted, window)
        with self._cv:
            if self._shutdown:
                raise RuntimeError("the batcher is shut down")
            self._new.append(r)
            self._cv.notify()
        return r

    def taken(self, r: Rollout) -> None:
        """The reader of ``r`` took one of its results (any thread): a paused ``r`` runs again."""
        with self._cv:
            r.unread -= 1
            self._cv.notify()

    def drop(self, r: Rollout) -> None:
        """The reader of ``r`` went away (any thread): ``r`` ends at its next boundary, at once if paused."""
        with self._cv:
            r.dropped = True
            self._cv.notify()

    @property
    def active(self) -> int:
        return len(self._rollouts)

    # -- the engine thread ----------------------------------------------------------------------
    def _run(self) -> None:
        while True:
            with self._cv:
                t0 = time.perf_counter()
                # a paused rollout is no work: the thread sleeps until its reader takes a result
                while not (self._jobs or self._new or self._shutdown or any(not r.paused for r in self._rollouts)):
                    self._cv.wait()
                self.stats.idle_s += time.perf_counter() - t0
                if self._shutdown and not self._jobs:
                    rollouts, self._rollouts = self._rollouts + list(self._new), []
                    self._new.clear()
                    break
                jobs = list(self._jobs)
                self._jobs.clear()
                self._rollouts.extend(self._new)  # newcomers join
                self._new.clear()
            for fut, fn, args, kwargs in jobs:
                if fut.set_running_or_notify_cancel():
                    self._pick_threads()
                    t0 = time.perf_counter()
                    try:
                        fut.set_result(fn(*args, **kwargs))
                    except BaseException as e:  # noqa: BLE001 - handed to the caller
                        fut.set_exception(e)
                    self.stats.jobs += 1
                    self.stats.jobs_s += time.perf_counter() - t0
            try:
                self._round()
            except Exception as e:  # noqa: BLE001 - a bug in a round must not stop the engine thread
                # (every stream would then wait forever): the rollouts of this round fail, the
                # batcher keeps serving new ones and submitted work
                log.exception("a batching round failed; its rollouts fail with it")
                failed, self._rollouts = self._rollouts, []
                for r in failed:
                    if not r.done:
                        with contextlib.suppress(Exception):
                            r._finish("error", RuntimeError(f"the batching engine failed: {e!r}"))
        for r in rollouts:  # shut down: the rollouts left are told so
            r._finish("error", RuntimeError("the engine shut down"))

    def _round(self) -> None:
        """Start the next rollout step of every rollout at a boundary, then evaluate the waiting
        calls of the earliest network, merged."""
        for r in self._rollouts:
            if r.step is None:
                with self._cv:
                    dropped, paused = r.dropped, r.paused
                if dropped:
                    r.close()
                elif not paused:
                    r.begin_step()
        self._rollouts = [r for r in self._rollouts if not r.done]
        waiting = [r for r in self._rollouts if r.call is not None]
        if not waiting:
            return
        starved = [r for r in waiting if r.waited >= MAX_WAIT_ROUNDS]
        if starved:  # a call that waited long enough runs now, whatever its phase
            kind = cast(_Call, max(starved, key=lambda r: r.waited).call).kind
        else:
            kind = min((cast(_Call, r.call).kind for r in waiting), key=PHASES.index)
        group = [r for r in waiting if cast(_Call, r.call).kind == kind]
        for r in waiting:
            if r.call is not None and r.call.kind != kind:
                r.waited += 1
        for nets in dict.fromkeys(id(cast(_Call, r.call).networks) for r in group):
            for chunk in self._chunks([r for r in group if id(cast(_Call, r.call).networks) == nets]):
                self._evaluate(chunk)
        self._rollouts = [r for r in self._rollouts if not r.done]

    def _chunks(self, group: list[Rollout]) -> list[list[Rollout]]:
        """``group`` in merged calls of at most :attr:`max_batch` samples, in order."""
        if self.max_batch is None:
            return [group]
        chunks: list[list[Rollout]] = [[]]
        n = 0
        for r in group:
            size = cast(_Call, r.call).n
            if chunks[-1] and n + size > self.max_batch:
                chunks.append([])
                n = 0
            chunks[-1].append(r)
            n += size
        return chunks

    def _counted(self, kind: str, calls: list[_Call], seconds: float) -> None:
        n = self.stats.count(kind, calls, seconds)
        if self._observe is not None:
            try:
                self._observe(kind, n, seconds)
            except Exception:  # noqa: BLE001 - metrics never stop the engine
                log.exception("a batcher observer failed")

    def _evaluate(self, group: list[Rollout]) -> None:
        calls = [cast(_Call, r.call) for r in group]  # the group: rollouts waiting on a call
        kind = calls[0].kind
        self._pick_threads()
        t0 = time.perf_counter()
        try:
            results = _evaluate(calls)
        except Exception:  # noqa: BLE001 - find whose input fails: each call on its own
            results = None
        dt = time.perf_counter() - t0
        st = self.stats
        st.network_s += dt
        if results is not None:
            self._counted(kind, calls, dt)
            for r, res in zip(group, results):
                r._advance(send=res)
            return
        for r, c in zip(group, calls):
            t0 = time.perf_counter()
            err: Exception | None = None
            alone: list = []
            try:
                alone = _evaluate([c])
            except Exception as e:  # noqa: BLE001 - thrown into the rollout whose call failed
                err = e
            dt = time.perf_counter() - t0
            st.network_s += dt
            self._counted(kind, [c], dt)
            if err is not None:
                r._advance(throw=err)
            else:
                r._advance(send=alone[0])


__all__ = [
    "MAX_WAIT_ROUNDS",
    "PARTIAL_CALLS",
    "PHASES",
    "BatchStats",
    "Batcher",
    "BatchingNetworks",
    "Rollout",
    "once",
]
