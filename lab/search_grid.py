"""What a `skeljax search` user waits for with the default λ2/λ1 axis of 0.5.10 (0.5…50) and the
one before (1…1000), and what each picks.

Each run is a fresh process (`python -m skeljax search FILES -o OUT [--ratios 1:1000:7]`), timed
wall-clock from launch to exit (`cli_startup._run`), the two grids alternating round by round and
sharing one cache directory (the first round compiles for both). Inputs:

- `demo`: the clip `skeljax demo` writes as `demo_raw.npz` (its defaults: seed 0, moderate); its
  ground truth scores each pick (MPJPE of `refine` at the picked weights, float64) against the
  best of `search --reference` on both grids;
- `ntu` (`--ntu`, default on when the shared data is there): the two NTU files of README's
  real-file search, `S001C001P001R001A011` and `S002C001P003R001A003` (no ground truth).

Run: `python lab/search_grid.py [--rounds 2] [--no-ntu]` →
`lab/results/search_grid.md/.json`.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import statistics
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "benchmarks"))  # the benchmarks' shared helpers (lab/ sits beside benchmarks/)
import accuracy  # results writing, versions
import cli_startup  # the timed CLI subprocess

GRIDS = {"1…1000 (up to 0.5.9)": ["--ratios", "1:1000:7"], "0.5…50 (default)": []}
NTU = [accuracy.DEFAULT_DATA / "kinect_v2" / "ntu" / f"{s}.skeleton"
       for s in ("S001C001P001R001A011", "S002C001P003R001A003")]


def _pick(path: Path) -> dict:
    d = json.loads(path.read_text())
    return {"weights": d["best"]["weights"], "ratio": d["best"]["ratio"],
            "accel_ratio": d["best"]["weights"].get("lambda_accel", float("nan")) / d["best"]["lambda1"],
            "rounds": len(d["rounds"]), "solves": sum(r["solves"] for r in d["rounds"]), "edges": d["edges"]}


def _ground_truth(raw: Path, clean: Path, picks: dict, env: dict, tmp: Path) -> dict:
    """MPJPE (mm) of each pick, and the best of `search --reference` on each grid."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import skeljax
    from skeljax._metrics import mean_joint_error

    clip, truth = skeljax.read(raw)[0], skeljax.read(clean)[0]
    out = {"picks_mm": {}, "best_mm": {}}
    for grid, runs in picks.items():
        w = runs[0]["weights"]
        r = skeljax.refine(clip, skeljax.RefineConfig().replace(**w))
        out["picks_mm"][grid] = 1e3 * float(mean_joint_error(r.positions, truth.positions))
        o = tmp / "gt.json"
        cli_startup._run(["search", str(raw), "--reference", str(clean), "-o", str(o), *GRIDS[grid]], env)
        out["best_mm"][grid] = 1e3 * json.loads(o.read_text())["best"]["value"]
    return out


def run(rounds: int, ntu: bool) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="search_grid_"))
    env = {**os.environ, "SKELJAX_CACHE_DIR": str(tmp / "cache")}
    import skeljax

    clean, corrupted = skeljax.synth.kinect_like_demo(seed=0, severity="moderate")
    raw, truth = tmp / "demo_raw.npz", tmp / "demo_clean.npz"
    skeljax.write(raw, corrupted.clip)
    skeljax.write(truth, clean)
    inputs = {"demo": [raw]}
    if ntu and all(f.exists() for f in NTU):
        inputs["ntu"] = NTU
    result = {"inputs": {k: [str(f) for f in v] for k, v in inputs.items()}, "rounds": rounds, "sets": {}}
    for name, files in inputs.items():
        seconds = {g: [] for g in GRIDS}
        picks = {g: [] for g in GRIDS}
        for k in range(rounds if name == "demo" else 1):
            for grid, flags in GRIDS.items():
                o = tmp / f"{name}_{k}.json"
                seconds[grid].append(cli_startup._run(["search", *map(str, files), "-o", str(o), *flags], env))
                picks[grid].append(_pick(o))
                print(f"{name} round {k + 1}, {grid}: {seconds[grid][-1]:.1f} s, pick {picks[grid][-1]['ratio']:.4g}, "
                      f"{picks[grid][-1]['accel_ratio']:.4g}", flush=True)
        entry = {"seconds": seconds, "picks": picks}
        if name == "demo":
            entry["ground_truth"] = _ground_truth(raw, truth, picks, env, tmp)
        result["sets"][name] = entry
    return result


def markdown(result: dict, command: str) -> str:
    lines = ["# `skeljax search`: the default λ2/λ1 axis before and after 0.5.10", "",
             f"Command: `{command}`; {os.cpu_count()} shared CPU cores; each run a fresh process, the grids "
             "alternating, one cache directory. See the script's docstring.", "",
             "| input | grid | wall s (each run) | median | × old | pick λ2/λ1, λ_accel/λ1 | widening rounds | solves |",
             "|---|---|---|---:|---:|---|---:|---:|"]
    for name, s in result["sets"].items():
        base = statistics.median(next(iter(s["seconds"].values())))
        for grid, t in s["seconds"].items():
            p = s["picks"][grid][-1]
            med = statistics.median(t)
            lines.append(f"| {name} | {grid} | {', '.join(f'{x:.1f}' for x in t)} | {med:.1f} | {med / base:.2f} | "
                         f"{p['ratio']:.4g}, {p['accel_ratio']:.4g} | {p['rounds'] - 1} | {p['solves']} |")
    gt = result["sets"].get("demo", {}).get("ground_truth")
    if gt:
        best = min(gt["best_mm"].values())
        lines += ["", "Demo clip against its ground truth (mm; the best of `search --reference` on each grid):", ""]
        lines += [f"- {g}: pick {gt['picks_mm'][g]:.3f} mm ({gt['picks_mm'][g] / best:.3f} × the best), "
                  f"this grid's best {gt['best_mm'][g]:.3f} mm" for g in gt["picks_mm"]]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=2, help="alternating rounds on the demo clip (NTU: one)")
    p.add_argument("--no-ntu", action="store_true", help="the demo clip only")
    p.add_argument("--out", type=Path, default=HERE / "results")
    args = p.parse_args(argv)
    result = run(args.rounds, not args.no_ntu)
    result["versions"] = accuracy.versions()
    command = "python lab/search_grid.py " + " ".join(argv if argv is not None else sys.argv[1:])
    accuracy.write_results(args.out, "search_grid", markdown(result, command), {"command": command, **result})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
