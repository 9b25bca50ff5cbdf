"""How far the float32 solvers stop from the optimum on `speed.py`'s batch clips.

`speed.py`'s batch case found `gauss_newton` and `lbfgs` (float32, warm `refine_batch`) up to 6.8 mm
apart on one of its 16 clips. This script tells which one is off: the same 16 `kinect_like_demo`
clips of 120–300 frames (seed 0), refined by `refine_batch` in float32 with each solver. Then, in a
float64 process, the `top` clips where the two differ most are refined by both solvers in float64.
The optimum is float64 Gauss–Newton at rtol = atol = 1e-10; float64 L-BFGS is shown beside it as a check.

Per clip: the largest distance of a refined joint to the optimum (mm), and the final energies.

Run: `python lab/solver_gap.py [--top 2]` → `lab/results/solver_gap.md/.json`.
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
SOLVERS = ("lbfgs", "gauss_newton")


def _clips():
    import numpy as np

    from skeljax import synth

    lengths = np.random.default_rng(0).integers(120, 301, size=16)
    clips = [synth.kinect_like_demo(seed=i, seconds=int(n) / 30.0)[1].clip for i, n in enumerate(lengths)]
    return [c.frames(slice(0, int(n))) for c, n in zip(clips, lengths, strict=True)]


def _phase_f32(tmp: Path) -> None:
    import numpy as np

    import skeljax

    clips = _clips()
    info = {}
    for name in SOLVERS:
        for i, r in enumerate(skeljax.refine_batch(clips, skeljax.RefineConfig(solver=name))):
            np.save(tmp / f"{name}_{i}.npy", r.positions)
            info[f"{name}_{i}"] = {"energy": float(r.energy_final), "steps": int(r.steps), "converged": bool(r.converged)}
    (tmp / "f32.json").write_text(json.dumps(info))


def _phase_f64(tmp: Path, top: int) -> None:
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    import skeljax

    clips = _clips()
    f32 = json.loads((tmp / "f32.json").read_text())
    gap = [float(np.max(np.linalg.norm(np.load(tmp / f"lbfgs_{i}.npy") - np.load(tmp / f"gauss_newton_{i}.npy"), axis=-1)))
           for i in range(len(clips))]
    rows = []
    for i in [int(k) for k in np.argsort(gap)[::-1][:top]]:
        opt = skeljax.refine(clips[i], skeljax.RefineConfig(solver=skeljax.GaussNewtonCG(rtol=1e-10, atol=1e-10)))
        lb = skeljax.refine(clips[i], skeljax.RefineConfig(solver="lbfgs"))
        row = {"clip": i, "frames": clips[i].n_frames, "gap_f32_mm": 1e3 * gap[i],
               "optimum_energy": float(opt.energy_final), "optimum_steps": int(opt.steps),
               "lbfgs64_energy": float(lb.energy_final), "lbfgs64_steps": int(lb.steps),
               "lbfgs64_to_optimum_mm": 1e3 * float(np.max(np.linalg.norm(lb.positions - opt.positions, axis=-1)))}
        for name in SOLVERS:
            p = np.load(tmp / f"{name}_{i}.npy")
            row[f"{name}32_to_optimum_mm"] = 1e3 * float(np.max(np.linalg.norm(p - opt.positions, axis=-1)))
            row[f"{name}32_mean_mm"] = 1e3 * float(np.mean(np.linalg.norm(p - opt.positions, axis=-1)))
            row[f"{name}32_energy"] = f32[f"{name}_{i}"]["energy"]
            row[f"{name}32_steps"] = f32[f"{name}_{i}"]["steps"]
        rows.append(row)
    (tmp / "f64.json").write_text(json.dumps(rows))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--top", type=int, default=2)
    p.add_argument("--out", type=Path, default=HERE / "results")
    p.add_argument("--phase", choices=("f32", "f64"), help=argparse.SUPPRESS)
    p.add_argument("--tmp", type=Path, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.phase == "f32":
        _phase_f32(args.tmp)
        return 0
    if args.phase == "f64":
        _phase_f64(args.tmp, args.top)
        return 0
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as d:
        for phase in ("f32", "f64"):  # separate processes: float32 and float64 do not mix in one
            subprocess.run([sys.executable, __file__, "--phase", phase, "--tmp", d, "--top", str(args.top)], check=True)
        rows = json.loads((Path(d) / "f64.json").read_text())
    head = ["clip", "frames", "f32 lbfgs↔gn max mm", "lbfgs f32 → opt max / mean mm", "gn f32 → opt max / mean mm",
            "lbfgs f64 → opt max mm", "energy: opt f64", "lbfgs f32", "gn f32", "steps lbfgs / gn f32"]
    lines = ["# Float32 solvers against the float64 optimum (`speed.py`'s batch clips)", "",
             (f"Command: `python lab/solver_gap.py --top {args.top}`; {time.perf_counter() - start:.0f} s. "
              "Optimum: float64 `GaussNewtonCG(rtol=1e-10, atol=1e-10)`. See the script's docstring."), "",
             "| " + " | ".join(head) + " |", "|" + "---:|" * len(head)]
    for r in rows:
        cells = [r["clip"], r["frames"], f"{r['gap_f32_mm']:.2f}",
                 f"{r['lbfgs32_to_optimum_mm']:.3f} / {r['lbfgs32_mean_mm']:.4f}",
                 f"{r['gauss_newton32_to_optimum_mm']:.3f} / {r['gauss_newton32_mean_mm']:.4f}",
                 f"{r['lbfgs64_to_optimum_mm']:.3f}", f"{r['optimum_energy']:.10g}", f"{r['lbfgs32_energy']:.7g}",
                 f"{r['gauss_newton32_energy']:.7g}", f"{r['lbfgs32_steps']} / {r['gauss_newton32_steps']}"]
        lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    text = "\n".join(lines) + "\n"
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "solver_gap.md").write_text(text)
    (args.out / "solver_gap.json").write_text(json.dumps({"top": args.top, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
