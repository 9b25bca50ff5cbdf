"""Where the default solve's time goes, and the throughput it could reach with ideal parts (float32).

Issue 9 asks for ≥ 20 000 frames/s of warm `refine_batch` on this 2-core CPU (120–300-frame
clips, ≤ 0.1 mm from the optimum). This script measures what bounds it, on `speed.py`'s 16 batch
clips (`kinect_like_demo`, 120–300 frames, seed 0, as `solver_gap.py` and `line_search.py`), each
prepared at its default bucket length and solved by the default `solve` (`ResolvedLBFGS` and its
Newton finish), one compiled program per bucket:

- `solve ms`: one warm solve (best of `--repeats`), with and without the finish (`newton_steps=0`);
- `steps`, `products`: L-BFGS steps (one energy evaluation each here: optimistix linearises the
  objective once per step, and the unit step is accepted) and the finish's Hessian–vector products;
- `eval ms`: one value-and-gradient of the objective L-BFGS minimises (preconditioned, lengths
  eliminated), timed inside a jitted loop of 50 (the fastest of its bucket's clips); `hvp ms`
  likewise for one Hessian–vector product (the gradient linearised once, as the finish does);
- `step overhead ms`: `(solve without finish − steps · eval) / steps`, the rest of an L-BFGS step
  (two-loop recursion over the history, line search, termination tests, state);
- `compile s`: per bucket, compiling the preparation and the solve programs cold (as the program
  store compiles them);
- `oracle steps`: the default solve started from its own answer plus 1 mm of white noise (std per
  coordinate, real frames), i.e. how many steps convergence itself costs from next to the answer.

Ceilings (frames/s, pooled: all frames over the summed times of one core, then × 2 as if two cores
scaled perfectly, which they do not: compare the measured `refine_batch` row):

- `measured`: the solves as they are;
- `free L-BFGS`: the same steps with zero step overhead, each one evaluation, plus the finish's
  Hessian–vector products alone (its CG vector work free too); and without the finish;
- `oracle start`: the measured solve from 1 mm of the answer;
- `oracle start, free L-BFGS`: its steps at one evaluation each, plus its finish's products;
- `oracle start, free L-BFGS, no finish`: its evaluations alone (misses the float32 accuracy goal:
  without the finish the float32 line search stops up to 1.2 mm from the optimum).

Run: `python lab/speed_ceiling.py [--repeats 3]` → `lab/results/speed_ceiling.md/.json`.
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
os.environ["SKELJAX_PROGRAM_CACHE"] = "off"
os.environ["SKELJAX_CACHE_DIR"] = "off"
HERE = Path(__file__).resolve().parent
LOOP = 50
GOAL = 20_000


def _clips():
    sys.path.insert(0, str(HERE))
    from solver_gap import _clips as clips

    return clips()


def _best(call, repeats: int) -> float:
    import jax

    jax.block_until_ready(call())
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(call())
        times.append(time.perf_counter() - start)
    return min(times)


def _per_call(make, w, args):
    """A timer: `timer(w, args, repeats)` is the ms of one call of `make(w, args)` (a function of an
    array like `w`, built once per run: a linearisation is made once, as the finish makes it), in a
    jitted loop of `LOOP` dependent calls."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    def run(w, args):
        fn = make(w, args)

        def body(_, carry):
            w, acc = carry
            g = fn(w)
            return w + 1e-12 * g, acc + jnp.sum(g)

        return jax.lax.fori_loop(0, LOOP, body, (w, jnp.zeros((), w.dtype)))

    compiled = eqx.filter_jit(run).lower(w, args).compile()
    return lambda w, args, repeats: 1e3 * _best(lambda: compiled(w, args), repeats) / LOOP


def _compiled(p: dict, name: str, fn, *args):
    import equinox as eqx

    from skeljax._programs import compiler_options

    start = time.perf_counter()
    compiled = eqx.filter_jit(fn).lower(*args).compile(compiler_options=compiler_options())
    p["compile_s"][name] = time.perf_counter() - start
    return compiled


