"""skeljax's own wide CSV (format `csv`), e.g. written by `skeljax refine -o out.csv`.

Layout::

    # skeljax csv fps=30.0 topology=kinect_v2
    # config={"atol": 1e-06, ...}
    # skeljax_version=0.5.11
    # solver=[{"steps": 12, "converged": true, "terms": {...}, "swaps": {...}}]
    frame,time,body,SpineBase.x,SpineBase.y,SpineBase.z,SpineBase.state,SpineMid.x,...
    0,0.000000,72057594037931648,0.205810,0.192052,3.810989,2,...

- Line 1 is a comment that makes the file self-describing (a spreadsheet or
  `pandas.read_csv(path, comment="#")` skips it): `fps` (shared by all bodies of a file) and
  `topology`, a preset name or the topology's compact JSON. `topology=` comes last and runs to
  the end of the line, so JSON with spaces in joint names needs no quoting.
- Then optional metadata comment lines `# KEY=VALUE` (`write_csv(metadata=)`, VALUE to the end
  of the line; `read_csv_metadata` reads them back). A refined output (`skeljax refine`,
  `skeljax batch`) carries its provenance there, the same texts as the NPZ keys of those names
  (`skeljax._provenance`): `config` (the `RefineConfig` as JSON, the form `--config` reads),
  `skeljax_version`, and `solver` (JSON list, per body in file order: steps, converged, term
  values, swaps repaired). Other comment lines there are allowed and ignored.
- Then a line names the columns; then one row per (body, frame), all rows of one body together.
  `frame` counts from 0 within a body's clip; `time` is seconds (`Clip.times`); `body` is the
  clip's `body_id` (the clip's index when it has none); per joint `x, y, z` in metres with six
  decimals (micrometres; an empty field is a missing joint) and the `state` 0/1/2; a refined
  clip also has `<joint>.reliable` (1 where skeljax trusted the observation, 0 where it did not:
  `Clip.reliable`) and `<joint>.swapped` (1 where the observation was its left/right mirror
  partner's, repaired: `Clip.swapped`) after each joint's `state`. Files without them read as
  before.
- Reading gives one clip per `body` in order of first appearance, `body_id` as a string. Its
  `timestamps` are the `time` column, or `None` when that column is just `frame / fps` (to the
  printed precision); `reliable` and `swapped` from their columns when present. Bone lengths and `confidence`
  are not stored: use NPZ for them.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .._clip import Clip
from .._errors import FormatError, InputError
from .._topology import PRESETS, Topology, get_topology
from ._registry import Format
from .kinect_csv import check_states, float_table, read_text_lines

MAGIC = "# skeljax csv"
_DECIMALS = 6
_JOINT_FIELDS = ("x", "y", "z", "state")
# Per-joint flag columns written after `state` when a clip has them (the `Clip` field of that name).
_OPTIONAL_FIELDS = ("reliable", "swapped")


def _columns(topology: Topology, fields: tuple[str, ...]) -> list[str]:
    return ["frame", "time", "body"] + [f"{j}.{c}" for j in topology.joints for c in fields]


def _topology_text(t: Topology) -> str:
    if PRESETS.get(t.name) == t:
        return t.name
    return json.dumps(t.to_dict(), separators=(",", ":"))


def _fmt(values: np.ndarray) -> np.ndarray:
    out = np.char.mod(f"%.{_DECIMALS}f", values)
    out[~np.isfinite(values)] = ""
    return out


# Every line break `str.splitlines` (hence `read_csv`) knows.
_LINE_BREAKS = ("\n", "\r", "\x0b", "\x0c", "\x1c", "\x1d", "\x1e", "\x85", "\u2028", "\u2029")


def _metadata_lines(metadata: dict[str, str] | None, path: Path) -> list[str]:
    lines = []
    for key, value in (metadata or {}).items():
        key, value = str(key), str(value)
        if not key or any(ch.isspace() or ch in "=#" for ch in key):
            raise InputError(f"metadata key {key!r} cannot be a CSV comment key (empty, space, '=' or '#')", path=path)
        if any(ch in value for ch in _LINE_BREAKS):
            raise InputError(f"metadata {key!r}: a value with a line break cannot be a CSV comment line", path=path)
        lines.append(f"# {key}={value}\n")
    return lines


def write_csv(path: Path, clips: list[Clip], *, metadata: dict[str, str] | None = None) -> None:
    """Write `clips` (same topology and fps) as skeljax's wide CSV (see the module docstring).

    `metadata`: text written as `# KEY=VALUE` comment lines after the first line (refined
    outputs: the provenance, `config`, `skeljax_version` and `solver`, as in the NPZ keys; see
    `skeljax._provenance`); keys without spaces, `=` or `#`, values without line breaks.
    """
    if not clips:
        raise InputError("nothing to write: no clips", path=path)
    comments = _metadata_lines(metadata, path)
    topology, fps = clips[0].topology, clips[0].fps
    for k, c in enumerate(clips[1:], start=1):
        if c.topology != topology:
            raise InputError(
                f"all clips of one CSV need one topology: clip 0 has {topology.name!r}, clip {k} {c.topology.name!r}",
                path=path,
            )
        if c.fps != fps:
            raise InputError(f"all clips of one CSV need one fps: clip 0 has {fps:g}, clip {k} {c.fps:g}", path=path)
    bodies = [str(k) if c.body_id is None else str(c.body_id) for k, c in enumerate(clips)]
    for b in bodies:
        if any(ch in b for ch in ',"\r\n') or b != b.strip():
            raise InputError(f"body id {b!r} cannot be written to CSV (comma, quote, newline or edge spaces)", path=path)
    if len(set(bodies)) != len(bodies):
        raise InputError(f"body ids must be distinct, got {bodies}", path=path)
    text = _topology_text(topology)
    if "\n" in text or "\r" in text:  # pragma: no cover - json.dumps never emits newlines
        raise InputError("topology text contains a newline", path=path)
    flags = tuple(f for f in _OPTIONAL_FIELDS if any(getattr(c, f) is not None for c in clips))
    fields = _JOINT_FIELDS + flags
    columns = _columns(topology, fields)
    with open(path, "w", newline="") as fh:
        fh.write(f"{MAGIC} fps={fps!r} topology={text}\n")
        fh.writelines(comments)
        fh.write(",".join(columns) + "\n")
        for clip, body in zip(clips, bodies, strict=True):
            n, nj, nf = clip.n_frames, clip.n_joints, len(fields)
            cells = np.empty((n, 3 + nf * nj), dtype=object)
            cells[:, 0] = np.arange(n).astype(str)
            cells[:, 1] = _fmt(clip.times)
            cells[:, 2] = body
            per_joint = np.empty((n, nj, nf), dtype=object)
            per_joint[:, :, :3] = _fmt(clip.positions)
            per_joint[:, :, 3] = clip.states.astype(str)
            for k, name in enumerate(flags, start=4):
                value = getattr(clip, name)
                per_joint[:, :, k] = "" if value is None else np.asarray(value).astype(np.int8).astype(str)
            cells[:, 3:] = per_joint.reshape(n, nf * nj)
            fh.writelines(",".join(row) + "\n" for row in cells.tolist())


def read_csv(path: Path, topology: Topology | None = None) -> list[Clip]:
    """Read skeljax's wide CSV: one clip per `body` (see the module docstring)."""
    lines = read_text_lines(path)
    if not lines or not lines[0].startswith(MAGIC):
        raise FormatError(f"expected the first line to start with {MAGIC!r}", path=path, line=1)
    meta = lines[0][len(MAGIC):]
    head, sep, topo_text = meta.partition("topology=")
    if not sep:
        raise FormatError("header line: missing 'topology=<preset or JSON>'", path=path, line=1)
    fields = dict(t.split("=", 1) for t in head.split() if "=" in t)
    try:
        fps = float(fields["fps"])
        if not (np.isfinite(fps) and fps > 0):
            raise ValueError
    except (KeyError, ValueError):
        raise FormatError(f"header line: expected fps=<positive number>, got {fields.get('fps')!r}", path=path, line=1) from None
    try:
        topo = get_topology(topo_text.strip())
    except InputError as e:
        raise FormatError(f"header line: topology: {e.message}", path=path, line=1) from None
    h = 1  # the column line: after line 1 and its metadata comment lines
    while h < len(lines) and lines[h].startswith("#"):
        h += 1
    header = [c.strip() for c in lines[h].split(",")] if len(lines) > h else []
    first = f"{topo.joints[0]}."
    fields = tuple(c[len(first):] for c in header[3:] if c.startswith(first))
    flags = fields[len(_JOINT_FIELDS):]
    columns = _columns(topo, fields)
    if (fields[: len(_JOINT_FIELDS)] != _JOINT_FIELDS or any(f not in _OPTIONAL_FIELDS for f in flags)
            or len(set(flags)) != len(flags) or header != columns):
        raise FormatError(
            f"line {h + 1}: expected the columns frame,time,body then <joint>.x,.y,.z,.state (optionally "
            f"{', '.join('.' + f for f in _OPTIONAL_FIELDS)}) for the {topo.n_joints} joints of {topo.name!r}",
            path=path, line=h + 1,
        )
    nf = len(fields)
    rows, numbers, bodies = [], [], []
    for i, line in enumerate(lines[h + 1:], start=h + 2):
        if not line.strip():
            continue
        if line.count(",") != len(columns) - 1:
            raise FormatError(f"expected {len(columns)} fields, got {line.count(',') + 1}", path=path, line=i)
        bodies.append(line.split(",", 3)[2].strip())
        rows.append(line)
        numbers.append(i)
    joints = [None, None, None] + [j for j in topo.joints for _ in range(nf)]
    table = float_table(
        rows, numbers, path=path, columns=columns, delimiter=",", joints=joints, skip=(2,), empty_is_nan=True
    )
    body_arr = np.asarray(bodies, dtype=object)
    clips = []
    for body in dict.fromkeys(bodies):
        rec = np.flatnonzero(body_arr == body)
        frame = table[rec, 0]
        n = len(rec)
        if not np.array_equal(np.sort(frame), np.arange(n)):
            bad = [int(r) for r in rec if not (table[r, 0] == round(table[r, 0]) and 0 <= table[r, 0] < n)]
            r = bad[0] if bad else int(rec[np.flatnonzero(np.diff(np.sort(frame)) == 0)[0]])
            raise FormatError(
                f"body {body!r}: frames must be 0..{n - 1}, each once; got frame {table[r, 0]:g}",
                path=path, line=numbers[r],
            )
        rec = rec[np.argsort(frame)]
        data = table[rec, 3:].reshape(n, topo.n_joints, nf)
        states = check_states(
            data[:, :, 3], [numbers[r] for r in rec], path=path, joints=topo.joints, what="state"
        )
        extra = {}
        for k, name in enumerate(flags, start=4):
            value = data[:, :, k]
            if np.isnan(value).all():  # written for another body of the file only
                continue
            bad = np.argwhere(~np.isin(value, (0.0, 1.0)))
            if bad.size:
                f, j = bad[0]
                raise FormatError(
                    f"joint {topo.joints[j]}: {name}: expected 0 or 1, got {value[f, j]:g}",
                    path=path, line=numbers[rec[f]],
                )
            extra[name] = value == 1.0
        times = table[rec, 1]
        if not np.isfinite(times).all():
            r = int(rec[np.flatnonzero(~np.isfinite(times))[0]])
            raise FormatError("time: expected a number, got an empty field", path=path, line=numbers[r])
        tol = 0.6 * 10.0 ** -_DECIMALS
        timestamps = None if np.all(np.abs(times - np.arange(n) / fps) <= tol) else times
        clips.append(
            Clip(
                positions=data[:, :, :3].copy(), states=states, topology=topo, fps=fps,
                timestamps=timestamps, body_id=body, source=str(path), **extra,
            )
        )
    return clips


