"""Azure Kinect body tracking (k4abt, 32 joints): the PyMoCapViewer CSV and offline_processor JSON.

**Coordinates.** k4abt reports millimetres in the depth camera's frame: x to the camera's right
(as seen from behind it), y down, z forward. skeljax uses Kinect v2 camera space: x to the
sensor's left, y up, z forward. Both frames are right-handed, so they differ by a rotation of
180° about the optical axis: `(x, y, z)_skeljax = (-x, -y, z)_k4a / 1000`. (Negating y alone
would mirror the body: its left side would land where Kinect v2 puts the right.) The readers
apply this and the writer applies its inverse.

**CSV** (format `azure_csv`, as written by justamad/PyMoCapViewer): `;` separated, a header
`timestamp;body_idx;<JOINT> (c);<JOINT> (x);<JOINT> (y);<JOINT> (z);…` for the k4abt joints,
one row per (frame, body). `timestamp` is in microseconds; `(c)` is the k4abt confidence level
(0 NONE, 1 LOW, 2 MEDIUM, 3 HIGH), kept in `Clip.confidence` and mapped onto states as
NONE → 0, LOW → 1, MEDIUM/HIGH → 2 (positions of NONE joints are kept: they are k4abt's
prediction). Each `body_idx` becomes a clip spanning its first to last timestamp on the file's
grid of distinct timestamps (absent frames NaN, state 0). Timestamps are seconds relative to the
file's earliest one; `fps` is one over the period of the clock fitted to them (`estimate_fps`). Identical duplicate rows are dropped.

**JSON** (format `azure_json`, written by microsoft/Azure-Kinect-Samples
`body-tracking-samples/offline_processor`): an object with `k4abt_sdk_version`, `source_file`,
`joint_names` (32 names), `bone_list` (pairs of names) and `frames`: a list of
`{"timestamp_usec", "frame_id", "num_bodies", "bodies": [{"body_id", "joint_positions":
[[x, y, z] × 32] (mm), "joint_orientations": [[w, x, y, z] × 32]}]}`. That file has no
confidence levels, so every joint is state 2 and `confidence` is `None`. One clip per
`body_id` on the grid of frames, timestamps relative to the first frame.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np

from .._clip import NOT_TRACKED, TRACKED, Clip
from .._errors import FormatError
from .._topology import AZURE_KINECT, Topology
from ._registry import Format
from .kinect_csv import estimate_fps, float_table, fmt_float, read_text_lines, write_body_rows

MM_PER_M = 1000.0
# k4abt confidence level → skeljax state: NONE → not tracked, LOW → inferred, MEDIUM/HIGH → tracked.
CONFIDENCE_TO_STATE = np.array([0, 1, 2, 2], dtype=np.int8)
_K4A_TO_SKELJAX = np.array([-1.0, -1.0, 1.0])
_HEADER_RE = re.compile(r"^\s*(.+?)\s*\((c|x|y|z)\)\s*$")


def k4a_to_skeljax(pos_mm: np.ndarray) -> np.ndarray:
    """k4abt depth-camera millimetres `[..., 3]` → skeljax metres (x left, y up, z forward)."""
    return np.asarray(pos_mm, dtype=np.float64) * _K4A_TO_SKELJAX / MM_PER_M


def skeljax_to_k4a(pos_m: np.ndarray) -> np.ndarray:
    """The inverse of `k4a_to_skeljax`."""
    return np.asarray(pos_m, dtype=np.float64) * _K4A_TO_SKELJAX * MM_PER_M


def _grid_clips(
    keys: np.ndarray,
    times_us: np.ndarray,
    pos_mm: np.ndarray,
    conf: np.ndarray | None,
    *,
    grid_us: np.ndarray,
    path: Path,
) -> list[Clip]:
    """One clip per distinct key (first-appearance order) on the sorted time grid `grid_us`."""
    nj = AZURE_KINECT.n_joints
    t0 = grid_us[0]
    fps = estimate_fps((grid_us - t0) / 1e6)
    slot = np.searchsorted(grid_us, times_us)
    clips = []
    for key in dict.fromkeys(keys.tolist()):
        rec = np.flatnonzero(keys == key)
        first, last = int(slot[rec].min()), int(slot[rec].max())
        n = last - first + 1
        pos = np.full((n, nj, 3), np.nan)
        pos[slot[rec] - first] = k4a_to_skeljax(pos_mm[rec])
        states = np.full((n, nj), NOT_TRACKED, dtype=np.int8)
        if conf is None:
            states[slot[rec] - first] = TRACKED
            confidence = None
        else:
            confidence = np.full((n, nj), np.nan)
            confidence[slot[rec] - first] = conf[rec]
            states[slot[rec] - first] = CONFIDENCE_TO_STATE[conf[rec].astype(np.int64)]
        clips.append(
            Clip(
                positions=pos, states=states, topology=AZURE_KINECT, fps=fps,
                timestamps=(grid_us[first: last + 1] - t0) / 1e6, confidence=confidence,
                body_id=str(key), source=str(path),
            )
        )
    return clips


# ---------------------------------------------------------------------------------------
# CSV
# ---------------------------------------------------------------------------------------

def read_azure_csv(path: Path, topology: Topology | None = None) -> list[Clip]:
    """Read a PyMoCapViewer Azure Kinect CSV: one clip per `body_idx` (see the module docstring)."""
    lines = read_text_lines(path)
    if not lines:
        raise FormatError("empty file: expected a header 'timestamp;body_idx;<JOINT> (c);...'", path=path)
    header = [h.strip() for h in lines[0].split(";")]
    if header[-1] == "":
        header.pop()
    if header[:2] != ["timestamp", "body_idx"]:
        raise FormatError(f"header: expected 'timestamp;body_idx;...', got {';'.join(header[:2])!r}", path=path, line=1)
    col: dict[tuple[str, str], int] = {}
    for k, name in enumerate(header[2:], start=2):
        m = _HEADER_RE.match(name)
        if not m or m.group(1) not in AZURE_KINECT.index:
            raise FormatError(
                f"header column {k + 1}: expected '<k4abt joint> (c|x|y|z)', got {name!r}", path=path, line=1
            )
        col[(m.group(1), m.group(2))] = k
    missing = [f"{j} ({c})" for j in AZURE_KINECT.joints for c in "cxyz" if (j, c) not in col]
    if missing:
        raise FormatError(f"header: missing columns {missing[:4]}", path=path, line=1)

    rows, numbers = [], []
    for i, line in enumerate(lines[1:], start=2):
        if line.strip():
            if line.count(";") == len(header):  # a trailing ';'
                line = line.rstrip().removesuffix(";")
            rows.append(line)
            numbers.append(i)
    if not rows:
        raise FormatError("no data rows after the header", path=path, line=1)
    joints_of = [None, None] + [_HEADER_RE.match(h).group(1) for h in header[2:]]
    table = float_table(
        rows, numbers, path=path, columns=header, delimiter=";", joints=joints_of, empty_is_nan=True
    )
    times = table[:, 0]
    bodies = table[:, 1]
    for what, v in (("timestamp", times), ("body_idx", bodies)):
        bad = ~np.isfinite(v) | (v != np.round(v))
        if bad.any():
            r = int(np.flatnonzero(bad)[0])
            token = rows[r].split(";")[0 if what == "timestamp" else 1]
            raise FormatError(f"{what}: expected an integer, got {token!r}", path=path, line=numbers[r])
    idx = lambda c: [col[(j, c)] for j in AZURE_KINECT.joints]  # noqa: E731
    conf = table[:, idx("c")]
    bad = ~np.isin(conf, (0, 1, 2, 3))
    if bad.any():
        r, j = map(int, np.argwhere(bad)[0])
        raise FormatError(
            f"confidence: expected a k4abt level 0, 1, 2 or 3, got {conf[r, j]:g}",
            path=path, line=numbers[r], joint=AZURE_KINECT.joints[j],
        )
    pos = np.stack([table[:, idx("x")], table[:, idx("y")], table[:, idx("z")]], axis=-1)
    times = times.astype(np.int64)
    bodies = bodies.astype(np.int64)
    keep = _dedupe(times, bodies, table, numbers, path)
    return _grid_clips(
        bodies[keep], times[keep], pos[keep], conf[keep], grid_us=np.unique(times), path=path
    )


def _dedupe(times: np.ndarray, bodies: np.ndarray, table: np.ndarray, numbers: list[int], path: Path) -> np.ndarray:
    """Indices of rows to keep: identical repeats of (timestamp, body) dropped, differing ones an error."""
    order = np.lexsort((np.arange(len(times)), bodies, times))
    same = (np.diff(times[order]) == 0) & (np.diff(bodies[order]) == 0)
    keep = np.ones(len(times), dtype=bool)
    for k in np.flatnonzero(same):
        a, b = order[k], order[k + 1]
        if not np.array_equal(table[a], table[b], equal_nan=True):
            raise FormatError(
                f"a second, different row for body {bodies[b]} at timestamp {times[b]} "
                f"(first at line {numbers[a]})",
                path=path, line=numbers[b],
            )
        keep[b] = False
    return np.flatnonzero(keep)


def write_azure_csv(path: Path, clips: list[Clip]) -> None:
    """Write 32-joint clips as a PyMoCapViewer CSV (mm, y down; rows sorted by time, then body).

    `body_idx` is the clip's `body_id` when it is an integer, else its index. The confidence
    column is `clip.confidence` when present, else the state (0, 1, 2 → NONE, LOW, MEDIUM).
    Frames where a clip has no joint at all are not written.
    """
    header = ["timestamp", "body_idx"] + [f"{j} ({c})" for j in AZURE_KINECT.joints for c in "cxyz"]

    def row(clip, body, f, time_us):
        conf = clip.states[f] if clip.confidence is None else clip.confidence[f]
        conf = np.where(np.isfinite(conf), conf, 0).astype(np.int64)
        xyz = fmt_float(skeljax_to_k4a(clip.positions[f]))
        fields = [str(time_us), str(body)]
        for j in range(clip.n_joints):
            fields.append(str(conf[j]))
            fields.extend(xyz[3 * j: 3 * j + 3])
        return fields

    write_body_rows(path, clips, AZURE_KINECT, "an Azure Kinect CSV", "body_idx", header, ";", row)


def _sniff_csv(path: Path, head: bytes) -> bool:
    return head.lstrip(b"\xef\xbb\xbf").startswith(b"timestamp;body_idx;")


# ---------------------------------------------------------------------------------------
# offline_processor JSON
# ---------------------------------------------------------------------------------------

def read_azure_json(path: Path, topology: Topology | None = None) -> list[Clip]:
    """Read the JSON of Azure-Kinect-Samples' offline_processor: one clip per `body_id`."""
    try:
        doc = json.loads(path.read_bytes())
    except json.JSONDecodeError as e:
        raise FormatError(f"invalid JSON: {e.msg}", path=path, line=e.lineno) from None
    except UnicodeDecodeError:
        raise FormatError("not a text file (invalid UTF-8)", path=path) from None
    if not isinstance(doc, dict) or not isinstance(doc.get("frames"), list):
        raise FormatError("expected an object with a 'frames' list (Azure Kinect offline_processor)", path=path)
    names = doc.get("joint_names", list(AZURE_KINECT.joints))
    if not isinstance(names, list) or sorted(map(str, names)) != sorted(AZURE_KINECT.joints):
        raise FormatError("'joint_names': expected the 32 k4abt joint names", path=path)
    order = np.array([names.index(j) for j in AZURE_KINECT.joints])
    nj = len(names)
    grid, keys, times, positions = [], [], [], []
    for f, frame in enumerate(doc["frames"]):
        where = f"frames[{f}]"
        if not isinstance(frame, dict) or "timestamp_usec" not in frame:
            raise FormatError(f"{where}: expected an object with 'timestamp_usec' and 'bodies'", path=path, frame=f)
        t = _int(frame["timestamp_usec"], f"{where}.timestamp_usec", path, f)
        grid.append(t)
        bodies = frame.get("bodies", [])
        if not isinstance(bodies, list):
            raise FormatError(f"{where}.bodies: expected a list", path=path, frame=f)
        for b, body in enumerate(bodies):
            bw = f"{where}.bodies[{b}]"
            if not isinstance(body, dict) or "joint_positions" not in body:
                raise FormatError(f"{bw}: expected an object with 'body_id' and 'joint_positions'", path=path, frame=f)
            try:
                p = np.asarray(body["joint_positions"], dtype=np.float64)
            except (TypeError, ValueError):
                raise FormatError(f"{bw}.joint_positions: expected {nj} [x, y, z] number triples", path=path, frame=f) from None
            if p.shape != (nj, 3):
                raise FormatError(
                    f"{bw}.joint_positions: expected shape ({nj}, 3), got {p.shape}", path=path, frame=f
                )
            keys.append(_int(body.get("body_id", b), f"{bw}.body_id", path, f))
            times.append(t)
            positions.append(p[order])
    if not grid:
        return []
    grid_us = np.asarray(grid, dtype=np.int64)
    if np.any(np.diff(grid_us) <= 0):
        f = int(np.flatnonzero(np.diff(grid_us) <= 0)[0]) + 1
        raise FormatError("frames: timestamp_usec does not increase", path=path, frame=f)
    if not keys:
        return []
    keys_a, times_a = np.asarray(keys), np.asarray(times, dtype=np.int64)
    pairs = np.stack([times_a, keys_a], axis=1)
    if len(np.unique(pairs, axis=0)) != len(pairs):
        raise FormatError("a body_id appears twice in one frame", path=path)
    return _grid_clips(keys_a, times_a, np.stack(positions), None, grid_us=grid_us, path=path)


def _int(value: Any, what: str, path: Path, frame: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or value != int(value):
        raise FormatError(f"{what}: expected an integer, got {value!r}", path=path, frame=frame)
    return int(value)


def _sniff_json(path: Path, head: bytes) -> bool:
    s = head.lstrip()
    return s.startswith(b"{") and any(
        k in head for k in (b'"k4abt_sdk_version"', b'"bone_list"', b'"joint_positions"', b'"timestamp_usec"')
    )


FORMATS = (
    Format(
        name="azure_csv",
        extensions=(".csv",),
        read=read_azure_csv,
        write=write_azure_csv,
        sniff=_sniff_csv,
        description="Azure Kinect body tracking CSV (PyMoCapViewer): ';', mm, y down, k4abt confidence",
    ),
    Format(
        name="azure_json",
        extensions=(".json",),
        read=read_azure_json,
        sniff=_sniff_json,
        description="Azure Kinect offline_processor JSON (frames/bodies/joint_positions in mm)",
    ),
)

__all__ = ["FORMATS", "k4a_to_skeljax", "read_azure_csv", "read_azure_json", "skeljax_to_k4a", "write_azure_csv"]
