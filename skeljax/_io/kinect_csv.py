"""Kinect v2 and Kinect v1 CSV files (both `.csv`; told apart by content).

**Kinect v2 CSV** (format `kinect_v2_csv`; microsoft/LabanotationSuite's recorder): no header;
one row per frame, `timestamp, 25 × (x, y, z, trackingState)` in Kinect v2 `JointType` order,
comma separated, usually with a trailing comma. `timestamp` is the Kinect `RelativeTime` in
100 ns ticks; it becomes seconds relative to the first row (a repeated timestamp is read and left
to the time grid, which warns; a decreasing one is an error), and `fps` is one over the period
of the clock fitted to the timestamps (`estimate_fps`). Positions are metres in Kinect camera space (x to the sensor's left,
y up, z away from the sensor), which is skeljax's convention, so they are kept as they are.
trackingState is 0 not tracked, 1 inferred, 2 tracked. The writer emits the same layout
(shortest round-trip float text, `nan` for missing joints).

**Kinect v1 CSV** (format `kinect_v1_csv`; DavidJardim/precog_dataset_16): `;` separated; a
header of the 20 Kinect v1 joint names, then rows of 20 `"x y z"` fields (metres) and a trailing
integer action id. There are no tracking states (all 2) and no timestamps (30 Hz assumed). A
joint at exactly (0, 0, 0) — the SDK's "no position" — is read as missing (NaN, state 0). The
per-frame action ids are available from `read_kinect_v1_actions`.

This module also holds the small text-table helpers the other CSV readers share.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .._clip import NOT_TRACKED, TRACKED, Clip
from .._errors import FormatError, InputError
from .._timegrid import grid_period
from .._topology import KINECT_V1, KINECT_V2, Topology
from ._registry import Format

V2_TICKS_PER_SECOND = 1e7


# ---------------------------------------------------------------------------------------
# Shared helpers
# ---------------------------------------------------------------------------------------

def read_text_lines(path: Path) -> list[str]:
    """The lines of a text file (BOM and line terminators stripped), or a `FormatError`."""
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise InputError(f"cannot read: {e.strerror}", path=path) from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = raw[: e.start].count(b"\n") + 1
        raise FormatError("not a text file (invalid UTF-8)", path=path, line=line) from None
    return text.splitlines()


def split_fields(line: str, delimiter: str | None) -> list[str]:
    """The fields of one line (`delimiter=None`: runs of whitespace)."""
    return line.split() if delimiter is None else line.split(delimiter)


def float_table(
    lines: Sequence[str],
    line_numbers: Sequence[int],
    *,
    path: Path,
    columns: Sequence[str],
    delimiter: str | None = None,
    joints: Sequence[str | None] | None = None,
    skip: Sequence[int] = (),
    empty_is_nan: bool = False,
) -> np.ndarray:
    """Parse lines of `len(columns)` numeric fields into a float `[lines, columns]` array.

    The fast path is NumPy's C parser (`np.loadtxt`); on failure the offending line is located
    and a `FormatError` names the file, line, field (and joint), and what was expected. Columns
    in `skip` are not parsed (NaN in the result); `empty_is_nan` reads empty fields as NaN.
    """
    width = len(columns)
    n = len(lines)
    out = np.full((n, width), np.nan)
    if n == 0:
        return out
    use = [k for k in range(width) if k not in set(skip)]
    try:
        if delimiter is not None:
            counts = np.fromiter((line.count(delimiter) for line in lines), dtype=np.int64, count=n)
            if (counts != width - 1).any():
                raise ValueError
            if empty_is_nan:
                lines = [_fill_empty(line, delimiter) for line in lines]
        values = np.loadtxt(
            lines, delimiter=delimiter, comments=None, ndmin=2, dtype=np.float64,
            usecols=use if skip else None,
        )
        if values.shape != (n, len(use)):
            raise ValueError
        out[:, use] = values
    except ValueError:
        pass
    else:
        infinite = np.argwhere(np.isinf(out))
        if infinite.size:  # "inf" parses, but no tracker writes it: a corrupt field
            r, j = infinite[0]
            raise FormatError(
                f"field {j + 1} ({columns[j]}): expected a finite number, got {lines[r].split(delimiter)[j].strip()!r}",
                path=path, line=line_numbers[r], joint=None if joints is None else joints[j],
            )
        return out
    for line, number in zip(lines, line_numbers, strict=True):
        row = split_fields(line, delimiter)
        if len(row) != width:
            raise FormatError(f"expected {width} fields, got {len(row)}", path=path, line=number)
        for j in use:
            token = row[j]
            if empty_is_nan and token.strip() in ("", "nan"):
                continue
            try:
                if "_" in token:  # Python's float() takes "1_000"; NumPy's parser does not
                    raise ValueError
                float(token)
            except ValueError:
                raise FormatError(
                    f"field {j + 1} ({columns[j]}): expected a number, got {token!r}",
                    path=path,
                    line=number,
                    joint=None if joints is None else joints[j],
                ) from None
    raise FormatError("could not parse the numbers", path=path)


def _fill_empty(line: str, delimiter: str) -> str:
    """`line` with every empty (or blank) field replaced by `nan`."""
    if delimiter * 2 not in line and not line.startswith(delimiter) and not line.rstrip().endswith(delimiter) \
            and " " + delimiter not in line:
        return line
    return delimiter.join(f if f.strip() else "nan" for f in line.split(delimiter))


def check_states(
    states: np.ndarray, line_numbers: Sequence[int], *, path: Path, joints: Sequence[str], what: str
) -> np.ndarray:
    """`states` `[rows, joints]` as int8, or a `FormatError` at the first value not in 0, 1, 2."""
    ok = np.isin(states, (0, 1, 2))
    if not ok.all():
        r, j = map(int, np.argwhere(~ok)[0])
        raise FormatError(
            f"{what}: expected 0, 1 or 2, got {states[r, j]:g}", path=path, line=line_numbers[r], joint=joints[j]
        )
    return states.astype(np.int8)


def estimate_fps(times: np.ndarray, *, default: float = 30.0) -> float:
    """A reader's frame rate: one over the period of the clock fitted to `times` (seconds;
    `_timegrid.grid_period`, the fit the refinement's time grid uses, so jitter, millisecond
    quantisation and dropped frames do not bias it as a median or mean step would); `default`
    for fewer than two distinct times."""
    period = grid_period(times)
    return default if period is None or not period > 0 else float(1.0 / period)


def fmt_float(values: np.ndarray) -> list[str]:
    """Shortest round-trip text of each value (`nan` for NaN)."""
    return [repr(v) for v in np.asarray(values, dtype=np.float64).ravel().tolist()]


def write_body_rows(
    path: Path, clips: list[Clip], target: Topology, what: str, id_name: str, header: list[str], sep: str, row
) -> None:
    """The multi-body CSV writers' shared loop: each clip must have `target`'s joints; its id is
    its integer `body_id`, else its index (ids must differ); `row(clip, id, frame, time_us)` gives
    one line's fields for every frame with any joint; lines are sorted by time, then id."""
    if not clips:
        raise InputError("nothing to write: no clips", path=path)
    records = []
    used: set[int] = set()
    for k, clip in enumerate(clips):
        if clip.topology.joints != target.joints:
            raise InputError(
                f"{what} holds the {target.n_joints} {target.name} joints; clip {k} has topology {clip.topology.name!r}",
                path=path,
            )
        try:
            uid = int(clip.body_id)
        except (TypeError, ValueError):
            uid = k
        if uid in used:
            raise InputError(f"two clips would share {id_name} {uid}", path=path)
        used.add(uid)
        times = np.rint(clip.times * 1e6).astype(np.int64)
        for f in np.flatnonzero(np.isfinite(clip.positions).all(-1).any(-1)):
            records.append((times[f], uid, sep.join(row(clip, uid, f, times[f]))))
    records.sort(key=lambda r: (r[0], r[1]))
    with open(path, "w", newline="") as fh:
        fh.write(sep.join(header) + "\n")
        fh.writelines(r[2] + "\n" for r in records)


