"""The paper's measurements on real depth-camera recordings (no ground truth).

Every recording in `../shared/data` (NTU RGB+D and LabanotationSuite Kinect v2, PyMoCapViewer
Azure Kinect, precog Kinect v1) is read with `skeljax.read` (every body) and refined with
`RefineConfig()` (default) and `RefineConfig.paper()`. Per body track and configuration:

- per-bone length variance before/after (cm², the paper's Fig. 11–15), and its mean over bones;
- bone-length CV (mean over bones) and limb bone-length CV (`limb_bone_cv`) before/after (%);
- left/right bone-length asymmetry (mean over pairs) before/after (%);
- the paper's Fig. 16 distances summed over joints and frames before/after (metres): forward–
  backward prediction distance `Σ |f_F − f_B|` and joint-to-prediction distance `Σ |x − p|`
  (`skeljax.plot.prediction_distance_series`);
- solver steps, convergence and wall time (padded to a bucket length; compile excluded).

"Before" uses every finite joint-frame of the input (tracked and inferred). Figures of a few
recordings go to `benchmarks/results/figures/real_*.png`.

Run: `python benchmarks/real_kinect.py [--quick] [--data ../shared/data] [--out benchmarks/results]`
(`--quick`: the first recording of each kind, printed, nothing written).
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

import skeljax
from skeljax import plot
from skeljax._metrics import bone_length_cv, bone_lengths, limb_bone_cv, lr_asymmetry

from accuracy import DEFAULT_DATA, _bucket, _json_safe, refine_padded, versions  # noqa: E402

PATTERNS = ("kinect_v2/ntu/*.skeleton", "kinect_v2/labanotation/*.csv", "azure_kinect/*/*.csv",
            "kinect_v1/*/*.csv")
FIGURE_FILES = ("S002C001P003R001A003.skeleton", "Ges01_wavehand.csv", "azure_positions.csv", "Seq1_1.csv")


def measures(clip: skeljax.Clip, positions: np.ndarray) -> dict:
    topo = clip.topology
    with np.errstate(invalid="ignore"):
        var = np.nanvar(bone_lengths(positions, topo), axis=0) * 1e4
    fb, jp = plot.prediction_distance_series(positions)
    return {
        "bone_variance_cm2": [float(v) for v in var],
        "mean_bone_variance_cm2": float(np.nanmean(var)),
        "bone_cv_pct": 100 * float(np.nanmean(bone_length_cv(positions, topo))),
        "limb_cv_pct": 100 * limb_bone_cv(positions, topo),
        "lr_asym_pct": 100 * float(np.nanmean(lr_asymmetry(positions, topo))),
        "fb_distance_sum_m": float(fb.sum()),
        "joint_prediction_sum_m": float(jp.sum()),
    }


def run(data: Path, figures: Path | None, log=print, quick: bool = False) -> dict:
    configs = {"default": skeljax.RefineConfig(), "paper": skeljax.RefineConfig.paper()}
    # --quick: the first recording of each kind (NTU, Labanotation, Azure Kinect, Kinect v1).
    paths = [p for pat in PATTERNS for p in sorted(data.glob(pat))[: 1 if quick else None]]
    if not paths:
        raise SystemExit(f"no recordings under {data}")
    rows, warm = [], set()
    for path in paths:
        clips = skeljax.read(path)
        for i, clip in enumerate(clips):
            row = {"file": str(path.relative_to(data)), "body": i, "topology": clip.topology.name,
                   "frames": clip.n_frames, "fps": clip.fps, "bones": list(clip.topology.bone_names),
                   "before": measures(clip, clip.positions)}
            for name, cfg in configs.items():
                key = (name, clip.topology.name, _bucket(clip.n_frames))
                if key not in warm:  # compile first, so that `seconds` is the solve alone
                    refine_padded(clip, cfg)
                    warm.add(key)
                r = refine_padded(clip, cfg)
                row[name] = dict(measures(clip, r.positions), steps=r.steps, converged=r.converged, seconds=r.seconds)
                if figures is not None and name == "default" and path.name in FIGURE_FILES and i == 0:
                    figures.mkdir(parents=True, exist_ok=True)
                    stem = f"real_{path.stem}"
                    plot.bone_length_variance(clip, r, figures / f"{stem}_bone_variance.png",
                                              title=f"{path.name}: bone length variance (default config)")
                    plot.bone_length_series(clip, r, None, figures / f"{stem}_bone_length.png")
                    plot.prediction_distances(clip, r, figures / f"{stem}_prediction_distances.png")
                    plot.skeleton_overlay(clip, r, None, figures / f"{stem}_skeletons.png")
            rows.append(row)
            b, d, p = row["before"], row["default"], row["paper"]
            log(f"{row['file']} body {i}: {clip.n_frames} frames, limb CV {b['limb_cv_pct']:.2f} → "
                f"{d['limb_cv_pct']:.2f} (default) / {p['limb_cv_pct']:.2f} (paper) %, steps {d['steps']}/{p['steps']}")
    return {"rows": rows, "configs": list(configs), "versions": versions()}


def format_table(result: dict, markdown: bool = False) -> str:
    head = ("recording", "frames", "mean var cm² before/default/paper", "limb CV % before/default/paper",
            "L/R asym % before/default/paper", "Σ|f_F−f_B| m before/default/paper",
            "Σ|x−p| m before/default/paper", "steps default/paper", "s default/paper")
    lines = (["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)] if markdown else [" ; ".join(head)])
    for r in result["rows"]:
        b, d, p = r["before"], r["default"], r["paper"]

        def trio(k, f="{:.2f}"):
            return "/".join(f.format(x[k]) for x in (b, d, p))

        cells = [f"{r['file']}#{r['body']}", str(r["frames"]), trio("mean_bone_variance_cm2"), trio("limb_cv_pct"),
                 trio("lr_asym_pct"), trio("fb_distance_sum_m", "{:.1f}"), trio("joint_prediction_sum_m", "{:.1f}"),
                 f"{d['steps']}{'' if d['converged'] else '*'}/{p['steps']}{'' if p['converged'] else '*'}",
                 f"{d['seconds']:.2f}/{p['seconds']:.2f}"]
        lines.append(("| " + " | ".join(cells) + " |") if markdown else " ; ".join(cells))
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", type=Path, default=DEFAULT_DATA)
    p.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results")
    p.add_argument("--no-write", action="store_true")
    p.add_argument("--quick", action="store_true", help="one recording per kind; nothing written")
    args = p.parse_args(argv)
    args.no_write = args.no_write or args.quick  # a subset never replaces the full tables
    t0 = time.perf_counter()
    result = run(args.data, None if args.no_write else args.out / "figures", quick=args.quick)
    result["wall_seconds"] = time.perf_counter() - t0
    print(format_table(result))
    if not args.no_write:
        (args.out / "real_kinect.json").write_text(json.dumps(_json_safe(result), indent=1))
        v = result["versions"]
        text = [
            "# Real depth-camera recordings: before and after refinement", "",
            "Command: `python benchmarks/real_kinect.py`  ",
            f"Wall time {result['wall_seconds']:.0f} s on {v['cpu_count']} CPU cores; jax {v['jax']}, "
            f"optimistix {v['optimistix']}, float64. No ground truth: these are the paper's plausibility measures "
            "(see the docstring of `benchmarks/real_kinect.py`). `*` = not converged. Per-bone variances are in "
            "`real_kinect.json`; figures in `figures/real_*.png`.", "",
            format_table(result, markdown=True),
        ]
        (args.out / "real_kinect.md").write_text("\n".join(text))
        print(f"wrote {args.out / 'real_kinect.md'} ({result['wall_seconds']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
