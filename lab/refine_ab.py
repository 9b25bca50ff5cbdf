"""Offline refinement of this tree beside another source tree: compile time, warm solve, batch.

Each round runs one subprocess per tree (this checkout's `skeljax`, then the baseline's, put first
on `PYTHONPATH`), alternating, so that the shared machine's load hits both alike. A subprocess,
with the program store and JAX's compilation cache off (so it compiles, as on a fresh machine):

- `first`: `refine` of one 300-frame clip (`synth.demo_motion`, moderate corruption, 25 joints,
  float32): trace, compile and solve, wall seconds;
- `warm`: the median of 6 more `refine` calls of 300-frame clips (different seeds), seconds;
- `batch`: warm `refine_batch` of 16 clips of 120–300 frames (after one call that compiles),
  frames per second of wall time.

Run: `python lab/refine_ab.py --baseline DIR [--rounds 3]` (`DIR` holds a `skeljax`
package, e.g. `git archive <commit> skeljax | tar -x -C DIR`) → `lab/results/refine_ab.md/.json`.
"""

from __future__ import annotations

import json
import os
import sys
import time

from _alternate import alternate, parse


def case() -> dict:
    """One subprocess's measurements (printed as JSON)."""
    os.environ["SKELJAX_PROGRAM_CACHE"] = "off"
    os.environ["SKELJAX_CACHE_DIR"] = "off"
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    import numpy as np

    import skeljax
    from skeljax import synth

    def clip(n, seed):
        return synth.corrupt(synth.demo_motion(n / 30, 30, seed=seed), "moderate", seed=seed + 100).clip

    t0 = time.perf_counter()
    skeljax.refine(clip(300, 0))
    first = time.perf_counter() - t0
    warm = []
    for seed in range(1, 7):
        c = clip(300, seed)
        t0 = time.perf_counter()
        skeljax.refine(c)
        warm.append(time.perf_counter() - t0)
    rng = np.random.default_rng(0)
    clips = [clip(int(n), 20 + k) for k, n in enumerate(rng.integers(120, 301, 16))]
    skeljax.refine_batch(clips)
    t0 = time.perf_counter()
    skeljax.refine_batch(clips)
    batch = time.perf_counter() - t0
    frames = sum(c.n_frames for c in clips)
    return {"first_s": first, "warm_s": float(np.median(warm)), "batch_frames_per_s": frames / batch,
            "batch_frames": frames, "skeljax": skeljax.__file__, "load_avg_1min": os.getloadavg()[0]}


def main(argv=None) -> int:
    args = parse(__doc__.splitlines()[0], argv)
    if args.case:
        print(json.dumps(case()))
        return 0
    t_start = time.perf_counter()
    rows = alternate(__file__, args.baseline, args.rounds, lambda r: (
        f"first {r['first_s']:6.2f} s  warm {r['warm_s']:6.3f} s  batch {r['batch_frames_per_s']:7.0f} frames/s  "
        f"load {r['load_avg_1min']:.1f}"))

    import numpy as np

    keys = (("first_s", "first refine (compiles) s"), ("warm_s", "warm refine s"),
            ("batch_frames_per_s", "warm refine_batch frames/s"))
    med = {t: {k: float(np.median([r[k] for r in rows if r["tree"] == t])) for k, _ in keys} for t in ("baseline", "this tree")}
    command = "python lab/refine_ab.py " + " ".join(argv if argv is not None else sys.argv[1:])
    result = {"rows": rows, "medians": med, "command": command, "wall_seconds": time.perf_counter() - t_start}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "refine_ab.json").write_text(json.dumps(result, indent=1))
    md = ["# Offline refinement beside a baseline tree", "", f"Command: `{command}`  ",
          f"Wall time {result['wall_seconds']:.0f} s on {os.cpu_count()} shared CPU cores; alternating subprocesses, "
          "program store and JAX cache off, float32, 25 joints. See the docstring of `lab/refine_ab.py`.", "",
          "| median over rounds | " + " | ".join(h for _, h in keys) + " |", "|---|" + "---:|" * len(keys)]
    for t in ("baseline", "this tree"):
        md.append(f"| {t} | " + " | ".join(f"{med[t][k]:.3f}" if k != "batch_frames_per_s" else f"{med[t][k]:.0f}" for k, _ in keys) + " |")
    md.append("| this tree / baseline | " + " | ".join(f"{med['this tree'][k] / med['baseline'][k]:.2f}" for k, _ in keys) + " |")
    md += ["", "| round | tree | first s | warm s | batch frames/s | load |", "|---:|---|---:|---:|---:|---:|"]
    md += [f"| {r['round']} | {r['tree']} | {r['first_s']:.2f} | {r['warm_s']:.3f} | {r['batch_frames_per_s']:.0f} | "
           f"{r['load_avg_1min']:.1f} |" for r in rows]
    (args.out / "refine_ab.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
