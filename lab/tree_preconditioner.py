"""`GaussNewtonCG`'s tree preconditioner and whole solves: this tree beside a baseline tree.

Each round runs one subprocess per tree (this checkout's `skeljax`, then the baseline's, first on
`PYTHONPATH`), alternating, caches off, float32. A subprocess takes six clips of 120–300 frames
(`synth.kinect_like_demo`, seeds 0–5, severities mild/moderate/severe in turn, padded to their
default buckets) and measures, per clip: one application of `TreePreconditioner` (built by
`ResidualProblem.model` at the start; the mean of 50 applications inside one `fori_loop`, best
of 5 calls, ms) and the whole warm `solve` with `GaussNewtonCG()` (best of 3 calls, ms; its LM
steps and CG iterations).

Run: `python lab/tree_preconditioner.py --baseline DIR [--rounds 2]` (`DIR` holds a
`skeljax` package) → `lab/results/tree_preconditioner.md/.json`.
"""

from __future__ import annotations

import json
import os
import sys
import time

from _alternate import alternate, parse

LENGTHS = (120, 300, 180, 240, 150, 270)
SEVERITIES = ("mild", "moderate", "severe")


def case() -> dict:
    os.environ["SKELJAX_CACHE_DIR"] = "off"
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import numpy as np

    import skeljax
    from skeljax import synth
    from skeljax._refine import prepare, solved_arrays
    from skeljax._solve import GaussNewtonCG, ResidualProblem, solve

    def best(f, *args, repeats):
        jax.block_until_ready(f(*args))
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            jax.block_until_ready(f(*args))
            times.append(time.perf_counter() - t)
        return 1e3 * min(times)

    cfg = skeljax.RefineConfig()
    rows = []
    for seed, n in enumerate(LENGTHS):
        _, noisy = synth.kinect_like_demo(seed=seed, severity=SEVERITIES[seed % 3], seconds=n / 30 + 1)
        clip = noisy.clip.frames(slice(0, n))
        topo = clip.topology
        arrays = solved_arrays(clip, dtype=jnp.float32)
        p = eqx.filter_jit(lambda a, c: prepare(a, c, topo))(arrays, cfg)
        problem = eqx.filter_jit(lambda y0, data: ResidualProblem.build(cfg.terms, y0, data))(p.y0, p.data)
        dx = jnp.zeros_like(p.y0[0])
        pc = eqx.filter_jit(lambda pr, d: pr.model(d, jnp.asarray(1e-3, d.dtype))[0])(problem, dx)
        v = jnp.asarray(np.random.default_rng(seed).normal(size=dx.shape), jnp.float32)
        apply = eqx.filter_jit(lambda v, pc: jax.lax.fori_loop(0, 50, lambda i, u: pc(u) * 1e-3 + v, v))
        gn = eqx.filter_jit(lambda y0, data: solve(cfg.terms, y0, data, solver=GaussNewtonCG()))
        sol = gn(p.y0, p.data)
        rows.append({"frames": n, "padded": int(arrays.positions.shape[0]), "severity": SEVERITIES[seed % 3],
                     "apply_ms": best(apply, v, pc, repeats=5) / 50, "solve_ms": best(gn, p.y0, p.data, repeats=3),
                     "steps": int(sol.steps), "cg": int(sol.linear_steps)})
    return {"clips": rows, "skeljax": skeljax.__file__, "load_avg_1min": os.getloadavg()[0]}


def main(argv=None) -> int:
    args = parse(__doc__.splitlines()[0], argv, rounds=2)
    if args.case:
        print(json.dumps(case()))
        return 0
    import numpy as np

    runs = alternate(__file__, args.baseline, args.rounds, lambda r: "apply " + " ".join(
        f"{c['apply_ms']:.3f}" for c in r["clips"]) + " ms; solve " + " ".join(f"{c['solve_ms']:.0f}" for c in r["clips"])
        + f" ms; load {r['load_avg_1min']:.1f}")
    command = "python lab/tree_preconditioner.py " + " ".join(argv if argv is not None else sys.argv[1:])
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "tree_preconditioner.json").write_text(json.dumps({"runs": runs, "command": command}, indent=1))

    def med(tree, i, key):
        return float(np.median([r["clips"][i][key] for r in runs if r["tree"] == tree]))

    md = ["# Gauss–Newton's tree preconditioner beside a baseline tree", "", f"Command: `{command}`  ",
          f"{os.cpu_count()} shared CPU cores; alternating subprocesses, caches off, float32; medians over rounds (load "
          f"{min(r['load_avg_1min'] for r in runs):.1f}–{max(r['load_avg_1min'] for r in runs):.1f}). "
          "See the docstring of `lab/tree_preconditioner.py`. Steps and CG iterations differ where rounding "
          "changes the path.", "",
          "| frames (padded) | severity | apply ms baseline | this tree | ratio | GN solve ms baseline | this tree | ratio "
          "| LM steps / CG baseline | this tree |", "|---|---|---:|---:|---:|---:|---:|---:|---|---|"]
    clips = runs[0]["clips"]
    for i, c in enumerate(clips):
        ab, at = med("baseline", i, "apply_ms"), med("this tree", i, "apply_ms")
        sb, st = med("baseline", i, "solve_ms"), med("this tree", i, "solve_ms")
        md.append(f"| {c['frames']} ({c['padded']}) | {c['severity']} | {ab:.3f} | {at:.3f} | {at / ab:.2f} | {sb:.0f} | {st:.0f} | "
                  f"{st / sb:.2f} | {med('baseline', i, 'steps'):.0f} / {med('baseline', i, 'cg'):.0f} | "
                  f"{med('this tree', i, 'steps'):.0f} / {med('this tree', i, 'cg'):.0f} |")
    tb = sum(med("baseline", i, "solve_ms") for i in range(len(clips)))
    tt = sum(med("this tree", i, "solve_ms") for i in range(len(clips)))
    cb = sum(med("baseline", i, "cg") for i in range(len(clips)))
    ct = sum(med("this tree", i, "cg") for i in range(len(clips)))
    md += ["", f"All six solves: {tt:.0f} ms against {tb:.0f} ms ({tt / tb:.2f}×); per CG iteration {tt / ct:.3f} against "
               f"{tb / cb:.3f} ms ({(tt / ct) / (tb / cb):.2f}×)."]
    (args.out / "tree_preconditioner.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