def measure(repeats: int) -> dict:
    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import numpy as np

    import skeljax
    from skeljax import _solve as S
    from skeljax._host import refine_length
    from skeljax._refine import pad_clips, prepare

    clips = _clips()
    config = skeljax.RefineConfig()
    terms = config.terms
    plain = S.ResolvedLBFGS(rtol=config.solver.rtol, atol=config.solver.atol, newton_steps=0)
    rng = np.random.default_rng(0)
    programs: dict[int, dict] = {}
    rows = []
    for i, clip in enumerate(clips):
        length = refine_length(clip.n_frames)
        topo = clip.topology
        arrays = jax.tree.map(lambda a: a[0] if getattr(a, "ndim", 0) else a, pad_clips([clip], length))
        if length not in programs:
            # Compiled as the program store compiles (XLA:CPU's older fusion emitters), timed.
            programs[length] = p = {"compile_s": {}}
            p["prepare"] = _compiled(p, "prepare", lambda a, c: prepare(a, c, topo), arrays, config)
            prep = p["prepare"](arrays, config)
            y0, data = prep.y0, prep.data
            for name, key, solver in (("solve", "solve", config.solver), ("solve without finish", "plain", plain)):
                p[key] = _compiled(p, name, lambda y, d, s=solver: S.solve(terms, y, d, solver=s, max_steps=config.max_steps), y0, data)
            p["args"] = eqx.filter_jit(lambda y, d: S._normalised((terms, d, y, S.preconditioner(terms, y, d))))
        p = programs[length]
        prep = p["prepare"](arrays, config)
        y0, data = prep.y0, prep.data
        out = p["solve"](y0, data)
        out_plain = p["plain"](y0, data)
        t_solve = _best(lambda: p["solve"](y0, data), repeats)
        t_plain = _best(lambda: p["plain"](y0, data), repeats)
        mask = np.asarray(data.frame_mask)[:, None, None]
        start = np.asarray(out.y[0]) + 1e-3 * rng.standard_normal(out.y[0].shape) * mask
        y_oracle = (jnp.asarray(start, y0[0].dtype), y0[1])
        oracle = p["solve"](y_oracle, data)
        oracle_plain = p["plain"](y_oracle, data)
        t_oracle = _best(lambda: p["solve"](y_oracle, data), repeats)
        t_oracle_plain = _best(lambda: p["plain"](y_oracle, data), repeats)
        kargs = p["args"](y0, data)
        w = jnp.full_like(y0[0], 1e-4)
        if "eval" not in p:
            grad = jax.grad(S._normalised_energy)
            p["eval"] = _per_call(lambda _, a: lambda u: grad(u, a), w, kargs)
            p["hvp"] = _per_call(lambda u, a: jax.linearize(lambda v: grad(v, a), u)[1], w, kargs)
        # Every clip times its bucket's evaluation again; the bucket's fastest time is used (the
        # machine is shared: the least disturbed run is nearest what the evaluation costs).
        p.setdefault("eval_ms", []).append(p["eval"](w, kargs, repeats))
        p.setdefault("hvp_ms", []).append(p["hvp"](w, kargs, repeats))
        steps, plain_steps = int(out.steps), int(out_plain.steps)
        row = {
            "clip": i, "frames": clip.n_frames, "bucket": length,
            "solve_ms": 1e3 * t_solve, "no_finish_ms": 1e3 * t_plain,
            "steps": steps, "lbfgs_steps": plain_steps, "products": int(out.linear_steps),
            "finish_ms": 1e3 * (t_solve - t_plain),
            "oracle_ms": 1e3 * t_oracle, "oracle_no_finish_ms": 1e3 * t_oracle_plain,
            "oracle_steps": int(oracle_plain.steps), "oracle_products": int(oracle.linear_steps),
            "converged": bool(out.converged), "oracle_converged": bool(oracle.converged),
            "oracle_mm": 1e3 * float(np.max(np.linalg.norm((np.asarray(oracle.y[0]) - np.asarray(out.y[0])) * mask, axis=-1))),
        }
        rows.append(row)
        print(f"clip {i:2d} {clip.n_frames:3d} frames ({length}): {row['solve_ms']:6.1f} ms, {steps} steps + "
              f"{row['products']} products; oracle {row['oracle_steps']} steps", flush=True)
    for row in rows:
        p = programs[row["bucket"]]
        row["eval_ms"], row["hvp_ms"] = min(p["eval_ms"]), min(p["hvp_ms"])
        row["step_overhead_ms"] = (row["no_finish_ms"] - row["lbfgs_steps"] * row["eval_ms"]) / max(row["lbfgs_steps"], 1)
    # What a user gets: warm refine_batch of the 16 clips (one call that compiles first).
    skeljax.refine_batch(clips, config)
    t_batch = _best(lambda: skeljax.refine_batch(clips, config), repeats)
    compile_s = {length: p["compile_s"] for length, p in programs.items()}
    return {"rows": rows, "batch_s": t_batch, "compile_s": compile_s}


