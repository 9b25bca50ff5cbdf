"""`skeljax search` in-process (threads) vs on an embedded Dask LocalCluster of 1 and 2 workers.

Input: N synthetic Kinect-like NPZ clips (`skeljax.synth.kinect_like_demo`, moderate, 60–200
frames, so several length buckets) with their ground truth. Each engine runs the same search
(`run_search`, what `skeljax search … --reference … [--dask local:N]` runs: block_holdout,
λ2/λ1 × λ_accel/λ1 grid, no widening), after one in-process warm-up search that fills the
persistent compilation cache, so the times compare the engines, not compilation. Reports wall
time end to end (cluster start-up included), solves/s, the speed ratio to in-process and the
largest relative difference of any criterion value from the in-process result.

    python benchmarks/dask_search.py [--files 12] [--quick]
"""

from __future__ import annotations

import argparse
import io
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import skeljax
from skeljax import synth
from skeljax._cli.search import run_search

RESULTS = Path(__file__).resolve().parent / "results"


def make_files(folder: Path, n: int, lo: int, hi: int) -> tuple[list[Path], list[Path], int]:
    folder.mkdir(parents=True)
    rng = np.random.default_rng(0)
    files, refs, frames = [], [], 0
    for k in range(n):
        length = int(rng.integers(lo, hi + 1))
        clean, noisy = synth.kinect_like_demo(seed=k, severity="moderate", seconds=length / 30.0 + 0.1)
        files.append(folder / f"clip{k:03d}.npz")
        refs.append(folder / f"clip{k:03d}_gt.npz")
        skeljax.write(files[-1], noisy.clip.frames(slice(0, length)))
        skeljax.write(refs[-1], clean.frames(slice(0, length)))
        frames += length
    return files, refs, frames


def search(files, refs, ratios, accel, out: Path, **kw) -> tuple[float, dict]:
    t = time.perf_counter()
    run_search(files, references=refs, ratios=ratios, accel_ratios=accel, criterion="block_holdout", output=out,
               widen=0, out=io.StringIO(), **kw)
    return time.perf_counter() - t, json.loads(out.read_text())


def max_rel(a: dict, b: dict) -> float:
    worst = 0.0
    for k, v in b["all_values"].items():
        x, y = np.asarray(a["all_values"][k], float), np.asarray(v, float)
        worst = max(worst, float(np.nanmax(np.abs(x - y) / np.abs(y))))
    return worst


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--files", type=int, default=12)
    ap.add_argument("--quick", action="store_true", help="6 files of 40–100 frames, a 3 × 2 grid")
    args = ap.parse_args(argv)
    n, lo, hi = (6, 40, 100) if args.quick else (args.files, 60, 200)
    ratios, accel = ([3.0, 30.0, 300.0], [0.5, 2.0]) if args.quick else ([1.0, 5.0, 25.0, 125.0, 625.0], [0.5, 1.0, 2.0])
    root = Path(tempfile.mkdtemp(prefix="skeljax-dask-search-"))
    try:
        files, refs, frames = make_files(root / "in", n, lo, hi)
        points = len(ratios) * len(accel)
        solves = (points + 1) * n
        print(f"{n} clips, {frames} frames, {points} grid points: {solves} solves", flush=True)
        search(files, refs, ratios, accel, root / "warm.json", strategy="threads")  # fills the compilation cache
        rows, base = {}, None
        for name, kw in (("in-process (threads)", {"strategy": "threads"}),
                         ("dask local:1", {"strategy": "threads", "dask": "local:1"}),
                         ("dask local:2", {"strategy": "threads", "dask": "local:2"})):
            seconds, data = search(files, refs, ratios, accel, root / "out.json", **kw)
            base = data if base is None else base
            rows[name] = {"seconds": seconds, "solves_per_second": solves / seconds, "max_rel_diff": max_rel(data, base),
                          "best": data["best"]["weights"]}
            print(f"{name:22s} {seconds:7.1f} s  {solves / seconds:7.1f} solves/s  "
                  f"max rel diff {rows[name]['max_rel_diff']:.1e}", flush=True)
        t0 = rows["in-process (threads)"]["seconds"]
        for row in rows.values():
            row["ratio_to_in_process"] = t0 / row["seconds"]
    finally:
        shutil.rmtree(root, ignore_errors=True)
    load = os.getloadavg()[0]
    name = "dask_search_quick" if args.quick else "dask_search"
    result = {"clips": n, "frames": frames, "grid_points": points, "solves": solves, "rows": rows,
              "load_average_1min": load, "cores": os.cpu_count(),
              "versions": {"skeljax": skeljax.__version__, "python": sys.version.split()[0]}}
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / f"{name}.json").write_text(json.dumps(result, indent=1))
    cmd = "python benchmarks/dask_search.py" + (" --quick" if args.quick else f" --files {n}")
    lines = [f"# `skeljax search` in-process vs Dask LocalCluster{' (quick)' if args.quick else ''}", "",
             (f"`{cmd}` — {n} clips, {frames} frames ({lo}–{hi} each), {points} grid points + the start config, "
              f"{solves} solves, block_holdout with references (mpjpe reported); warm compilation cache, end to end "
              f"(cluster start-up included); {os.cpu_count()}-core CPU, 1-min load average {load:.1f} at the end."),
             "",
             "| engine | wall s | solves/s | speed vs in-process | max rel. diff of criteria |", "|---|---|---|---|---|"]
    lines += [f"| {k} | {v['seconds']:.1f} | {v['solves_per_second']:.1f} | {v['ratio_to_in_process']:.2f}× "
              f"| {v['max_rel_diff']:.1e} |" for k, v in rows.items()]
    (RESULTS / f"{name}.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {RESULTS / (name + '.md')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
