"""Where block holdout's preference for a weak bone term comes from, joint by joint.

On real NTU files `skeljax search` (the bracket, whose λ2 is block holdout's pick) takes λ2/λ1 to
the grid's low edge, widening after widening (README, "Choosing the weights"). This benchmark
refines the files at a few λ2/λ1 (λ_accel and the rest at the default config), hides the same
seeded blocks as `BlockHoldout` (10 frames of one joint, 10 % of the tracked joint-frames), and
reports the mean distance to the hidden observations per joint, plus the same with the error's
component along the observed bone to the parent removed (`along_bone_free`: what is left when
the tracker's bone-length "breathing" is not counted).

A joint in the middle of a nearly straight chain (SpineMid between SpineBase and SpineShoulder,
an elbow or wrist of a stretched arm) is the case to look at: hidden, it is held only by its two
bones, and where their lengths add up to a little more than the distance between the chain's
observed ends (by `s`), it may sit anywhere on a circle of radius ≈ √(2ab·s / (a + b)) around the
line (≈ 25 mm for the spine's 253 and 188 mm and s = 3 mm). The data term pins it where it is
observed; the holdout measures it where it is not.

Run: `python lab/holdout_by_joint.py [FILES…] [--ratios R…] [--stem NAME]` (default: the two
NTU files of README's real-file search, and the demo clip's synthetic corruption for contrast) →
`lab/results/NAME.md/.json` (default `holdout_by_joint`).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import dataclasses
import sys
import time
from pathlib import Path
from typing import ClassVar

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "benchmarks"))  # the benchmarks' shared helpers (lab/ sits beside benchmarks/)
import accuracy  # results writing and versions

import skeljax
from skeljax import RefineConfig, search, synth

NTU = accuracy.DEFAULT_DATA / "kinect_v2" / "ntu"
DEFAULT_FILES = [NTU / "S001C001P001R001A011.skeleton", NTU / "S002C001P003R001A003.skeleton"]
RATIOS = (0.01, 0.1, 1.0, 5.0, 25.0)


class AlongBoneFreeHoldout(search.BlockHoldout):
    """`BlockHoldout` (same hidden blocks, same solves) scored without the error's component along
    the observed bone from the joint's parent (the root: the whole error)."""

    name: ClassVar[str] = "along_bone_free"

    def statistics(self, lanes):
        parents = np.asarray(lanes.topology.parents)
        target = lanes.target
        bone = target - target[:, :, np.where(parents < 0, np.arange(parents.size), parents)]
        length = np.linalg.norm(bone, axis=-1, keepdims=True)
        ok = (parents >= 0)[None, None, :, None] & np.isfinite(length) & (length > 1e-6)
        u = np.where(ok, bone / np.where(ok, length, 1.0), 0.0)
        e = lanes.positions - target
        e = e - (e * u).sum(axis=-1, keepdims=True) * u
        return super().statistics(dataclasses.replace(lanes, positions=target + e))


def demo_clip() -> skeljax.Clip:
    """The synthetic clip `skeljax demo` refines (its defaults: seed 0, moderate): the contrast case."""
    _, corrupted = synth.kinect_like_demo(seed=0, severity="moderate")
    return corrupted.clip


def run(clips: list[skeljax.Clip], ratios) -> dict:
    config = RefineConfig()
    l1 = float(config.lambda1)
    start = time.perf_counter()
    g = search.weight_grid(clips, {"lambda2": [r * l1 for r in ratios]}, search.BlockHoldout(), None, config,
                           report=[AlongBoneFreeHoldout()], strategy="threads")
    out = {"ratios": list(ratios), "clips": [c.source or "" for c in clips], "seconds": time.perf_counter() - start,
           "joints": list(clips[0].topology.joints), "criteria": {}}
    for name in ("block_holdout", "along_bone_free"):
        stats = g.all_statistics[name].sum(axis=1)  # pooled over clips: [points, width]
        num, den = search.BlockHoldout().joint_units(stats)
        with np.errstate(invalid="ignore", divide="ignore"):
            per_joint = num / den
        out["criteria"][name] = {"pooled_mm": (1e3 * g.all_values[name]).tolist(),
                                 "per_joint_mm": (1e3 * per_joint).T.tolist(),  # [joints][points]
                                 "hidden_joint_frames": den[0].astype(int).tolist()}
    return out


def markdown(result: dict, command: str) -> str:
    lines = ["# Block holdout joint by joint", "", f"Command: `{command}`; float64, the default config but λ2. "
             "See the script's docstring. Mean distance (mm) to the hidden observations at each λ2/λ1.", ""]
    for label, r in result["sets"].items():
        head = ", ".join(f"{x:g}" for x in r["ratios"])
        lines += [f"## {label}: {', '.join(Path(c).name for c in r['clips'])} ({r['seconds']:.0f} s)", ""]
        for name, c in r["criteria"].items():
            lines.append(f"- `{name}` pooled: " + ", ".join(f"{x:g}: {v:.2f}" for x, v in zip(r["ratios"], c["pooled_mm"])))
        lines += ["", f"| joint | hidden | block_holdout at {head} | along_bone_free at {head} |", "|---|---:|---|---|"]
        bh, ab = r["criteria"]["block_holdout"], r["criteria"]["along_bone_free"]
        for j, name in enumerate(r["joints"]):
            if bh["hidden_joint_frames"][j] == 0:
                continue
            lines.append(f"| {name} | {bh['hidden_joint_frames'][j]} | "
                         + ", ".join(f"{v:.1f}" for v in bh["per_joint_mm"][j]) + " | "
                         + ", ".join(f"{v:.1f}" for v in ab["per_joint_mm"][j]) + " |")
        lines.append("")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("files", nargs="*", type=Path)
    p.add_argument("--ratios", nargs="+", type=float, default=list(RATIOS))
    p.add_argument("--stem", default="holdout_by_joint")
    p.add_argument("--out", type=Path, default=HERE / "results")
    args = p.parse_args(argv)
    sets = {}
    files = args.files or DEFAULT_FILES
    clips = [c for f in files for c in skeljax.read(f)]
    sets["real"] = run(clips, args.ratios)
    if not args.files:
        sets["synthetic (the demo clip)"] = run([demo_clip()], args.ratios)
    result = {"sets": sets, "versions": accuracy.versions()}
    command = "python lab/holdout_by_joint.py " + " ".join(argv if argv is not None else sys.argv[1:])
    accuracy.write_results(args.out, args.stem, markdown(result, command), {"command": command, **result})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
