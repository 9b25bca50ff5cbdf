"""OpenSim's TRC marker files (format `trc`): `skeljax refine -o out.trc`, and TRC in.

The joint centres of each body become the markers of one TRC 4 file, the layout OpenSim's
`TRCFileAdapter` writes and reads (and Pose2Sim's TRC files), tab-separated::

    PathFileType	4	(X/Y/Z)	out.trc
    DataRate	CameraRate	NumFrames	NumMarkers	Units	OrigDataRate	OrigDataStartFrame	OrigNumFrames
    30	30	300	21	mm	30	1	300
    Frame#	Time	SpineBase			SpineMid			...
    		X1	Y1	Z1	X2	Y2	Z2	...
    <blank line>
    1	0.000000	-1510.123456	-221.000000	-12.500000	...

- Marker names are the topology's joint names (non-empty, unique, without tabs, line breaks
  or edge spaces: an `InputError` before anything is written otherwise).
- `Frame#` counts from 1 (OpenSim's writer; `OrigDataStartFrame` 1); `Time` is the clip's
  `Clip.times` in seconds (six decimals). `DataRate`, `CameraRate` and `OrigDataRate` are the
  clip's fps.
- Every field of a data row is followed by a tab, as OpenSim writes them: a missing joint
  (NaN) is three empty fields, which OpenSim reads as a NaN marker (also when it is the last
  marker of the row).
- `Units`: `mm` (the default, OpenSim's) or `m` (writer keyword `units=`); six decimals in
  mm, nine in m (a nanometre either way).

**Axes.** skeljax's clips are in camera coordinates (Kinect v2's: origin at the sensor, +x to
the sensor's left, +y up, +z along the optical axis, away from the sensor; right-handed).
OpenSim's ground frame has +y up, +x forward and +z to the right. With the person facing
the sensor, forward is toward the sensor (−z_cam) and the person's right is the sensor's left
(+x_cam), so by default (`frame="opensim"`) every position is rotated by ::

    p_opensim = R @ p_camera,   R = [[0, 0, -1],
                                     [0, 1,  0],
                                     [1, 0,  0]]

i.e. x_os = −z_cam, y_os = y_cam, z_os = x_cam: a proper rotation (det R = +1) of −90° about
the vertical axis y (clockwise seen from above), so up stays up and no left/right mirroring
happens. The origin stays at the sensor (OpenSim does not need the floor at y = 0 for IK; the
floor is about the sensor's height below it). `frame="camera"` keeps the camera axes; such a
file says so with a fifth field `skeljax:frame=camera` on line 1 (OpenSim reads line 1 only
for its first word).

**One file per body.** A file holds one body: body 0 of the clips goes to the path given
(`out.trc`), body k ≥ 1 to `out_body<k>.trc` beside it (`out_body1.trc`, `out_body2.trc`, …;
`body_path`). Files of an earlier run with more bodies are not removed. Written through
`skeljax.write` (`-o out.trc`), all files are written to temporary files first and renamed
only when every body has been written.

**Reading** (`read_trc`) gives one clip (a TRC file is one body). Positions are converted to
metres (`Units` mm, cm or m) and back to camera coordinates: by `R.T` unless line 1 says
`skeljax:frame=camera` (or `frame="camera"` is passed; `frame="opensim"` forces the rotation
back). Empty fields are missing joints (NaN, state 0), the others tracked (state 2). The
topology: the one passed, its joints taken from the markers of those names; otherwise the
preset whose joints are exactly the file's markers. `timestamps` are the `Time` column, or
`None` when it is `frame / fps` (to the printed precision).
"""

from __future__ import annotations

import os
import re
import tempfile
from pathlib import Path

import numpy as np

from .._clip import Clip
from .._errors import FormatError, InputError
from .._topology import PRESETS, Topology
from ._registry import Format

