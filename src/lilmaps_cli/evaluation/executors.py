"""Run a set of independent jobs: in this process, in local processes, or as Ray tasks.

A job is ``fn(payload, on_progress) -> result`` where ``fn`` is an importable top-level
function and ``payload``/``result`` are plain data. Every executor calls, from the caller's
thread, ``on_start(key)`` when a job is handed out, ``on_progress(key, done, total, stats)``
as the job reports (local and process executors; Ray tasks report only start and end),
and either ``on_done(key, result)`` or ``on_error(key, message)``. A failing job never
stops the others; the caller decides what a failure means.

Jobs are handed out in the order given (the caller's priority: the longest first packs
workers best), each once the jobs it waits for (``after``: key -> keys of the same run)
have succeeded; a job whose prerequisite failed is an error itself and never runs. So one
run covers a whole dependency graph: no stage waits for the slowest job of the one before.

- ``SequentialExecutor``: one job after the other in this process (the default).
- ``ProcessExecutor``: ``concurrent.futures.ProcessPoolExecutor`` with the *spawn* start
  method (safe with torch and threads); progress travels back through a queue handed to the
  workers at start-up.
- ``RayExecutor``: Ray tasks on an existing cluster (``address``) or a local instance, with
  ``num_cpus``/``num_gpus`` per task. Ray is the optional extra ``lilmaps-cli[ray]`` and is
  imported only here, only when used. On a multi-node cluster the datasets and the output
  directory must be on a file system every node sees under the same paths.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import queue as queue_mod
import time
import traceback
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any, Protocol

from ..errors import DependencyError, LilmapsError

JobFn = Callable[[Any, Any], Any]  # fn(payload, on_progress) -> result


@dataclass
class JobEvents:
    """Callbacks an executor drives (all optional, all called from the caller's thread)."""

    on_start: Callable[[str], None] | None = None
    on_progress: Callable[[str, int, int, Mapping[str, float]], None] | None = None
    on_done: Callable[[str, Any], None] | None = None
    on_error: Callable[[str, str], None] | None = None

    def start(self, key: str) -> None:
        if self.on_start:
            self.on_start(key)

    def progress(self, key: str, done: int, total: int, stats: Mapping[str, float]) -> None:
        if self.on_progress:
            self.on_progress(key, done, total, stats)

    def done(self, key: str, result: Any) -> None:
        if self.on_done:
            self.on_done(key, result)

    def error(self, key: str, message: str) -> None:
        if self.on_error:
            self.on_error(key, message)


class Executor(Protocol):
    name: str

    def run(self, fn: JobFn, jobs: Sequence[tuple[str, Any]], events: JobEvents,
            after: Mapping[str, Sequence[str]] | None = None) -> None:
        """Run ``fn(payload, on_progress)`` for every ``(key, payload)``, each after the
        jobs ``after[key]``; report via events."""
        ...


class Dependencies:
    """Which job may start next: the first, in the given order, whose prerequisites
    (``after``) have all succeeded. A failed job takes the jobs waiting for it down with
    it (transitively), each with a one-line message naming the prerequisite."""

    def __init__(self, jobs: Sequence[tuple[str, Any]],
                 after: Mapping[str, Sequence[str]] | None = None) -> None:
        self._payload = dict(jobs)
        if len(self._payload) != len(jobs):
            raise ValueError("job keys must be unique")
        after = after or {}
        self._waiting = {k: set(after.get(k, ())) for k, _ in jobs}
        unknown = (set(after).union(*after.values())) - set(self._payload)
        if unknown:
            raise ValueError(f"after names jobs that are not in this run: "
                             f"{', '.join(sorted(unknown))}")
        self._queue = [k for k, _ in jobs]  # not handed out yet, in priority order

    def __len__(self) -> int:
        return len(self._queue)

    def take(self) -> tuple[str, Any] | None:
        """The next job that may start (removed from the queue), or None."""
        for i, key in enumerate(self._queue):
            if not self._waiting[key]:
                del self._queue[i]
                return key, self._payload[key]
        return None

    def succeeded(self, key: str) -> None:
        for waits in self._waiting.values():
            waits.discard(key)

    def failed(self, key: str, events: JobEvents) -> None:
        """``key`` failed: report every job that waits for it, directly or not, as an
        error, and drop them."""
        down = [key]
        while down:
            bad = down.pop()
            for k in [k for k in self._queue if bad in self._waiting[k]]:
                self._queue.remove(k)
                events.error(k, f"required job {bad} did not finish")
                down.append(k)

    def stuck(self, events: JobEvents) -> None:
        """Nothing runs and nothing may start: the jobs left wait for each other (a cycle);
        each is an error."""
        for k in self._queue:
            events.error(k, f"job {k} waits for {', '.join(sorted(self._waiting[k]))}, "
                            "which wait for it in turn")
        self._queue.clear()


def _error_text(exc: BaseException) -> str:
    if isinstance(exc, LilmapsError):
        return str(exc)
    return f"{type(exc).__name__}: {exc}"


class SequentialExecutor:
    """One job after another in this process."""

    name = "local"

    def __init__(self, debug: bool = False) -> None:
        self.debug = debug

    def run(self, fn: JobFn, jobs: Sequence[tuple[str, Any]], events: JobEvents,
            after: Mapping[str, Sequence[str]] | None = None) -> None:
        deps = Dependencies(jobs, after)
        while (job := deps.take()) is not None:
            key, payload = job
            events.start(key)

            def on_progress(done: int, total: int, stats: Mapping[str, float],
                            _key: str = key) -> None:
                events.progress(_key, done, total, stats)

            try:
                result = fn(payload, on_progress)
            except KeyboardInterrupt:
                raise
            except Exception as exc:  # noqa: BLE001 - one failing cell must not stop the grid
                if self.debug:
                    traceback.print_exc()
                events.error(key, _error_text(exc))
                deps.failed(key, events)
                continue
            deps.succeeded(key)
            events.done(key, result)
        deps.stuck(events)


# -- local processes ----------------------------------------------------------------------

_WORKER_QUEUE: Any = None


def _init_worker(q: Any) -> None:
    global _WORKER_QUEUE
    _WORKER_QUEUE = q


def _pool_call(fn: JobFn, key: str, payload: Any) -> Any:
    """Runs in a worker process: announce the start, relay progress through the queue."""
    q = _WORKER_QUEUE
    if q is not None:
        q.put(("start", key, 0, 0, {}))

    def on_progress(done: int, total: int, stats: Mapping[str, float]) -> None:
        if q is not None:
            q.put(("progress", key, int(done), int(total),
                   {k: float(v) for k, v in stats.items()}))

    try:
        return fn(payload, on_progress)
    except LilmapsError as exc:
        # re-raise as a plain error with the one-line message (always picklable)
        raise RuntimeError(_error_text(exc)) from None
    finally:
        # the queue's feeder thread may deliver after the result: this marks the job's last
        # message, so the parent reports done only after all of its progress
        if q is not None:
            q.put(("end", key, 0, 0, {}))


class ProcessExecutor:
    """``jobs`` local worker processes (spawn start method)."""

    name = "processes"

    def __init__(self, jobs: int = 2) -> None:
        if jobs < 1:
            raise LilmapsError(f"--jobs must be at least 1 (got {jobs})", field="jobs")
        self.jobs = int(jobs)

    def run(self, fn: JobFn, jobs: Sequence[tuple[str, Any]], events: JobEvents,
            after: Mapping[str, Sequence[str]] | None = None) -> None:
        if not jobs:
            return
        deps = Dependencies(jobs, after)
        workers = min(self.jobs, len(jobs))
        ctx = multiprocessing.get_context("spawn")
        q = ctx.Queue()
        pending: dict[Future[Any], str] = {}
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx,
                                 initializer=_init_worker, initargs=(q,)) as pool:

            def hand_out() -> None:
                # one job per free worker, so the next one is picked when a worker frees
                # up: a job that became ready meanwhile goes before later ones in the order
                while len(pending) < workers and (job := deps.take()) is not None:
                    try:
                        pending[pool.submit(_pool_call, fn, job[0], job[1])] = job[0]
                    except BrokenProcessPool as exc:  # a worker died: no job runs any more
                        events.error(job[0], _error_text(exc))
                        deps.failed(job[0], events)

            ended: set[str] = set()
            try:
                hand_out()
                while pending:
                    self._drain(q, events, ended)
                    finished, _ = wait(list(pending), timeout=0.2, return_when=FIRST_COMPLETED)
                    self._drain(q, events, ended)
                    for fut in finished:
                        key = pending.pop(fut)
                        exc = fut.exception()
                        if not isinstance(exc, BrokenProcessPool):  # else no worker is left
                            self._drain_until_end(q, events, ended, key)  # to send its end
                        if exc is not None:
                            events.error(key, exc.args[0] if isinstance(exc, RuntimeError)
                                         and exc.args else _error_text(exc))
                            deps.failed(key, events)
                        else:
                            deps.succeeded(key)
                            events.done(key, fut.result())
                    hand_out()
                deps.stuck(events)
            except BaseException:
                for fut in pending:
                    fut.cancel()
                # Ctrl-C reaches the workers too (same process group), SIGTERM only this
                # process: stop them, so leaving the pool does not wait for running cells
                for proc in list((getattr(pool, "_processes", None) or {}).values()):
                    with contextlib.suppress(Exception):
                        proc.terminate()
                raise
        q.close()

    @staticmethod
    def _dispatch(msg: tuple[Any, ...], events: JobEvents, ended: set[str]) -> None:
        kind, key, done, total, stats = msg
        if kind == "start":
            events.start(key)
        elif kind == "end":
            ended.add(key)
        else:
            events.progress(key, done, total, stats)

    @classmethod
    def _drain(cls, q: Any, events: JobEvents, ended: set[str]) -> None:
        while True:
            try:
                cls._dispatch(q.get_nowait(), events, ended)
            except queue_mod.Empty:
                return

    @classmethod
    def _drain_until_end(cls, q: Any, events: JobEvents, ended: set[str], key: str,
                         timeout: float = 30.0) -> None:
        """Relay messages until job ``key``'s end marker (a worker killed hard never sends
        one: give up after ``timeout`` seconds)."""
        deadline = time.monotonic() + timeout
        while key not in ended:
            left = deadline - time.monotonic()
            if left <= 0:
                return
            try:
                cls._dispatch(q.get(timeout=left), events, ended)
            except queue_mod.Empty:
                return