def _check_joints(clip: Clip, target: Topology, path: Path, fmt: str) -> None:
    if clip.topology.joints != target.joints:
        raise InputError(
            f"{fmt} holds the {target.n_joints} {target.name} joints; the clip has topology "
            f"{clip.topology.name!r} ({clip.n_joints} joints): convert it first",
            path=path,
        )


# ---------------------------------------------------------------------------------------
# Kinect v2 CSV
# ---------------------------------------------------------------------------------------

_V2_COLUMNS = ["timestamp"] + [f"{j}.{c}" for j in KINECT_V2.joints for c in ("x", "y", "z", "state")]
_V2_JOINTS = [None] + [j for j in KINECT_V2.joints for _ in range(4)]


def _strip_trailing(line: str, delimiter: str) -> str:
    line = line.rstrip()
    return line[:-1] if line.endswith(delimiter) else line


def _v2_rows(lines: list[str]) -> tuple[list[str], list[int]]:
    rows, numbers = [], []
    for i, line in enumerate(lines):
        if line.strip():
            rows.append(_strip_trailing(line, ","))
            numbers.append(i + 1)
    return rows, numbers


def read_kinect_v2_csv(path: Path, topology: Topology | None = None) -> list[Clip]:
    """Read a Kinect v2 CSV (one body; see the module docstring)."""
    rows, numbers = _v2_rows(read_text_lines(path))
    if not rows:
        raise FormatError("empty file: expected rows of timestamp, 25 × (x, y, z, state)", path=path)
    table = float_table(rows, numbers, path=path, columns=_V2_COLUMNS, delimiter=",", joints=_V2_JOINTS)
    ticks = table[:, 0]
    data = table[:, 1:].reshape(len(table), KINECT_V2.n_joints, 4)
    states = check_states(data[:, :, 3], numbers, path=path, joints=KINECT_V2.joints, what="trackingState")
    times = (ticks - ticks[0]) / V2_TICKS_PER_SECOND
    bad = np.flatnonzero(np.diff(times) < 0)  # a repeat is left to the time grid (it warns)
    if bad.size:
        r = int(bad[0]) + 1
        raise FormatError(
            f"timestamp {ticks[r]:.0f} goes back (previous row: {ticks[r - 1]:.0f}); timestamps must not decrease",
            path=path, line=numbers[r],
        )
    return [
        Clip(
            positions=data[:, :, :3].copy(), states=states, topology=KINECT_V2,
            fps=estimate_fps(times), timestamps=times, source=str(path),
        )
    ]


