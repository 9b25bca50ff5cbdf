"""`skeljax batch` in-process (threads) vs on an embedded Dask LocalCluster of 1 and 2 workers.

Input: N synthetic Kinect-like NPZ files (`skeljax.synth.kinect_like_demo`, moderate, 120–300
frames). Each configuration refines all of them into a fresh output folder through `run_batch`
(what `skeljax batch … [--dask local:N]` runs), after one warm-up batch that fills the
persistent compilation cache, so the times compare the engines, not compilation. Reports wall
time and frames/s end to end (cluster start-up included) and the ratio to in-process.

    python benchmarks/dask_batch.py [--files 64]
"""

from __future__ import annotations

import argparse
import io
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import skeljax
from skeljax import synth
from skeljax._cli.batch import run_batch

RESULTS = Path(__file__).resolve().parent / "results"


def make_files(folder: Path, n: int) -> int:
    folder.mkdir(parents=True)
    rng = np.random.default_rng(0)
    frames = 0
    for k in range(n):
        length = int(rng.integers(120, 301))
        _, noisy = synth.kinect_like_demo(seed=k, severity="moderate", seconds=length / 30.0 + 0.1)
        clip = noisy.clip.frames(slice(0, length))
        skeljax.write(folder / f"clip{k:03d}.npz", clip)
        frames += clip.n_frames
    return frames


def timed(src: Path, out: Path, **kw) -> float:
    shutil.rmtree(out, ignore_errors=True)
    t = time.perf_counter()
    rc = run_batch([src], out, progress=False, out=io.StringIO(), **kw)
    if rc != 0:
        raise RuntimeError(f"batch failed: {json.loads((out / 'batch_report.json').read_text())['failed'][:3]}")
    return time.perf_counter() - t


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--files", type=int, default=64)
    ap.add_argument("--quick", action="store_true", help="8 files; writes dask_batch_quick.{json,md}")
    args = ap.parse_args(argv)
    if args.quick:
        args.files = 8
    stem = "dask_batch_quick" if args.quick else "dask_batch"
    root = Path(tempfile.mkdtemp(prefix="skeljax-dask-bench-"))
    try:
        frames = make_files(root / "in", args.files)
        print(f"{args.files} files, {frames} frames")
        timed(root / "in", root / "warm")  # fills the compilation cache for every bucket
        rows = {}
        for name, kw in (("in-process (threads)", {}), ("dask local:1", {"dask": "local:1"}),
                         ("dask local:2", {"dask": "local:2"})):
            seconds = timed(root / "in", root / "out", **kw)
            rows[name] = {"seconds": seconds, "frames_per_second": frames / seconds}
            print(f"{name:22s} {seconds:7.1f} s  {frames / seconds:8.0f} frames/s", flush=True)
        base = rows["in-process (threads)"]["seconds"]
        for row in rows.values():
            row["ratio_to_in_process"] = base / row["seconds"]
    finally:
        shutil.rmtree(root, ignore_errors=True)
    result = {"files": args.files, "frames": frames, "rows": rows,
              "versions": {"skeljax": skeljax.__version__, "python": sys.version.split()[0]}}
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / f"{stem}.json").write_text(json.dumps(result, indent=1))
    lines = ["# `skeljax batch` in-process vs Dask LocalCluster", "",
             f"`python benchmarks/dask_batch.py {'--quick' if args.quick else f'--files {args.files}'}` — {args.files} files, {frames} frames "
             "(120–300 each), warm compilation cache, end to end (cluster start-up included), this 2-core CPU.", "",
             "| engine | wall s | frames/s | speed vs in-process |", "|---|---|---|---|"]
    lines += [f"| {k} | {v['seconds']:.1f} | {v['frames_per_second']:.0f} | {v['ratio_to_in_process']:.2f}× |"
              for k, v in rows.items()]
    (RESULTS / f"{stem}.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {RESULTS / (stem + '.md')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