# -- Ray -----------------------------------------------------------------------------------

def _import_ray() -> Any:
    try:
        import ray
    except ImportError as e:
        raise DependencyError(
            "the Ray executor needs ray: pip install 'lilmaps-cli[ray]'") from e
    return ray


def _ray_call(fn: JobFn, payload: Any) -> Any:
    try:
        return fn(payload, None)
    except LilmapsError as exc:
        raise RuntimeError(_error_text(exc)) from None


class RayExecutor:
    """Ray tasks with ``num_cpus``/``num_gpus`` each, on ``address`` (``None``: a running
    instance if this process already joined one, else a new local one; ``"auto"``: the
    cluster this machine belongs to)."""

    name = "ray"

    def __init__(self, address: str | None = None, num_cpus: float = 1.0,
                 num_gpus: float = 0.0) -> None:
        self.address = address
        self.num_cpus = float(num_cpus)
        self.num_gpus = float(num_gpus)
        self._ray = _import_ray()

    def run(self, fn: JobFn, jobs: Sequence[tuple[str, Any]], events: JobEvents,
            after: Mapping[str, Sequence[str]] | None = None) -> None:
        if not jobs:
            return
        deps = Dependencies(jobs, after)
        ray = self._ray
        started_here = False
        if not ray.is_initialized():
            try:
                ray.init(address=self.address, include_dashboard=False,
                         log_to_driver=False, ignore_reinit_error=True)
            except (ConnectionError, RuntimeError, ValueError) as e:
                raise DependencyError(f"cannot connect to Ray at {self.address!r}: {e}") from e
            started_here = True
        try:
            task = ray.remote(num_cpus=self.num_cpus, num_gpus=self.num_gpus)(_ray_call)
            refs: dict[Any, str] = {}

            def hand_out() -> None:  # every ready job: Ray's scheduler places them
                while (job := deps.take()) is not None:
                    refs[task.remote(fn, job[1])] = job[0]
                    events.start(job[0])

            hand_out()
            while refs:
                ready, _ = ray.wait(list(refs), num_returns=1, timeout=1.0)
                for ref in ready:
                    key = refs.pop(ref)
                    try:
                        result = ray.get(ref)
                    except Exception as exc:  # noqa: BLE001 - report and go on
                        cause = getattr(exc, "cause", None) or exc
                        msg = (cause.args[0] if isinstance(cause, RuntimeError) and cause.args
                               else _error_text(cause))
                        events.error(key, str(msg).strip().splitlines()[0])
                        deps.failed(key, events)
                        continue
                    deps.succeeded(key)
                    events.done(key, result)
                hand_out()
            deps.stuck(events)
        finally:
            if started_here:
                ray.shutdown()


