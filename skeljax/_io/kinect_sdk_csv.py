"""Kinect v1 SDK skeleton CSV with quaternions and millisecond ticks (format `kinect_v1_sdk_csv`).

The layout of the Kinect recordings of maxlieblich/lifting-equation-kinect (`DataFiles/kin/*.csv`),
a Kinect v1 SDK skeleton stream saved with each joint's position and orientation::

    HipCenterX,HipCenterY,HipCenterZ,HipCenterQ0,HipCenterQ1,HipCenterQ2,HipCenterQ3,SpineX,...,FootRightQ3,Ticks
    3.235,0.226,0.494,0.045,-0.04,0.998,-0.021,3.227,...,12824650

- Comma separated, one header line, then one row per frame. For each of the 20 Kinect v1 joints
  (HipCenter, Spine, ShoulderCenter, Head, ShoulderLeft, …, FootRight) the columns `<Joint>X`,
  `<Joint>Y`, `<Joint>Z` (metres) and `<Joint>Q0` … `<Joint>Q3` (the joint's orientation
  quaternion, ignored here), then `Ticks`, a clock in milliseconds. Columns are matched by name,
  so their order does not matter; the quaternion columns may be absent; any other column, a
  repeated one or a missing position/`Ticks` column is a header error.
- There are no tracking states: every joint with a position is read as tracked (2). A joint
  with an empty or `nan` field, or at exactly (0, 0, 0) (the SDK's "no position"), is missing
  (NaN, state 0). The real files have neither: all their joints are present in every frame.
- `Ticks` become `timestamps` in seconds relative to the first row; they must not go back (a
  repeated tick, a frame logged twice, is read: the time grid gives the repeat the first one's
  slot and warns). The recorder's clock is quantised to whole milliseconds, so a ~33.35 ms frame
  period shows as steps of 32 and 34 ms alternately, and the median step (34 ms, 29.4 Hz) is
  wrong: `fps` is one over the period of the clock fitted to the ticks (`_timegrid.grid_period`,
  the time grid's own fit: ≈ 29.99 Hz on the real files; dropped frames, whole missing periods,
  do not lower it).

**Axes.** The file's frame is not the SDK's camera frame: X points away from the sensor (depth:
the hips' median 2.3–3.1 m in the real files), Y is lateral with the person's left at −Y, Z is up
(the origin at about the sensor's height: the feet 0.55–0.77 m below it). skeljax uses Kinect
camera space: x to the sensor's left, y up, z away from the sensor. A person facing the sensor
has their left on the sensor's right, so in real Kinect data (the NTU, Labanotation and precog
files) ShoulderLeft lies at smaller x than ShoulderRight, the feet point to −z (towards the
sensor) and the head to +y. In these files ShoulderLeft lies at smaller Y than ShoulderRight in
every frame, the feet point to −X and the head to +Z, so the mapping is::

    x = Y,  y = Z,  z = X

a cyclic permutation of the axes: a proper rotation (determinant +1, no mirror), which keeps the
body's handedness and puts the person's left where real Kinect data has it (−x). A mirror (e.g.
x = −Y) would turn every left limb into a right one's mirror image.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .._clip import NOT_TRACKED, TRACKED, Clip
from .._errors import FormatError
from .._topology import KINECT_V1, Topology
from ._registry import Format
from .kinect_csv import estimate_fps, float_table, read_text_lines

TICKS_PER_SECOND = 1000.0
_AXES = ("X", "Y", "Z")
# skeljax axis k takes the file's axis _FROM_FILE[k]: x = Y, y = Z, z = X (a proper rotation).
_FROM_FILE = (1, 2, 0)
_POSITION_COLUMNS = [f"{j}{a}" for j in KINECT_V1.joints for a in _AXES]
_QUATERNION_COLUMNS = [f"{j}Q{k}" for j in KINECT_V1.joints for k in range(4)]
_TICKS = "Ticks"
_REQUIRED = frozenset(_POSITION_COLUMNS) | {_TICKS}
_ALLOWED = _REQUIRED | frozenset(_QUATERNION_COLUMNS)
_HEAD_BYTES = 8192


def _header_fields(line: str) -> list[str]:
    fields = [h.strip() for h in line.split(",")]
    if len(fields) > 1 and fields[-1] == "":
        fields.pop()  # a trailing comma
    return fields


def _check_header(fields: list[str], path: Path) -> None:
    seen: set[str] = set()
    for k, name in enumerate(fields, start=1):
        if name not in _ALLOWED:
            raise FormatError(
                f"header: field {k}: unknown column {name!r}; expected <Joint>X/Y/Z and <Joint>Q0..Q3 of "
                "the 20 Kinect v1 joints and Ticks",
                path=path, line=1,
            )
        if name in seen:
            raise FormatError(f"header: field {k}: column {name!r} appears twice", path=path, line=1)
        seen.add(name)
    missing = [c for c in (*_POSITION_COLUMNS, _TICKS) if c not in seen]
    if missing:
        raise FormatError(
            f"header: missing column{'s' if len(missing) > 1 else ''} {', '.join(missing[:3])}"
            + (f" and {len(missing) - 3} more" if len(missing) > 3 else ""),
            path=path, line=1,
        )


def read_kinect_v1_sdk_csv(path: Path, topology: Topology | None = None) -> list[Clip]:
    """Read a Kinect v1 SDK CSV with quaternions and ticks (one body; see the module docstring)."""
    lines = read_text_lines(path)
    if not lines or not lines[0].strip():
        raise FormatError(
            "empty file: expected a header of <Joint>X,Y,Z,Q0..Q3 columns for the 20 Kinect v1 joints and Ticks",
            path=path, line=1,
        )
    header = _header_fields(lines[0])
    _check_header(header, path)
    trailing = lines[0].rstrip().endswith(",")  # then every row ends with one too
    rows, numbers = [], []
    for i, line in enumerate(lines[1:], start=2):
        if line.strip():
            line = line.rstrip()
            rows.append(line[:-1] if trailing and line.endswith(",") else line)
            numbers.append(i)
    if not rows:
        raise FormatError("no data rows after the header", path=path, line=1)
    # the joint each column belongs to (for messages): "ElbowLeftX" -> ElbowLeft, "ElbowLeftQ0" -> ElbowLeft
    joints = [None if c == _TICKS else c[:-1] if c[-1] in _AXES else c[:-2] for c in header]
    table = float_table(
        rows, numbers, path=path, columns=header, delimiter=",", joints=joints, empty_is_nan=True
    )
    col = {name: k for k, name in enumerate(header)}
    ticks = table[:, col[_TICKS]]
    bad = np.flatnonzero(~np.isfinite(ticks))
    if bad.size:
        r = int(bad[0])
        raise FormatError(
            f"field {col[_TICKS] + 1} ({_TICKS}): expected a number of milliseconds, got an empty field",
            path=path, line=numbers[r],
        )
    back = np.flatnonzero(np.diff(ticks) < 0)
    if back.size:
        r = int(back[0]) + 1
        raise FormatError(
            f"{_TICKS} {ticks[r]:.0f} goes back (previous row: {ticks[r - 1]:.0f}); ticks must not decrease",
            path=path, line=numbers[r],
        )
    order = [col[f"{j}{_AXES[a]}"] for j in KINECT_V1.joints for a in _FROM_FILE]
    pos = table[:, order].reshape(len(table), KINECT_V1.n_joints, 3)
    absent = ~np.isfinite(pos).all(axis=-1) | (pos == 0).all(axis=-1)
    pos[absent] = np.nan
    states = np.where(absent, np.int8(NOT_TRACKED), np.int8(TRACKED))
    times = (ticks - ticks[0]) / TICKS_PER_SECOND
    return [
        Clip(
            positions=pos, states=states, topology=KINECT_V1, fps=estimate_fps(times),
            timestamps=times, source=str(path),
        )
    ]


def _sniff(path: Path, head: bytes) -> bool:
    text = head.decode("utf-8-sig", errors="replace")
    lines = text.splitlines()
    if not lines or (len(lines) == 1 and len(head) >= _HEAD_BYTES):  # first line not complete
        return False
    fields = _header_fields(lines[0])
    return _REQUIRED <= set(fields) and set(fields) <= _ALLOWED and len(set(fields)) == len(fields)


FORMAT = Format(
    name="kinect_v1_sdk_csv",
    extensions=(".csv",),
    read=read_kinect_v1_sdk_csv,
    sniff=_sniff,
    description="Kinect v1 SDK CSV: header <Joint>X,Y,Z,Q0..Q3 × 20 joints + Ticks (ms); X depth, Y lateral, Z up",
)

__all__ = ["FORMAT", "read_kinect_v1_sdk_csv"]
