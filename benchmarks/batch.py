"""Throughput of batched refinement: a per-clip loop against vmapped length buckets.

Clips: `skeljax.synth.kinect_like_demo` (21-joint built-in motion seen by a virtual Kinect,
"moderate" Kinect-like corruption), one seed per clip, lengths drawn from an NTU-RGB+D-like
distribution (log-normal, median 80 frames, clipped to 30–300 frames at 30 Hz).

Strategies (all share one `RefineConfig()`; times after `block_until_ready`):

- `refine` per clip: what a user writes first. It pads each clip to its default bucket
  (`_host.refine_length`: 16, 24, 32, 48, 64, 96, …) and compiles once per distinct bucket; its
  warm time is measured on a random subset of 8 clips against the loop strategy on the same clips
  (interleaved), and the whole set's is the loop's scaled by that ratio; its cold time is
  `distinct buckets × the loop's compile time per program + warm time` (estimates, labelled so:
  in this process its programs are mostly the loop's already).
- `refine_batch(strategy="loop")`: each clip padded to its `refine_length` (the default since
  0.5.12, so that a clip's result does not depend on the batch), one compiled solve per bucket
  shape, called once per clip. The cache directory is a new, empty one, so "cold" compiles.
- `refine_batch(strategy="threads")`: the loop's solves on 2 threads (one per core).
- `refine_batch(strategy="vmap")`: one vmapped solve per bucket (chunks of ≤ 64 clips).
- `refine_batch(strategy="vmap", chunk=8)`: smaller vmapped groups (less waiting for the slowest
  clip of a group).

For each: cold time (with compilation), best of two interleaved warm repeats, frames per second
of wall time and per second of this process's CPU time (steadier on a shared machine),
compilations, steps, converged count, and the largest difference to the loop result (mm).

Run: `python benchmarks/batch.py [--quick] [--clips 64] [--dtype float64|float32|both]`; writes
benchmarks/results/batch.{json,md}. Each dtype runs in its own process (x64 is process-wide).
`--quick`: 8 clips of 49–64 frames (one length bucket, so `refine` per clip compiles nothing the
loop has not), float64 only; the table printed, nothing written.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

RESULTS = Path(__file__).resolve().parent / "results"


def make_clips(n: int, seed: int = 0, shortest: int = 30, longest: int = 300):
    import numpy as np

    from skeljax import synth

    rng = np.random.default_rng(seed)
    lengths = np.clip(np.round(np.exp(rng.normal(np.log(80.0), 0.5, n))), shortest, longest).astype(int)
    clips, clean = [], []
    for i, f in enumerate(lengths):
        c, k = synth.kinect_like_demo(seed=seed * 1000 + i, severity="moderate", seconds=float(f) / 30.0)
        clips.append(k.clip.frames(slice(0, int(f))))
        clean.append(c.frames(slice(0, int(f))))
    return clips, clean


def _summary(results, clips, reference=None):
    import numpy as np

    from skeljax._batch import BatchFailure

    ok = [r for r in results if not isinstance(r, BatchFailure)]
    steps = [(r.result if isinstance(r, BatchFailure) else r).steps for r in results
             if not isinstance(r, BatchFailure) or r.result is not None]
    out = {
        "converged": len(ok),
        "failed": len(results) - len(ok),
        "failure_codes": sorted({r.code for r in results if isinstance(r, BatchFailure)}),
        "steps_mean": float(np.mean(steps)) if steps else None,
        "steps_max": int(np.max(steps)) if steps else None,
    }
    if reference is not None:
        diffs = []
        for a, b in zip(results, reference):
            pa = a.result.positions if isinstance(a, BatchFailure) and a.result else getattr(a, "positions", None)
            pb = b.result.positions if isinstance(b, BatchFailure) and b.result else getattr(b, "positions", None)
            if pa is not None and pb is not None:
                diffs.append(float(np.abs(pa - pb).max()))
        out["max_diff_to_loop_mm"] = 1000 * max(diffs) if diffs else None
    return out


def run_one(dtype: str, n_clips: int, seed: int, quick: bool = False) -> dict:
    import jax

    jax.config.update("jax_enable_x64", dtype == "float64")
    import numpy as np

    import skeljax
    from skeljax._batch import count_compilations, refine_batch
    from skeljax._host import refine_length
    from skeljax._metrics import mean_joint_error

    clips, clean = make_clips(n_clips, seed, *((49, 64) if quick else (30, 300)))
    frames = sum(c.n_frames for c in clips)
    config = skeljax.RefineConfig()

    def clock(fn):
        w, c = time.perf_counter(), time.process_time()
        res = fn()
        return res, time.perf_counter() - w, time.process_time() - c

    strategies = {
        "refine_batch loop": lambda: refine_batch(clips, config, strategy="loop"),
        "refine_batch threads (2 workers)": lambda: refine_batch(clips, config, strategy="threads", workers=2),
        "refine_batch vmap (chunk 64)": lambda: refine_batch(clips, config, strategy="vmap", chunk=64),
        "refine_batch vmap (chunk 8)": lambda: refine_batch(clips, config, strategy="vmap", chunk=8),
    }
    rows, results = {}, {}
    for name, fn in strategies.items():  # cold: with compilation
        with count_compilations() as cc:
            res, wall, cpu = clock(fn)
        results[name] = res
        rows[name] = {"strategy": name, "cold_s": wall, "cold_cpu_s": cpu, "compilations": cc.count,
                      "warm_s": float("inf"), "warm_cpu_s": float("inf")}
    for _ in range(2):  # warm, interleaved (the machine is shared: take the best of two)
        for name, fn in strategies.items():
            _, wall, cpu = clock(fn)
            rows[name]["warm_s"] = min(rows[name]["warm_s"], wall)
            rows[name]["warm_cpu_s"] = min(rows[name]["warm_cpu_s"], cpu)
    loop = results["refine_batch loop"]
    for name, res in results.items():
        rows[name].update(_summary(res, clips, None if res is loop else loop))
    errs = [mean_joint_error(r.positions, c.positions) for r, c in zip(loop, clean) if hasattr(r, "positions")]
    raw_errs = [mean_joint_error(k.positions, c.positions) for k, c in zip(clips, clean)]

    # Naive: `refine` per clip (padded to its default bucket, one compilation per distinct bucket).
    # Measured warm on a random subset of 8 clips against the loop strategy on the same subset,
    # interleaved; its compilations are costed at the loop's compile time per program.
    from skeljax._host import refine_length

    pick = np.random.default_rng(seed + 1).choice(len(clips), size=min(8, len(clips)), replace=False)
    subset = [clips[i] for i in pick]
    sub_frames = sum(c.n_frames for c in subset)
    clock(lambda: [skeljax.refine(c, config) for c in subset])
    naive_w = naive_c = loop_w = loop_c = float("inf")
    for _ in range(2):
        naive, w, c = clock(lambda: [skeljax.refine(c, config) for c in subset])
        naive_w, naive_c = min(naive_w, w), min(naive_c, c)
        _, w, c = clock(lambda: refine_batch(subset, config, strategy="loop"))
        loop_w, loop_c = min(loop_w, w), min(loop_c, c)
    distinct = len({refine_length(c.n_frames) for c in clips})
    loop_row = rows["refine_batch loop"]
    compile_per_shape = (loop_row["cold_s"] - loop_row["warm_s"]) / max(loop_row["compilations"], 1)
    # The whole set's naive time: the loop's, times the naive/loop ratio measured on the same clips.
    naive_whole_w = loop_row["warm_s"] * naive_w / loop_w
    naive_whole_c = loop_row["warm_cpu_s"] * naive_c / loop_c
    rows["naive"] = {
        "strategy": "refine per clip, default buckets (estimated)",
        "cold_s": distinct * compile_per_shape + naive_whole_w, "cold_cpu_s": None,
        "warm_s": naive_whole_w, "warm_cpu_s": naive_whole_c, "compilations": distinct,
        "converged": sum(r.converged for r in naive), "failed": None,
        "steps_mean": float(np.mean([r.steps for r in naive])), "steps_max": int(max(r.steps for r in naive)),
        "note": f"refine per clip: random subset of {len(subset)} clips ({sub_frames} frames), warm "
                f"{naive_w:.2f} s wall / {naive_c:.2f} s CPU against {loop_w:.2f} s / {loop_c:.2f} s for "
                f"refine_batch loop on the same clips (the whole-set estimate scales the loop's time by that "
                f"ratio); {distinct} distinct default buckets in the whole set, each costed at the loop's "
                f"{compile_per_shape:.1f} s per compiled program (its cold time: that many compilations + the "
                f"warm estimate)",
        "subset_loop_warm_s": loop_w, "subset_loop_warm_cpu_s": loop_c, "subset_naive_warm_s": naive_w,
        "subset_naive_warm_cpu_s": naive_c, "subset_frames": sub_frames, "subset_clips": len(subset),
    }
    rows = list(rows.values())
    for r in rows:
        r["frames_per_s_warm"] = frames / r["warm_s"]
        r["frames_per_cpu_s_warm"] = frames / r["warm_cpu_s"]
        r["frames_per_s_cold"] = frames / r["cold_s"]
    lengths = [c.n_frames for c in clips]
    # The buckets refine_batch used by default: each clip at refine's padded length.
    sizes = [refine_length(n) for n in lengths]
    buckets = sorted(set(sizes))
    padded = sum(sizes)
    return {
        "dtype": dtype,
        "quick": quick,
        "clips": n_clips,
        "frames": frames,
        "lengths": {"min": min(lengths), "median": float(np.median(lengths)), "max": max(lengths)},
        "buckets": buckets,
        "padding_fraction": 1 - frames / padded,
        "mean_joint_error_mm": {"raw": 1000 * float(np.mean(raw_errs)), "refined": 1000 * float(np.mean(errs))},
        "rows": rows,
    }


def machine() -> dict:
    import jax

    return {
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "processor": platform.processor(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "load_average_at_start": os.getloadavg(),
    }


def to_markdown(report: dict) -> str:
    m = report["machine"]
    lines = [
        "# Batched refinement throughput",
        "",
        f"Machine: {m['cpu_count']} CPU cores, {m['platform']}, JAX {m['jax']} ({m['backend']}); "
        f"load average at start {', '.join(f'{x:.1f}' for x in m['load_average_at_start'])} "
        "(the machine is shared: other jobs ran at the same time, so treat ±20 % as noise).",
        "Generated by `python benchmarks/batch.py`; clips from `skeljax.synth.kinect_like_demo` "
        "(21 joints, moderate corruption), NTU-like lengths. `RefineConfig()` defaults (L-BFGS, rtol = atol = 1e-6).",
        "",
    ]
    if any(run.get("quick") for run in report["runs"]):
        lines[-1:-1] = ["`--quick`: a smoke run (8 clips clipped to 49–64 frames, float64 only), "
                        "not the published table.", ""]
    for run in report["runs"]:
        lines += [
            f"## {run['dtype']}: {run['clips']} clips, {run['frames']} frames "
            f"(lengths {run['lengths']['min']}–{run['lengths']['max']}, median {run['lengths']['median']:.0f}), "
            f"buckets {run['buckets']}, padding {run['padding_fraction']:.1%}",
            "",
            f"Mean joint error against the clean motion: raw {run['mean_joint_error_mm']['raw']:.1f} mm → "
            f"refined {run['mean_joint_error_mm']['refined']:.1f} mm.",
            "",
            "| strategy | frames/s warm (wall) | frames per CPU-s warm | frames/s cold (wall) | warm s | cold s | compilations | converged | steps mean / max | max diff to loop (mm) |",
            "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for r in run["rows"]:
            total = r.get("subset_clips", run["clips"])
            conv = "–" if r["converged"] is None else f"{r['converged']}/{total}"
            diff = r.get("max_diff_to_loop_mm")
            lines.append(
                f"| {r['strategy']} | {r['frames_per_s_warm']:.0f} | {r['frames_per_cpu_s_warm']:.0f} | {r['frames_per_s_cold']:.0f} | "
                f"{r['warm_s']:.1f} | {r['cold_s']:.1f} | {r['compilations']} | {conv} | "
                f"{r['steps_mean']:.0f} / {r['steps_max']} | {'–' if diff is None else f'{diff:.3g}'} |"
            )
        notes = [r["note"] for r in run["rows"] if r.get("note")]
        lines += [""] + [f"- {n}" for n in notes] + [""]
    lines += conclusions(report)
    return "\n".join(lines) + "\n"


def conclusions(report: dict) -> list[str]:
    """What the numbers say, computed from them."""
    out = ["## Conclusions", ""]
    for run in report["runs"]:
        rows = {r["strategy"]: r for r in run["rows"]}
        loop = rows["refine_batch loop"]
        threads = next(r for k, r in rows.items() if k.startswith("refine_batch threads"))
        vmap = rows["refine_batch vmap (chunk 64)"]
        naive = next(r for k, r in rows.items() if k.startswith("refine per clip"))
        best = max(run["rows"], key=lambda r: r["frames_per_s_warm"])
        out.append(
            f"- {run['dtype']}: fastest warm is **{best['strategy']}** ({best['frames_per_s_warm']:.0f} frames/s); "
            f"threads/loop = {threads['frames_per_s_warm'] / loop['frames_per_s_warm']:.2f}×, "
            f"loop/vmap(64) = {loop['frames_per_s_warm'] / vmap['frames_per_s_warm']:.1f}×. "
            f"On the same clips the loop over the batch's buckets takes "
            f"{naive['subset_loop_warm_s'] / naive['subset_naive_warm_s']:.2f}× the warm time of `refine` per clip "
            f"over its default buckets ({run['padding_fraction']:.0%} padded frames in the batch's); cold, the "
            f"whole set takes {loop['cold_s']:.0f} s with the batch's {loop['compilations']} compilations against "
            f"≈ {naive['cold_s']:.0f} s for `refine` per clip ({naive['compilations']} default buckets)."
        )
    out += [
        "- `threads` reuses the programs the loop row compiled (the same jitted solve), so its cold "
        "and warm times coincide here; alone it compiles what the loop compiles.",
        "- vmap runs every clip of a bucket until the slowest has converged, and a vmapped step costs "
        "about twice an unbatched one per clip on this CPU (measured separately: 100 fixed L-BFGS steps "
        "on 48-frame clips, 0.45 ms per step unbatched against 0.9–1.0 ms per clip and step for 4–16 "
        "vmapped clips), so it loses on a CPU; it is kept for accelerators (`strategy=\"auto\"` picks it off CPU). In "
        "float32 one vmapped clip stalled at max_steps where its unbatched solve converged: float32 "
        "L-BFGS is sensitive to rounding (see ../shared/notes/solver-measurements.md).",
        "- The issue's goal of ≥ 5 000 frames/s is not reached on this 2-core CPU: the solver itself "
        "(L-BFGS, ~60 steps of ≈ 0.5 ms per clip of ≈ 90 frames) bounds a core at ≈ 1 200–1 700 "
        "frames/s; batching cannot beat that, only use both cores.",
    ]
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--clips", type=int, default=64)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--dtype", choices=("float64", "float32", "both"), default="both")
    p.add_argument("--json-only", action="store_true", help="print one run's JSON (used internally)")
    p.add_argument("--markdown-only", action="store_true", help="rewrite batch.md from batch.json")
    p.add_argument("--quick", action="store_true",
                   help="8 clips of 49–64 frames, float64 only; printed, nothing written")
    args = p.parse_args(argv)
    if args.quick:  # a small run never replaces the full tables
        args.clips, args.dtype = 8, "float64"
    if args.markdown_only:
        report = json.loads((RESULTS / "batch.json").read_text())
        (RESULTS / "batch.md").write_text(to_markdown(report))
        print(to_markdown(report))
        return 0
    if args.json_only:
        print(json.dumps(run_one(args.dtype, args.clips, args.seed, args.quick)))
        return 0
    info = machine()
    runs = []
    for dtype in (("float64", "float32") if args.dtype == "both" else (args.dtype,)):
        # An empty cache directory per run, so that "cold" compiles (the program store and JAX's
        # cache would otherwise serve programs of earlier runs).
        with tempfile.TemporaryDirectory() as cache:
            out = subprocess.run(
                [sys.executable, __file__, "--json-only", "--dtype", dtype, "--clips", str(args.clips), "--seed", str(args.seed)]
                + (["--quick"] if args.quick else []),
                check=True, stdout=subprocess.PIPE, text=True, env=dict(os.environ, SKELJAX_CACHE_DIR=cache),
            )
        runs.append(json.loads(out.stdout.strip().splitlines()[-1]))
        print(f"{dtype}: done", file=sys.stderr)
    report = {"machine": info, "runs": runs}
    if not args.quick:
        RESULTS.mkdir(parents=True, exist_ok=True)
        (RESULTS / "batch.json").write_text(json.dumps(report, indent=2) + "\n")
        (RESULTS / "batch.md").write_text(to_markdown(report))
    print(to_markdown(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
