"""What sets the solvers' iteration counts: each default term removed or reweighted in turn.

The default energy (`default_terms()`: Huber observation and prediction at λ1 = 0.2, symmetric
bone lengths at λ2 = 1, acceleration at 0.2, damping) is solved with the default L-BFGS and with
`GaussNewtonCG()` on three synthetic clips (`synth.kinect_like_demo`, seeds 0–2, mild / moderate /
severe, 300 frames in the 384-frame bucket), once per variant of the energy: without the
acceleration term, without the bone-length term, λ2 × 0.1 and × 10, λ_accel × 5, and a plain
sum of squares instead of the Huber loss. Reported per variant and clip: L-BFGS steps, and
Gauss–Newton's outer (Levenberg–Marquardt) steps, conjugate-gradient iterations and CG iterations
per step; and the warm solve times (best of `--repeats`, ms; noisy on a shared machine, the counts
are not). The counts say which coupling each solver's preconditioner leaves to the iterations:
L-BFGS's temporal change of variables does not see the bone tree, and Gauss–Newton's per-frame tree
preconditioner does not see the acceleration term's coupling of neighbouring frames.

Run: `python lab/solver_structure.py [--float64] [--repeats 3]` →
`lab/results/solver_structure.md/.json` (`solver_structure_float64.*` with `--float64`).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ["SKELJAX_CACHE_DIR"] = "off"
HERE = Path(__file__).resolve().parent
SEVERITIES = ("mild", "moderate", "severe")
FRAMES = 300


def variants():
    from skeljax import _energy as E
    from skeljax._config import default_terms

    base = default_terms()
    return {
        "default": base,
        "no acceleration term": tuple(t for t in base if not isinstance(t, E.AccelerationTerm)),
        "no bone-length term": tuple(t for t in base if not isinstance(t, E.SymmetricBoneLengthTerm)),
        "λ2 × 0.1": default_terms(lambda2=0.1),
        "λ2 × 10": default_terms(lambda2=10.0),
        "λ_accel × 5": default_terms(lambda_accel=1.0),
        "no Huber loss": default_terms(observation_scale=None),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--float64", action="store_true", help="solve in float64 (default float32, as the CLI)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", type=Path, default=HERE / "results")
    args = p.parse_args(argv)
    import jax

    if args.float64:
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    import skeljax
    from skeljax import synth
    from skeljax._refine import refine_arrays, solved_arrays
    from skeljax._solve import GaussNewtonCG

    dtype = jnp.float64 if args.float64 else jnp.float32
    clips = []
    for seed, severity in enumerate(SEVERITIES):
        _, noisy = synth.kinect_like_demo(seed=seed, severity=severity, seconds=FRAMES / 30 + 1)
        clips.append(noisy.clip.frames(slice(0, FRAMES)))
    topology = clips[0].topology
    arrays = [solved_arrays(c, dtype=dtype) for c in clips]
    config = skeljax.RefineConfig()

    def run(a, terms, solver):
        return refine_arrays(a, config.replace(terms=terms, solver=solver), topology).solution

    def best(f, *x):
        out = jax.block_until_ready(f(*x))
        times = []
        for _ in range(args.repeats):
            t = time.perf_counter()
            jax.block_until_ready(f(*x))
            times.append(time.perf_counter() - t)
        return out, 1e3 * min(times)

    started = time.perf_counter()
    rows = []
    for name, terms in variants().items():
        row = {"variant": name, "clips": []}
        for a, severity in zip(arrays, SEVERITIES):
            lb, lb_ms = best(run, a, terms, config.solver)
            gn, gn_ms = best(run, a, terms, GaussNewtonCG())
            row["clips"].append({
                "severity": severity, "lbfgs_steps": int(lb.steps), "lbfgs_ms": lb_ms, "lbfgs_converged": bool(lb.converged),
                "gn_steps": int(gn.steps), "gn_cg": int(gn.linear_steps), "gn_ms": gn_ms, "gn_converged": bool(gn.converged),
            })
        rows.append(row)
        print(name, " | ".join(f"{c['severity']}: L-BFGS {c['lbfgs_steps']} steps, GN {c['gn_steps']} / {c['gn_cg']} CG"
                               for c in row["clips"]), flush=True)
    wall = time.perf_counter() - started
    dt = "float64" if args.float64 else "float32"
    stem = "solver_structure" + ("_float64" if args.float64 else "")
    command = "python lab/solver_structure.py " + " ".join(argv if argv is not None else sys.argv[1:])
    args.out.mkdir(parents=True, exist_ok=True)
    meta = {"command": command.strip(), "dtype": dt, "frames": FRAMES, "padded": int(arrays[0].positions.shape[0]),
            "wall_s": wall, "load_avg": os.getloadavg(), "jax": jax.__version__, "machine": platform.platform()}
    (args.out / f"{stem}.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))

    md = ["# What sets the solvers' iteration counts", "", f"Command: `{meta['command']}`  ",
          f"{os.cpu_count()} shared CPU cores, {dt}, jax {jax.__version__}; wall time {wall:.0f} s; load average at the end "
          f"{meta['load_avg'][0]:.1f}. Three synthetic clips ({', '.join(SEVERITIES)}; {FRAMES} frames in the "
          f"{meta['padded']}-frame bucket); each row solves them with one variant of the default energy. "
          "`GN`: `GaussNewtonCG()`, outer steps / CG iterations (CG per step). Times: best of "
          f"{args.repeats} warm solves (ms; the counts are deterministic, the times are not). See the docstring of "
          "`lab/solver_structure.py`.", "",
          "| energy | L-BFGS steps | L-BFGS ms | GN steps / CG | GN CG per step | GN ms |", "|---|---|---|---|---|---|"]
    def cells(cs, fmt):
        return ", ".join(fmt(c) for c in cs)

    for row in rows:
        cs = row["clips"]
        md.append("| " + " | ".join([
            row["variant"],
            cells(cs, lambda c: str(c["lbfgs_steps"])),
            cells(cs, lambda c: f"{c['lbfgs_ms']:.0f}"),
            cells(cs, lambda c: f"{c['gn_steps']} / {c['gn_cg']}"),
            cells(cs, lambda c: f"{c['gn_cg'] / max(c['gn_steps'], 1):.1f}"),
            cells(cs, lambda c: f"{c['gn_ms']:.0f}"),
        ]) + " |")
    unconverged = [(r["variant"], c["severity"]) for r in rows for c in r["clips"] if not (c["lbfgs_converged"] and c["gn_converged"])]
    md += ["", "Every solve converged." if not unconverged else
           "Not converged: " + ", ".join(f"{v} ({s})" for v, s in unconverged) + "."]
    (args.out / f"{stem}.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
