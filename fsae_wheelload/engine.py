"""The one engine for offline work that outgrows one process: dask.distributed.

A `LocalCluster` on this machine by default; ``--scheduler tcp://host:8786`` (or the
``DASK_SCHEDULER_ADDRESS`` environment variable) sends the same tasks to a team's cluster.
``workers=0`` runs the tasks in this process, one after another, without dask: the reference
the distributed results are tested against, and the path for a machine without the extra.

The live logger never imports this module: dask is in the ``season`` extra, imported lazily.
Tasks are plain functions of picklable arguments; each outcome carries its value or the error
text, so one failing task (a corrupt log) is reported and the others go on.
"""

from __future__ import annotations

import os
import sys
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, TextIO

__all__ = ["EngineConfig", "Outcome", "add_engine_args", "add_jobs_alias", "engine_config_from_args", "map_tasks"]

SCHEDULER_ENV = "DASK_SCHEDULER_ADDRESS"


@dataclass(frozen=True)
class EngineConfig:
    """Where offline tasks run. ``scheduler`` wins over ``workers``; ``workers=0``: in this process."""

    scheduler: str | None = None  # tcp://host:8786; None: $DASK_SCHEDULER_ADDRESS, else a LocalCluster
    workers: int | None = None  # LocalCluster worker processes (None: one per core)
    threads_per_worker: int = 1  # numpy / onnxruntime already use the core; 1 keeps tasks independent
    memory_limit: str = "auto"  # per worker, dask's syntax ("4GiB")

    def resolved_scheduler(self) -> str | None:
        return self.scheduler or os.environ.get(SCHEDULER_ENV) or None

    def n_workers(self) -> int:
        """Tasks that run at once: the LocalCluster's workers, 1 in process; for a remote scheduler
        (whose size is not known here) one per core of this machine. Plans and estimates use it."""
        if self.resolved_scheduler() or self.workers is None:
            return os.cpu_count() or 1
        return max(1, self.workers)

    def describe(self) -> str:
        s = self.resolved_scheduler()
        if s:
            return f"dask scheduler {s}"
        if self.workers == 0:
            return "in process (no dask)"
        return f"dask LocalCluster, {self.n_workers()} worker(s) x {self.threads_per_worker} thread(s)"


@dataclass
class Outcome:
    """One task's result: ``value`` or ``error`` (the exception's type, text and traceback)."""

    key: str
    value: Any = None
    error: str | None = None
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return self.error is None


def _run_one(fn: Callable[..., Any], key: str, args: tuple, kwargs: dict) -> Outcome:
    """Runs on the worker: never raises, so the scheduler never retries or loses a sibling."""
    t0 = time.perf_counter()
    try:
        return Outcome(key, fn(*args, **kwargs), None, time.perf_counter() - t0)
    except Exception as e:  # noqa: BLE001 - isolated per task by design, reported by the caller
        tb = traceback.format_exc(limit=6)
        return Outcome(key, None, f"{type(e).__name__}: {e}\n{tb}", time.perf_counter() - t0)


class _Progress:
    """A one-line progress bar on stderr (a terminal) or one line per finished task (a pipe)."""

    def __init__(self, total: int, label: str, stream: TextIO | None) -> None:
        self.total, self.label, self.stream = total, label, stream
        self.done = self.failed = 0
        self.t0 = time.perf_counter()
        self.tty = bool(stream is not None and getattr(stream, "isatty", lambda: False)())

    def update(self, o: Outcome) -> None:
        self.done += 1
        self.failed += 0 if o.ok else 1
        if self.stream is None:
            return
        el = time.perf_counter() - self.t0
        eta = el / self.done * (self.total - self.done)
        frac = self.done / max(self.total, 1)
        bar = "#" * int(30 * frac) + "." * (30 - int(30 * frac))
        fail = f", {self.failed} failed" if self.failed else ""
        msg = f"{self.label} [{bar}] {self.done}/{self.total}{fail}  {el:.0f} s, ~{eta:.0f} s left"
        if self.tty:
            self.stream.write("\r" + msg + ("\n" if self.done == self.total else ""))
        else:
            self.stream.write(f"{msg}  ({o.key}{' FAILED' if not o.ok else ''})\n")
        self.stream.flush()


