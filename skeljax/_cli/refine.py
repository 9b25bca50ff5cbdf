"""`skeljax refine IN -o OUT`: refine every body of one recording."""

from __future__ import annotations

from pathlib import Path

from ._common import (
    EXIT_FAILED,
    EXIT_OK,
    add_config_args,
    add_io_args,
    config_from_args,
    add_units_arg,
    config_request,
    read_clips,
    write_options,
)


def refine_summary_rows(raw, refined) -> list[tuple[str, str, str]]:
    """Before/after rows (bone-length CV, L/R asymmetry) for one body."""
    import numpy as np

    from .._metrics import bone_length_cv, lr_asymmetry

    cv0 = np.nanmean(bone_length_cv(raw.positions, raw.topology))
    cv1 = np.nanmean(bone_length_cv(refined.positions, raw.topology))
    rows = [("mean bone-length CV", f"{cv0:.2%}", f"{cv1:.2%}")]
    if raw.topology.symmetric:
        a0 = np.nanmean(lr_asymmetry(raw.positions, raw.topology))
        a1 = np.nanmean(lr_asymmetry(refined.positions, raw.topology))
        rows.append(("mean L/R asymmetry", f"{a0:.2%}", f"{a1:.2%}"))
    return rows


def run(args) -> int:
    import numpy as np

    from .._errors import InputError
    from .._io._registry import check_writable
    from .._provenance import write_refined
    from . import _lean

    request = config_request(args)
    # A warm cache: the stored programs run without building the configuration or importing the
    # solver stack (`_lean`; the same results). Checked first, as before: the configuration,
    # then the output's format, then the input.
    warm = _lean.load_config(request) if _lean.enabled() else None
    config = None if warm is not None else config_from_args(args, request)
    fmt = check_writable(args.output, args.output_format)  # before any work: `-o out.parquet` fails now
    options = write_options(args, fmt, args.output)  # `--units m` for a TRC output, refused for others
    clips = read_clips(args.input, args.format, args.topology)
    for clip in clips:
        if not np.isfinite(np.asarray(clip.positions)).all(axis=-1).any():
            raise InputError(f"body {_body(clip)}: no finite joint position in any frame: nothing to refine", path=args.input)
    results = None if warm is None else _lean.refine_clips(*warm, clips)
    if results is None:
        config = config_from_args(args, request) if config is None else config
        config_json, swaps = config.to_json(), config.swaps is not None
        results = []
        for clip in clips:
            results.append(_refine_one(args, clip, config))
            _report(clip, results[-1], swaps)
        if _lean.enabled():
            for clip in clips:
                _lean.record(request, config, clip)
    else:
        config_json, swaps = warm[1].config_json, warm[1].swaps
        for clip, r in zip(clips, results, strict=True):
            _report(clip, r, swaps)
    failed = sum(not r.converged for r in results)
    if fmt.writes_raw:
        options["raw"] = clips  # the raw skeleton beside the refined one
    # With the provenance (config, skeljax_version, solver) in NPZ, CSV and MCAP, as `batch`.
    write_refined(args.output, results, config_json, format=fmt.name, **options)
    print(f"wrote {args.output}")
    return EXIT_FAILED if failed else EXIT_OK


def _body(clip):
    """The body number the messages name (0 for a file of one unnamed body)."""
    return clip.body_id if clip.body_id is not None else 0


def _refine_one(args, clip, config):
    """`refine(clip, config)` (the full path); a clip it cannot refine is an `InputError`."""
    import sys

    from .._errors import InputError
    from .._host import MAX_PADDED_REFINE, refine_length
    from .._refine import program_cached, refine

    body = _body(clip)
    if program_cached(clip, config) is False:
        # The first run on a machine compiles for ~10 s: say so at once (stderr, so stdout stays
        # the same whether the program was compiled or loaded).
        # A program serves a whole length bucket (`refine_length`): name the bucket, so that a user
        # sees why a clip of another length in it does not compile again.
        serves = (f"the {refine_length(clip.n_frames)}-frame bucket; once per machine and length bucket"
                  if clip.n_frames <= MAX_PADDED_REFINE else "unpadded; once per machine and clip length")
        print(f"body {body}: compiling the solver for {clip.n_frames} frames ({serves}; later runs load it)…",
              file=sys.stderr, flush=True)
    try:
        return refine(clip, config)
    except ValueError as e:  # e.g. an empty track, timestamps going back, dense BFGS on a long clip
        reason = str(e).removeprefix(f"{clip.source}: ") if clip.source else str(e)
        raise InputError(f"body {body}: cannot refine: {reason}", path=args.input) from None


def _report(clip, r, swaps: bool) -> None:
    """The lines printed for one refined body."""
    body = _body(clip)
    status = "converged" if r.converged else "NOT converged (result kept; try --max-steps)"
    print(f"body {body}: {clip.n_frames} frames, {r.steps} steps, {r.seconds:.2f} s, {status}; "
          f"energy {r.energy_initial:.4g} → {r.energy_final:.4g}; "
          f"unreliable joint-frames {1 - r.reliable.mean():.1%}")
    print("  terms: " + ", ".join(f"{k} {v:.4g}" for k, v in r.term_values.items()))
    if swaps:
        counts = r.swap_counts
        print("  left/right swaps repaired (frames): "
              + (", ".join(f"{g} {n}" for g, n in counts.items()) if any(counts.values()) else "none"))
    for name, before, after in refine_summary_rows(clip, r):
        print(f"  {name:<22} {before:>8} → {after:>8}")


def register_parser(sub) -> None:
    p = sub.add_parser("refine", help="refine one recording (every body in it)")
    p.add_argument("input", type=Path)
    p.add_argument("-o", "--output", type=Path, required=True, help="output file (.npz, .mcap, .csv, .trc, .c3d, ...)")
    add_io_args(p)
    p.add_argument("--output-format", help="output format (default: from the output extension)")
    add_units_arg(p)
    add_config_args(p)
    p.set_defaults(func=run)
