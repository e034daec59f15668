"""``cosim sweep``: a grid of budgets x loss rates (x pose errors x message ages), each
point its own ``cosim run``.

Every point runs as a subprocess (libsumo allows one simulation per process and
Zenoh does not survive fork), on a local process pool or a Dask cluster. A point's
summary rows are appended to ``results.csv`` atomically (rewrite + rename under a
lock) as soon as it finishes, so a killed sweep loses no finished point and a rerun
skips them. Points after the first reuse the perception cache: only codec, channel,
transport and fusion run again. Points that run at once on this machine split its
cores between them (``OMP_NUM_THREADS``: the cores over ``--workers``), so they do not
oversubscribe it; a remote cluster's workers keep their machines' own setting.

A sweep's processes end with it, however it ends: each pool worker and each point's
``cosim run`` asks Linux for a signal when its parent dies (``PR_SET_PDEATHSIG``), the
workers SIGKILL (they hold nothing), the runs SIGTERM, which ``cosim`` turns into a
clean exit that removes the run's socket.
"""

from __future__ import annotations

import fcntl
import itertools
import json
import logging
import os
import subprocess
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import Executor, ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

import pandas as pd

from cosim.core.errors import CosimError
from cosim.core.files import writable_directory, write_text
from cosim.core.runtime import END_WITH_PARENT_ENV, end_with_parent

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Point:
    budget: str        # as the user wrote it, e.g. "0.5Mb"
    loss: float
    pose_noise: tuple[float, float] = (0.0, 0.0)     # sigma x, y (m) and yaw (deg)
    age_ms: float = 0.0                              # each CAV's capture before the ego's

    @property
    def name(self) -> str:
        name = f"bw{self.budget}-loss{self.loss:g}"
        if self.pose_noise != (0.0, 0.0):
            name += f"-pose{self.pose_noise[0]:g}m{self.pose_noise[1]:g}deg"
        if self.age_ms:
            name += f"-age{self.age_ms:g}ms"
        return name

    def arguments(self) -> list[str]:
        """What ``cosim run`` is told of this point beyond the budget and loss."""
        out = []
        if self.pose_noise != (0.0, 0.0):
            out += ["--pose-noise", f"{self.pose_noise[0]:g}/{self.pose_noise[1]:g}"]
        if self.age_ms:
            out += ["--age", f"{self.age_ms:g}ms"]
        return out


def grid(budgets: Sequence[str], losses: Sequence[float],
         poses: Sequence[tuple[float, float]] = ((0.0, 0.0),),
         ages_ms: Sequence[float] = (0.0,)) -> list[Point]:
    return [Point(b, l, p, a) for b, l, p, a in itertools.product(budgets, losses, poses, ages_ms)]


def run_point(scenario: str, point: Point, out: str, extra: Sequence[str],
              threads: int | None = None, figures: bool = False) -> dict:
    """One sweep point in a fresh interpreter; returns its summary (raises on failure).
    ``threads``: the point's torch threads (``OMP_NUM_THREADS``); None leaves the
    machine's setting. ``figures``: the point's run figures too (a few seconds a point,
    ``benchmarks/bench_run.py``)."""
    directory = Path(out) / "points" / point.name
    argv = [sys.executable, "-m", "cosim.cli", "run", scenario, "--bw", point.budget,
            "--loss", str(point.loss), *point.arguments(), "--out", str(directory), "--quiet",
            "--no-ladder", *([] if figures else ["--no-figures"]), *extra]
    # The child arms its own parent-death signal (``cosim`` reads the variable at start):
    # after exec, not in a preexec_fn, which is unsafe in a process with threads.
    env = {**os.environ, END_WITH_PARENT_ENV: str(os.getpid())}
    if threads is not None:
        env["OMP_NUM_THREADS"] = str(threads)
    done = subprocess.run(argv, capture_output=True, text=True, env=env)
    if done.returncode != 0:
        lines = (done.stderr or done.stdout).strip().splitlines()
        raise CosimError(f"sweep point {point.name} failed: {lines[-1] if lines else done.returncode}")
    return json.loads((directory / "summary.json").read_text())


