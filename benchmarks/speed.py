"""Speed: skeljax's solvers against SciPy L-BFGS-B on the same energy, and the baseline filters.

Clips: `synth.demo_motion(seconds=n / 30)` placed in camera (`place_in_camera`, 2.5 m), corrupted
with the `"moderate"` severity, seed 0; `n` = 90 (the only size dense BFGS accepts: it refuses more
than 6000 unknowns), 300, 1000, 3000 frames (10 000 with `--long`).

Every case runs in its own subprocess, so that its peak memory is its own: `peak_rss_mb` is the
process's resident-set high-water mark (`getrusage(RUSAGE_SELF).ru_maxrss`) at the end minus the
resident set just before the first compilation (after imports and making the clip), i.e. what
compiling and running the case added (XLA's buffers included, which tracemalloc does not see).

- **skeljax** (`solver` ∈ lbfgs, bfgs, nonlinear_cg; float32 or float64): `refine` with
  `RefineConfig(solver=...)` (default configuration otherwise). `compile_s` = first call − the
  median warm call; `run_s` = median warm call (`--repeats`); `fps` = frames / `run_s`.
- **scipy L-BFGS-B** (float64): what a researcher would write — `skeljax.prepare` on the same clip,
  then `scipy.optimize.minimize(method="L-BFGS-B", jac=True)` on the flattened unknowns
  (joints and bone lengths) with `jax.jit(jax.value_and_grad(energy))` (no preconditioning),
  `maxiter=20000`, SciPy's default tolerances. `run_s` excludes the `prepare` and the compilation
  (one warm-up call); `energy_final` and `max_diff_mm` (largest joint distance to skeljax lbfgs
  float64's result) tell whether it reached the same minimum.
- **filters**: every `skeljax.baselines` filter with its defaults, on the same positions (numpy).

Ratios: `run_s / run_s(skeljax lbfgs float64)` for the same clip.

- **optimum**: skeljax `GaussNewtonCG(atol=1e-11, cg_rtol=1e-6)` in float64, the converged optimum
  (`max mm to optimum`: every row's largest joint distance to it; the issue's goal is ≤ 0.1 mm in float32).
- **batch** (`--batch-clips N`, default 16): warm `refine_batch` (default strategy) of N
  `kinect_like_demo` clips of 120–300 frames in float32 with `lbfgs` and with `gauss_newton`, one
  process, interleaved repeats (best warm time reported), and the largest joint distance between the
  two solvers' results.

Run: `python benchmarks/speed.py [--long] [--sizes 300 1000] [--repeats 2] [--solvers lbfgs gauss_newton]
[--batch-clips 16] [--out benchmarks/results]`.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
# Every case compiles afresh (its "compile s" column): no program store or JAX cache from an earlier run.
os.environ.setdefault("SKELJAX_CACHE_DIR", "off")
os.environ.setdefault("SKELJAX_PROGRAM_CACHE", "off")

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

SOLVERS = ("lbfgs", "bfgs", "nonlinear_cg", "gauss_newton")
DTYPES = ("float64", "float32")
MAX_DENSE_UNKNOWNS = 6000


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _maxrss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux


def make_clip(n_frames: int):
    from skeljax import synth

    clean = synth.place_in_camera(synth.demo_motion(seconds=n_frames / 30.0, fps=30.0, seed=0), distance=2.5)
    clean = clean.frames(slice(0, n_frames))
    return clean, synth.corrupt(clean, "moderate", seed=0).clip


def run_case(case: dict) -> dict:
    """One case, in this process (called in a subprocess by `main`)."""
    import jax

    jax.config.update("jax_enable_x64", case.get("dtype", "float64") == "float64")
    import numpy as np

    import skeljax

    if case["kind"] == "batch":
        return _batch_case(case)
    n = case["frames"]
    clean, noisy = make_clip(n)
    out = dict(case)
    if case["kind"] == "filters":
        from skeljax import baselines

        for name, fn in baselines.BASELINES.items():
            fn(noisy.positions[:10], 30.0)  # imports
            times = []
            for _ in range(case["repeats"]):
                t = time.perf_counter()
                fn(noisy.positions, 30.0)
                times.append(time.perf_counter() - t)
            out[name] = {"run_s": float(np.median(times)), "fps": n / float(np.median(times))}
        return out
    rss0 = _rss_mb()
    if case["kind"] == "skeljax":
        if case["solver"] == "optimum":  # the converged float64 optimum every row is compared with
            config = skeljax.RefineConfig(solver=skeljax.GaussNewtonCG(rtol=0.0, atol=1e-11, cg_rtol=1e-6,
                                                                        cg_max_steps=500))
        else:
            config = skeljax.RefineConfig(solver=case["solver"])
        t = time.perf_counter()
        r = skeljax.refine(noisy, config)
        first = time.perf_counter() - t
        times = []
        for _ in range(case["repeats"]):
            r = skeljax.refine(noisy, config)
            times.append(r.seconds)
        run_s = float(np.median(times))
        out.update(compile_s=max(first - run_s, 0.0), run_s=run_s, fps=n / run_s, steps=r.steps,
                   linear_steps=int(r.linear_steps),
                   converged=r.converged, energy_final=r.energy_final,
                   mpjpe_mm=1e3 * float(np.nanmean(np.linalg.norm(r.positions - clean.positions, axis=-1))))
        if case.get("save"):
            np.save(case["save"], r.positions)
        if case.get("compare") and os.path.exists(case["compare"]):
            out["max_diff_mm"] = 1e3 * float(np.max(np.linalg.norm(r.positions - np.load(case["compare"]), axis=-1)))
        if case.get("optimum") and os.path.exists(case["optimum"]):
            out["optimum_mm"] = 1e3 * float(np.max(np.linalg.norm(r.positions - np.load(case["optimum"]), axis=-1)))
    elif case["kind"] == "scipy":
        import jax.numpy as jnp
        import scipy.optimize
        from jax.flatten_util import ravel_pytree

        config = skeljax.RefineConfig()
        # config holds arrays: close over it instead of passing it static.
        prep = jax.jit(lambda a: skeljax.prepare(a, config, noisy.topology))
        p = jax.block_until_ready(prep(skeljax.ClipArrays.from_clip(noisy)))
        flat0, unravel = ravel_pytree(p.y0)
        data, terms = p.data, config.terms
        value_and_grad = jax.jit(jax.value_and_grad(lambda flat: skeljax.energy(terms, unravel(flat), data)))

        def fun(x):
            v, g = value_and_grad(jnp.asarray(x))
            return float(v), np.asarray(g, dtype=np.float64)

        t = time.perf_counter()
        fun(np.asarray(flat0))
        compile_s = time.perf_counter() - t
        t = time.perf_counter()
        res = scipy.optimize.minimize(fun, np.asarray(flat0, dtype=np.float64), jac=True, method="L-BFGS-B",
                                      options={"maxiter": 20000, "maxfun": 40000})
        run_s = time.perf_counter() - t
        joints = np.asarray(unravel(jnp.asarray(res.x))[0])
        out.update(compile_s=compile_s, run_s=run_s, fps=n / run_s, steps=int(res.nit), evaluations=int(res.nfev),
                   converged=bool(res.success), message=str(res.message), energy_final=float(res.fun),
                   mpjpe_mm=1e3 * float(np.nanmean(np.linalg.norm(joints - clean.positions, axis=-1))))
        if case.get("compare") and os.path.exists(case["compare"]):
            ref = np.load(case["compare"])
            out["max_diff_mm"] = 1e3 * float(np.max(np.linalg.norm(joints - ref, axis=-1)))
        if case.get("optimum") and os.path.exists(case["optimum"]):
            out["optimum_mm"] = 1e3 * float(np.max(np.linalg.norm(joints - np.load(case["optimum"]), axis=-1)))
    out["peak_rss_mb"] = _maxrss_mb() - rss0
    return out


def _batch_case(case: dict) -> dict:
    """Warm `refine_batch` (default strategy) of the same clips per solver, interleaved repeats."""
    import numpy as np

    import skeljax
    from skeljax import synth

    rng = np.random.default_rng(case.get("seed", 0))
    lengths = rng.integers(case["min_frames"], case["max_frames"] + 1, size=case["clips"])
    clips = [synth.kinect_like_demo(seed=i, seconds=int(n) / 30.0)[1].clip for i, n in enumerate(lengths)]
    clips = [c.frames(slice(0, int(n))) for c, n in zip(clips, lengths)]
    frames = int(sum(c.n_frames for c in clips))
    configs = {name: skeljax.RefineConfig(solver=name) for name in case["solvers"]}
    out = dict(case, frames=frames, lengths=[int(n) for n in lengths], rows={})
    results = {}
    for name, config in configs.items():
        t = time.perf_counter()
        skeljax.refine_batch(clips, config)
        out["rows"][name] = {"cold_s": time.perf_counter() - t, "warm_s": []}
    for _ in range(case["repeats"]):
        for name, config in configs.items():
            t = time.perf_counter()
            results[name] = skeljax.refine_batch(clips, config)
            out["rows"][name]["warm_s"].append(time.perf_counter() - t)
    first = case["solvers"][0]
    for name, row in out["rows"].items():
        rs = results[name]
        row["best_warm_s"] = min(row["warm_s"])
        row["fps"] = frames / row["best_warm_s"]
        row["steps_mean"] = float(np.mean([r.steps for r in rs]))
        row["converged"] = int(sum(bool(r.converged) for r in rs))
        row[f"max_mm_to_{first}"] = 1e3 * max(
            float(np.max(np.linalg.norm(a.positions - b.positions, axis=-1))) for a, b in zip(rs, results[first]))
    return out


def format_batch(r: dict, markdown: bool = False) -> str:
    first = r["solvers"][0]
    head = ("solver", "cold s", "warm s (best)", "frames/s", f"× {first}", "steps mean", "converged",
            f"max mm to {first}")
    base = r["rows"][first]["best_warm_s"]
    title = (f"warm refine_batch, {r['clips']} clips of {r['min_frames']}–{r['max_frames']} frames "
             f"({r['frames']} frames), {r['dtype']}, {r['repeats']} interleaved repeats")
    lines = [f"### {title}" if markdown else title, ""]
    if markdown:
        lines += ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    else:
        lines.append("".join(f"{h:>16}" if i else f"{h:<16}" for i, h in enumerate(head)))
    for name, v in r["rows"].items():
        cells = [name, f"{v['cold_s']:.1f}", f"{v['best_warm_s']:.2f}", f"{v['fps']:.0f}", f"{base / v['best_warm_s']:.2f}",
                 f"{v['steps_mean']:.1f}", f"{v['converged']}/{r['clips']}", f"{v[f'max_mm_to_{first}']:.3f}"]
        lines.append("| " + " | ".join(cells) + " |" if markdown else
                     "".join(f"{c:>16}" if i else f"{c:<16}" for i, c in enumerate(cells)))
    return "\n".join(lines + [""])


def _subprocess(case: dict, timeout: float) -> dict:
    cmd = [sys.executable, __file__, "--case", json.dumps(case)]
    t = time.perf_counter()
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return dict(case, error=f"timed out after {timeout:.0f} s")
    if proc.returncode != 0:
        return dict(case, error=proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else f"rc {proc.returncode}")
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    out["process_s"] = time.perf_counter() - t
    return out


def cases(sizes, repeats: int, tmp: Path, filters: bool = True, solvers=SOLVERS) -> list[dict]:
    out = []
    for n in sizes:
        ref = str(tmp / f"lbfgs64_{n}.npy")
        optimum = str(tmp / f"optimum_{n}.npy")
        out.append({"kind": "skeljax", "frames": n, "solver": "optimum", "dtype": "float64", "repeats": 1, "save": optimum})
        for dtype in DTYPES:
            for solver in solvers:
                if solver == "bfgs" and n * 21 * 3 > MAX_DENSE_UNKNOWNS:
                    continue
                c = dict(kind="skeljax", frames=n, solver=solver, dtype=dtype, repeats=repeats if n <= 1000 else 1,
                         optimum=optimum)
                if solver == "lbfgs" and dtype == "float64":
                    c["save"] = ref
                else:
                    c["compare"] = ref
                out.append(c)
        out.append(dict(kind="scipy", frames=n, solver="scipy L-BFGS-B", dtype="float64", compare=ref, optimum=optimum))
        if filters:
            out.append(dict(kind="filters", frames=n, dtype="float64", repeats=3))
    return out


def label(c: dict) -> str:
    if c["kind"] == "skeljax":
        if c["solver"] == "optimum":
            return "optimum (gauss_newton, atol 1e-11) float64"
        return f"skeljax {c['solver']} {c['dtype']}"
    return c["solver"]


def format_tables(results: list[dict], markdown: bool = False) -> str:
    lines = []
    results = [r for r in results if r.get("kind") != "batch"]
    sizes = sorted({r["frames"] for r in results})
    for n in sizes:
        rows = [r for r in results if r["frames"] == n]
        base = next((r for r in rows if r["kind"] == "skeljax" and r["solver"] == "lbfgs" and r["dtype"] == "float64"
                     and "run_s" in r), None)
        head = ("case", "compile s", "run s", "frames/s", "× lbfgs64", "steps", "CG", "peak MB", "energy", "MPJPE mm",
                "max mm to lbfgs64", "max mm to optimum")
        if markdown:
            lines += [f"### {n} frames", "", "| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
        else:
            lines += [f"{n} frames", "".join(f"{h:>14}" if i else f"{h:<30}" for i, h in enumerate(head))]
        for r in rows:
            if r["kind"] == "filters":
                entries = [(f"filter {k}", v) for k, v in r.items() if isinstance(v, dict)]
            else:
                entries = [(label(r), r)]
            for name, v in entries:
                if "error" in v:
                    cells = [name, v["error"]] + [""] * (len(head) - 2)
                else:
                    ratio = v["run_s"] / base["run_s"] if base else float("nan")
                    conv = "" if v.get("converged", True) else " (not converged)"
                    cells = [name, f"{v.get('compile_s', 0):.2f}", f"{v['run_s']:.3f}", f"{v['fps']:.0f}",
                             f"{ratio:.2f}", f"{v.get('steps', '')}{conv}", f"{v['linear_steps']}" if v.get("linear_steps") else "",
                             f"{v['peak_rss_mb']:.0f}" if "peak_rss_mb" in v else "",
                             f"{v['energy_final']:.6g}" if "energy_final" in v else "",
                             f"{v['mpjpe_mm']:.2f}" if "mpjpe_mm" in v else "",
                             f"{v['max_diff_mm']:.3f}" if "max_diff_mm" in v else "",
                             f"{v['optimum_mm']:.4f}" if "optimum_mm" in v else ""]
                if markdown:
                    lines.append("| " + " | ".join(cells) + " |")
                else:
                    lines.append("".join(f"{c:>14}" if i else f"{c:<30}" for i, c in enumerate(cells)))
        lines.append("")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--case", help=argparse.SUPPRESS)
    p.add_argument("--sizes", type=int, nargs="*", default=[90, 300, 1000, 3000])
    p.add_argument("--long", action="store_true", help="add 10 000 frames")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--timeout", type=float, default=900.0, help="per case, seconds")
    p.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results")
    p.add_argument("--no-write", action="store_true")
    p.add_argument("--quick", action="store_true", help="300 frames only, 1 repeat, no filters")
    p.add_argument("--solvers", nargs="*", default=list(SOLVERS), help="skeljax solvers (names of --solver)")
    p.add_argument("--batch-clips", type=int, default=16, help="clips of 120–300 frames for the warm refine_batch "
                   "comparison (float32, lbfgs against gauss_newton); 0: skip it")
    args = p.parse_args(argv)
    if args.case:
        print(json.dumps(run_case(json.loads(args.case))))
        return 0
    import importlib.metadata
    import platform
    import tempfile

    sizes = list(args.sizes) + ([10000] if args.long else [])
    if args.quick:
        sizes, args.repeats = [300], 1
    t0 = time.perf_counter()
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        todo = cases(sizes, args.repeats, Path(tmp), filters=not args.quick, solvers=args.solvers)
        if args.batch_clips:
            todo.append({"kind": "batch", "dtype": "float32", "clips": args.batch_clips, "min_frames": 120,
                         "max_frames": 300, "solvers": ["lbfgs", "gauss_newton"], "repeats": max(args.repeats, 2)})
        for c in todo:
            r = _subprocess(c, args.timeout)
            results.append(r)
            print(json.dumps({k: v for k, v in r.items() if k not in ("save", "compare")}), flush=True)
    batches = [r for r in results if r.get("kind") == "batch" and "rows" in r]
    text = format_tables(results) + "".join("\n" + format_batch(b) for b in batches)
    print(text)
    meta = {"python": platform.python_version(), "platform": platform.platform(), "cpu_count": os.cpu_count()}
    for pkg in ("jax", "jaxlib", "optimistix", "numpy", "scipy"):
        meta[pkg] = importlib.metadata.version(pkg)
    import jax

    meta["jax_backend"] = jax.default_backend()
    meta["devices"] = [str(d) for d in jax.devices()]
    if not args.no_write:
        args.out.mkdir(parents=True, exist_ok=True)
        for r in results:
            r.pop("save", None), r.pop("compare", None)
        stem = "speed_quick" if args.quick else "speed"  # a quick run never replaces the full results
        (args.out / f"{stem}.json").write_text(json.dumps({"versions": meta, "results": results,
                                                         "wall_seconds": time.perf_counter() - t0}, indent=1))
        cmd = "python benchmarks/speed.py " + " ".join(argv if argv is not None else sys.argv[1:])
        (args.out / f"{stem}.md").write_text(
            "# Speed\n\n" f"Command: `{cmd.strip()}`  \n"
            f"Machine: {meta['cpu_count']} CPU cores, {meta['platform']}, backend {meta['jax_backend']}; "
            f"jax {meta['jax']}, optimistix {meta['optimistix']}, scipy {meta['scipy']}. "
            f"Wall time {time.perf_counter() - t0:.0f} s; load average at the end "
            f"{', '.join(f'{x:.1f}' for x in os.getloadavg())} (a shared machine: compare rows, not runs).\n\n"
            "Moderate-severity synthetic clips (`demo_motion` + `corrupt`, seed 0). `× lbfgs64`: run time relative "
            "to skeljax lbfgs float64 on the same clip; `max mm to lbfgs64`: the largest distance of a refined joint to that "
            "float64 result (the accuracy a faster row must keep). `peak MB`: RSS high-water mark added by compiling and "
            "running the case (own subprocess). SciPy minimises the same `skeljax.energy` on the same `prepare`d "
            "arguments through a jitted `jax.value_and_grad`, without skeljax's preconditioning; its compile "
            "column is the first (compiling) value-and-gradient call. See the docstring of `benchmarks/speed.py`."
            "`max mm to optimum`: the largest distance of a refined joint to the converged float64 optimum (Gauss–Newton "
            "with atol 1e-11 m; the accuracy goal is ≤ 0.1 mm in float32); `CG`: conjugate-gradient iterations of the "
            "Gauss–Newton rows, all steps together (each costs about one value-and-gradient)."
            "\n\n" + format_tables(results, markdown=True) + "".join("\n" + format_batch(b, markdown=True) for b in batches))
    return 0


if __name__ == "__main__":
    sys.exit(main())
