"""The `skeljax` command line: one module per command, each with `register_parser(subparsers)`
and `run(args)`. User errors print one line `error: …` and exit with status 2."""

from __future__ import annotations

import argparse
import os
import sys
import warnings

from . import batch, convert, demo, info, refine, report, search, stream
from ._common import EXIT_FAILED, EXIT_OK, EXIT_USAGE

__all__ = ["EXIT_FAILED", "EXIT_OK", "EXIT_USAGE", "build_parser", "main"]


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
    elif args.command == "search" and not jax.config.jax_enable_x64:
        name = search.influence_probed(args)
        if name is not None:
            jax.config.update("jax_enable_x64", True)
            print(f"criterion {name}: solving in float64 (its influence probes are linear solves through the "
                  "refinement, which do not converge in float32)", file=sys.stderr)
    from .._cache import disable_compilation_cache, enable_compilation_cache

    if getattr(args, "no_cache", False):
        disable_compilation_cache()
    else:
        enable_compilation_cache()


def build_parser() -> argparse.ArgumentParser:
    from .. import __version__

    parser = _Parser(prog="skeljax", description="Refine depth-camera skeletons (Li et al., Sensors 2019).")
    parser.add_argument("--version", action="version", version=f"skeljax {__version__}")
    parser.add_argument("--float64", action="store_true", help="solve in float64 (1.4–3x slower, measured; default float32)")
    parser.add_argument("--no-cache", dest="no_cache", action="store_true",
                        help="do not keep compiled programs on disk (default: JAX's cache in $SKELJAX_CACHE_DIR, "
                             "else $XDG_CACHE_HOME/skeljax/jax, else ~/.cache/skeljax/jax, and whole executables "
                             "in its programs/ folder, SKELJAX_PROGRAM_CACHE=off for JAX's cache alone; "
                             "SKELJAX_CACHE_DIR=off switches both off)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    for command in (info, convert, refine, demo, batch, search, report, stream):
        command.register_parser(sub)
    parser.set_defaults(commands=sub.choices)
    return parser


def _reject_unknown(args, extras) -> None:
    """An unknown flag: the subcommand's usage and the nearest flag it has (argparse would print
    the top-level usage)."""
    import difflib

    command = args.commands[args.command]
    flags = [o for a in command._actions for o in a.option_strings]
    first = next((e for e in extras if e.startswith("-")), extras[0])
    near = difflib.get_close_matches(first.split("=", 1)[0], flags, n=1, cutoff=0.6)
    hint = f" (did you mean {near[0]}?)" if near else ""
    command.error(f"unrecognized arguments: {' '.join(extras)}{hint}")


def main(argv=None) -> int:
    from .._errors import SkeljaxError

    parser = build_parser()
    args, extras = parser.parse_known_args(argv)
    if extras:
        _reject_unknown(args, extras)
    _setup_jax(args)
    format_warning = warnings.formatwarning
    warnings.formatwarning = _one_line_warning  # restored below: `main` may run inside a library's process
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
    finally:
        warnings.formatwarning = format_warning


def _one_line_warning(message, category, filename, lineno, line=None) -> str:
    """A warning as the CLI prints it: one line like its errors, without the library's source
    line (skeljax's own warnings already name the file, frame and joint)."""
    if category.__module__.split(".")[0] == "skeljax":
        return f"warning: {message}\n"
    return f"warning: {category.__name__}: {message}\n"


