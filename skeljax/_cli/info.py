"""`skeljax info FILE`: joints, frames, fps, bodies, states, bone lengths, CV, L/R asymmetry."""

from __future__ import annotations

import json
from pathlib import Path

from ._common import EXIT_OK, add_io_args, read_clips


def provenance(path: Path, format: str | None = None) -> dict | None:
    """What a refined output says of its making (`skeljax_version`, `config`, `solver`): from
    the NPZ keys, the skeljax CSV header comment lines or the MCAP metadata record that
    `skeljax refine` and `skeljax batch` (in-process or on Dask) write; None for any other file
    (`skeljax._provenance.read_provenance`)."""
    from .._provenance import read_provenance

    return read_provenance(path, format)


def _config_line(config: dict) -> str:
    terms = ", ".join(t.get("type", "?") for t in config.get("terms", []))
    weights = ", ".join(f"{k} {config[k]:g}" for k in ("lambda1", "lambda2", "lambda_accel") if k in config)
    return f"{weights}; terms: {terms}"


def run(args) -> int:
    from .._metrics import clip_summary

    clips = read_clips(args.input, args.format, args.topology)
    from .._swaps import swap_counts

    summaries = [clip_summary(c) for c in clips]
    for c, summary in zip(clips, summaries):
        if c.swapped is not None:  # a refined file: frames with a repaired swap, per group
            summary["swaps_repaired"] = swap_counts(c.swapped, c.topology)
    made = provenance(Path(args.input), args.format)
    if args.json:
        print(json.dumps({"file": str(args.input), "bodies": summaries, "refined": made}, indent=2))
        return EXIT_OK
    print(f"{args.input}: {len(clips)} body track(s)")
    if made is not None:
        print(f"refined by skeljax {made['skeljax_version']}: {_config_line(made['config'])}")
    for k, (c, s) in enumerate(zip(clips, summaries)):
        print(f"\nbody {c.body_id if c.body_id is not None else 0}: topology {c.topology.name}, "
              f"{c.n_joints} joints, {c.n_frames} frames, {c.fps:g} fps, {s['duration_s']:.2f} s")
        if c.reliable is not None:
            solver = (made or {}).get("solver") or []
            outcome = ""
            if k < len(solver):
                outcome = f"; solver {'converged' if solver[k]['converged'] else 'NOT converged'} in {solver[k]['steps']} steps"
            print(f"  refined: reliable joint-frames {c.reliable.mean():.1%}{outcome}")
        if c.swapped is not None:
            counts = s["swaps_repaired"]
            print("  left/right swaps repaired (frames): "
                  + (", ".join(f"{g} {n}" for g, n in counts.items()) if any(counts.values()) else "none"))
        print(f"  states: tracked {s['tracked']:.1%}, inferred {s['inferred']:.1%}, "
              f"not tracked {s['not_tracked']:.1%}")
        print(f"  {'bone':<30} {'mean (m)':>9} {'CV':>7}")
        for b in s["bones"]:
            mean = "—" if b["mean_length_m"] is None else f"{b['mean_length_m']:.3f}"
            cv = "—" if b["cv"] is None else f"{b['cv']:.1%}"
            print(f"  {b['name']:<30} {mean:>9} {cv:>7}")
        if s["symmetric"]:
            print(f"  {'left/right bones':<46} {'asymmetry':>9}")
            for a in s["symmetric"]:
                v = "—" if a["asymmetry"] is None else f"{a['asymmetry']:.1%}"
                print(f"  {a['left'] + ' / ' + a['right']:<46} {v:>9}")
    return EXIT_OK


def register_parser(sub) -> None:
    p = sub.add_parser("info", help="describe a recording: joints, frames, states, bone lengths")
    p.add_argument("input", type=Path)
    add_io_args(p)
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=run)
