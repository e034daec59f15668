"""Sweep throughput: points per minute on the local process pool and on a Dask
LocalCluster, with 1 and 2 workers, every point reading one perception cache.

The cache is filled first by one run (the frames every point shares), so each sweep
measures what its points cost once the perception is there: a fresh interpreter, the
checkpoint, the codec, channel, Zenoh and fusion. Each sweep's first point still runs
alone before the pool starts (``cosim.sim.sweep``), as it would on an empty cache.

    .venv/bin/python benchmarks/bench_sweep.py [--frames 20] [--bw 0.05Mb,0.1Mb,0.2Mb,0.5Mb]
        [--loss 0,0.1]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common import SCENARIO


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--bw", default="0.05Mb,0.1Mb,0.2Mb,0.5Mb")
    parser.add_argument("--loss", default="0,0.1")
    args = parser.parse_args()
    points = len(args.bw.split(",")) * len(args.loss.split(","))
    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "COSIM_CACHE": str(Path(tmp) / "cache")}
        cosim = [sys.executable, "-m", "cosim.cli"]
        t0 = time.perf_counter()
        subprocess.run([*cosim, "run", str(SCENARIO), "--bw", "0.1Mb", "--frames",
                        str(args.frames), "--no-ladder", "--quiet", "--out",
                        str(Path(tmp) / "fill")], env=env, check=True, capture_output=True)
        print(f"perception cache filled: {time.perf_counter() - t0:.1f} s "
              f"({args.frames} frames)")
        rates = {}
        for executor in ("local", "dask"):
            for workers in (1, 2):
                out = Path(tmp) / f"{executor}-{workers}"
                t0 = time.perf_counter()
                subprocess.run([*cosim, "sweep", str(SCENARIO), "--bw", args.bw, "--loss",
                                args.loss, "--frames", str(args.frames), "--workers",
                                str(workers), "--executor", executor, "--out", str(out)],
                               env=env, check=True, capture_output=True)
                wall = time.perf_counter() - t0
                rates[(executor, workers)] = points / wall * 60
                print(f"{executor:<6} {workers} worker(s): {points} points in {wall:6.1f} s, "
                      f"{rates[(executor, workers)]:.1f} points/min", flush=True)
    for executor in ("local", "dask"):
        print(f"{executor}: 2 workers / 1 worker {rates[(executor, 2)] / rates[(executor, 1)]:.2f}x")
    print(f"dask / local, 2 workers: {rates[('dask', 2)] / rates[('local', 2)]:.2f}x")


if __name__ == "__main__":
    main()