def make_executor(kind: str = "local", *, jobs: int = 1, ray_address: str | None = None,
                  ray_num_cpus: float = 1.0, ray_num_gpus: float = 0.0,
                  debug: bool = False) -> Executor:
    """``local`` with ``jobs == 1``: sequential in this process; ``local`` with more: a spawn
    process pool; ``ray``: Ray tasks."""
    if kind == "local":
        if jobs < 1:
            raise LilmapsError(f"--jobs must be at least 1 (got {jobs})", field="jobs")
        return SequentialExecutor(debug=debug) if jobs == 1 else ProcessExecutor(jobs)
    if kind == "ray":
        return RayExecutor(ray_address, num_cpus=ray_num_cpus, num_gpus=ray_num_gpus)
    raise LilmapsError(f"unknown executor {kind!r} (local, ray)", field="executor")


def threads_per_job(executor: Executor, cpu_count: int | None = None) -> int:
    """Torch threads for each job so that parallel jobs do not oversubscribe the cores."""
    import os

    cpus = cpu_count or os.cpu_count() or 1
    if isinstance(executor, ProcessExecutor):
        return max(1, cpus // executor.jobs)
    if isinstance(executor, RayExecutor):
        return max(1, int(executor.num_cpus))
    return cpus


__all__ = ["Dependencies", "Executor", "JobEvents", "ProcessExecutor", "RayExecutor", "SequentialExecutor",
           "make_executor", "threads_per_job"]
