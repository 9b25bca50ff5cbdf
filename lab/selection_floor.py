"""How close to the ground-truth best can any criterion get that only sees the observations?

Every ground-truth-free criterion of `skeljax.search` scores a refinement against the observed
joint-frames that `prepare` trusts: GCV and SURE estimate the error there, block and point holdout
the error at hidden observations (that error plus the noise level). The goal of issue 10 is stated
in MPJPE over *all* joint-frames (those occluded, inferred or swapped included) of the clean
motion. This benchmark asks what the best possible such criterion would pick: it scores the same
grid as `lambda_selection.py` with **oracles** that know the clean motion but are restricted as
the criteria are, and reports their picks in the goal's terms (MPJPE / the grid's best, / the
default configuration; goal ≤ 1.02 and ≤ 1):

- `trusted_mse`: the mean squared error against the clean motion on the trusted, observed
  joint-frames (what an exact SURE with the true noise level estimates, without its variance);
- `trusted_mpjpe`: the mean distance to the clean motion on those joint-frames;
- `trusted_joint_rms`: the mean over joints of each joint's root-mean-square error on those
  joint-frames (per-joint SUREs, exact, then their roots: squared within a joint, linear across);
- `mse`: the mean squared error on all joint-frames (the goal's set, squared instead of distances);
- `mpjpe` with the significance rule: the goal's own metric, known exactly, behind the guard
  (what the guard alone costs);
- `untrusted_mpjpe`: the mean distance on the joint-frames not trusted (reported, to show where
  the goal's metric and the trusted one part).

Each with its minimum (`MinimumPick`) and with `SignificancePick(0.05)` over the clips (the rule
`skeljax search` applies to ground-truth-free criteria: the default point unless a point is better
by a one-sided paired t test).

Clips and seeds as `lambda_selection.py`: `--quick` (C, the accuracy benchmark's three 120-frame
`mocap/` segments) or `--which mocap_extra --stride 7 --head 112 --offset K` (H with K = 0, H2 3,
H3 4, H4 1, H5 2, H6 5, H7 6), and `Hall` (`--stride 1`: all of them at once, seeds by their
place in that list: one pick for a dataset-sized set), `T` (`--stride 1 --start 112`: frames
112…223 of the ten clips that have them, read for λ selection first here); `--all` runs the eight small sets in turn. Grid λ2/λ1 ∈ 1, 5,
31.25 × λ_accel/λ1 ∈ 0.25…4, float64.

Run: `python lab/selection_floor.py --all` → `lab/results/selection_floor.md/.json`.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import sys
import time
from pathlib import Path
from typing import ClassVar

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "benchmarks"))  # the benchmarks' shared helpers (lab/ sits beside benchmarks/)
import accuracy  # clip generation shared with the accuracy benchmark
import lambda_selection  # the sets' segments

from skeljax import RefineConfig, search, synth

RATIOS = (1.0, 5.0, 31.25)  # the grid of README's λ-selection table
ACCEL_RATIOS = (0.25, 0.5, 1.0, 2.0, 4.0)
# The sets of README's λ-selection table: label → (which, stride, offset); mocap_extra ones cut to 112
# frames. "Hall": every mocap_extra clip of 112 frames or more at once (a dataset-sized pick).
SETS = {"C": ("mocap", 1, 0), "H": ("mocap_extra", 7, 0), "H2": ("mocap_extra", 7, 3), "H3": ("mocap_extra", 7, 4),
        "H4": ("mocap_extra", 7, 1), "H5": ("mocap_extra", 7, 2), "H6": ("mocap_extra", 7, 5),
        "H7": ("mocap_extra", 7, 6), "Hall": ("mocap_extra", 1, 0), "T": ("mocap_extra", 1, 0)}
# Where a set's 112-frame cut starts: T is the frames 112…223 of the clips that have them (no rule was
# designed or checked on those frames).
START = {"T": 112}
RULES = {"min": search.MinimumPick(), "sig": search.SignificancePick(alpha=0.05)}


class _Oracle(search.GroundTruthError):
    """A ground-truth score on a subset of the joint-frames (`_subset`), squared or not."""

    squared: ClassVar[bool] = False

    def _subset(self, lanes: search.Lanes) -> np.ndarray:
        raise NotImplementedError

    def statistics(self, lanes):
        m = lanes.mask & self._subset(lanes)
        d = np.linalg.norm(lanes.positions - lanes.target, axis=-1)
        d = np.where(m, d**2 if self.squared else d, 0.0)
        return np.stack([d.sum(axis=(1, 2)), m.sum(axis=(1, 2))], axis=-1)

    def units(self, stats):
        return None  # clips are the pick rule's units

    def baseline(self, scored):
        return None


class TrustedMSE(_Oracle):
    name: ClassVar[str] = "trusted_mse"
    squared: ClassVar[bool] = True

    def _subset(self, lanes):
        return lanes.reliable & lanes.valid


class TrustedMPJPE(_Oracle):
    name: ClassVar[str] = "trusted_mpjpe"

    def _subset(self, lanes):
        return lanes.reliable & lanes.valid


class MSE(_Oracle):
    name: ClassVar[str] = "mse"
    squared: ClassVar[bool] = True

    def _subset(self, lanes):
        return np.ones(lanes.mask.shape, bool)


class UntrustedMPJPE(_Oracle):
    name: ClassVar[str] = "untrusted_mpjpe"

    def _subset(self, lanes):
        return ~(lanes.reliable & lanes.valid)


class TrustedJointRMS(TrustedMSE):
    """The mean over joints of each joint's root-mean-square error on its trusted joint-frames
    (pooled over the clips): what per-joint SUREs with exact noise levels would give, their
    roots taken, which weighs a joint's error as MPJPE does (linearly), not squared."""

    name: ClassVar[str] = "trusted_joint_rms"

    def statistics(self, lanes):
        m = lanes.mask & self._subset(lanes)
        d2 = np.where(m, np.sum((lanes.positions - lanes.target) ** 2, axis=-1), 0.0)
        return np.stack([d2.sum(axis=1), m.sum(axis=1)], axis=-1).reshape(d2.shape[0], -1)  # [L, 2·joints]

    def value(self, stats):
        sq, n = stats[..., 0::2], stats[..., 1::2]
        with np.errstate(invalid="ignore", divide="ignore"):
            rms = np.sqrt(sq / n)
        return np.nanmean(np.where(n > 0, rms, np.nan), axis=-1)


