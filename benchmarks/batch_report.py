"""What writing `batch_report.json` costs a long `skeljax batch`: after every chunk, or throttled.

The report lists every finished file, so one write costs in proportion to the files done. This
script times `BatchReport.write` (the real method, to a temporary folder) with `N` finished
files of the shape `skeljax batch` records (one body, its steps and swaps), for `N` in `--files`
(best of `--repeats`), fits the cost per file, and projects the total over a run of `--run`
files of `--frames` frames each, refined at `--rate` frames/s, in chunks of `--batch-size`
files (the CLI's default 64):

- `every chunk` (skeljax ≤ 0.5.6): one write per chunk, `Σ_k cost(k · batch_size)`;
- `throttled` (`BatchReport.write_partial`): a write only once `PARTIAL_EVERY` seconds (10) and
  20 times the last write's duration have passed since the last, simulated on the run's clock
  (solve time per chunk from `--rate`, plus the writes themselves).

Run: `python benchmarks/batch_report.py [--files 1000 10000 100000] [--run 100000]` →
`benchmarks/results/batch_report.md/.json`.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def report_with(n: int, directory: Path):
    from skeljax._cli.batch import BatchReport

    report = BatchReport(path=directory / "batch_report.json", output_dir=str(directory), format="npz",
                         strategy="threads", config={"terms": "default"}, version="bench", total_files=n)
    now = time.time()
    for i in range(n):
        report.done.append({"file": f"/data/nturgbd/S{i // 1000:03d}C001P001R001A{i % 1000:03d}.skeleton",
                            "output": f"/out/S{i // 1000:03d}C001P001R001A{i % 1000:03d}.npz", "bodies": 1,
                            "frames": 100, "steps": [85], "converged": [True], "swaps": [{"arms": 0, "legs": 0}],
                            "finished_unix": now})
        report.cv_before.append(0.08)
        report.cv_after.append(0.01)
    report.clips = report.frames = n
    return report


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--files", type=int, nargs="+", default=[1000, 10000, 100000])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--run", type=int, default=100000, help="files in the projected run (NTU RGB+D: ≈ 10⁵)")
    p.add_argument("--frames", type=int, default=100, help="frames per file in the projected run")
    p.add_argument("--rate", type=float, default=3000.0, help="refined frames/s in the projected run")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--out", type=Path, default=HERE / "results")
    p.add_argument("--quick", action="store_true", help="reports of 1 000 and 10 000 files, one write each; "
                   "writes batch_report_quick.{json,md}")
    args = p.parse_args(argv)
    if args.quick:
        args.files, args.repeats = [1000, 10000], 1
    stem = "batch_report_quick" if args.quick else "batch_report"
    from skeljax._cli.batch import BatchReport

    timings = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.files:
            report = report_with(n, Path(tmp))
            best = float("inf")
            for _ in range(args.repeats):
                t = time.perf_counter()
                report.write()
                best = min(best, time.perf_counter() - t)
            size = (Path(tmp) / "batch_report.json").stat().st_size
            timings.append({"files": n, "seconds": best, "mb": size / 1e6})
            print(f"{n} files: {best:.3f} s a write, {size / 1e6:.1f} MB", flush=True)
    big = max(timings, key=lambda r: r["files"])
    per_file = big["seconds"] / big["files"]  # the largest size: the per-file cost dominates there

    def cost(done: int) -> float:
        return per_file * done

    chunks = -(-args.run // args.batch_size)
    solve = args.batch_size * args.frames / args.rate  # seconds of refining per chunk
    every = sum(cost(min(args.run, (k + 1) * args.batch_size)) for k in range(chunks))
    clock, last, last_cost, throttled, writes = 0.0, 0.0, 0.0, 0.0, 0
    for k in range(chunks):
        clock += solve
        if clock - last >= max(BatchReport.PARTIAL_EVERY, 20.0 * last_cost):
            last_cost = cost(min(args.run, (k + 1) * args.batch_size))
            clock += last_cost
            throttled += last_cost
            writes += 1
            last = clock
    final = cost(args.run)
    refining = chunks * solve
    rows = [("every chunk (≤ 0.5.6)", chunks, every + final), ("throttled (`write_partial`)", writes, throttled + final)]
    command = "python benchmarks/batch_report.py " + " ".join(argv if argv is not None else sys.argv[1:])
    md = ["# `batch_report.json`: what rewriting it costs a long batch", "", f"Command: `{command.strip()}`  ",
          f"{os.cpu_count()} shared CPU cores; load average at the end {os.getloadavg()[0]:.1f}. See the docstring of "
          "`benchmarks/batch_report.py`.", "", "| finished files | one write, s | report MB |", "|---:|---:|---:|"]
    md += [f"| {r['files']} | {r['seconds']:.3f} | {r['mb']:.1f} |" for r in timings]
    md += ["", f"Projected run: {args.run} files of {args.frames} frames at {args.rate:.0f} frames/s ({refining:.0f} s of "
               f"refining), chunks of {args.batch_size} files, {per_file * 1e6:.1f} µs per listed file and write:", "",
           "| partial report | writes | seconds writing | × the refining time |", "|---|---:|---:|---:|"]
    md += [f"| {name} | {n + 1} | {sec:.0f} | {sec / refining:.3f} |" for name, n, sec in rows]
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"{stem}.json").write_text(json.dumps({
        "command": command.strip(), "timings": timings, "per_file_s": per_file, "run": vars(args) | {"out": None},
        "refining_s": refining, "policies": [{"policy": n, "writes": w + 1, "seconds": s} for n, w, s in rows]}, indent=1))
    (args.out / f"{stem}.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
