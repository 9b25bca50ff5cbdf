"""The solver's preconditioner application: `lax.linalg.tridiagonal_solve` (skeljax ≤ 0.2) against
precomputed Thomas factors applied as two `lax.scan` recurrences (the current `Preconditioner`).

1. Micro: one application `M⁻¹ z` for 21 joints at 320, 3 000 and 54 000 frames (best of 5).
2. Solves: `solve` with the default `RefineConfig()` terms and L-BFGS (rtol = atol = 1e-6) on
   `--clips` synthetic clips of 120–300 frames (`kinect_like_demo`, "moderate"), padded to their
   default buckets, float32; both preconditioners compiled in one process and timed interleaved
   (best of `--repeats`), with steps and the largest distance (mm) of the refined joints to the
   converged float64 optimum (L-BFGS rtol = atol = 1e-10, computed in a subprocess with x64).

Run: `python lab/preconditioner.py [--clips 8] [--repeats 3] [--quick]`; writes
lab/results/preconditioner.{json,md}.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp

RESULTS = Path(__file__).resolve().parent / "results"


def make_clips(n: int):
    import numpy as np

    from skeljax import synth

    rng = np.random.default_rng(1)
    out = []
    for i in range(n):
        f = int(rng.integers(120, 301))
        _, noisy = synth.kinect_like_demo(seed=5000 + i, severity="moderate", seconds=f / 30.0)
        out.append(noisy.clip.frames(slice(0, f)))
    return out


def _prepared(clip, config, dtype):
    import jax

    import skeljax
    from skeljax._batch import default_bucket

    arrays = skeljax.ClipArrays.from_clip(clip, default_bucket(clip.n_frames), dtype=dtype)
    return jax.block_until_ready(jax.jit(lambda a: skeljax.prepare(a, config, clip.topology))(arrays))


def references(n: int, path: str) -> None:
    """Float64 optima of the benchmark clips, saved to `path` (.npz)."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import equinox as eqx
    import numpy as np
    import optimistix as optx

    import skeljax

    config = skeljax.RefineConfig()
    tight = eqx.filter_jit(lambda p: skeljax.solve(config.terms, p.y0, p.data, solver=optx.LBFGS(rtol=1e-10, atol=1e-10),
                                                   max_steps=20000))
    out = {}
    for i, clip in enumerate(make_clips(n)):
        sol = tight(_prepared(clip, config, "float64"))
        out[f"clip{i}"] = np.asarray(sol.y[0])[: clip.n_frames]
    np.savez(path, **out)


class LaxTridiagonal(eqx.Module):
    """The previous application: `lax.linalg.tridiagonal_solve` on `[joints, 3, frames]` bands."""

    lower: jax.Array
    diag: jax.Array
    upper: jax.Array

    @classmethod
    def of(cls, lower, diag, upper) -> LaxTridiagonal:
        t = (1, 2, 0)
        return cls(*(jnp.transpose(x, t) for x in (lower, diag, upper)))

    def __call__(self, z):
        rhs = jnp.transpose(z, (1, 2, 0))[..., None]
        dx = jax.lax.linalg.tridiagonal_solve(self.lower, self.diag, self.upper, rhs)[..., 0]
        return jnp.transpose(dx, (2, 0, 1))


def _bands(n_frames: int, n_joints: int = 21, seed: int = 0):
    import numpy as np

    rng = np.random.default_rng(seed)
    off = -np.abs(rng.normal(size=n_frames)).astype(np.float32)
    off[0] = 0.0
    up = np.append(off[1:], 0.0).astype(np.float32)
    shape = (n_frames, n_joints, 3)
    diag = (np.abs(off) + np.abs(up))[:, None, None] + 0.1 + rng.random(shape).astype(np.float32)
    return (np.broadcast_to(off[:, None, None], shape).copy(), diag.astype(np.float32),
            np.broadcast_to(up[:, None, None], shape).copy(), rng.normal(size=shape).astype(np.float32))


def _best(fn, *args, repeats: int) -> float:
    import jax

    jax.block_until_ready(fn(*args))
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t)
    return best


def micro(sizes, repeats: int) -> list[dict]:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from skeljax._solve import Preconditioner

    rows = []
    for n in sizes:
        lower, diag, upper, z = (jnp.asarray(x) for x in _bands(n))
        old = jax.jit(lambda lo, d, up, z: LaxTridiagonal.of(lo, d, up)(z))
        new = jax.jit(lambda p, z: p(z))
        p = Preconditioner.factor(lower, diag, upper)
        t_old = _best(old, lower, diag, upper, z, repeats=repeats)
        t_new = _best(new, p, z, repeats=repeats)
        diff = float(np.max(np.abs(np.asarray(old(lower, diag, upper, z)) - np.asarray(new(p, z)))))
        rows.append({"frames": n, "lax_ms": 1e3 * t_old, "thomas_ms": 1e3 * t_new, "speedup": t_old / t_new, "max_abs_diff": diff})
        print(json.dumps(rows[-1]), flush=True)
    return rows