ORACLES = (TrustedMSE(), TrustedMPJPE(), TrustedJointRMS(), MSE(), UntrustedMPJPE())


def run_set(label: str, log=print) -> dict:
    which, stride, offset = SETS[label]
    quick = which == "mocap"
    segments = lambda_selection.load(accuracy.DEFAULT_DATA, quick, which, stride, None if quick else 112, offset,
                                     START.get(label, 0))
    config = RefineConfig()
    l1 = float(config.lambda1)
    axes = {"lambda2": [r * l1 for r in RATIOS], "lambda_accel": [a * l1 for a in ACCEL_RATIOS]}
    out = {"segments": [s.name for s in segments], "results": {}}
    for s_idx, severity in enumerate(synth.SEVERITIES):
        clips = [synth.corrupt(seg.clean, severity, 1000 * s_idx + i).clip for i, seg in enumerate(segments)]
        g = search.weight_grid(clips, axes, "mpjpe", [s.clean for s in segments], config, report=ORACLES,
                               strategy="threads", bucket_sizes=accuracy.BUCKETS)
        gt = g.all_values["mpjpe"]
        best = float(np.nanmin(gt))
        j2, ja = RATIOS.index(5.0), ACCEL_RATIOS.index(1.0)
        default = float(gt[j2, ja])
        counts = {n: g.all_statistics[n][j2, ja, :, 1].sum() for n in ("mpjpe", "trusted_mpjpe")}
        row = {"mpjpe_mm": (1e3 * gt).tolist(), "best_mm": 1e3 * best, "default_mm": 1e3 * default,
               "trusted_fraction": float(counts["trusted_mpjpe"] / counts["mpjpe"]), "picks": {}}
        for name in ("mpjpe", *(c.name for c in ORACLES)):
            v, pc = g.all_values[name], g.all_per_clip[name]
            row.setdefault("values", {})[name] = v.tolist()
            row.setdefault("per_clip", {})[name] = np.moveaxis(pc, -1, 0).tolist()
            if name == "untrusted_mpjpe":
                continue
            for rname, rule in RULES.items():
                if name == "mpjpe" and rname == "min":
                    continue  # the grid's best by definition
                idx = search._pick(rule, v, pc, None, np.where(np.isfinite(v), g.steps, np.inf))
                row["picks"][f"{name} [{rname}]"] = {
                    "lambda2_over_lambda1": RATIOS[idx[0]], "lambda_accel_over_lambda1": ACCEL_RATIOS[idx[1]],
                    "over_best": float(gt[idx]) / best, "over_default": float(gt[idx]) / default}
        ib = np.unravel_index(int(np.nanargmin(gt)), gt.shape)
        row["best_at"] = {"lambda2_over_lambda1": RATIOS[ib[0]], "lambda_accel_over_lambda1": ACCEL_RATIOS[ib[1]]}
        out["results"][severity] = row
        log(f"{label} {severity}: {100 * row['trusted_fraction']:.0f} % trusted; best {1e3 * best:.3f} mm at {row['best_at']}, default {1e3 * default:.3f} mm; "
            + "; ".join(f"{k} {p['lambda2_over_lambda1']:g}/{p['lambda_accel_over_lambda1']:g} "
                        f"{p['over_best']:.3f}/{p['over_default']:.3f}" for k, p in row["picks"].items()))
    return out