def write_kinect_v2_csv(path: Path, clips: list[Clip]) -> None:
    """Write one 25-joint clip as a Kinect v2 CSV (timestamps as 100 ns ticks from `clip.times`)."""
    if len(clips) != 1:
        raise InputError(f"a Kinect v2 CSV holds exactly one body; got {len(clips)} clips", path=path)
    clip = clips[0]
    _check_joints(clip, KINECT_V2, path, "a Kinect v2 CSV")
    ticks = np.rint(clip.times * V2_TICKS_PER_SECOND).astype(np.int64)
    pos = [fmt_float(p) for p in clip.positions.reshape(clip.n_frames, -1)]
    out = []
    for f in range(clip.n_frames):
        fields = [str(ticks[f])]
        for j in range(clip.n_joints):
            fields.extend(pos[f][3 * j: 3 * j + 3])
            fields.append(str(int(clip.states[f, j])))
        out.append(",".join(fields) + ",\n")
    with open(path, "w", newline="") as fh:
        fh.writelines(out)


def _first_line(head: bytes) -> str | None:
    text = head.decode("utf-8-sig", errors="replace")
    lines = text.splitlines()
    if not lines or (len(lines) == 1 and len(head) >= 8192):  # first line not complete
        return None
    return lines[0]


def _sniff_v2(path: Path, head: bytes) -> bool:
    line = _first_line(head)
    if line is None:
        return False
    row = line.split(",")
    if row and row[-1].strip() == "":
        row.pop()
    if len(row) != len(_V2_COLUMNS) or not row[0].strip().isdigit():
        return False
    return all(s.strip() in ("0", "1", "2") for s in row[4::4])