# p_opensim = R @ p_camera (see the module docstring).
R_CAMERA_TO_OPENSIM = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
UNITS: dict[str, float] = {"mm": 0.001, "cm": 0.01, "m": 1.0}  # metres per file unit
_DECIMALS = {"mm": 6, "m": 9}
_FRAMES = ("opensim", "camera")
_CAMERA_TAG = "skeljax:frame=camera"
_KEYS = ("DataRate", "CameraRate", "NumFrames", "NumMarkers", "Units", "OrigDataRate",
         "OrigDataStartFrame", "OrigNumFrames")
# `skeljax.write`'s temporary file: ".<name>.<8 random characters>.tmp" (tempfile.mkstemp).
_TEMP_NAME = re.compile(r"^\.(?P<name>.+)\.[a-z0-9_]{8}\.tmp$")


def body_path(path: str | os.PathLike, body: int) -> Path:
    """The file of body `body`: `path` itself for body 0, `<stem>_body<k><suffix>` for k ≥ 1."""
    path = Path(path)
    return path if body == 0 else path.with_name(f"{path.stem}_body{body}{path.suffix}")


def discard(pending: list[tuple[Path, Path]]) -> None:
    """Remove the temporary files of a multi-body write that failed (`(temporary, target)` pairs)."""
    for tmp, _ in pending:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass


def check_marker_names(topology: Topology, path: Path) -> None:
    """An `InputError` when `topology`'s joint names cannot be TRC marker names (empty,
    duplicate, tab, line break, edge spaces)."""
    names = topology.joints
    for name in names:
        if not name or name != name.strip() or any(ch in name for ch in "\t\r\n"):
            raise InputError(
                f"joint name {name!r} of topology {topology.name!r} cannot be a TRC marker name "
                "(empty, tab, line break or edge spaces)", path=path,
            )
    if len(set(names)) != len(names):  # pragma: no cover - Topology refuses duplicates already
        raise InputError(f"topology {topology.name!r}: duplicate joint names", path=path)


def _check(clips: list[Clip], path: Path, units: str, frame: str) -> None:
    if units not in _DECIMALS:
        raise InputError(f"TRC units must be 'mm' or 'm', got {units!r}", path=path)
    if frame not in _FRAMES:
        raise InputError(f"TRC frame must be 'opensim' or 'camera', got {frame!r}", path=path)
    if not clips:
        raise InputError("nothing to write: no clips", path=path)
    for k, clip in enumerate(clips):
        check_marker_names(clip.topology, path)
        if clip.n_frames == 0:
            raise InputError(f"body {k}: no frames: a TRC file needs at least one", path=path)
        if not np.isfinite(clip.times).all():
            raise InputError(f"body {k}: frames without a finite time cannot be written to TRC", path=path)


def _text(clip: Clip, name: str, units: str, frame: str) -> str:
    nj, n = clip.n_joints, clip.n_frames
    pos = np.asarray(clip.positions, dtype=np.float64)
    if frame == "opensim":
        pos = pos @ R_CAMERA_TO_OPENSIM.T
    pos = pos / UNITS[units]
    rate = format(clip.fps, ".10g")
    first = f"PathFileType\t4\t(X/Y/Z)\t{name}" + (f"\t{_CAMERA_TAG}" if frame == "camera" else "")
    lines = [
        first,
        "\t".join(_KEYS),
        "\t".join([rate, rate, str(n), str(nj), units, rate, "1", str(n)]),
        "Frame#\tTime\t" + "".join(f"{j}\t\t\t" for j in clip.topology.joints),
        "\t\t" + "".join(f"X{i}\tY{i}\tZ{i}\t" for i in range(1, nj + 1)),
        "",
    ]
    cells = np.char.mod(f"%.{_DECIMALS[units]}f", pos.reshape(n, 3 * nj))
    cells[~np.isfinite(pos.reshape(n, 3 * nj))] = ""
    frames = np.arange(1, n + 1).astype(str)
    times = np.char.mod("%.6f", np.asarray(clip.times, dtype=np.float64))
    rows = ["\t".join([f, t, *row]) + "\t" for f, t, row in zip(frames, times, cells.tolist(), strict=True)]
    return "\n".join(lines + rows) + "\n"


