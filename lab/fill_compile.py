"""Compile and run time of the repetition fill: this checkout against an earlier revision, side by side.

The baseline is `skeljax/_repetition.py` as of `--baseline` (a git revision of this repository),
loaded next to the current module in the same process (its `RepetitionFill` made a subclass of the
current `AbstractFill`, so `refine` accepts it; everything else it imports is the current code).
For each clip length, both fills (`RepetitionFill()`, the gated default) are jitted alone on a
synthetic failures clip (`synth.demo_motion`, `synth.corrupt(..., "failures")`; the reliable
mask is the oracle one: tracked, not misplaced, not an outlier) and measured: trace + lower
seconds, compile seconds (wall and process CPU), kernels (`fusion` instructions of the optimised
HLO), XLA temporaries (`Compiled.memory_analysis`, MB), run time (median of 15 calls, the two versions
alternating, ms), and whether
both give the same result (filled joint-frames, offsets, positions to 1e-6 m). With `--refine`,
the first `skeljax.refine` call (trace, compile, solve) of a 100-frame NTU file with the fill off,
the baseline fill and the current fill, in that order, and a second call of each (warm). JAX's
persistent cache and the program store are off (`SKELJAX_CACHE_DIR=off`).

Run: `python lab/fill_compile.py [--baseline REV] [--frames 150 300 1200] [--refine]
[--quick] [--stem fill_compile]`; writes `lab/results/<stem>.{json,md}`.
"""

from __future__ import annotations

import os

os.environ["SKELJAX_CACHE_DIR"] = "off"
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import platform
import statistics
import subprocess
import sys
import time
import types
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import skeljax
from skeljax import synth

ROOT = Path(__file__).resolve().parents[1]
NTU = Path("/work/shared/data/kinect_v2/ntu/S001C001P001R001A011.skeleton")


def load_baseline(rev: str) -> types.ModuleType:
    """`skeljax/_repetition.py` at `rev`, as a module whose fill subclasses the current `AbstractFill`."""
    src = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:skeljax/_repetition.py"], check=True,
                         capture_output=True, text=True).stdout
    src = src.replace("from ._", "from skeljax._")
    src = src.replace("class RepetitionFill(AbstractFill):", "class RepetitionFill(_CurrentAbstractFill):")
    src = src.replace("from skeljax._trust import bridge_gaps",
                      "from skeljax._trust import bridge_gaps\nfrom skeljax._repetition import AbstractFill as _CurrentAbstractFill")
    module = types.ModuleType("skeljax_fill_baseline")
    sys.modules[module.__name__] = module
    exec(compile(src, f"{rev}:skeljax/_repetition.py", "exec"), module.__dict__)  # noqa: S102 (this repository's own file)
    return module


def clip_arrays(n: int, seed: int = 0):
    """A synthetic `n`-frame clip with failures: positions, oracle reliable mask, frame mask."""
    demo = synth.place_in_camera(synth.demo_motion(seconds=n / 30.0, fps=30.0, seed=seed), distance=2.5)
    cor = synth.corrupt(demo, "failures", seed=seed)
    x = jnp.asarray(np.nan_to_num(cor.clip.positions[:n]), jnp.float32)
    reliable = jnp.asarray((cor.clip.states == 2) & (cor.failure_kind == 0) & ~cor.outlier)[:n]
    return demo.topology, x, reliable, jnp.ones(n, bool)


def measure_fill(fill, n: int) -> tuple[dict, object]:
    topo, x, r, m = clip_arrays(n)
    fn = jax.jit(lambda x, r, m: fill(x, r, m, topo))
    t0 = time.perf_counter()
    lowered = fn.lower(x, r, m)
    t1 = time.perf_counter()
    c0 = time.process_time()
    compiled = lowered.compile()
    t2, c1 = time.perf_counter(), time.process_time()
    out = jax.block_until_ready(compiled(x, r, m))
    row = {"frames": n, "lower_s": t1 - t0, "compile_s": t2 - t1, "compile_cpu_s": c1 - c0,
           "kernels": compiled.as_text().count("fusion("),
           "temp_mb": compiled.memory_analysis().temp_size_in_bytes / 1e6,
           "filled": int(np.asarray(out.filled).sum())}
    return row, out, lambda: jax.block_until_ready(compiled(x, r, m))


def time_interleaved(calls: list, repeats: int = 15) -> list[float]:
    """Median milliseconds of each call, the calls alternating (a shared machine's load hits all)."""
    runs: list[list[float]] = [[] for _ in calls]
    for _ in range(repeats):
        for i, call in enumerate(calls):
            t = time.perf_counter()
            call()
            runs[i].append(time.perf_counter() - t)
    return [statistics.median(r) * 1e3 for r in runs]


