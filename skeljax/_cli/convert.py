"""`skeljax convert IN OUT`: between any readable and any writable format."""

from __future__ import annotations

from pathlib import Path

from ._common import EXIT_OK, add_io_args, add_units_arg, read_clips, write_options


def run(args) -> int:
    from .. import write
    from .._io._registry import check_writable

    fmt = check_writable(args.output, args.output_format)
    options = write_options(args, fmt, args.output)
    clips = read_clips(args.input, args.format, args.topology)
    write(args.output, clips, format=args.output_format, **options)
    print(f"wrote {args.output}: {len(clips)} body track(s), {sum(c.n_frames for c in clips)} frames")
    return EXIT_OK


def register_parser(sub) -> None:
    p = sub.add_parser("convert", help="convert between formats")
    p.add_argument("input", type=Path)
    p.add_argument("output", type=Path)
    add_io_args(p)
    p.add_argument("--output-format", help="output format (default: from the output extension)")
    add_units_arg(p)
    p.set_defaults(func=run)
