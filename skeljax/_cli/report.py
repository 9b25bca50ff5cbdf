"""`skeljax report INPUT [-o DIR]`: refine every body of a recording and write the paper's figures."""

from __future__ import annotations

import re
from pathlib import Path


def register_parser(subparsers) -> None:
    """Register the `report` subcommand on an argparse subparsers object."""
    p = subparsers.add_parser(
        "report", help="refine a recording and write figures (bone variance, lengths, predictions, skeletons)"
    )
    p.add_argument("input", type=Path)
    p.add_argument("-o", "--output", type=Path, help="output folder (default ./<input stem>_report)")
    p.add_argument("--format", help="input format (default: detected from extension and content)")
    p.add_argument("--topology", help="reduce or map to this topology (preset name or .json/.toml file)")
    p.set_defaults(func=run)


def _safe(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_") or "body"


def run(args) -> int:
    from .. import InputError, read, refine
    from .. import plot

    clips = read(args.input, format=args.format, topology=args.topology)
    if not clips:
        raise InputError("no body track found in the file", path=args.input)
    out = args.output if args.output is not None else Path(f"{Path(args.input).stem}_report")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(f"cannot create the output folder: {e.strerror}", path=out) from None
    for i, clip in enumerate(clips):
        tag = f"body{i}" if clip.body_id is None else f"body{i}_{_safe(str(clip.body_id))}"
        if clip.n_frames < 2:
            print(f"{tag}: {clip.n_frames} frame(s), skipped")
            continue
        refined = refine(clip)
        state = "converged" if refined.converged else "NOT converged"
        print(f"{tag}: {clip.n_frames} frames, {refined.steps} steps, {state}, {refined.seconds:.1f} s")
        figures = {
            "bone_variance": lambda p: plot.bone_length_variance(clip, refined, p),
            "bone_length": lambda p: plot.bone_length_series(clip, refined, None, p),
            "prediction_distances": lambda p: plot.prediction_distances(clip, refined, p),
            "skeletons": lambda p: plot.skeleton_overlay(clip, refined, None, p),
        }
        for name, draw in figures.items():
            path = out / f"{tag}_{name}.png"
            draw(path)
            print(path)
    return 0