def solves(n_clips: int, repeats: int, ref_path: str) -> list[dict]:
    import equinox as eqx
    import numpy as np
    import optimistix as optx

    import skeljax
    from skeljax import _solve

    config = skeljax.RefineConfig()
    refs = np.load(ref_path)
    new_pre = _solve.preconditioner

    def old_pre(terms, y0, data):
        # The same bands, applied by lax.linalg.tridiagonal_solve.
        saved = _solve.Preconditioner.factor
        captured = {}

        def grab(lower, diag, upper):
            captured.update(lower=lower, diag=diag, upper=upper)
            return saved(lower, diag, upper)

        _solve.Preconditioner.factor = grab
        try:
            new_pre(terms, y0, data)
        finally:
            _solve.Preconditioner.factor = saved
        return LaxTridiagonal.of(captured["lower"], captured["diag"], captured["upper"])

    def make(pre):
        def run(p):
            _solve.preconditioner = pre
            try:
                return skeljax.solve(config.terms, p.y0, p.data, solver=optx.LBFGS(rtol=1e-6, atol=1e-6))
            finally:
                _solve.preconditioner = new_pre
        return eqx.filter_jit(run)

    fns = {"lax tridiagonal_solve": make(old_pre), "thomas factors": make(new_pre)}
    rows = []
    for i, clip in enumerate(make_clips(n_clips)):
        p = _prepared(clip, config, "float32")
        sols = {k: f(p) for k, f in fns.items()}
        best = {k: float("inf") for k in fns}
        for _ in range(repeats):
            for k, f in fns.items():
                t = time.perf_counter()
                jax.block_until_ready(f(p))
                best[k] = min(best[k], time.perf_counter() - t)
        for k, sol in sols.items():
            err = 1e3 * float(np.max(np.linalg.norm(np.asarray(sol.y[0])[: clip.n_frames] - refs[f"clip{i}"], axis=-1)))
            rows.append({"clip": i, "frames": clip.n_frames, "variant": k, "seconds": best[k], "steps": int(sol.steps),
                         "converged": bool(sol.converged), "max_mm_to_optimum": err})
            print(json.dumps(rows[-1]), flush=True)
    return rows


def to_markdown(report: dict) -> str:
    lines = ["# Preconditioner application", "", f"Command: `{report['command']}`  ", f"Machine: {report['machine']}.", "",
             "## One application `M⁻¹ z` (21 joints, float32, best of the repeats)", "",
             "| frames | lax.linalg.tridiagonal_solve ms | Thomas factors ms | speed-up | max abs diff |",
             "|---:|---:|---:|---:|---:|"]
    for r in report["micro"]:
        lines.append(f"| {r['frames']} | {r['lax_ms']:.2f} | {r['thomas_ms']:.2f} | {r['speedup']:.2f}× | {r['max_abs_diff']:.1e} |")
    lines += ["", "## Whole solves (default terms, L-BFGS 1e-6, float32), interleaved in one process", "",
              "| variant | clips | frames | seconds (sum of best) | frames/s | × lax | steps mean | converged | max mm to float64 optimum (worst clip) | median over clips |",
              "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    import numpy as np

    variants = sorted({r["variant"] for r in report["solves"]})
    base = sum(r["seconds"] for r in report["solves"] if r["variant"] == "lax tridiagonal_solve")
    for v in variants:
        rows = [r for r in report["solves"] if r["variant"] == v]
        sec = sum(r["seconds"] for r in rows)
        frames = sum(r["frames"] for r in rows)
        errs = [r["max_mm_to_optimum"] for r in rows]
        lines.append(f"| {v} | {len(rows)} | {frames} | {sec:.2f} | {frames / sec:.0f} | {base / sec:.2f} | "
                     f"{np.mean([r['steps'] for r in rows]):.0f} | {sum(r['converged'] for r in rows)}/{len(rows)} | "
                     f"{max(errs):.2f} | {np.median(errs):.2f} |")
    lines += ["", "The machine is shared (load average at start: " + report["load"] + "); compare the ratios, not the absolute "
              "figures. Both variants take the same steps up to float32 rounding: the preconditioner's bands are identical."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--clips", type=int, default=8)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--quick", action="store_true", help="4 clips, micro sizes 320 and 3000")
    p.add_argument("--references", help=argparse.SUPPRESS)
    p.add_argument("--out", type=Path, default=RESULTS)
    args = p.parse_args(argv)
    if args.references:
        references(args.clips, args.references)
        return 0
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    sizes = [320, 3000] if args.quick else [320, 3000, 54000]
    n_clips = 4 if args.quick else args.clips
    with tempfile.TemporaryDirectory() as tmp:
        ref = str(Path(tmp) / "refs.npz")
        subprocess.run([sys.executable, __file__, "--clips", str(n_clips), "--references", ref], check=True)
        import jax

        report = {"command": "python lab/preconditioner.py " + " ".join(argv if argv is not None else sys.argv[1:]),
                  "machine": f"{os.cpu_count()} CPU cores, {platform.platform()}, jax {jax.__version__} ({jax.default_backend()})",
                  "load": load, "micro": micro(sizes, 5), "solves": solves(n_clips, args.repeats, ref)}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "preconditioner.json").write_text(json.dumps(report, indent=1))
    (args.out / "preconditioner.md").write_text(to_markdown(report))
    print(to_markdown(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