@contextmanager
def client(config: EngineConfig, n_tasks: int | None = None) -> Iterator[Any]:
    """A dask ``Client`` on the configured scheduler, or on a LocalCluster (no more workers than
    ``n_tasks``) closed afterwards."""
    try:
        from distributed import Client, LocalCluster
    except ImportError as e:  # the extra is missing: say how to get it
        from .errors import ConfigError

        raise ConfigError("dask.distributed is not installed: pip install -e '.[season]' "
                          "(or run with --workers 0, in this process)") from e
    addr = config.resolved_scheduler()
    if addr:
        with Client(addr) as c:
            yield c
        return
    n = config.n_workers() if n_tasks is None else max(1, min(config.n_workers(), n_tasks))
    with LocalCluster(n_workers=n, threads_per_worker=config.threads_per_worker, processes=True,
                      memory_limit=config.memory_limit, host="127.0.0.1", dashboard_address=":0") as cluster, \
            Client(cluster) as c:
        yield c


def map_tasks(fn: Callable[..., Any], tasks: Sequence[tuple[str, tuple, dict]], config: EngineConfig, *,
              label: str = "tasks", progress: TextIO | None = sys.stderr,
              on_done: Callable[[int, Outcome], None] | None = None) -> list[Outcome]:
    """Run ``fn(*args, **kwargs)`` for each ``(key, args, kwargs)``; outcomes in the order given.

    The order of results never depends on the number of workers or on which finished first, so
    anything written from them is the same bytes whatever the cluster. ``on_done(i, outcome)`` is
    called as each task finishes (in finishing order: a log line, not a result to build on)."""
    bar = _Progress(len(tasks), label, progress)

    def done(i: int, o: Outcome) -> None:
        bar.update(o)
        if on_done is not None:
            on_done(i, o)

    if not config.resolved_scheduler() and config.workers == 0:
        out = []
        for i, (key, args, kwargs) in enumerate(tasks):
            o = _run_one(fn, key, args, kwargs)
            done(i, o)
            out.append(o)
        return out
    from distributed import as_completed

    with client(config, len(tasks)) as c:
        # dask's own unique keys (pure=False): a fixed key would be shared with another client of a
        # team's scheduler submitting the same names, which would then get this run's results
        futs = [c.submit(_run_one, fn, key, args, kwargs, pure=False) for key, args, kwargs in tasks]
        index = {f.key: i for i, f in enumerate(futs)}
        results: list[Outcome | None] = [None] * len(futs)
        for f in as_completed(futs):
            i = index[f.key]
            try:
                o = f.result()
            except Exception as e:  # noqa: BLE001 - a worker died (out of memory, killed)
                o = Outcome(tasks[i][0], None, f"{type(e).__name__}: {e} (worker lost)")
            f.release()  # the worker may drop the result now: memory stays one task's, not the season's
            futs[i] = None
            results[i] = o
            done(i, o)
    missing = [tasks[i][0] for i, o in enumerate(results) if o is None]
    if missing:  # never shift results onto the wrong task
        raise RuntimeError(f"engine: no outcome for {len(missing)} task(s): {', '.join(missing[:5])}")
    return results  # type: ignore[return-value]


def add_engine_args(p: Any) -> None:
    """``--scheduler`` and ``--workers`` on an argparse parser (replay, dataset, accuracy)."""
    g = p.add_argument_group("engine (dask.distributed)")
    g.add_argument("--scheduler", default=None,
                   help=f"dask scheduler address, e.g. tcp://host:8786 (default: ${SCHEDULER_ENV}, "
                        "else a LocalCluster on this machine)")
    g.add_argument("--workers", type=int, default=None,
                   help="LocalCluster worker processes (default: one per core; 0: in this process, no dask)")
    g.add_argument("--worker-memory", default="auto", help="memory limit per LocalCluster worker, e.g. 4GiB")


def add_jobs_alias(p: Any) -> None:
    """The deprecated ``--jobs N`` of the process pools the engine replaced (tools.sim dataset,
    tools.bench.accuracy): ``--jobs 1`` ran in this process (``--workers 0``), N > 1 is ``--workers N``."""
    p.add_argument("--jobs", type=int, default=None, help="deprecated alias: --jobs 1 is --workers 0, "
                   "--jobs N is --workers N")


def engine_config_from_args(a: Any) -> EngineConfig:
    workers = a.workers
    jobs = getattr(a, "jobs", None)  # the deprecated alias, where the parser has it (add_jobs_alias)
    if jobs is not None:
        if jobs < 1:
            raise ValueError(f"--jobs: expected 1 or more, got {jobs}")
        if workers is not None:
            raise ValueError("--jobs is the deprecated alias of --workers: give one of them")
        workers = 0 if jobs == 1 else jobs
        print(f"--jobs is deprecated: use --workers {workers}", file=sys.stderr)
    if workers is not None and workers < 0:
        raise ValueError(f"--workers: expected 0 or more, got {workers}")
    return EngineConfig(scheduler=a.scheduler, workers=workers, memory_limit=a.worker_memory)
