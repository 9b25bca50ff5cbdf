"""Choosing the weights without ground truth: how far each criterion's pick lands from the
ground-truth best of the same grid, at every severity.

**Clips** are those of `benchmarks/accuracy.py` (motion capture from `../shared/data/mocap` on the
21-joint Kinect v2 skeleton, 2.5 m from a virtual Kinect; `--quick`: its three 120-frame segments),
corrupted by `synth.corrupt(segment, severity, 1000 · s + i)` for every severity of
`synth.SEVERITIES` (the test seeds of `accuracy.py`).

**Grid**: λ2/λ1 × λ_accel/λ1 at the default λ1 (`--ratios`, `--accel-ratios`), plus the default
configuration's own point. At each point every clip is refined once per set of inputs (the
observations; the observations with single joint-frames hidden; with blocks hidden) and scored by
every candidate criterion in one pass (`search.weight_grid(..., report=...)`):

- `mpjpe`: ground truth (the reference: its best is what the others should find);
- `gcv`, `sure`: generalised cross-validation / Stein's unbiased risk estimate with the influence
  matrix trace from Hutchinson probes through the differentiable solve (forward mode, implicit
  function theorem); `sure` with the noise level estimated from the data (`noise_variance`);
- `holdout`: single hidden joint-frames (the former default), `block_holdout`: hidden blocks of
  `--block` frames of single joints.

**Reported** per severity and criterion: the pick, its ground-truth MPJPE, and its ratio to the
ground-truth best of the grid and to the default configuration (the goal: within 2 % of the best,
and never worse than the default). Pooled over the clips of a severity (one pick per severity and
criterion, as `skeljax search` picks one configuration for a dataset).

Run: `python benchmarks/lambda_selection.py [--quick] [--probes 2] [--block 10] [--out benchmarks/results]`.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import accuracy  # clip generation and severity presets shared with the accuracy benchmark

from skeljax import RefineConfig, search, synth

CANDIDATES = ("gcv", "sure", "holdout", "block_holdout")


def run(data: Path, quick: bool, ratios, accel_ratios, probes: int, block: int, strategy: str, log=print) -> dict:
    t0 = time.perf_counter()
    segments = accuracy.load_segments(data, quick)
    config = RefineConfig()
    l1 = float(config.lambda1)
    axes = {"lambda2": [r * l1 for r in ratios], "lambda_accel": [a * l1 for a in accel_ratios]}
    report = [search.GCV(probes_=probes), search.SURE(probes_=probes), search.PointHoldout(),
              search.BlockHoldout(block=block)]
    log(f"{len(segments)} segments, {sum(s.clean.n_frames for s in segments)} frames; grid "
        f"{len(ratios)} × {len(accel_ratios)} (+ the default point)")
    out = {}
    for s_idx, severity in enumerate(synth.SEVERITIES):
        ts = time.perf_counter()
        cors = [synth.corrupt(seg.clean, severity, 1000 * s_idx + i) for i, seg in enumerate(segments)]
        clips = [c.clip for c in cors]
        refs = [seg.clean for seg in segments]
        g = search.weight_grid(clips, axes, "mpjpe", refs, config, report=report, strategy=strategy,
                               bucket_sizes=accuracy.BUCKETS)
        gt = g.all_values["mpjpe"]
        best = float(np.nanmin(gt))
        default = g.at_config["mpjpe"]
        rows = {}
        for name in ("mpjpe", *CANDIDATES):
            v = g.all_values[name]
            idx = np.unravel_index(int(np.nanargmin(v)), v.shape)
            rows[name] = {
                "pick": {"lambda2_over_lambda1": float(g.weights["lambda2"][idx]) / l1,
                         "lambda_accel_over_lambda1": float(g.weights["lambda_accel"][idx]) / l1},
                "mpjpe_mm": 1e3 * float(gt[idx]),
                "ratio_to_best": float(gt[idx]) / best,
                "ratio_to_default": float(gt[idx]) / default,
                "on_edge": any(i in (0, n - 1) for i, n in zip(idx, v.shape)),
                "values": [[None if not np.isfinite(x) else float(x) for x in row] for row in v],
            }
        out[severity] = {
            "raw_mpjpe_mm": 1e3 * g.baseline["mpjpe"],
            "default_mpjpe_mm": 1e3 * default,
            "best_mpjpe_mm": 1e3 * best,
            "mpjpe_grid_mm": (1e3 * gt).tolist(),
            "criteria": rows,
            "seconds": time.perf_counter() - ts,
        }
        log(format_table(out[severity], severity))
    return {
        "quick": quick,
        "segments": [{"name": s.name, "frames": s.clean.n_frames} for s in segments],
        "ratios": list(ratios),
        "accel_ratios": list(accel_ratios),
        "lambda1": l1,
        "probes": probes,
        "block": block,
        "strategy": strategy,
        "results": out,
        "versions": accuracy.versions(),
        "wall_seconds": time.perf_counter() - t0,
    }


def format_table(r: dict, severity: str, markdown: bool = False) -> str:
    head = ("criterion", "λ2/λ1", "λacc/λ1", "MPJPE mm", "/ GT best", "/ default", "edge")
    title = (f"### {severity}: raw {r['raw_mpjpe_mm']:.2f} mm, default {r['default_mpjpe_mm']:.3f} mm, "
             f"grid's ground-truth best {r['best_mpjpe_mm']:.3f} mm")
    lines = [title, ""]
    if markdown:
        lines += ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    else:
        lines.append("".join(f"{h:>14}" for h in head))
    for name, row in r["criteria"].items():
        cells = [(name + (" (ground truth)" if name == "mpjpe" else "")), f"{row['pick']['lambda2_over_lambda1']:.3g}",
                 f"{row['pick']['lambda_accel_over_lambda1']:.3g}", f"{row['mpjpe_mm']:.3f}",
                 f"{row['ratio_to_best']:.4f}", f"{row['ratio_to_default']:.4f}", "yes" if row["on_edge"] else ""]
        lines.append("| " + " | ".join(cells) + " |" if markdown else "".join(f"{c:>14}" for c in cells))
    return "\n".join(lines) + "\n"


def write_markdown(result: dict, path: Path, command: str) -> None:
    v = result["versions"]
    lines = [
        "# Choosing the weights without ground truth",
        "",
        f"Command: `{command}`  ",
        (f"Wall time: {result['wall_seconds']:.0f} s on {v['cpu_count']} shared CPU cores; jax {v['jax']}, "
         f"optimistix {v['optimistix']}, float64."),
        "",
        (f"{len(result['segments'])} segments of `benchmarks/accuracy.py` "
        f"({sum(s['frames'] for s in result['segments'])} frames), each severity with the accuracy benchmark's "
        f"test seeds. Grid: λ2/λ1 ∈ {result['ratios']} × λ_accel/λ1 ∈ {result['accel_ratios']} at "
        f"λ1 = {result['lambda1']:g}, plus the default point. One pick per severity and criterion (pooled over "
        f"the clips). Columns: the pick, its ground-truth MPJPE, the ratio to the grid's ground-truth best and "
        f"to the default configuration (goal: ≤ 1.02 and ≤ 1). gcv/sure: {result['probes']} Hutchinson probe(s); "
        f"block_holdout: blocks of {result['block']} frames, 10 % of the tracked joint-frames."),
        "",
    ]
    for sev, r in result["results"].items():
        lines.append(format_table(r, sev, markdown=True))
    path.write_text("\n".join(lines) + "\n")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", type=Path, default=accuracy.DEFAULT_DATA)
    p.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results")
    p.add_argument("--quick", action="store_true", help="the accuracy benchmark's three 120-frame segments")
    p.add_argument("--ratios", type=float, nargs="+", default=[1.0, 2.5, 5.0, 12.5, 31.25])
    p.add_argument("--accel-ratios", type=float, nargs="+", default=[0.25, 0.5, 1.0, 2.0, 4.0])
    p.add_argument("--probes", type=int, default=1)
    p.add_argument("--block", type=int, default=10)
    p.add_argument("--strategy", default="threads", choices=("threads", "loop", "vmap"))
    p.add_argument("--no-write", action="store_true")
    args = p.parse_args(argv)
    result = run(args.data, args.quick, args.ratios, args.accel_ratios, args.probes, args.block, args.strategy)
    if not args.no_write:
        args.out.mkdir(parents=True, exist_ok=True)
        stem = "lambda_selection_quick" if args.quick else "lambda_selection"
        (args.out / f"{stem}.json").write_text(json.dumps(result, indent=1))
        write_markdown(result, args.out / f"{stem}.md",
                       "python benchmarks/lambda_selection.py " + " ".join(argv if argv is not None else sys.argv[1:]))
        print(f"wrote {args.out / (stem + '.md')} and .json ({result['wall_seconds']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
