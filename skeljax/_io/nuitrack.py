"""NuiTrack's CSV Recorder export (format `nuitrack_csv`), mapped onto the `nuitrack` preset.

What NuiTrack documents (3DiVi/nuitrack-sdk, `doc/CSV_Recorder.md`): comma separated, a header
row, one row per (frame, user). Columns `timestamp` ("internal sensor time representation in
microseconds"), `serial` (the sensor), `id` (the user id), then per joint `<Joint_Name>.x`,
`.y`, `.z` and, for some joints, an optional `.rot` ("the angle between two adjacent joints").
The documented sample names joints by their `JointType` enum names (`JOINT_WAIST`,
`JOINT_LEFT_COLLAR`, ...), lists JOINT_WAIST, TORSO, NECK, HEAD, RIGHT_COLLAR, LEFT_COLLAR,
LEFT_SHOULDER … RIGHT_ANKLE (the SDK's unused fingertips and feet are absent), and its values are
metres (e.g. a waist at z = 3.38). Both collars carry the same position in that sample. It
also repeats some rows verbatim (same timestamp, same values).

What this reader assumes:

- Joint names are matched case-insensitively after dropping a `JOINT_` prefix and underscores,
  so `JOINT_LEFT_COLLAR`, `LeftCollar` and `LEFT_COLLAR` all name the preset's `LeftCollar`.
  Columns of joints outside the preset (fingertips, feet) and `.rot` columns are ignored; a
  preset joint without columns is missing (NaN, state 0).
- Units: metres as in the documented sample; but the SDK's `Joint.real` is millimetres, so a
  file whose median |z| exceeds 20 is read as millimetres.
- Axes: NuiTrack's real-world frame has x to the sensor's right, y up, z away from the sensor
  (the sample's left joints have larger x than its right joints for a user facing the sensor;
  ROS wrappers map it to ROS with `y = -x`). skeljax (Kinect v2) has x to the sensor's left, so
  x is negated; y and z are kept.
- Empty or non-finite fields, and a joint at exactly (0, 0, 0), are missing (NaN, state 0);
  every other joint is state 2 (the export has no confidence).
- One clip per (`serial`, `id`); `body_id` is the id (prefixed `serial/` when the file has more
  than one sensor). Each clip spans its first to last timestamp on its sensor's grid of distinct
  timestamps. Timestamps are seconds relative to the file's earliest one; `fps` is one over the
  period of the clock fitted to them (`estimate_fps`). Identical repeated rows are dropped; differing rows for the same user and
  timestamp are an error.

The writer emits `timestamp,serial,id,JOINT_<NAME>.x,.y,.z,...` in metres in NuiTrack's axes
(no `.rot` columns; `serial` is empty).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .._clip import NOT_TRACKED, TRACKED, Clip
from .._errors import FormatError
from .._topology import NUITRACK, Topology
from ._registry import Format
from .kinect_csv import estimate_fps, float_table, fmt_float, read_text_lines, write_body_rows

_MM_THRESHOLD = 20.0  # median |z| above this means millimetres (a person 20 m away is implausible)
_AXES = np.array([-1.0, 1.0, 1.0])  # NuiTrack (x right, y up, z forward) <-> skeljax (x left)


def _norm(name: str) -> str:
    n = name.strip().upper()
    if n.startswith("JOINT_"):
        n = n[len("JOINT_"):]
    return n.replace("_", "")


_PRESET = {_norm(j): j for j in NUITRACK.joints}


def _enum_name(joint: str) -> str:
    """`LeftCollar` → `JOINT_LEFT_COLLAR`."""
    out = "".join("_" + c if c.isupper() and k else c for k, c in enumerate(joint))
    return "JOINT_" + out.upper()


def read_nuitrack_csv(path: Path, topology: Topology | None = None) -> list[Clip]:
    """Read a NuiTrack CSV Recorder file: one clip per user (see the module docstring)."""
    lines = read_text_lines(path)
    if not lines:
        raise FormatError("empty file: expected a header 'timestamp,serial,id,JOINT_WAIST.x,...'", path=path)
    header = [h.strip() for h in lines[0].split(",")]
    lower = [h.lower() for h in header]
    if "timestamp" not in lower:
        raise FormatError("header: expected a 'timestamp' column", path=path, line=1)
    c_time = lower.index("timestamp")
    c_serial = lower.index("serial") if "serial" in lower else None
    c_id = lower.index("id") if "id" in lower else None
    xyz: dict[str, list[int | None]] = {j: [None, None, None] for j in NUITRACK.joints}
    for k, h in enumerate(header):
        if "." not in h:
            continue
        name, _, axis = h.rpartition(".")
        joint = _PRESET.get(_norm(name))
        if joint is not None and axis.lower() in ("x", "y", "z"):
            xyz[joint]["xyz".index(axis.lower())] = k
    found = [j for j in NUITRACK.joints if all(c is not None for c in xyz[j])]
    if not found:
        raise FormatError(
            "header: no '<Joint_Name>.x/.y/.z' columns of NuiTrack joints (e.g. JOINT_WAIST.x)", path=path, line=1
        )
    rows, numbers, serial = [], [], []
    for i, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        if line.count(",") == len(header):  # a trailing ','
            line = line.rstrip().removesuffix(",")
        if line.count(",") != len(header) - 1:
            raise FormatError(
                f"expected {len(header)} fields (as in the header), got {line.count(',') + 1}", path=path, line=i
            )
        serial.append(line.split(",", c_serial + 1)[c_serial].strip() if c_serial is not None else "")
        rows.append(line)
        numbers.append(i)
    if not rows:
        raise FormatError("no data rows after the header", path=path, line=1)
    table = float_table(
        rows, numbers, path=path, columns=header, delimiter=",", empty_is_nan=True,
        skip=() if c_serial is None else (c_serial,),
    )
    times = table[:, c_time]
    ids = table[:, c_id] if c_id is not None else np.zeros(len(table))
    for what, v, c in (("timestamp", times, c_time), ("id", ids, c_id)):
        bad = ~np.isfinite(v) | (v != np.round(v))
        if bad.any():
            r = int(np.flatnonzero(bad)[0])
            raise FormatError(
                f"{what}: expected an integer, got {rows[r].split(',')[c]!r}", path=path, line=numbers[r]
            )
    times = times.astype(np.int64)
    ids = ids.astype(np.int64)

    nj = NUITRACK.n_joints
    pos = np.full((len(table), nj, 3), np.nan)
    for j, name in enumerate(NUITRACK.joints):
        if name in found:
            pos[:, j] = table[:, xyz[name]]
    finite = np.isfinite(pos)
    z = np.abs(pos[..., 2][finite.all(-1)])
    scale = 1e-3 if z.size and np.median(z) > _MM_THRESHOLD else 1.0
    pos = pos * _AXES * scale
    absent = ~finite.all(-1) | (pos == 0).all(-1)
    pos[absent] = np.nan

    serials = np.asarray(serial, dtype=object)
    multi = len(set(serial)) > 1
    t0 = times.min()
    clips = []
    for s in dict.fromkeys(serial):
        in_s = np.flatnonzero(serials == s)
        grid = np.unique(times[in_s])
        fps = estimate_fps((grid - grid[0]) / 1e6)
        for uid in dict.fromkeys(ids[in_s].tolist()):
            rec = in_s[ids[in_s] == uid]
            rec = _dedupe(rec, times, table, numbers, path, uid)
            slot = np.searchsorted(grid, times[rec])
            first, last = int(slot.min()), int(slot.max())
            n = last - first + 1
            p = np.full((n, nj, 3), np.nan)
            p[slot - first] = pos[rec]
            st = np.full((n, nj), NOT_TRACKED, dtype=np.int8)
            st[slot - first] = np.where(absent[rec], np.int8(NOT_TRACKED), np.int8(TRACKED))
            clips.append(
                Clip(
                    positions=p, states=st, topology=NUITRACK, fps=fps,
                    timestamps=(grid[first: last + 1] - t0) / 1e6,
                    body_id=f"{s}/{uid}" if multi else str(uid), source=str(path),
                )
            )
    return clips


def _dedupe(rec: np.ndarray, times: np.ndarray, table: np.ndarray, numbers: list[int], path: Path, uid: int) -> np.ndarray:
    order = rec[np.argsort(times[rec], kind="stable")]
    dup = np.flatnonzero(np.diff(times[order]) == 0)
    keep = np.ones(len(order), dtype=bool)
    for k in dup:
        a, b = order[k], order[k + 1]
        if not np.array_equal(table[a], table[b], equal_nan=True):
            raise FormatError(
                f"a second, different row for user {uid} at timestamp {times[b]} (first at line {numbers[a]})",
                path=path, line=numbers[b],
            )
        keep[k + 1] = False
    return order[keep]


def write_nuitrack_csv(path: Path, clips: list[Clip]) -> None:
    """Write `nuitrack`-topology clips as a NuiTrack CSV (metres, NuiTrack axes, µs timestamps).

    The user `id` is the clip's `body_id` when it is an integer, else its index; rows are sorted
    by timestamp, then id; frames where a clip has no joint are not written.
    """
    header = ["timestamp", "serial", "id"] + [f"{_enum_name(j)}.{c}" for j in NUITRACK.joints for c in "xyz"]

    def row(clip, uid, f, time_us):
        values = ["" if v == "nan" else v for v in fmt_float(clip.positions[f] * _AXES)]
        return [str(time_us), "", str(uid), *values]

    write_body_rows(path, clips, NUITRACK, "a NuiTrack CSV", "user id", header, ",", row)


def _sniff(path: Path, head: bytes) -> bool:
    first = head.lstrip(b"\xef\xbb\xbf").split(b"\n", 1)[0].decode("utf-8", errors="replace")
    cols = [c.strip().lower() for c in first.split(",")]
    if "timestamp" not in cols:
        return False
    return any(
        c.endswith(".x") and _norm(c[:-2]) in _PRESET for c in cols
    )


FORMAT = Format(
    name="nuitrack_csv",
    extensions=(".csv",),
    read=read_nuitrack_csv,
    write=write_nuitrack_csv,
    sniff=_sniff,
    description="NuiTrack CSV Recorder export (timestamp µs, serial, id, JOINT_<NAME>.x/.y/.z[/.rot])",
)

__all__ = ["FORMAT", "read_nuitrack_csv", "write_nuitrack_csv"]
