"""Dropped and irregular frames: refining on the time grid vs treating rows as evenly spaced.

Ground truth: the held-out motion-capture segments of `benchmarks/accuracy.py` (Kinect v2 21
joints, 30 Hz, in camera coordinates), corrupted with `skeljax.synth`'s `moderate` model. Then
rows are removed, keeping the true timestamps of the rest, in three patterns a user meets:

- `drop 10 %`: each frame dropped independently with probability 0.1 (a busy USB bus);
- `bursts`: bursts of 2–8 consecutive frames dropped, about one per second (tracker stalls);
- `decimated`: one row every 2–10 frames (UTKinect-Action3D's skeleton rows).

For each, mean per-joint error (mm) at the kept rows against the truth, for the raw input,
`skeljax.refine` with `time_grid=True` (the default: rows placed on the 30 Hz grid, the dropped
slots not tracked) and with `time_grid=False` (rows taken as consecutive frames, as before).

    python benchmarks/time_grid.py [--quick] [--segments N]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import accuracy  # noqa: E402  (the same segments and placement)

import skeljax  # noqa: E402
from skeljax import synth  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


def keep_rows(n: int, pattern: str, rng: np.random.Generator) -> np.ndarray:
    """Indices of the rows kept under `pattern` (always the first and last)."""
    if pattern == "drop 10 %":
        keep = rng.random(n) >= 0.1
    elif pattern == "bursts":
        keep = np.ones(n, dtype=bool)
        for _ in range(rng.poisson(n / accuracy.FPS)):
            start = int(rng.integers(n))
            keep[start : start + int(rng.integers(2, 9))] = False
    elif pattern == "decimated":
        idx = np.cumsum(rng.integers(2, 11, n))
        keep = np.zeros(n, dtype=bool)
        keep[idx[idx < n]] = True
    else:
        raise ValueError(pattern)
    keep[[0, -1]] = True
    return np.flatnonzero(keep)


PATTERNS = ("drop 10 %", "bursts", "decimated")


def run(quick: bool, n_segments: int | None, log=print) -> dict:
    segments = accuracy.load_segments(accuracy.DEFAULT_DATA, quick)[:n_segments]
    log(f"{len(segments)} segments, {sum(s.clean.n_frames for s in segments)} frames")
    grid_cfg, flat_cfg = skeljax.RefineConfig(), skeljax.RefineConfig(time_grid=False)
    table = {}
    for p_idx, pattern in enumerate(PATTERNS):
        t0 = time.perf_counter()
        clips, truths = [], []
        for i, seg in enumerate(segments):
            rng = np.random.default_rng(7000 + 100 * p_idx + i)
            cor = synth.corrupt(seg.clean, "moderate", seed=3000 + i).clip
            rows = keep_rows(cor.n_frames, pattern, rng)
            times = rows / accuracy.FPS
            clips.append(cor.replace(positions=cor.positions[rows], states=cor.states[rows], timestamps=times,
                                     confidence=None, reliable=None))
            truths.append(seg.clean.positions[rows])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", skeljax.TimestampWarning)
            on_grid = skeljax.refine_batch(clips, grid_cfg)
            flat = skeljax.refine_batch(clips, flat_cfg)
        errs = {"raw": [], "time_grid=True": [], "time_grid=False": []}
        for clip, truth, g, f in zip(clips, truths, on_grid, flat):
            for name, est in (("raw", clip.positions), ("time_grid=True", _positions(g)),
                              ("time_grid=False", _positions(f))):
                e = np.linalg.norm(est - truth, axis=-1)
                errs[name].append(e[np.isfinite(e)])
        rows = {k: 1e3 * float(np.concatenate(v).mean()) for k, v in errs.items()}
        kept = sum(c.n_frames for c in clips) / sum(s.clean.n_frames for s in segments)
        table[pattern] = {"mpjpe_mm": rows, "ratio_to_raw": {k: v / rows["raw"] for k, v in rows.items()},
                          "kept_share": kept}
        log(f"{pattern:10s} kept {100 * kept:4.1f} %  raw {rows['raw']:6.2f} mm  grid {rows['time_grid=True']:6.2f}"
            f"  flat {rows['time_grid=False']:6.2f}  ({time.perf_counter() - t0:.0f} s)")
    return {"segments": [s.name for s in segments], "severity": "moderate", "patterns": table,
            "versions": accuracy.versions()}


def _positions(r) -> np.ndarray:
    if isinstance(r, skeljax.BatchFailure):
        if r.result is None:
            raise RuntimeError(f"clip {r.index} failed: {r.reason}")
        return r.result.positions
    return r.positions


def write_markdown(result: dict, path: Path, command: str) -> None:
    lines = [
        "# Dropped and irregular frames: refining on the time grid",
        "",
        f"`{command}` — {len(result['segments'])} held-out mocap segments, `moderate` corruption, rows removed "
        "with their true timestamps kept (see the script's docstring). Mean per-joint error at the kept rows.",
        "",
        "| pattern | rows kept | raw mm | time_grid=True mm (× raw) | time_grid=False mm (× raw) |",
        "|---|---|---|---|---|",
    ]
    for pattern, row in result["patterns"].items():
        m, r = row["mpjpe_mm"], row["ratio_to_raw"]
        lines.append(
            f"| {pattern} | {100 * row['kept_share']:.1f} % | {m['raw']:.2f} | {m['time_grid=True']:.2f} "
            f"({r['time_grid=True']:.3f}) | {m['time_grid=False']:.2f} ({r['time_grid=False']:.3f}) |"
        )
    path.write_text("\n".join(lines) + "\n")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="three 120-frame segments")
    ap.add_argument("--segments", type=int, default=None, help="use the first N segments")
    args = ap.parse_args(argv)
    result = run(args.quick, args.segments)
    RESULTS.mkdir(exist_ok=True)
    stem = "time_grid_quick" if args.quick else "time_grid"
    (RESULTS / f"{stem}.json").write_text(json.dumps(result, indent=1))
    cmd = "python benchmarks/time_grid.py" + (" --quick" if args.quick else "") + (
        f" --segments {args.segments}" if args.segments else "")
    write_markdown(result, RESULTS / f"{stem}.md", cmd)
    print(f"wrote {RESULTS / (stem + '.md')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
