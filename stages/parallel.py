"""Independent stages side by side in worker processes, each with its own torch thread
budget, so that a 2-core machine trains two models at once instead of idling one core.

    results = run_jobs([Job("train a", fn, (cfg_a,)), Job("train b", fn, (cfg_b,))], workers=2,
                       progress=lambda label, done, total: ...)

`fn(*args, progress=report)` runs in a worker (spawned, so it shares no torch or MuJoCo
state with the parent) and may call `report(done, total)`; those reports reach `progress`
in the parent. Results come back keyed by label, whatever order the jobs finish in; an
exception in a job (a StageError, say) is raised in the parent once the running jobs are
done. Every job is a function of its arguments (seeded, one thread), so its result does not
depend on how many workers ran or in which order.
"""
from __future__ import annotations

import multiprocessing
import os
import queue as queue_mod
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from typing import Callable

Progress = Callable[[str, int, int], None]   # (label, done, total)


@dataclass
class Job:
    label: str
    fn: Callable
    args: tuple


def default_workers(threads_per_job: int = 1) -> int:
    """One worker per core (per `threads_per_job` cores)."""
    return max(1, (os.cpu_count() or 1) // max(1, threads_per_job))


def _init(threads: int) -> None:
    import torch  # noqa: PLC0415

    torch.set_num_threads(threads)


def _call(fn: Callable, args: tuple, label: str, reports) -> object:
    last = [0.0]

    def report(done: int, total: int | None) -> None:   # a few reports a second cross the queue, not one a step
        now = time.monotonic()
        if now - last[0] >= 0.25 or (total is not None and done >= total):
            last[0] = now
            reports.put((label, done, total))
    return fn(*args, progress=report)


def run_jobs(jobs: list[Job], workers: int, progress: Progress | None = None, threads: int = 1) -> dict:
    """Run `jobs`, `workers` at a time (inline when workers <= 1 or there is one job)."""
    report = progress or (lambda _label, _done, _total: None)
    if workers <= 1 or len(jobs) <= 1:
        return {job.label: job.fn(*job.args, progress=lambda d, t, _l=job.label: report(_l, d, t)) for job in jobs}
    ctx = multiprocessing.get_context("spawn")
    results: dict = {}
    with ctx.Manager() as manager:
        reports = manager.Queue()
        with ProcessPoolExecutor(min(workers, len(jobs)), mp_context=ctx, initializer=_init,
                                 initargs=(threads,)) as pool:
            futures = {pool.submit(_call, job.fn, job.args, job.label, reports): job.label for job in jobs}
            pending, error = set(futures), None
            while pending:
                done, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
                _drain(reports, report)
                for future in done:
                    exc = future.exception()
                    if exc is not None:
                        error = error or exc
                        for other in pending:          # nothing new starts after a failure
                            other.cancel()
                    else:
                        results[futures[future]] = future.result()
            _drain(reports, report)
            if error is not None:
                raise error
    return results


def _drain(reports, report: Progress) -> None:
    while True:
        try:
            label, done, total = reports.get_nowait()
        except queue_mod.Empty:
            return
        report(label, done, total)
