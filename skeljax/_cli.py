"""The `skeljax` command line. User errors print one line `error: …` and exit with status 2."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # argparse's own usage errors: one line, exit 2
        self.print_usage(sys.stderr)
        print(f"error: {message}", file=sys.stderr)
        raise SystemExit(EXIT_USAGE)


def _setup_jax(args) -> None:
    # Set before JAX is first used. float32 is the default: on the demo clips it agrees with
    # float64 to 0.01 mm mean / 1 mm max and solves 1.4–3x faster (README).
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    import jax

    if getattr(args, "float64", False):  # otherwise leave JAX's (or JAX_ENABLE_X64's) choice
        jax.config.update("jax_enable_x64", True)
    from ._cache import disable_compilation_cache, enable_compilation_cache

    if getattr(args, "no_cache", False):
        disable_compilation_cache()
    else:
        enable_compilation_cache()


def _read_clips(path, fmt=None, topology=None):
    from . import read

    clips = read(path, format=fmt, topology=topology)
    if not clips:
        from ._errors import InputError

        raise InputError("no body track found in the file", path=path)
    return clips


# --- info ---------------------------------------------------------------------------------


def _cmd_info(args) -> int:
    from ._metrics import clip_summary

    clips = _read_clips(args.input, args.format, args.topology)
    summaries = [clip_summary(c) for c in clips]
    if args.json:
        print(json.dumps({"file": str(args.input), "bodies": summaries}, indent=2))
        return EXIT_OK
    print(f"{args.input}: {len(clips)} body track(s)")
    for c, s in zip(clips, summaries):
        print(f"\nbody {c.body_id if c.body_id is not None else 0}: topology {c.topology.name}, "
              f"{c.n_joints} joints, {c.n_frames} frames, {c.fps:g} fps, {s['duration_s']:.2f} s")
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


# --- convert --------------------------------------------------------------------------------


def _cmd_convert(args) -> int:
    from . import write
    from ._io._registry import check_writable

    check_writable(args.output, args.output_format)
    clips = _read_clips(args.input, args.format, args.topology)
    write(args.output, clips, format=args.output_format)
    print(f"wrote {args.output}: {len(clips)} body track(s), {sum(c.n_frames for c in clips)} frames")
    return EXIT_OK


# --- refine -----------------------------------------------------------------------------------


def refine_summary_rows(raw, refined) -> list[tuple[str, str, str]]:
    """Before/after rows (bone-length CV, L/R asymmetry) for one body."""
    import numpy as np

    from ._metrics import bone_length_cv, lr_asymmetry

    cv0 = np.nanmean(bone_length_cv(raw.positions, raw.topology))
    cv1 = np.nanmean(bone_length_cv(refined.positions, raw.topology))
    rows = [("mean bone-length CV", f"{cv0:.2%}", f"{cv1:.2%}")]
    if raw.topology.symmetric:
        a0 = np.nanmean(lr_asymmetry(raw.positions, raw.topology))
        a1 = np.nanmean(lr_asymmetry(refined.positions, raw.topology))
        rows.append(("mean L/R asymmetry", f"{a0:.2%}", f"{a1:.2%}"))
    return rows


def _cmd_refine(args) -> int:
    from . import write
    from ._refine import refine

    from ._cli_config import config_from_args

    import numpy as np

    from ._errors import InputError
    from ._io._registry import check_writable

    config = config_from_args(args)
    check_writable(args.output, args.output_format)  # before any work: `-o out.parquet` fails now
    clips = _read_clips(args.input, args.format, args.topology)
    for clip in clips:
        if not np.isfinite(np.asarray(clip.positions)).all(axis=-1).any():
            body = clip.body_id if clip.body_id is not None else 0
            raise InputError(f"body {body}: no finite joint position in any frame: nothing to refine", path=args.input)
    results, failed = [], 0
    for clip in clips:
        body = clip.body_id if clip.body_id is not None else 0
        try:
            r = refine(clip, config)
        except ValueError as e:  # e.g. an empty track, or dense BFGS on a long clip
            raise InputError(f"body {body}: cannot refine: {e}", path=args.input) from None
        results.append(r)
        status = "converged" if r.converged else "NOT converged (result kept; try --max-steps)"
        failed += not r.converged
        print(f"body {body}: {clip.n_frames} frames, {r.steps} steps, {r.seconds:.2f} s, {status}; "
              f"energy {r.energy_initial:.4g} → {r.energy_final:.4g}; "
              f"unreliable joint-frames {1 - r.reliable.mean():.1%}")
        print("  terms: " + ", ".join(f"{k} {v:.4g}" for k, v in r.term_values.items()))
        for name, before, after in refine_summary_rows(clip, r):
            print(f"  {name:<22} {before:>8} → {after:>8}")
    out = [r.clip for r in results]
    fmt = check_writable(args.output, args.output_format)
    options = {"raw": clips} if fmt.name == "mcap" else {}
    if fmt.name == "npz":  # provenance (the NPZ contract only grows)
        from . import __version__

        options["metadata"] = {
            "config": config.to_json(), "skeljax_version": __version__,
            "solver": json.dumps([{"steps": r.steps, "converged": r.converged, "terms": r.term_values} for r in results]),
        }
    write(args.output, out, format=fmt.name, **options)
    print(f"wrote {args.output}")
    return EXIT_FAILED if failed else EXIT_OK


# --- demo -------------------------------------------------------------------------------------


def _cmd_demo(args) -> int:
    import numpy as np

    from . import synth, write
    from ._metrics import bone_length_cv, mean_joint_error
    from ._config import RefineConfig
    from ._refine import refine

    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    clean, corrupted = synth.kinect_like_demo(seed=args.seed, severity=args.severity, seconds=args.seconds)
    noisy = corrupted.clip
    print(f"demo: {noisy.n_frames} frames of built-in motion at {noisy.fps:g} fps seen by a virtual Kinect, "
          f"{args.severity} Kinect-like corruption (seed {args.seed})")
    rows = []
    for name, config in (("skeljax default", RefineConfig()), ("skeljax paper preset", RefineConfig.paper())):
        r = refine(noisy, config)
        rows.append((name, r))
    print(f"\n{'':<22} {'mean joint error':>17} {'bone-length CV':>15} {'steps':>6} {'time':>7}")
    cv = np.nanmean(bone_length_cv(noisy.positions, noisy.topology))
    print(f"{'raw input':<22} {mean_joint_error(noisy.positions, clean.positions) * 1000:>14.1f} mm {cv:>15.2%}")
    for name, r in rows:
        e = mean_joint_error(r.positions, clean.positions) * 1000
        cv = np.nanmean(bone_length_cv(r.positions, noisy.topology))
        print(f"{name:<22} {e:>14.1f} mm {cv:>15.2%} {r.steps:>6} {r.seconds:>6.2f}s")
    refined = rows[0][1]
    write(out / "demo.npz", refined.clip)
    write(out / "demo_raw.npz", noisy)
    write(out / "demo.mcap", refined.clip, raw=[noisy])
    try:
        from . import plot

        plot.demo_figure(clean, noisy, refined, out / "demo.png")
        png = ", demo.png"
    except ImportError:
        png = ""
    print(f"\nwrote {out}/demo.npz, demo_raw.npz, demo.mcap (open in Foxglove){png} "
          f"in {time.perf_counter() - start:.1f} s")
    return EXIT_OK


# --- main ---------------------------------------------------------------------------------------


def _add_io_args(p, topology_help="reduce or map to this topology (preset name or .json/.toml file)"):
    p.add_argument("--format", help="input format (default: detected from extension and content)")
    p.add_argument("--topology", help=topology_help)


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = _Parser(prog="skeljax", description="Refine depth-camera skeletons (Li et al., Sensors 2019).")
    parser.add_argument("--version", action="version", version=f"skeljax {__version__}")
    parser.add_argument("--float64", action="store_true", help="solve in float64 (1.4–3x slower, measured; default float32)")
    parser.add_argument("--no-cache", dest="no_cache", action="store_true",
                        help="do not keep compiled programs on disk (default: kept in $SKELJAX_CACHE_DIR, "
                             "else $XDG_CACHE_HOME/skeljax/jax, else ~/.cache/skeljax/jax; SKELJAX_CACHE_DIR=off "
                             "switches it off too)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    p = sub.add_parser("info", help="describe a recording: joints, frames, states, bone lengths")
    p.add_argument("input", type=Path)
    _add_io_args(p)
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=_cmd_info)

    p = sub.add_parser("convert", help="convert between formats")
    p.add_argument("input", type=Path)
    p.add_argument("output", type=Path)
    _add_io_args(p)
    p.add_argument("--output-format", help="output format (default: from the output extension)")
    p.set_defaults(func=_cmd_convert)

    p = sub.add_parser("refine", help="refine one recording (every body in it)")
    p.add_argument("input", type=Path)
    p.add_argument("-o", "--output", type=Path, required=True, help="output file (.npz, .mcap, .csv)")
    _add_io_args(p)
    p.add_argument("--output-format", help="output format (default: from the output extension)")
    from ._cli_config import add_config_args

    add_config_args(p)
    p.set_defaults(func=_cmd_refine)

    p = sub.add_parser("demo", help="refine a built-in synthetic Kinect recording and compare with ground truth")
    p.add_argument("-o", "--output", default="skeljax_demo", help="output folder (default ./skeljax_demo)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--severity", choices=("mild", "moderate", "severe"), default="moderate")
    p.add_argument("--seconds", type=float, default=10.0, help="length of the built-in motion (default 10 s)")
    p.set_defaults(func=_cmd_demo)

    for module, adders in (("_cli_batch", ("add_batch_command", "add_search_command")),
                           ("_cli_report", ("add_report_command",))):
        try:
            mod = __import__(f"skeljax.{module}", fromlist=list(adders))
        except ModuleNotFoundError as e:
            if e.name != f"skeljax.{module}":
                raise
            continue
        for name in adders:
            getattr(mod, name)(sub)
    return parser


def main(argv=None) -> int:
    from ._errors import SkeljaxError

    parser = build_parser()
    args = parser.parse_args(argv)
    _setup_jax(args)
    try:
        return int(args.func(args) or 0)
    except SkeljaxError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except BrokenPipeError:
        # `skeljax info FILE | head -1`: the reader left; no traceback (Python's documented recipe).
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return EXIT_OK
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