# ---------------------------------------------------------------------------------------
# Kinect v1 CSV
# ---------------------------------------------------------------------------------------

def _read_v1(path: Path) -> tuple[Clip, np.ndarray | None]:
    lines = read_text_lines(path)
    if not lines:
        raise FormatError("empty file: expected a header of the 20 Kinect v1 joint names", path=path)
    header = [h.strip() for h in lines[0].split(";")]
    if header and header[-1] == "":
        header.pop()
    unknown = [h for h in header if h not in KINECT_V1.index]
    missing = [j for j in KINECT_V1.joints if j not in header]
    if unknown or missing or len(header) != KINECT_V1.n_joints:
        raise FormatError(
            "header: expected the 20 Kinect v1 joint names separated by ';'"
            + (f"; unknown {unknown[:3]}" if unknown else "")
            + (f"; missing {missing[:3]}" if missing else ""),
            path=path, line=1,
        )
    rows, numbers = [], []
    for i, line in enumerate(lines[1:], start=2):
        if line.strip():
            rows.append(line.replace(";", " "))
            numbers.append(i)
    if not rows:
        raise FormatError("no data rows after the header", path=path, line=1)
    has_action = len(rows[0].split()) == 3 * len(header) + 1
    columns = [f"{h}.{c}" for h in header for c in ("x", "y", "z")] + (["action"] if has_action else [])
    joints = [h for h in header for _ in range(3)] + ([None] if has_action else [])
    table = float_table(rows, numbers, path=path, columns=columns, joints=joints)
    actions = None
    if has_action:
        actions = table[:, -1]
        if not np.all(actions == np.round(actions)):
            r = int(np.flatnonzero(actions != np.round(actions))[0])
            raise FormatError(f"action id: expected an integer, got {actions[r]:g}", path=path, line=numbers[r])
        actions = actions.astype(np.int64)
        table = table[:, :-1]
    order = [header.index(j) for j in KINECT_V1.joints]
    pos = table.reshape(len(table), len(header), 3)[:, order]
    absent = (pos == 0).all(axis=-1)
    pos[absent] = np.nan
    states = np.where(absent, np.int8(NOT_TRACKED), np.int8(TRACKED))
    clip = Clip(positions=pos, states=states, topology=KINECT_V1, fps=30.0, source=str(path))
    return clip, actions


def read_kinect_v1_csv(path: Path, topology: Topology | None = None) -> list[Clip]:
    """Read a Kinect v1 CSV (one body, 30 Hz, all joints tracked; see the module docstring)."""
    return [_read_v1(path)[0]]


def read_kinect_v1_actions(path: str | os.PathLike) -> np.ndarray | None:
    """The per-frame action ids `[frames]` (int) of a Kinect v1 CSV, or `None` without that column."""
    return _read_v1(Path(path))[1]


def _sniff_v1(path: Path, head: bytes) -> bool:
    line = _first_line(head)
    if line is None or ";" not in line:
        return False
    names = [h.strip() for h in line.split(";") if h.strip()]
    return sorted(names) == sorted(KINECT_V1.joints)


FORMATS = (
    Format(
        name="kinect_v2_csv",
        extensions=(".csv",),
        read=read_kinect_v2_csv,
        write=write_kinect_v2_csv,
        sniff=_sniff_v2,
        description="Kinect v2 CSV: timestamp (100 ns ticks), 25 × (x, y, z, state), no header",
    ),
    Format(
        name="kinect_v1_csv",
        extensions=(".csv",),
        read=read_kinect_v1_csv,
        sniff=_sniff_v1,
        description="Kinect v1 CSV: ';'-separated, header of 20 joint names, rows of \"x y z\" + action id",
    ),
)

__all__ = [
    "FORMATS",
    "read_kinect_v1_actions",
    "read_kinect_v1_csv",
    "read_kinect_v2_csv",
    "write_kinect_v2_csv",
]
