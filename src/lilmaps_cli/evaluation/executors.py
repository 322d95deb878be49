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
- ``ProcessExecutor``: worker processes started with the *spawn* method (safe with torch and
  threads), each with its own pipe for the job, its progress and its result. A worker that
  dies mid-job (SIGKILL from the OOM killer) costs that job one retry on a fresh worker
  (``on_retry``); a second death fails it with the signal named. Nothing else is touched.
- ``RayExecutor``: Ray tasks on an existing cluster (``address``) or a local instance, with
  ``num_cpus``/``num_gpus`` per task; a task whose worker or node is lost is retried once
  by Ray itself (``max_retries``), a Python exception in a task fails it at once. Ray is
  the optional extra ``lilmaps-cli[ray]`` and is imported only here, only when used. On a
  multi-node cluster the datasets and the output directory must be on a file system every
  node sees under the same paths.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import pickle
import signal
import traceback
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from multiprocessing.connection import Connection
from multiprocessing.connection import wait as mp_wait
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
    on_retry: Callable[[str, str], None] | None = None  # (key, why): it runs once more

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

    def retry(self, key: str, why: str) -> None:
        if self.on_retry:
            self.on_retry(key, why)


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

    def retry(self, key: str) -> None:
        """``key`` was handed out but is to run once more: it goes first."""
        self._queue.insert(0, key)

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

def _death_text(exitcode: int | None) -> str:
    """Why a worker process ended without finishing its job, e.g. 'worker killed by
    SIGKILL' (the OOM killer's signal) or 'worker exited with code 3'."""
    if exitcode is not None and exitcode < 0:
        try:
            return f"worker killed by {signal.Signals(-exitcode).name}"
        except ValueError:
            return f"worker killed by signal {-exitcode}"
    return f"worker exited with code {exitcode}" if exitcode is not None else "worker lost"


