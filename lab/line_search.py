"""The default L-BFGS beside the tree before it: steps, time and distance to the optimum, float32.

Version 0.5.8 changed two things in `solve`'s quasi-Newton path: the energy is scaled to
`NORMALISED_ENERGY` at the initial guess (optimistix skips curvature pairs with `sᵀy` below the
machine epsilon in absolute terms, which an energy of ≈ 0.1 meets long before float32 stops
resolving it), and the default minimiser is `ResolvedLBFGS`, whose line search stops once the
decrease it would test next is below the energy's rounding (optimistix's halves the last step
≈ 25 times). This script measures both on `speed.py`'s 16 batch clips (`kinect_like_demo`,
120–300 frames, seed 0, as `solver_gap.py`):

- `baseline`: the default config of a baseline tree (`--baseline DIR`, e.g. 0.5.7: `optx.LBFGS`,
  no scaling);
- `this tree`: the default config here (`ResolvedLBFGS`, scaled);
- `this tree, optx.LBFGS`: the scaling alone (`RefineConfig(solver=optx.LBFGS(1e-6, 1e-6))`);
- `this tree, no finish`: `ResolvedLBFGS(newton_steps=0)`, this tree's L-BFGS without the Newton
  step that 0.5.9 added after it (`ResolvedLBFGS.finish`);
- `this tree, cg=R`: the default with the finish's CG stopped at relative residual `R`
  (`ResolvedLBFGS(newton_cg_rtol=R)`);
- a case name ending in `@64` runs in float64.

`--cases TREE:VARIANT …` picks them (`baseline:default this:default this:optx` by default, the
0.5.8 comparison; `--stem` names the result files). Each case is one subprocess (float32 unless
`@64`, program store and JAX cache off); the cases alternate for `--rounds` rounds. Per case: warm `refine_batch` of the 16 clips (after one call that compiles),
frames/s of wall time; L-BFGS steps per clip; the largest and the median (over clips) distance of
a refined joint-frame to the optimum (float64 `GaussNewtonCG(rtol=atol=1e-10)`, computed once in a
float64 subprocess of this tree), mm; Hessian–vector products of the Newton finish per clip
(`Refined.linear_steps`). Steps and distances are deterministic; times are not.

Run: `python lab/line_search.py --baseline DIR [--rounds 2] [--cases …] [--stem NAME]` →
`lab/results/NAME.md/.json` (`line_search` by default).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
CASES = ("baseline:default", "this:default", "this:optx")
LABELS = {"default": "", "optx": ", optx.LBFGS", "no_finish": ", no finish"}


def _clips():
    sys.path.insert(0, str(HERE))
    from solver_gap import _clips as clips

    return clips()


def _optimum(tmp: Path) -> None:
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    import skeljax

    config = skeljax.RefineConfig(solver=skeljax.GaussNewtonCG(rtol=1e-10, atol=1e-10))
    for i, clip in enumerate(_clips()):
        np.save(tmp / f"optimum_{i}.npy", skeljax.refine(clip, config).positions)


def _label(case: str) -> str:
    tree, variant = case.split(":")
    name, _, bits = variant.partition("@")
    label = f", {name}" if name.startswith(("cg=", "newton=")) else LABELS[name]
    return ("baseline" if tree == "baseline" else "this tree") + label + (", float64" if bits else "")


def _case(tmp: Path, variant: str) -> dict:
    os.environ["SKELJAX_PROGRAM_CACHE"] = "off"
    os.environ["SKELJAX_CACHE_DIR"] = "off"
    variant, _, bits = variant.partition("@")
    if bits:
        import jax

        jax.config.update("jax_enable_x64", True)
    import numpy as np

    import skeljax

    clips = _clips()  # refine works in JAX's default float: float64 once x64 is on
    if variant == "optx":
        import optimistix as optx

        config = skeljax.RefineConfig(solver=optx.LBFGS(rtol=1e-6, atol=1e-6))
    elif variant.startswith("cg="):
        config = skeljax.RefineConfig(solver=skeljax.ResolvedLBFGS(rtol=1e-6, atol=1e-6, newton_cg_rtol=float(variant[3:])))
    elif variant.startswith("newton="):
        config = skeljax.RefineConfig(solver=skeljax.ResolvedLBFGS(rtol=1e-6, atol=1e-6, newton_steps=int(variant[7:])))
    elif variant == "no_finish":
        config = skeljax.RefineConfig(solver=skeljax.ResolvedLBFGS(rtol=1e-6, atol=1e-6, newton_steps=0))
    else:
        config = skeljax.RefineConfig()
    skeljax.refine_batch(clips, config)
    t0 = time.perf_counter()
    out = skeljax.refine_batch(clips, config)
    seconds = time.perf_counter() - t0
    gaps = [1e3 * float(np.max(np.linalg.norm(r.positions - np.load(tmp / f"optimum_{i}.npy"), axis=-1)))
            for i, r in enumerate(out)]
    return {"solver": type(config.solver).__name__, "frames_per_s": sum(c.n_frames for c in clips) / seconds,
            "steps": [int(r.steps) for r in out], "products": [int(getattr(r, "linear_steps", 0)) for r in out],
            "converged": sum(bool(r.converged) for r in out),
            "max_mm": gaps, "skeljax": skeljax.__file__, "load_avg_1min": os.getloadavg()[0]}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--baseline", type=Path)
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--cases", nargs="+", default=list(CASES), help="TREE:VARIANT (TREE baseline or this; "
                   f"VARIANT one of {sorted(LABELS)}, cg=R or newton=N, '@64' for float64)")
    p.add_argument("--stem", default="line_search")
    p.add_argument("--out", type=Path, default=HERE / "results")
    p.add_argument("--case", help=argparse.SUPPRESS)
    p.add_argument("--optimum", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--tmp", type=Path, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.optimum:
        _optimum(args.tmp)
        return 0
    if args.case:
        print(json.dumps(_case(args.tmp, args.case)))
        return 0
    if args.baseline is None or not (args.baseline / "skeljax").is_dir():
        p.error("--baseline DIR must hold a skeljax package")
    import numpy as np

    start = time.perf_counter()
    rows = []
    with tempfile.TemporaryDirectory() as d:
        env = dict(os.environ, PYTHONPATH=str(ROOT))
        subprocess.run([sys.executable, __file__, "--optimum", "--tmp", d], check=True, env=env)
        for k in range(args.rounds):
            for case in args.cases:
                tree, variant = case.split(":")
                env = dict(os.environ, PYTHONPATH=str(args.baseline if tree == "baseline" else ROOT))
                res = subprocess.run([sys.executable, __file__, "--case", variant, "--tmp", d],
                                     capture_output=True, text=True, check=True, env=env)
                row = {"round": k, "case": case, **json.loads(res.stdout.strip().splitlines()[-1])}
                rows.append(row)
                print(f"round {k} {_label(case):28s} {row['solver']:14s} {row['frames_per_s']:6.0f} frames/s  "
                      f"steps {np.mean(row['steps']):6.1f}  max {max(row['max_mm']):.3f} mm  "
                      f"load {row['load_avg_1min']:.1f}", flush=True)
    command = "python lab/line_search.py " + " ".join(argv if argv is not None else sys.argv[1:])
    head = ["case", "solver", "frames/s (median of rounds)", "× first", "mean steps", "× first", "Hessian–vector products",
            "converged", "to optimum: worst clip mm", "median clip mm", "clips > 0.1 mm"]
    md = ["# The default L-BFGS beside a baseline tree (16 clips of 120–300 frames)", "",
          f"Command: `{command}`; {time.perf_counter() - start:.0f} s, {os.cpu_count()} shared CPU cores. "
          "See the script's docstring.", "", "| " + " | ".join(head) + " |", "|---|---|" + "---:|" * (len(head) - 2)]
    summary = {}
    for case in args.cases:
        mine = [r for r in rows if r["case"] == case]
        summary[case] = {
            "label": _label(case), "solver": mine[0]["solver"],
            "frames_per_s": float(np.median([r["frames_per_s"] for r in mine])),
            "mean_steps": float(np.mean(mine[0]["steps"])), "mean_products": float(np.mean(mine[0]["products"])),
            "converged": mine[0]["converged"],
            "worst_mm": max(mine[0]["max_mm"]), "median_mm": float(np.median(mine[0]["max_mm"])),
            "over_0_1_mm": sum(g > 0.1 for g in mine[0]["max_mm"])}
    base = summary[args.cases[0]]
    for s in summary.values():
        md.append(f"| {s['label']} | {s['solver']} | "
                  f"{s['frames_per_s']:.0f} | {s['frames_per_s'] / base['frames_per_s']:.2f} | {s['mean_steps']:.1f} | "
                  f"{s['mean_steps'] / base['mean_steps']:.2f} | {s['mean_products']:.1f} | {s['converged']}/16 | {s['worst_mm']:.3f} | "
                  f"{s['median_mm']:.3f} | {s['over_0_1_mm']} |")
    md += ["", "Per round (frames/s, load average):", "", "| round | case | frames/s | load |", "|---:|---|---:|---:|"]
    md += [f"| {r['round']} | {_label(r['case'])} | {r['frames_per_s']:.0f} | {r['load_avg_1min']:.1f} |" for r in rows]
    text = "\n".join(md) + "\n"
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"{args.stem}.md").write_text(text)
    (args.out / f"{args.stem}.json").write_text(json.dumps({"command": command, "summary": summary, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