def _ceilings(rows: list[dict], batch_s: float) -> list[tuple[str, float]]:
    frames = sum(r["frames"] for r in rows)

    def rate(ms: float) -> float:  # two cores, perfect scaling
        return 2 * frames / (ms / 1e3)

    def finish(r, kind):  # its Hessian–vector products alone (free CG)
        return (r["products"] if kind == "default" else r["oracle_products"]) * r["hvp_ms"]

    return [
        ("measured: warm `refine_batch` (2 threads, prepare and unpacking included)", frames / batch_s),
        ("measured solves", rate(sum(r["solve_ms"] for r in rows))),
        ("free L-BFGS (steps × one evaluation, plus the finish)",
         rate(sum(r["lbfgs_steps"] * r["eval_ms"] + finish(r, "default") for r in rows))),
        ("free L-BFGS, no finish (misses the accuracy goal)", rate(sum(r["lbfgs_steps"] * r["eval_ms"] for r in rows))),
        ("oracle start (1 mm from the answer), measured", rate(sum(r["oracle_ms"] for r in rows))),
        ("oracle start, free L-BFGS", rate(sum(r["oracle_steps"] * r["eval_ms"] + finish(r, "oracle") for r in rows))),
        ("oracle start, free L-BFGS, no finish (misses the accuracy goal)",
         rate(sum(r["oracle_steps"] * r["eval_ms"] for r in rows))),
    ]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", type=Path, default=HERE / "results")
    args = p.parse_args(argv)
    import jax
    import numpy as np

    start = time.perf_counter()
    result = measure(args.repeats)
    rows = result["rows"]
    ceilings = _ceilings(rows, result["batch_s"])
    load = os.getloadavg()
    command = "python lab/speed_ceiling.py " + " ".join(argv if argv is not None else sys.argv[1:])
    md = [
        "# Where the default solve's time goes, and what ideal parts would give (float32)", "",
        f"Command: `{command}`  ",
        f"{os.cpu_count()} shared CPU cores, {platform.platform()}, jax {jax.__version__}; wall time "
        f"{time.perf_counter() - start:.0f} s; load average at the end {load[0]:.1f}, {load[1]:.1f}, {load[2]:.1f}. "
        "Times are warm, best of the repeats; steps and products are deterministic. See the script's docstring.", "",
        "| clip | frames (bucket) | solve ms | L-BFGS steps | products | eval ms | step overhead ms | hvp ms | finish ms "
        "| oracle steps | oracle products | oracle solve ms |",
        "|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        md.append(f"| {r['clip']} | {r['frames']} ({r['bucket']}) | {r['solve_ms']:.1f} | {r['lbfgs_steps']} | {r['products']} | "
                  f"{r['eval_ms']:.3f} | {r['step_overhead_ms']:.3f} | {r['hvp_ms']:.3f} | {r['finish_ms']:.1f} | "
                  f"{r['oracle_steps']} | {r['oracle_products']} | {r['oracle_ms']:.1f} |")
    total = sum(r["solve_ms"] for r in rows)
    evals = sum(r["lbfgs_steps"] * r["eval_ms"] for r in rows)
    over = sum(r["lbfgs_steps"] * r["step_overhead_ms"] for r in rows)
    fin = sum(r["finish_ms"] for r in rows)
    md += ["", f"Of the {total:.0f} ms of the 16 solves: L-BFGS's evaluations {evals:.0f} ms ({100 * evals / total:.0f} %), "
           f"the rest of its steps {over:.0f} ms ({100 * over / total:.0f} %), the Newton finish {fin:.0f} ms "
           f"({100 * fin / total:.0f} %). Median over clips: {np.median([r['lbfgs_steps'] for r in rows]):.0f} L-BFGS steps "
           f"from the initial guess, {np.median([r['oracle_steps'] for r in rows]):.0f} from 1 mm of the answer "
           f"(all {sum(r['oracle_converged'] for r in rows)}/16 converged, within "
           f"{max(r['oracle_mm'] for r in rows):.3f} mm of the first answer).", "",
           f"| ceiling | frames/s | / the goal ({GOAL}) |", "|---|---:|---:|"]
    md += [f"| {name} | {value:.0f} | {value / GOAL:.2f} |" for name, value in ceilings]
    md += ["", "Compiling each bucket's programs (s, cold: JAX's cache and the program store off; the refinement "
           "program that `refine` compiles holds the preparation and the solve together):", "",
           "| bucket | prepare | solve | solve without finish |", "|---:|---:|---:|---:|"]
    md += [f"| {length} | {c['prepare']:.1f} | {c['solve']:.1f} | {c['solve without finish']:.1f} |"
           for length, c in sorted(result["compile_s"].items())]
    text = "\n".join(md) + "\n"
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "speed_ceiling.md").write_text(text)
    (args.out / "speed_ceiling.json").write_text(json.dumps(
        {"command": command, "rows": rows, "batch_s": result["batch_s"], "ceilings": dict(ceilings),
         "compile_s": result["compile_s"], "load": load}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