def _worker_main(conn: Connection, debug: bool) -> None:
    """A worker process: run the jobs the parent sends, one at a time, sending back
    ``("progress", key, done, total, stats)`` and then ``("done", key, result)`` or
    ``("error", key, message)``; ``None`` (or a closed pipe) ends it."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # on Ctrl-C the parent stops its workers
    with contextlib.suppress(EOFError, OSError):
        while (task := conn.recv()) is not None:
            fn, key, payload = task

            def on_progress(done: int, total: int, stats: Mapping[str, float],
                            _key: str = key) -> None:
                conn.send(("progress", _key, int(done), int(total),
                           {k: float(v) for k, v in stats.items()}))

            try:
                result = fn(payload, on_progress)
            except Exception as exc:  # noqa: BLE001 - the parent reports it, the worker goes on
                if debug:
                    traceback.print_exc()
                conn.send(("error", key, _error_text(exc)))
                continue
            try:
                conn.send(("done", key, result))
            except (TypeError, AttributeError, pickle.PicklingError) as exc:
                conn.send(("error", key, f"its result cannot be sent back ({exc})"))


@dataclass
class _Worker:
    process: Any  # multiprocessing's SpawnProcess
    conn: Connection  # the parent's end of the worker's pipe
    key: str | None = None  # the job it runs now


class ProcessExecutor:
    """``jobs`` local worker processes (spawn start method), each with a pipe of its own.

    A worker that dies (a signal such as the OOM killer's SIGKILL, a crash in native code)
    costs only its own job: that job is run once more on a fresh worker (``retries``), and
    fails with the cause named (``worker killed by SIGKILL``) if that worker dies too. The
    other workers and the jobs queued go on untouched."""

    name = "processes"

    def __init__(self, jobs: int = 2, *, retries: int = 1, debug: bool = False) -> None:
        if jobs < 1:
            raise LilmapsError(f"--jobs must be at least 1 (got {jobs})", field="jobs")
        self.jobs = int(jobs)
        self.retries = int(retries)
        self.debug = debug

    def run(self, fn: JobFn, jobs: Sequence[tuple[str, Any]], events: JobEvents,
            after: Mapping[str, Sequence[str]] | None = None) -> None:
        if not jobs:
            return
        deps = Dependencies(jobs, after)
        ctx = multiprocessing.get_context("spawn")
        size = min(self.jobs, len(jobs))
        workers: list[_Worker] = []
        deaths: dict[str, int] = {}

        def start_worker() -> _Worker:
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_worker_main, args=(child, self.debug), daemon=True)
            proc.start()
            child.close()
            worker = _Worker(proc, parent)
            workers.append(worker)
            return worker

        def hand_out() -> None:
            # one job per free worker, so the next one is picked when a worker frees up: a
            # job that became ready meanwhile goes before later ones in the order
            while True:
                idle = next((w for w in workers if w.key is None), None)
                room = len(workers) < size  # (a dead worker leaves room for a fresh one)
                if idle is None and not room:
                    return
                job = deps.take()
                if job is None:
                    return
                if idle is None or (room and job[0] in deaths):  # a retry: a fresh worker
                    idle = start_worker()
                idle.key = job[0]
                events.start(job[0])
                with contextlib.suppress(OSError):  # a worker dead already: its sentinel says
                    idle.conn.send((fn, job[0], job[1]))

        def finished(worker: _Worker, kind: str, key: str, value: Any) -> None:
            worker.key = None
            if kind == "done":
                deps.succeeded(key)
                events.done(key, value)
            else:
                events.error(key, value)
                deps.failed(key, events)

        def receive(worker: _Worker) -> bool:
            """Relay what the worker sent; False once its pipe is closed."""
            try:
                while worker.conn.poll():
                    kind, key, *rest = worker.conn.recv()
                    if kind == "progress":
                        events.progress(key, *rest)
                    else:
                        finished(worker, kind, key, rest[0])
            except (EOFError, OSError):
                return False
            return True

        def buried(worker: _Worker) -> None:
            """The worker is gone: its job, if any, runs again on a fresh worker or fails."""
            worker.process.join(timeout=5)
            workers.remove(worker)
            worker.conn.close()
            key, worker.key = worker.key, None
            if key is None:
                return
            cause = _death_text(worker.process.exitcode)
            if deaths.get(key, 0) < self.retries:
                deaths[key] = deaths.get(key, 0) + 1
                events.retry(key, cause)
                deps.retry(key)
            else:
                events.error(key, f"{cause}" + (", also on its retry" if self.retries else ""))
                deps.failed(key, events)

        try:
            hand_out()
            while busy := [w for w in workers if w.key is not None]:
                ready = set(mp_wait([w.conn for w in busy] + [w.process.sentinel for w in busy],
                                    timeout=1.0))
                for w in busy:
                    if w.conn in ready and receive(w) and w.process.sentinel not in ready:
                        continue
                    if w.process.sentinel in ready or not w.process.is_alive():
                        receive(w)  # its last messages, if it finished before it ended
                        buried(w)
                hand_out()
            deps.stuck(events)
        except BaseException:
            # Ctrl-C or SIGTERM: stop the workers now (they ignore SIGINT), then leave
            for w in workers:
                with contextlib.suppress(Exception):
                    w.process.terminate()
            raise
        finally:
            for w in workers:
                with contextlib.suppress(OSError):
                    w.conn.send(None)
            for w in workers:
                w.process.join(timeout=10)
                if w.process.is_alive():
                    w.process.kill()
                    w.process.join()
                w.conn.close()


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
                 num_gpus: float = 0.0, *, retries: int = 1) -> None:
        self.address = address
        self.num_cpus = float(num_cpus)
        self.num_gpus = float(num_gpus)
        self.retries = int(retries)
        self._ray = _import_ray()

    def _failure_text(self, exc: BaseException) -> str:
        """One line for a failed task: the job's own error, or the lost worker or node."""
        lost = tuple(getattr(self._ray.exceptions, name) for name in (
            "WorkerCrashedError", "NodeDiedError", "LocalRayletDiedError", "OwnerDiedError")
            if hasattr(self._ray.exceptions, name))
        if isinstance(exc, lost):
            again = f", also on its {self.retries} retr{'y' if self.retries == 1 else 'ies'}" \
                if self.retries else ""
            return f"Ray worker lost ({type(exc).__name__}){again}"
        cause = getattr(exc, "cause", None) or exc
        msg = (cause.args[0] if isinstance(cause, RuntimeError) and cause.args
               else _error_text(cause))
        return str(msg).strip().splitlines()[0]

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
            # a task whose worker process or node is lost runs once more (Ray's own retry);
            # an exception raised by the job is its answer and fails it at once
            task = ray.remote(num_cpus=self.num_cpus, num_gpus=self.num_gpus,
                              max_retries=self.retries, retry_exceptions=False)(_ray_call)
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
                        events.error(key, self._failure_text(exc))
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
        return SequentialExecutor(debug=debug) if jobs == 1 else ProcessExecutor(jobs,
                                                                                  debug=debug)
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
