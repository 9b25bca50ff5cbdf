"""Where the repetition fill fires, and whether its gates keep it (issue #15).

For every segment and severity of `benchmarks/accuracy.py` (same clips, placement, seeds), the
fill stage is run **without its gates** (`RepetitionFill(max_relative_cost=1e9,
min_disagreement=0, max_end_mismatch=1e9)`) on the trust stage's `reliable` mask, and each
stretch it fills (one limb chain, a run of consecutive filled frames) is listed with: its length;
the share of its chain joint-frames hit by a gross error (`Corrupted.gross`; 0: a trust-test false
alarm); the match's RMS cost, relative cost, disagreement and end mismatch (`FillResult`); whether
the gated default `RepetitionFill()` accepts it; and the mean error (mm, against ground truth,
over the stretch's chain joint-frames) of the raw input, the fill itself, the refined result
without the fill (`RefineConfig(fill=None)`) and with the ungated fill. The summary per severity counts
stretches, false alarms, the stretches where the ungated fill made the result worse, and those
the gates accept.

Run: `python lab/fill_diagnosis.py [--quick] [--set mocap|mocap_extra] [--severities ...]
[--stride N] [--stem NAME]`; writes `lab/results/<stem>.{json,md}`.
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

import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))  # the benchmarks' shared helpers
import accuracy

from skeljax import ClipArrays, RefineConfig, RepetitionFill, synth
from skeljax._cache import enable_compilation_cache
from skeljax._refine import prepare, refine_arrays, unpack
from skeljax._repetition import limb_chains

UNGATED = RepetitionFill(max_relative_cost=1e9, min_disagreement=0.0, max_end_mismatch=1e9)


def stretches(segment, severity: str, seed: int, gated: RepetitionFill) -> list[dict]:
    """The stretches the ungated fill fills in one corrupted segment (module docstring)."""
    cor = synth.corrupt(segment.clean, severity, seed)
    noisy, n = cor.clip, cor.clip.n_frames
    arrays = ClipArrays.from_clip(noisy, accuracy._bucket(n))
    topo = noisy.topology
    off = unpack(noisy, refine_arrays(arrays, RefineConfig(fill=None), topo), n_frames=n).positions
    on = unpack(noisy, refine_arrays(arrays, RefineConfig(fill=UNGATED), topo), n_frames=n).positions
    prep = prepare(arrays, RefineConfig(fill=UNGATED), topo)
    mask = jnp.asarray(arrays.frame_mask)
    loose = UNGATED(prep.data.observed, prep.reliable, mask, topo)
    kept = gated(prep.data.observed, prep.reliable, mask, topo)
    filled = np.asarray(loose.filled)[:n]
    offset, kept_offset = np.asarray(loose.offset)[:n], np.asarray(kept.offset)[:n]
    fields = {k: np.asarray(getattr(loose, k))[:n] for k in ("cost", "relative_cost", "disagreement", "end_mismatch")}
    truth = segment.clean.positions
    err = {name: np.linalg.norm(np.asarray(p)[:n] - truth, axis=-1)
           for name, p in (("raw", noisy.positions), ("fill", np.asarray(loose.positions)[:n]),
                           ("off", off), ("ungated", on))}
    rows = []
    for c, chain in enumerate(limb_chains(topo)):
        frames = np.nonzero(offset[:, c] != 0)[0]
        for run in np.split(frames, np.nonzero(np.diff(frames) > 1)[0] + 1) if frames.size else []:
            joints = list(chain)
            if not filled[run][:, joints].any():
                continue
            t = run[0]
            row = {"segment": segment.name, "severity": severity, "chain": c, "start": int(t), "frames": int(run.size),
                   "gross_share": float(cor.gross[run][:, joints].mean()),
                   "accepted": bool(kept_offset[t, c] != 0)}
            row.update({k: float(v[t, c]) for k, v in fields.items()})
            row.update({f"{k}_mm": 1e3 * float(v[run][:, joints].mean()) for k, v in err.items()})
            rows.append(row)
    return rows


def summary(rows: list[dict]) -> dict:
    def count(pred):
        return sum(1 for r in rows if pred(r))

    return {
        "stretches": len(rows),
        "false_alarms": count(lambda r: r["gross_share"] == 0),
        "ungated_worse": count(lambda r: r["ungated_mm"] > r["off_mm"]),
        "accepted": count(lambda r: r["accepted"]),
        "accepted_false_alarms": count(lambda r: r["accepted"] and r["gross_share"] == 0),
        "accepted_worse": count(lambda r: r["accepted"] and r["ungated_mm"] > r["off_mm"]),
        "frames_median": float(np.median([r["frames"] for r in rows])) if rows else float("nan"),
        "cost_median_mm": 1e3 * float(np.median([r["cost"] for r in rows])) if rows else float("nan"),
    }


def write_markdown(result: dict, path: Path, command: str) -> None:
    lines = ["# Where the repetition fill fires (ungated), and what its gates keep", "",
             f"Command: `{command}`  ", (f"Wall time: {result['wall_seconds']:.0f} s; {len(result['segments'])} segments "
             f"from `{result['data_set']}`. See the docstring of `lab/fill_diagnosis.py`."), "",
             "| severity | stretches | false alarms (no gross error) | ungated fill worse than none | gated: accepted | accepted false alarms | accepted and worse | median frames | median cost mm |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for sev, s in result["summary"].items():
        lines.append(f"| {sev} | {s['stretches']} | {s['false_alarms']} | {s['ungated_worse']} | {s['accepted']} | "
                     f"{s['accepted_false_alarms']} | {s['accepted_worse']} | {s['frames_median']:.0f} | {s['cost_median_mm']:.0f} |")
    lines += ["", "## Stretches", "",
              "| severity | segment | chain | start | frames | gross share | cost mm | relative cost | disagreement mm | end mismatch mm | accepted | raw mm | fill mm | no fill mm | ungated mm |",
              "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|---:|---:|---:|"]
    for r in result["rows"]:
        lines.append(f"| {r['severity']} | {r['segment']} | {r['chain']} | {r['start']} | {r['frames']} | {r['gross_share']:.2f} | "
                     f"{1e3 * r['cost']:.0f} | {r['relative_cost']:.2f} | {1e3 * r['disagreement']:.0f} | {1e3 * r['end_mismatch']:.0f} | "
                     f"{'yes' if r['accepted'] else 'no'} | {r['raw_mm']:.0f} | {r['fill_mm']:.0f} | {r['off_mm']:.0f} | {r['ungated_mm']:.0f} |")
    path.write_text("\n".join(lines) + "\n")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--set", default="mocap", dest="which")
    ap.add_argument("--severities", nargs="+", default=list(synth.SEVERITIES), choices=accuracy.ALL_SEVERITIES)
    ap.add_argument("--stride", type=int, default=1)
    ap.add_argument("--stem", default="fill_diagnosis")
    ap.add_argument("--data", type=Path, default=accuracy.DEFAULT_DATA)
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results")
    args = ap.parse_args(argv)
    start = time.perf_counter()
    enable_compilation_cache()
    segments = accuracy.load_segments(args.data, args.quick, args.which)[:: args.stride]
    gated = RepetitionFill()
    rows = []
    for sev in args.severities:
        for i, seg in enumerate(segments):
            rows += stretches(seg, sev, 1000 * accuracy.ALL_SEVERITIES.index(sev) + i, gated)
        print(sev, summary([r for r in rows if r["severity"] == sev]), flush=True)
    result = {"data_set": args.which, "quick": args.quick, "segments": [s.name for s in segments], "rows": rows,
              "summary": {s: summary([r for r in rows if r["severity"] == s]) for s in args.severities},
              "gated": gated.__class__.__name__ + "()", "wall_seconds": time.perf_counter() - start}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"{args.stem}.json").write_text(json.dumps(result, indent=1))
    write_markdown(result, args.out / f"{args.stem}.md", "python lab/fill_diagnosis.py " + " ".join(argv or sys.argv[1:]))
    print(f"wrote {args.out / args.stem}.md and .json ({time.perf_counter() - start:.0f} s)")


if __name__ == "__main__":
    main()