def read_csv_metadata(path: Path) -> dict[str, str]:
    """The `# KEY=VALUE` metadata comment lines of a skeljax CSV (`write_csv(metadata=)`: a
    refined output's `config`, `skeljax_version`, `solver`), as text; `{}` where there are
    none. Reads only the comment lines at the top of the file."""
    out: dict[str, str] = {}
    try:
        with open(path, encoding="utf-8-sig", newline="") as fh:
            first = fh.readline()
            if not first.startswith(MAGIC):
                raise FormatError(f"expected the first line to start with {MAGIC!r}", path=path, line=1)
            for line in fh:
                if not line.startswith("#"):
                    break
                key, sep, value = line[1:].rstrip("\r\n").lstrip().partition("=")
                if sep and key and not any(ch.isspace() or ch == "#" for ch in key):
                    out[key] = value
    except OSError as e:
        raise InputError(f"cannot read: {e.strerror}", path=path) from None
    except UnicodeDecodeError:
        raise FormatError("not a text file (invalid UTF-8)", path=path) from None
    return out


def _sniff(path: Path, head: bytes) -> bool:
    return head.lstrip(b"\xef\xbb\xbf").startswith(MAGIC.encode())


FORMAT = Format(
    name="csv",
    extensions=(".csv",),
    read=read_csv,
    write=write_csv,
    sniff=_sniff,
    description="skeljax wide CSV: '# skeljax csv fps=… topology=…', frame,time,body,<joint>.x/.y/.z/.state",
    read_metadata=read_csv_metadata,
)

__all__ = ["FORMAT", "read_csv", "read_csv_metadata", "write_csv"]
