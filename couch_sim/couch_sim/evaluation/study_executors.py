"""Where a study's tasks run: local worker processes, or a Dask distributed cluster.

Both run :func:`couch_sim.evaluation.study.run_task` on the tasks of
:func:`~couch_sim.evaluation.study.plan_tasks` and yield each with its rows as it finishes
(the :class:`~couch_sim.evaluation.study.Executor` protocol; ``SerialExecutor`` there runs
them in this process). The rows do not depend on the executor. Apart from the study module
because distributed's API carries no types (this module is not under ``mypy --strict``).

The default, :class:`LocalExecutor`, is concurrent.futures' process pool rather than
Dask's local scheduler: the same processes, without Dask's scheduler in between, and its
start costs nothing beyond the processes themselves.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any

from couch_sim.errors import StudyError
from couch_sim.evaluation.study import Task, run_task


def local_cores() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


class LocalExecutor:
    """Local worker processes (concurrent.futures), ``jobs`` of them.

    Processes, because the loop is Python and numpy under the interpreter lock. Spawned,
    not forked: a fork copies a process with threads (a test runner's, a Dask client's,
    the progress bar's) in whatever state their locks are, and a fork server would outlive
    the run. Each worker imports the study module (and loads the compiled plant) once,
    about a second, and ends with the run.
    """

    def __init__(self, jobs: int | None = None) -> None:
        self.jobs = jobs or local_cores()
        self.description = f'local processes ({self.jobs})'

    @property
    def workers(self) -> int:
        return self.jobs

    def run(self, tasks: Sequence[Task]) -> Iterator[tuple[Task, list[dict[str, Any]]]]:
        context = multiprocessing.get_context('spawn')
        pool = ProcessPoolExecutor(max_workers=min(self.jobs, max(len(tasks), 1)),
                                   mp_context=context)
        try:
            futures = {pool.submit(run_task, task): task for task in tasks}
            for future in as_completed(futures):
                yield futures[future], future.result()
        finally:
            # After a failure or a stop, the tasks not yet started are dropped.
            pool.shutdown(wait=True, cancel_futures=True)


class DaskExecutor:
    """A Dask distributed cluster at ``address`` (``tcp://host:8786``, or a LocalCluster's).

    Each worker needs this package installed (the tasks carry their traces, not paths).
    Longer tasks get a higher priority, so that they start first.
    """

    def __init__(self, address: str) -> None:
        from distributed import Client

        try:
            self.client = Client(address, set_as_default=False, timeout='10s')
        except (OSError, TimeoutError) as err:
            raise StudyError(f'cannot connect to the Dask scheduler at {address}: {err}') from err
        self.description = f'dask {address}'

    @property
    def workers(self) -> int:
        return max(1, sum(self.client.nthreads().values()))

    def run(self, tasks: Sequence[Task]) -> Iterator[tuple[Task, list[dict[str, Any]]]]:
        from distributed import as_completed as dask_completed

        futures = {}
        for task in tasks:
            future = self.client.submit(run_task, task, pure=False,
                                        priority=len(tasks) - task.index)
            futures[future.key] = (future, task)
        try:
            for future in dask_completed([f for f, _ in futures.values()], loop=self.client.loop):
                yield futures[future.key][1], future.result()
        finally:
            self.client.cancel([f for f, _ in futures.values()])

    def close(self) -> None:
        self.client.close()
