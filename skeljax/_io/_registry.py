"""The format registry, detection and the atomic-write wrapper."""

from __future__ import annotations

import dataclasses
import importlib
import os
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .._clip import Clip
from .._errors import FormatError, InputError
from .._topology import Topology, get_topology

# reader(path, topology_or_None) -> list of clips (one per body track)
Reader = Callable[[Path, Topology | None], list[Clip]]
# writer(path, clips, **options) -> None; writes to exactly `path` (the caller makes it atomic)
Writer = Callable[..., None]
# sniff(path, head) -> True when the first bytes `head` look like this format
Sniffer = Callable[[Path, bytes], bool]


# read_metadata(path) -> the `metadata=` strings a writer stored (empty when none)
MetadataReader = Callable[[Path], dict[str, str]]


@dataclasses.dataclass(frozen=True)
class Format:
    """One file format: its name (as given to `--format`), extensions, and functions.

    `read_metadata` is set for the formats that store string metadata beside the clips (a
    refined output's provenance, `skeljax._provenance`): their writer takes `metadata=` (a dict
    of str to str) and `read_metadata(path)` gives it back. `writes_raw`: the writer also takes
    `raw=` (the input clips, stored beside the refined ones: MCAP's `/skeleton/raw`, C3D's `raw_`
    points), which the commands that refine pass.
    """

    name: str
    extensions: tuple[str, ...]
    read: Reader | None = None
    write: Writer | None = None
    sniff: Sniffer | None = None
    description: str = ""
    read_metadata: MetadataReader | None = None
    writes_raw: bool = False


# Modules that each define `FORMAT` (or `FORMATS`) at import time.
_MODULES = ("npz", "ntu", "kinect_csv", "kinect_sdk_csv", "azure", "nuitrack", "bvh", "mcap", "csv_out", "trc", "c3d")


def _load_formats() -> dict[str, Format]:
    formats: dict[str, Format] = {}
    for m in _MODULES:
        try:
            mod = importlib.import_module(f".{m}", __package__)
        except ModuleNotFoundError as e:
            if e.name and e.name.endswith(f"_io.{m}"):
                continue  # format module not written yet
            raise
        for f in getattr(mod, "FORMATS", ()) or (getattr(mod, "FORMAT", None),):
            if f is not None:
                formats[f.name] = f
    return formats


FORMATS: dict[str, Format] = _load_formats()

_HEAD_BYTES = 8192


def detect_format(path: str | os.PathLike, *, for_writing: bool = False) -> Format:
    """The format of `path`: by extension, then (for reading) by content among candidates."""
    path = Path(path)
    suffix = "".join(path.suffixes[-1:]).lower()
    candidates = [f for f in FORMATS.values() if suffix in f.extensions]
    if for_writing:
        candidates = [f for f in candidates if f.write is not None]
        if not candidates:
            raise InputError(
                f"cannot write {suffix or 'files without extension'}: writable formats are "
                + ", ".join(f"{f.name} ({'/'.join(f.extensions)})" for f in FORMATS.values() if f.write),
                path=path,
            )
        # Several writers share an extension (.csv): the format named after it is the default.
        exact = [f for f in candidates if f.name == suffix.lstrip(".")]
        return (exact or candidates)[0]
    candidates = [f for f in candidates if f.read is not None] or [
        f for f in FORMATS.values() if f.read is not None and f.sniff is not None
    ]
    if len(candidates) == 1 and candidates[0].sniff is None:
        return candidates[0]
    try:
        with open(path, "rb") as fh:
            head = fh.read(_HEAD_BYTES)
    except OSError as e:
        raise InputError(f"cannot open: {e.strerror}", path=path) from None
    for f in candidates:
        if f.sniff is None or f.sniff(path, head):
            return f
    raise InputError(
        "unrecognised file format; pass --input-format (or --format) with one of: " + ", ".join(sorted(FORMATS)),
        path=path,
    )


def _get(name: str, path: Path) -> Format:
    try:
        return FORMATS[name]
    except KeyError:
        raise InputError(
            f"unknown format {name!r}; known formats: {', '.join(sorted(FORMATS))}", path=path
        ) from None


def read(
    path: str | os.PathLike, *, format: str | None = None, topology: Topology | str | None = None
) -> list[Clip]:
    """Read every body track in `path`.

    **Arguments:**

    - `path`: the file.
    - `format`: a name in `FORMATS`; detected from extension and content when `None`.
    - `topology`: for formats that need one (BVH, NuiTrack) the target; for the others the
      clips are reduced to it by joint name (e.g. `"kinect_v2_21"`).

    **Returns:** a list of `Clip`s, one per body track (possibly empty).
    """
    path = Path(path)
    if not path.exists():
        raise InputError("no such file", path=path)
    fmt = _get(format, path) if format else detect_format(path)
    if fmt.read is None:
        raise InputError(f"format {fmt.name!r} cannot be read", path=path)
    target = None if topology is None else get_topology(topology)
    clips = fmt.read(path, target)
    for k, clip in enumerate(clips):
        check_plausible(clip, path, body=k if len(clips) > 1 else None)
    if target is not None:
        clips = [c if c.topology == target else c.to_topology(target) for c in clips]
    return clips


MAX_COORDINATE = 100.0  # metres: a body tracker sees a few metres; more is a unit or parse error


def check_plausible(clip: Clip, path: Path, body: int | None = None) -> None:
    """A `FormatError` naming the frame and joint of the first coordinate beyond
    `MAX_COORDINATE` metres (millimetres read as metres, an overflowed field)."""
    pos = np.asarray(clip.positions)
    far = np.abs(np.nan_to_num(pos, nan=0.0)) > MAX_COORDINATE
    if far.any():
        f, j, a = np.argwhere(far)[0]
        where = "" if body is None else f"body {body}: "
        raise FormatError(
            f"{where}coordinate {'xyz'[a]} = {pos[f, j, a]:.6g} m is not a plausible position "
            f"(|x| ≤ {MAX_COORDINATE:g} m): wrong units (millimetres?) or a corrupt field",
            path=path, frame=int(f), joint=clip.topology.joints[j],
        )


def current_umask() -> int:
    """The process's file-mode creation mask (read without changing it for good)."""
    mask = os.umask(0)
    os.umask(mask)
    return mask


def check_writable(path: str | os.PathLike, format: str | None = None) -> Format:
    """The format `write` would use for `path`; raises `InputError` before any work is done
    when there is none (e.g. `out.parquet`)."""
    path = Path(path)
    fmt = _get(format, path) if format else detect_format(path, for_writing=True)
    if fmt.write is None:
        raise InputError(f"format {fmt.name!r} cannot be written", path=path)
    return fmt


def write(
    path: str | os.PathLike, clips: Clip | Sequence[Clip], *, format: str | None = None, **options: Any
) -> Path:
    """Write `clips` to `path` atomically (a temporary file in the same folder, then a rename).

    `options` go to the format's writer (e.g. `raw=` clips for MCAP). Returns the path.
    """
    path = Path(path)
    if isinstance(clips, Clip):
        clips = [clips]
    fmt = check_writable(path, format)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        fmt.write(Path(tmp), list(clips), **options)
        # mkstemp creates 0600; a finished output gets what a plain open() would (0666 & ~umask).
        os.chmod(tmp, 0o666 & ~current_umask())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return path
