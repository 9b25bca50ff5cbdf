"""One exception root for everything skeljax raises at its boundary (I/O, CLI); where its
warnings point (`caller_stacklevel`)."""

from __future__ import annotations

import os
import sys


class SkeljaxError(Exception):
    """Root of every error skeljax raises on purpose."""


class ClusterError(SkeljaxError, RuntimeError):
    """A Dask cluster could not finish the work (no worker left, a task that kills workers)."""


class InputError(SkeljaxError, ValueError):
    """Bad input data: the message names the file, and where known the line, frame and joint.

    **Arguments:**

    - `message`: what is wrong and, where possible, what was expected.
    - `path`: the file being read or written.
    - `line`: 1-based line number in a text file.
    - `frame`: 0-based frame index.
    - `joint`: joint name (or index).
    """

    def __init__(
        self,
        message: str,
        *,
        path: str | os.PathLike | None = None,
        line: int | None = None,
        frame: int | None = None,
        joint: str | int | None = None,
    ):
        self.message = message
        self.path = None if path is None else os.fspath(path)
        self.line = line
        self.frame = frame
        self.joint = joint
        where = []
        if self.path is not None:
            where.append(self.path)
        if line is not None:
            where.append(f"line {line}")
        if frame is not None:
            where.append(f"frame {frame}")
        if joint is not None:
            where.append(f"joint {joint}")
        super().__init__(": ".join([*where, message]))


class FormatError(InputError):
    """A file is not of the format it claims to be, or is malformed."""


def caller_stacklevel() -> int:
    """`warnings.warn`'s `stacklevel` from the calling function that names the first frame
    outside skeljax: the user's call, however deep in the package the warning is raised
    (Python 3.11 has no `skip_file_prefixes`). The runtime type checks' wrappers (jaxtyping,
    beartype; on in the tests) are skipped with it."""

    def package(frame) -> str:
        return (frame.f_globals.get("__name__") or "").split(".")[0]

    frame = sys._getframe(1)
    while frame is not None and package(frame) in _CHECKERS:  # this function's own wrappers
        frame = frame.f_back
    level = 1  # `frame` calls `warnings.warn`
    while frame is not None and package(frame) in ("skeljax", *_CHECKERS):
        frame, level = frame.f_back, level + 1
    return level - 1 if frame is None else level


_CHECKERS = ("jaxtyping", "beartype")
