"""Running the ablation grid (:mod:`.grid`): every cell not yet in the results store
(:mod:`.result_store`), in one executor run (:mod:`.executors`: a cell starts once the
cells it requires are done, the longest first, :meth:`.grid.Grid.schedule`); each result
is stored as it arrives, so an interrupted run resumes; a cell whose worker process dies
runs once more on a fresh one (:class:`~.executors.ProcessExecutor`). The caller follows
the run through :class:`~.executors.JobEvents` (``on_done`` receives the cell's
:class:`~.runs.CellResult`, ``on_retry`` says why a cell runs again).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .executors import Executor, JobEvents, threads_per_job
from .grid import Grid
from .result_store import ResultStore
from .runs import CellResult, run_cell_job


@dataclass
class RunOutcome:
    results: dict[str, CellResult]  # every finished cell (this run and earlier runs)
    computed: list[str]  # cells computed in this run
    skipped: list[str]  # cells already done before this run
    failed: dict[str, str]  # cell id -> one-line error
    retried: dict[str, str] = field(default_factory=dict)  # cell id -> why its worker died


JobFunction = Callable[[Any, Any], Any]


def run_grid(grid: Grid, outdir: str | Path, executor: Executor, *,
             events: JobEvents | None = None, job: JobFunction = run_cell_job,
             threads: int | None = None) -> RunOutcome:
    """Run every cell of ``grid`` not yet in ``OUTDIR/cells``; store each result as it
    arrives. ``job`` is the executors' job function (tests swap in a stand-in)."""
    events = events or JobEvents()
    store = ResultStore(outdir)
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    results = store.load_grid(grid)
    outcome = RunOutcome(results=results, computed=[], skipped=list(results), failed={})
    nthreads = threads if threads is not None else threads_per_job(executor)

    def done(key: str, data: Any) -> None:
        result = CellResult.from_dict(data)
        store.save(result)
        outcome.results[key] = result
        outcome.computed.append(key)
        events.done(key, result)

    def error(key: str, message: str) -> None:
        outcome.failed[key] = message
        events.error(key, message)

    def retry(key: str, why: str) -> None:
        outcome.retried[key] = why
        events.retry(key, why)

    job_events = JobEvents(on_start=events.on_start, on_progress=events.on_progress,
                           on_done=done, on_error=error, on_retry=retry)
    todo = [(cid, {"cell": grid.cells[cid].to_dict(), "workdir": str(outdir),
                   "threads": nthreads})
            for cid in grid.schedule() if cid not in outcome.results]
    after = {cid: [d for d in grid.cells[cid].requires.values() if d not in outcome.results]
             for cid, _ in todo}
    executor.run(job, todo, job_events, after=after)
    return outcome