def same(a, b) -> bool:
    return (np.array_equal(np.asarray(a.filled), np.asarray(b.filled))
            and np.array_equal(np.asarray(a.offset), np.asarray(b.offset))
            and np.allclose(np.asarray(a.positions), np.asarray(b.positions), atol=1e-6, rtol=0))


def measure_refine(fills: dict) -> list[dict]:
    clip = skeljax.read(NTU)[0]
    rows = []
    for name, fill in fills.items():
        config = skeljax.RefineConfig(fill=fill)
        t0 = time.perf_counter()
        jax.block_until_ready(skeljax.refine(clip, config).clip.positions)
        t1 = time.perf_counter()
        jax.block_until_ready(skeljax.refine(clip, config).clip.positions)
        t2 = time.perf_counter()
        rows.append({"fill": name, "first_s": t1 - t0, "second_s": t2 - t1})
        print(f"refine {name}: first {t1 - t0:.1f} s, second {t2 - t1:.2f} s", flush=True)
    return rows


def _same_text(row: dict) -> str:
    if not row["same_as_baseline"]:
        return "NO"
    return "yes, bits" if row.get("bit_identical") else "yes"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--baseline", default="7556bbc", help="git revision of the baseline fill")
    p.add_argument("--frames", type=int, nargs="+", default=[150, 300, 1200])
    p.add_argument("--refine", action="store_true", help="also time a first and second refine call")
    p.add_argument("--quick", action="store_true", help="150 frames only, no refine")
    p.add_argument("--stem", default="fill_compile")
    p.add_argument("--out", type=Path, default=ROOT / "lab" / "results")
    args = p.parse_args(argv)
    if args.quick:
        args.frames, args.refine = [150], False
    base = load_baseline(args.baseline)
    rev = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], check=False, capture_output=True,
                         text=True).stdout.strip()
    rows = []
    for n in args.frames:
        calls = []
        for name, fill in (("baseline", base.RepetitionFill()), ("current", skeljax.RepetitionFill())):
            row, out, call = measure_fill(fill, n)
            row["version"] = name
            if name == "baseline":
                ref = out
            else:
                row["same_as_baseline"] = same(ref, out)
                row["bit_identical"] = all(np.array_equal(np.asarray(getattr(ref, f)), np.asarray(getattr(out, f)))
                                           for f in ("positions", "filled", "offset", "cost"))
            rows.append(row)
            calls.append(call)
        for row, ms in zip(rows[-2:], time_interleaved(calls), strict=True):
            row["run_ms"] = ms
            print(row, flush=True)
    refine_rows = measure_refine({"off": None, "baseline": base.RepetitionFill(), "current": skeljax.RepetitionFill()}) \
        if args.refine else []
    load = os.getloadavg()[0]
    result = {"baseline": args.baseline, "current": rev, "jax": jax.__version__, "platform": platform.platform(),
              "cpus": os.cpu_count(), "load_average_end": load, "fill": rows, "refine": refine_rows}
    lines = [
        "# Repetition fill: compile and run time, baseline against current",
        "",
        (f"Generated by `python lab/fill_compile.py {' '.join(argv if argv is not None else sys.argv[1:])}`"
         f": `RepetitionFill()` jitted alone on a synthetic `failures` clip, the fill of `{args.baseline}` "
         f"against this checkout (`{rev}`, uncommitted edits included), one process, side by side; jax "
         f"{jax.__version__}, {os.cpu_count()} CPU cores, load average {load:.1f} at the end. Compile CPU is "
         "process time (XLA compiles on several threads); run ms: median of 15 calls, the two versions alternating. "
         "Same result: filled joint-frames and offsets equal, positions within 1e-6 m; bits: positions, filled, "
         "offsets and costs bit for bit."),
        "",
        ("| frames | version | trace + lower s | compile s | compile CPU s | kernels | XLA temp MB | run ms | "
         "filled | same result |"),
        "|---:|---|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        lines.append(f"| {r['frames']} | {r['version']} | {r['lower_s']:.2f} | {r['compile_s']:.2f} | "
                     f"{r['compile_cpu_s']:.2f} | {r['kernels']} | {r['temp_mb']:.1f} | {r['run_ms']:.1f} | "
                     f"{r['filled']} | {'' if r['version'] == 'baseline' else _same_text(r)} |")
    if refine_rows:
        lines += ["", f"`skeljax.refine` of `{NTU.name}` (100 frames, float32), caches off, same process:", "",
                  "| fill | first call s (trace, compile, solve) | second call s |", "|---|---:|---:|"]
        lines += [f"| {r['fill']} | {r['first_s']:.1f} | {r['second_s']:.2f} |" for r in refine_rows]
    text = "\n".join(lines) + "\n"
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"{args.stem}.json").write_text(json.dumps(result, indent=1))
    (args.out / f"{args.stem}.md").write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