def sweep(scenario: str, budgets: Sequence[str], losses: Sequence[float], out: Path, *,
          poses: Sequence[tuple[float, float]] = ((0.0, 0.0),),
          ages_ms: Sequence[float] = (0.0,),
          workers: int = 1, executor: str = "local", scheduler: str | None = None,
          extra: Sequence[str] = (), point_figures: bool = False,
          on_point: Callable[[Point], None] | None = None) -> pd.DataFrame:
    """Run every point of budgets x losses x pose errors x ages not yet in
    ``out/results.csv``; returns all rows. Each point writes its tables; its figures only
    with ``point_figures`` (the sweep draws its own)."""
    out = writable_directory(Path(out))
    points = grid(budgets, losses, poses, ages_ms)
    todo = [p for p in points if p.name not in done_points(out)]
    log.info("%d of %d points to run", len(todo), len(points))
    if todo:
        # The first point fills the perception cache; the others then only re-run the
        # bandwidth-dependent part.
        first, rest = todo[0], todo[1:]
        _record(out, first, run_point(scenario, first, str(out), extra, figures=point_figures))
        if on_point:
            on_point(first)
        if executor == "dask":
            scheduler = scheduler or os.environ.get("DASK_SCHEDULER_ADDRESS")
        # Points on this machine share its cores; a cluster's workers keep their own setting.
        remote = executor == "dask" and bool(scheduler)
        threads = None if remote else max(1, (os.cpu_count() or 1) // workers)
        with _executor(executor, workers, scheduler) as pool:
            futures = {pool.submit(run_point, scenario, p, str(out), list(extra), threads,
                                   point_figures): p for p in rest}
            for future in as_completed(futures):
                point = futures[future]
                _record(out, point, future.result())
                if on_point:
                    on_point(point)
    results = load_results(out)
    from cosim.sim.plots import sweep_curves

    sweep_curves(results, out)
    return results


def done_points(out: Path) -> set[str]:
    results = out / "results.csv"
    if not results.exists():
        return set()
    return set(pd.read_csv(results)["point"])


AXES = {"pose_xy_m": 0.0, "pose_yaw_deg": 0.0, "age_ms": 0.0}   # and their values when unset


def load_results(out: Path) -> pd.DataFrame:
    """Every point's rows; points of sweeps older than an axis hold its default."""
    results = pd.read_csv(out / "results.csv")
    for name, default in AXES.items():
        results[name] = results[name].fillna(default) if name in results else default
    return results


def _record(out: Path, point: Point, summary: dict) -> None:
    rows = [{"point": point.name, "budget": point.budget, "budget_bits": summary["budget_bits"],
             "loss": point.loss, "pose_xy_m": point.pose_noise[0],
             "pose_yaw_deg": point.pose_noise[1], "age_ms": point.age_ms,
             "frames": summary["frames"], "method": method, **values}
            for method, values in summary["methods"].items()]
    with _lock(out / ".results.lock"):
        path = out / "results.csv"
        old = pd.read_csv(path) if path.exists() else pd.DataFrame()
        new = pd.concat([old, pd.DataFrame(rows)], ignore_index=True)
        write_text(path, new.to_csv(index=False))


@contextmanager
def _lock(path: Path):
    with open(path, "w") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


@contextmanager
def _executor(kind: str, workers: int, scheduler: str | None = None):
    """A pool of ``workers`` processes; with ``dask``, a Dask cluster's executor: the one
    at ``scheduler``, else a LocalCluster of ``workers``
    single-threaded worker processes on 127.0.0.1. Dask logs at cosim's own level
    (warnings, or with ``-v`` everything), so a sweep prints as much on Dask as on the
    local pool."""
    if kind == "local":
        with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"),
                                 initializer=end_with_parent, initargs=(os.getpid(),)) as pool:
            yield pool
        return
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError:
        raise CosimError("--executor dask needs the dask extra: pip install 'cosim[dask]'") from None
    level = max(logging.getLogger().getEffectiveLevel(), logging.INFO)
    logging.getLogger("distributed").setLevel(level)   # the scheduler's, here, propagate
    if scheduler:
        with Client(scheduler) as client:
            yield client.get_executor()
        return
    # every server on loopback, the scheduler's HTTP routes on a free port (not 8787)
    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                      host="127.0.0.1", dashboard_address="127.0.0.1:0",
                      silence_logs=level) as cluster, Client(cluster) as client:
        executor: Executor = client.get_executor()
        yield executor
