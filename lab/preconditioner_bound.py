"""How many L-BFGS steps a perfect preconditioner would save: a bound for issue 9's solver goal.

The default solver is L-BFGS on preconditioned offsets (`skeljax._solve.preconditioner`: a
tridiagonal temporal factor per joint and coordinate). Its steps cost about one value and
gradient each, so its speed is steps × evaluation cost. This script measures the first factor's
floor: on short clips whose full Hessian fits in memory, L-BFGS (the same tolerances, float64) runs
on the offsets `x = x0 + L⁻ᵀ z`, `L` the Cholesky factor of the exact Hessian of the reduced
energy (lengths eliminated, as the solvers see it) **at the optimum**: the best linear change of
variables there is, built from knowledge no solver has at the start, at a cost no solver could pay.

Per clip (`synth.kinect_like_demo`, moderate, seeds 0…, `--frames` frames, unpadded, 21 joints):
the Hessian's extreme eigenvalues at the start `x0` and at the optimum (float64 Gauss–Newton to
1e-11 m), the steps of today's L-BFGS, of L-BFGS with the exact-Hessian factor, and of
Gauss–Newton, and each result's largest joint distance to the optimum (mm).

Run: `python lab/preconditioner_bound.py [--frames 40] [--clips 4]`
→ `lab/results/preconditioner_bound.md/.json`.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("SKELJAX_CACHE_DIR", "off")
HERE = Path(__file__).resolve().parent


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=40, help="clip length (the Hessian is (75·frames)² entries)")
    p.add_argument("--clips", type=int, default=4)
    p.add_argument("--out", type=Path, default=HERE / "results")
    args = p.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np
    import optimistix as optx

    import skeljax
    from skeljax import synth
    from skeljax._refine import clip_arrays
    from skeljax._solve import GaussNewtonCG, _offset_energy, solve

    config = skeljax.RefineConfig()
    t_start = time.perf_counter()
    rows = []
    for seed in range(args.clips):
        clip = synth.kinect_like_demo(seed=seed, seconds=args.frames / 30.0)[1].clip.frames(slice(0, args.frames))
        prepared = jax.jit(lambda a, topology=clip.topology: skeljax.prepare(a, config, topology))(
            clip_arrays(clip, dtype="float64"))
        terms, data, y0 = config.terms, prepared.data, prepared.y0
        shape = y0[0].shape
        n = int(np.prod(shape))

        def f(v):
            return _offset_energy(v.reshape(shape), (terms, data, y0))

        optimum = jax.jit(lambda y0, d: solve(terms, y0, d, solver=GaussNewtonCG(rtol=0.0, atol=1e-11, cg_rtol=1e-8,
                                                                                 cg_max_steps=1000), max_steps=500))(y0, data)
        x_opt = (optimum.y[0] - y0[0]).reshape(-1)
        hessian = jax.jit(jax.hessian(f))
        eig_start = np.linalg.eigvalsh(np.asarray(hessian(jnp.zeros(n))))
        h_opt = hessian(x_opt)
        eig_opt = np.linalg.eigvalsh(np.asarray(h_opt))
        factor = jnp.linalg.cholesky(h_opt)
        change = jax.scipy.linalg.solve_triangular(factor, jnp.eye(n), lower=True).T  # L⁻ᵀ

        bound = optx.minimise(lambda z, _: f(change @ z), optx.LBFGS(rtol=1e-6, atol=1e-6), jnp.zeros(n),
                              max_steps=3000, throw=False)
        current = jax.jit(lambda y0, d: solve(terms, y0, d))(y0, data)

        def mm(x):
            return 1e3 * float(jnp.max(jnp.linalg.norm(x.reshape(shape) - x_opt.reshape(shape), axis=-1)))

        row = {
            "seed": seed, "frames": args.frames, "unknowns": n,
            "eig_start_min": float(eig_start.min()), "eig_start_max": float(eig_start.max()),
            "eig_opt_min": float(eig_opt.min()), "eig_opt_max": float(eig_opt.max()),
            "lbfgs_steps": int(current.steps), "lbfgs_mm": mm(current.y[0] - y0[0]),
            "bound_steps": int(bound.stats["num_steps"]), "bound_mm": mm(change @ bound.value),
            "gauss_newton_steps": int(optimum.steps),
        }
        rows.append(row)
        print(json.dumps(row), flush=True)

    wall = time.perf_counter() - t_start
    meta = {"command": "python lab/preconditioner_bound.py " + " ".join(argv if argv is not None else sys.argv[1:]),
            "wall_s": wall, "jax": jax.__version__, "load_average": os.getloadavg()}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "preconditioner_bound.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    ratio = [r["lbfgs_steps"] / r["bound_steps"] for r in rows]
    lines = [
        "# L-BFGS steps with a perfect preconditioner (a bound)",
        "",
        f"Command: `{meta['command'].strip()}`  ",
        f"Wall time {wall:.0f} s on 2 shared CPU cores; jax {jax.__version__}, float64, the default configuration. "
        "`exact-Hessian L-BFGS`: L-BFGS (rtol = atol = 1e-6, as the default) on `x = x0 + L⁻ᵀz`, `L` the Cholesky "
        "factor of the reduced energy's Hessian at the optimum. `mm`: the largest joint distance to the optimum "
        "(Gauss–Newton, atol 1e-11 m). See the script's docstring.",
        "",
        "| clip | unknowns | Hessian eigenvalues at x0 | at the optimum | L-BFGS steps (mm) | exact-Hessian L-BFGS steps (mm) | "
        "Gauss–Newton steps | L-BFGS / bound |",
        "|---:|---:|---|---|---:|---:|---:|---:|",
    ]
    for r, q in zip(rows, ratio):
        lines.append(
            f"| {r['seed']} | {r['unknowns']} | {r['eig_start_min']:.3g} … {r['eig_start_max']:.3g} | "
            f"{r['eig_opt_min']:.3g} … {r['eig_opt_max']:.3g} | {r['lbfgs_steps']} ({r['lbfgs_mm']:.4f}) | "
            f"{r['bound_steps']} ({r['bound_mm']:.4f}) | {r['gauss_newton_steps']} | {q:.1f} |")
    lines += ["", f"Today's L-BFGS takes {min(ratio):.1f}–{max(ratio):.1f}× the steps of the bound."]
    (args.out / "preconditioner_bound.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
