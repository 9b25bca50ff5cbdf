"""The swap detector (`RefineConfig().swaps`, before any refinement) on every shared real recording.

Reads every depth-camera recording under `../shared/data` (NTU RGB+D and Labanotation Kinect v2,
PyMoCapViewer Azure Kinect, precog Kinect v1), runs the default `ViterbiSwaps` on each body track
(tracked, finite joint-frames), and lists the frames it would repair per group. Writes
`swaps_real.json` and `swaps_real.md`. Run: `python benchmarks/swaps_real.py [--data ../shared/data]`.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import numpy as np

import skeljax
from skeljax._swaps import swap_counts

DEFAULT_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


@eqx.filter_jit
def _detect(det, x, v, m, topology):
    return det(x, v, m, topology)


def runs(mask: np.ndarray) -> list[list[int]]:
    """`[start, stop)` frame runs where `mask` is set."""
    d = np.diff(np.concatenate([[0], mask.astype(int), [0]]))
    return [[int(a), int(b)] for a, b in zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1))]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", type=Path, default=DEFAULT_DATA)
    p.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results")
    p.add_argument("--quick", action="store_true", help="the first 3 recordings; writes swaps_real_quick.{json,md}")
    args = p.parse_args(argv)
    stem = "swaps_real_quick" if args.quick else "swaps_real"
    det = skeljax.RefineConfig().swaps
    files = sorted(f for d in ("kinect_v2", "azure_kinect", "kinect_v1") for f in (args.data / d).rglob("*")
                   if f.suffix in (".skeleton", ".csv"))
    if args.quick:
        files = files[:3]
    rows = []
    for f in files:
        for clip in skeljax.read(f):
            x = np.asarray(clip.positions)
            v = np.isfinite(x).all(-1) & (clip.states == skeljax.TRACKED)
            out = _detect(det, jnp.asarray(np.where(v[..., None], x, 0.0)), jnp.asarray(v),
                          jnp.ones(clip.n_frames, bool), clip.topology)
            sw = np.asarray(out.swapped)
            rows.append({"file": str(f.relative_to(args.data)), "body": str(clip.body_id), "topology": clip.topology.name,
                         "frames": clip.n_frames, "counts": swap_counts(sw, clip.topology),
                         "runs": runs(sw.any(1)), "joints": sorted({clip.topology.joints[j] for j in np.nonzero(sw.any(0))[0]})})
            print(rows[-1])
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"{stem}.json").write_text(json.dumps(rows, indent=1))
    intro = (f"`python benchmarks/swaps_real.py{' --quick' if args.quick else ''}`: the default `ViterbiSwaps` (before refinement) on every body track "
             "of every depth-camera recording in `../shared/data`. Frames it would repair per group, and the runs of "
             "flagged frames.")
    lines = ["# The swap detector on the shared real recordings", "", intro, "",
             "| file | body | topology | frames | repaired frames per group | runs [start, stop) | joints |",
             "|---|---|---|---:|---|---|---|"]
    for r in rows:
        counts = ", ".join(f"{g} {n}" for g, n in r["counts"].items() if n) or "none"
        lines.append(f"| {r['file']} | {r['body']} | {r['topology']} | {r['frames']} | {counts} | "
                     f"{r['runs'][:6]}{' …' if len(r['runs']) > 6 else ''} | {', '.join(r['joints'][:8])} |")
    (args.out / f"{stem}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
