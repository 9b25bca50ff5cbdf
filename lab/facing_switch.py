"""Where the error left by the facing pass (0.5.14) is on the real lifting pairs, and whether
the frames around a facing switch are better left to the solver (their readings untrusted)
than taken as read or mirrored.

For each trial of `benchmarks/real_gt.py` (same alignment, same targets): the default's error
per frame, split by distance to the nearest facing switch the default decided (switch frames:
within `--window` frames of one), and the error of the oracle that mirrors exactly the frames
the markers say are mirrored. Then variants, as input edits (no product change): the readings
within ±k frames of each decided switch marked inferred (k = 2, 4, 8), so the solver weighs
them as untrusted and fills them from the frames around.

Run: `python lab/facing_switch.py [--trials 1l 1r 1w] [--untrust 2 4 8]` →
`lab/results/facing_switch.md/.json`. Trials are cached under `/tmp` (alignment takes a while).
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import sys
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "benchmarks"))

import numpy as np  # noqa: E402

import real_gt  # noqa: E402
from accuracy import write_results  # noqa: E402
import skeljax  # noqa: E402


def load(names, cache=Path("/tmp/skeljax_real_gt_trials.pkl")):
    if cache.exists():
        trials = pickle.loads(cache.read_bytes())
    else:
        trials = {t.name: t for t in real_gt.load_trials(real_gt.DEFAULT_DATA)}
        cache.write_bytes(pickle.dumps(trials))
    return [trials[n] for n in names] if names else list(trials.values())


def decided_mirror(result) -> np.ndarray:
    """Bool `[frames]`: the frames the swap repair read whole-body mirrored (every joint of a
    left/right pair swapped)."""
    sym = [j for pair in result.clip.topology.symmetric for j in map(result.clip.topology.joint_index, pair)]
    return np.asarray(result.swapped)[:, sym].all(1)


def near(mask: np.ndarray, k: int) -> np.ndarray:
    """Frames within k of a change of `mask`."""
    edges = np.flatnonzero(np.diff(mask.astype(int)) != 0)
    out = np.zeros(mask.shape, bool)
    for e in edges:
        out[max(0, e - k + 1):e + k + 1] = True
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--trials", nargs="*", default=["1l", "1r", "1w"])
    p.add_argument("--untrust", type=int, nargs="*", default=[2, 4, 8])
    p.add_argument("--window", type=int, default=8)
    p.add_argument("--out", type=Path, default=HERE / "results")
    a = p.parse_args(argv)
    rows, table = [], {}
    for t in load(a.trials):
        default = skeljax.refine(t.clip)
        mirror = decided_mirror(default)
        switch = near(mirror, a.window)
        truly = (t.true_swap.sum(1) >= 4)  # the markers: most of the body read mirrored
        res = {"frames": int(len(mirror)), "decided_mirrored": float(mirror.mean()),
               "marker_mirrored": float(truly.mean()), "switches": int(np.sum(np.diff(mirror.astype(int)) != 0)),
               "switch_frames": float(switch.mean())}
        e_def = t.errors(np.asarray(default.positions, float)[:, t.kinect_index])
        e_raw = t.raw_error
        for name, e in (("raw", e_raw), ("default", e_def)):
            res[name] = {"all": real_gt._mean_mm(e), "switch": real_gt._mean_mm(e[switch]),
                         "other": real_gt._mean_mm(e[~switch]), "gross": real_gt._mean_mm(e[t.gross])}
        for k in a.untrust:
            states = np.array(t.clip.states)
            states[near(mirror, k)] = np.minimum(states[near(mirror, k)], 1)
            out = skeljax.refine(t.clip.replace(states=states))
            e = t.errors(np.asarray(out.positions, float)[:, t.kinect_index])
            res[f"untrust {k}"] = {"all": real_gt._mean_mm(e), "switch": real_gt._mean_mm(e[switch]),
                                   "other": real_gt._mean_mm(e[~switch]), "gross": real_gt._mean_mm(e[t.gross])}
        table[t.name] = res
        print(t.name, json.dumps(res), flush=True)
    methods = [m for m in next(iter(table.values())) if isinstance(next(iter(table.values()))[m], dict)]
    lines = ["| trial | decided mirrored | markers mirrored | switches | switch frames | "
             + " | ".join(f"{m}: all / switch / other / gross mm" for m in methods) + " |",
             "|---|---:|---:|---:|---:|" + "---|" * len(methods)]
    for n, r in table.items():
        lines.append(f"| {n} | {r['decided_mirrored']:.3f} | {r['marker_mirrored']:.3f} | {r['switches']} | "
                     f"{r['switch_frames']:.3f} | " + " | ".join(
                         "{all:.1f} / {switch:.1f} / {other:.1f} / {gross:.1f}".format(**r[m]) for m in methods) + " |")
    command = f"`python lab/facing_switch.py {' '.join(argv or sys.argv[1:])}`"
    write_results(a.out, "facing_switch", command + "\n\n" + "\n".join(lines) + "\n", table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
