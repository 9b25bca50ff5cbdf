"""Peak memory of refining one long clip (the issue's goal: a 54 000-frame, 30-minute clip in < 2 GB).

Each size runs in its own subprocess (so `ru_maxrss` is that case's high-water mark, compilation
included): a synthetic `kinect_like_demo` clip ("moderate" corruption) of the given length,
`refine` with `RefineConfig()` (float32 unless `--float64`) and a step cap `--steps` (memory does
not grow with steps: L-BFGS keeps a fixed history; the cap keeps the run short). Reports the peak
RSS of the process, the RSS before refining (Python, JAX and the clip), their difference, bytes per
frame of that difference, and seconds per solver step.

Run: `python benchmarks/memory.py [--sizes 3000 18000 54000] [--steps 30] [--quick]`; writes
benchmarks/results/memory.{json,md} (`memory_quick.*` with `--quick`).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def run_case(frames: int, steps: int, float64: bool) -> dict:
    import jax

    jax.config.update("jax_enable_x64", float64)
    import skeljax
    from skeljax import synth

    _, noisy = synth.kinect_like_demo(seed=0, severity="moderate", seconds=frames / 30.0)
    clip = noisy.clip.frames(slice(0, frames))
    before = _rss_mb()
    config = skeljax.RefineConfig(max_steps=steps)
    t = time.perf_counter()
    r = skeljax.refine(clip, config)
    first = time.perf_counter() - t
    r = skeljax.refine(clip, config)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {
        "frames": frames, "joints": clip.n_joints, "dtype": "float64" if float64 else "float32", "steps": int(r.steps),
        "first_call_s": first, "run_s": r.seconds, "s_per_step": r.seconds / max(int(r.steps), 1),
        "rss_before_mb": before, "peak_rss_mb": peak, "added_mb": peak - before,
        "bytes_per_frame": (peak - before) * 2**20 / frames,
    }


def to_markdown(report: dict) -> str:
    lines = [
        "# Memory of one long clip",
        "",
        f"Command: `{report['command']}`  ",
        (f"Machine: {report['machine']}. Each row is its own process; `refine` with "
         f"`RefineConfig(max_steps={report['steps']})` (memory does not grow with steps), called twice (compile + run)."),
        "",
        "| frames | dtype | steps | peak RSS MB | RSS before refine MB | added MB | added bytes/frame | s per step | first call s |",
        "|---:|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in report["results"]:
        if "error" in r:
            lines.append(f"| {r['frames']} | {r.get('dtype', '')} | {r['error']} |||||||")
            continue
        lines.append(f"| {r['frames']} | {r['dtype']} | {r['steps']} | {r['peak_rss_mb']:.0f} | {r['rss_before_mb']:.0f} | "
                     f"{r['added_mb']:.0f} | {r['bytes_per_frame']:.0f} | {r['s_per_step']:.3f} | {r['first_call_s']:.1f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--case", help=argparse.SUPPRESS)
    p.add_argument("--sizes", type=int, nargs="*", default=[3000, 18000, 54000])
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--float64", action="store_true")
    p.add_argument("--quick", action="store_true", help="sizes 3000 and 54000, 10 steps")
    p.add_argument("--out", type=Path, default=RESULTS)
    args = p.parse_args(argv)
    if args.case:
        print(json.dumps(run_case(int(args.case), args.steps, args.float64)))
        return 0
    if args.quick:
        args.sizes, args.steps = [3000, 54000], 10
    results = []
    for n in args.sizes:
        cmd = [sys.executable, __file__, "--case", str(n), "--steps", str(args.steps)] + (["--float64"] if args.float64 else [])
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            tail = proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else f"rc {proc.returncode}"
            r = {"frames": n, "error": tail}
        else:
            r = json.loads(proc.stdout.strip().splitlines()[-1])
        results.append(r)
        print(json.dumps(r), flush=True)
    import jax

    report = {
        "command": "python benchmarks/memory.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "machine": f"{os.cpu_count()} CPU cores, {platform.platform()}, jax {jax.__version__} ({jax.default_backend()})",
        "steps": args.steps, "results": results,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    stem = "memory_quick" if args.quick else "memory"  # a quick run never replaces the full results
    (args.out / f"{stem}.json").write_text(json.dumps(report, indent=1))
    (args.out / f"{stem}.md").write_text(to_markdown(report))
    print(to_markdown(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