def _atomic_text(path: Path, text: str) -> Path:
    """`text` in a temporary file beside `path` (renamed by the caller)."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "w", newline="") as fh:
        fh.write(text)
    from ._registry import current_umask  # defined after the registry imports this module

    os.chmod(tmp, 0o666 & ~current_umask())
    return Path(tmp)


def write_trc(path: str | os.PathLike, clips: Clip | list[Clip], *, units: str = "mm",
              frame: str = "opensim") -> list[Path]:
    """Write each clip as a TRC file: body 0 to `path`, body k to `body_path(path, k)`.

    **Arguments:**

    - `path`: the first body's file (`.trc`).
    - `clips`: one clip per body.
    - `units`: `"mm"` (OpenSim's default) or `"m"`.
    - `frame`: `"opensim"` (rotate camera axes to OpenSim's, `R_CAMERA_TO_OPENSIM`) or
      `"camera"` (keep them).

    Returns the paths written. Each file is written atomically.
    """
    path = Path(path)
    clips = [clips] if isinstance(clips, Clip) else list(clips)
    _check(clips, path, units, frame)
    path.parent.mkdir(parents=True, exist_ok=True)
    return _write_all(path, path, clips, units, frame, main_is_temp=False)


def _write_all(path: Path, final: Path, clips: list[Clip], units: str, frame: str, *, main_is_temp: bool) -> list[Path]:
    """Body 0's text to `path` (itself a temporary file when `main_is_temp`, renamed by the
    caller), the others' to temporary files renamed to `body_path(final, k)` at the end."""
    pending: list[tuple[Path, Path]] = []
    try:
        for k, clip in enumerate(clips):
            target = body_path(final, k)
            text = _text(clip, target.name, units, frame)
            if k == 0 and main_is_temp:
                with open(path, "w", newline="") as fh:
                    fh.write(text)
            else:
                pending.append((_atomic_text(target, text), target))
        for tmp, target in pending:
            os.replace(tmp, target)
    except BaseException:
        discard(pending)
        raise
    return [body_path(final, k) for k in range(len(clips))]


def _write_format(path: Path, clips: list[Clip], *, units: str = "mm", frame: str = "opensim") -> None:
    """The registry's writer: `path` is `skeljax.write`'s temporary file for the output; the
    other bodies' files go beside the output's final name (`body_path`)."""
    path = Path(path)
    m = _TEMP_NAME.match(path.name)
    final = path.with_name(m.group("name")) if m else path
    _check(clips, final, units, frame)
    _write_all(path, final, clips, units, frame, main_is_temp=m is not None)


def _fields(line: str) -> list[str]:
    """Tab-separated fields with OpenSim's rule: a trailing tab ends the line, adds no field."""
    line = line.rstrip("\r\n")
    parts = line.split("\t")
    if parts and parts[-1] == "":
        parts.pop()
    return [p.strip() for p in parts]


def read_trc(path: str | os.PathLike, topology: Topology | None = None, *, frame: str | None = None) -> list[Clip]:
    """Read a TRC file as one clip in camera coordinates, metres (see the module docstring).

    `frame`: `None` (from line 1: `skeljax:frame=camera` there means camera axes, else
    OpenSim's), `"opensim"` or `"camera"`.
    """
    from .kinect_csv import read_text_lines

    path = Path(path)
    if frame is not None and frame not in _FRAMES:
        raise InputError(f"TRC frame must be 'opensim' or 'camera', got {frame!r}", path=path)
    lines = read_text_lines(path)
    if len(lines) < 5 or not lines[0].split() or lines[0].split()[0] != "PathFileType":
        raise FormatError("not a TRC file: expected 'PathFileType' on line 1 and 5 header lines", path=path, line=1)
    if frame is None:
        frame = "camera" if _CAMERA_TAG in lines[0].split("\t") else "opensim"
    keys = [k for k in _fields(lines[1]) if k]
    values = [v for v in _fields(lines[2]) if v]
    if keys != list(_KEYS):
        raise FormatError(f"line 2: expected the keys {' '.join(_KEYS)}", path=path, line=2)
    if len(values) != len(keys):
        raise FormatError(f"line 3: expected {len(keys)} values, got {len(values)}", path=path, line=3)
    meta = dict(zip(keys, values, strict=True))
    try:
        fps = float(meta["DataRate"])
        n_markers = int(meta["NumMarkers"])
        if not (np.isfinite(fps) and fps > 0) or n_markers < 1:
            raise ValueError
    except ValueError:
        raise FormatError(
            f"line 3: expected a positive DataRate and NumMarkers, got {meta['DataRate']!r}, {meta['NumMarkers']!r}",
            path=path, line=3,
        ) from None
    unit = meta["Units"].lower()
    if unit not in UNITS:
        raise FormatError(f"line 3: Units must be one of {', '.join(UNITS)}, got {meta['Units']!r}", path=path, line=3)
    labels = [c for c in _fields(lines[3]) if c]
    if labels[:2] != ["Frame#", "Time"] or len(labels) != n_markers + 2:
        raise FormatError(
            f"line 4: expected 'Frame#', 'Time' and {n_markers} marker names, got {len(labels)} labels",
            path=path, line=4,
        )
    markers = labels[2:]
    if len(set(markers)) != len(markers):
        raise FormatError("line 4: duplicate marker names", path=path, line=4)
    rows, numbers = [], []
    for i, line in enumerate(lines[5:], start=6):
        if not line.strip():
            if rows:
                break  # OpenSim: an empty line after the data ends it
            continue
        fields = _fields(line)
        if len(fields) != 2 + 3 * n_markers:
            raise FormatError(f"expected {2 + 3 * n_markers} fields, got {len(fields)}", path=path, line=i)
        rows.append(fields)
        numbers.append(i)
    if not rows:
        raise FormatError("no data rows", path=path)
    table = np.full((len(rows), 2 + 3 * n_markers), np.nan)
    for r, (fields, i) in enumerate(zip(rows, numbers, strict=True)):
        for c, text in enumerate(fields):
            if text:
                try:
                    table[r, c] = float(text)
                except ValueError:
                    joint = None if c < 2 else markers[(c - 2) // 3]
                    raise FormatError(f"expected a number, got {text!r}", path=path, line=i, joint=joint) from None
            elif c < 2:
                raise FormatError(f"{('Frame#', 'Time')[c]}: empty field", path=path, line=i)
    times = table[:, 1]
    pos = table[:, 2:].reshape(len(rows), n_markers, 3)
    pos[np.isnan(pos).any(axis=-1)] = np.nan  # a marker with any empty component is missing
    pos = pos * UNITS[unit]
    if frame == "opensim":
        pos = pos @ R_CAMERA_TO_OPENSIM  # R.T applied to each row vector: back to camera axes
    if topology is None:
        matches = [t for t in PRESETS.values() if set(t.joints) == set(markers)]
        if not matches:
            raise FormatError(
                f"the {n_markers} markers match no preset topology's joints; pass a topology "
                "(--topology) whose joint names are among the markers", path=path, line=4,
            )
        topology = matches[0]
    missing = [j for j in topology.joints if j not in markers]
    if missing:
        raise FormatError(
            f"topology {topology.name!r}: joints {missing} are not markers of this file", path=path, line=4,
        )
    index = {m: k for k, m in enumerate(markers)}
    pos = pos[:, [index[j] for j in topology.joints]]
    n = len(rows)
    timestamps = None if np.all(np.abs(times - np.arange(n) / fps) <= 6e-7) else times
    return [Clip(positions=pos, topology=topology, fps=fps, timestamps=timestamps, source=os.fspath(path))]


def _sniff(path: Path, head: bytes) -> bool:
    return head.lstrip(b"\xef\xbb\xbf").startswith(b"PathFileType")


FORMAT = Format(
    name="trc",
    extensions=(".trc",),
    read=read_trc,
    write=_write_format,
    sniff=_sniff,
    description="OpenSim TRC 4 markers (one file per body: out.trc, out_body1.trc, ...; mm, OpenSim axes)",
)

__all__ = ["FORMAT", "R_CAMERA_TO_OPENSIM", "body_path", "read_trc", "write_trc"]