def _misses(pick: dict) -> bool:
    """Over 2 % from the grid's best, at the table's three decimals (as README's λ-selection table)."""
    return round(pick["over_best"], 3) > 1.02


def _worse(pick: dict) -> bool:
    return round(pick["over_default"], 3) > 1.0


def markdown(result: dict, command: str) -> str:
    lines = ["# The floor of criteria that see only the observations", "",
             f"Command: `{command}`; {result['wall_seconds']:.0f} s on {os.cpu_count()} shared CPU cores, float64. "
             "See the script's docstring: oracles that know the clean motion, restricted as the ground-truth-free "
             "criteria are; each cell the pick's MPJPE (all joint-frames) / the grid's best and / the default "
             "(goal ≤ 1.02 and ≤ 1; cells outside it in bold).", ""]
    names = list(next(iter(next(iter(result["sets"].values()))["results"].values()))["picks"])
    lines += ["| set | severity | best at λ2/λ1, λacc/λ1 | " + " | ".join(names) + " |",
              "|---|---|---|" + "---:|" * len(names)]
    for label, s in result["sets"].items():
        for sev, r in s["results"].items():
            cells = []
            for n in names:
                p = r["picks"][n]
                c = f"{p['over_best']:.3f} / {p['over_default']:.3f}"
                cells.append(f"**{c}**" if _misses(p) or _worse(p) else c)
            b = r["best_at"]
            lines.append(f"| {label} | {sev} | {b['lambda2_over_lambda1']:g}, {b['lambda_accel_over_lambda1']:g} | "
                         + " | ".join(cells) + " |")
    lines.append("")
    misses = {n: sum(1 for s in result["sets"].values() for r in s["results"].values()
                     if _misses(r["picks"][n])) for n in names}
    worse = {n: sum(1 for s in result["sets"].values() for r in s["results"].values()
                    if _worse(r["picks"][n])) for n in names}
    cells = sum(len(s["results"]) for s in result["sets"].values())
    lines += [f"Over the {cells} cells: " + "; ".join(f"`{n}` {misses[n]} over 2 % from the best, {worse[n]} worse "
                                                      "than the default" for n in names) + ".", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sets", nargs="+", choices=list(SETS), default=None)
    p.add_argument("--all", action="store_true", help="the eight small sets (C, H … H7)")
    p.add_argument("--stem", default="selection_floor")
    p.add_argument("--out", type=Path, default=HERE / "results")
    args = p.parse_args(argv)
    labels = [s for s in SETS if s not in ("Hall", "T")] if args.all or not args.sets else args.sets
    start = time.perf_counter()
    result = {"sets": {}}
    for label in labels:
        result["sets"][label] = run_set(label)
    result["wall_seconds"] = time.perf_counter() - start
    result["versions"] = accuracy.versions()
    command = "python lab/selection_floor.py " + " ".join(argv if argv is not None else sys.argv[1:])
    accuracy.write_results(args.out, args.stem, markdown(result, command), {"command": command, **result})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
