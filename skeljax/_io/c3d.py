"""C3D point files (format `c3d`), through ezc3d: `skeljax refine -o out.c3d`, and C3D in.

Needs the `c3d` extra (`pip install skeljax[c3d]`, which installs `ezc3d`); it is imported
only when a C3D file is read or written, and its absence is an `InputError` naming the extra.

**Writing** (`write_c3d`): each body's joint centres are the C3D points of one file, labelled
with the topology's joint names (non-empty, unique, no line breaks or edge spaces),
`POINT:RATE` the clip's fps, `POINT:UNITS` `mm`, stored as floats (`POINT:SCALE` −1). A
missing joint (NaN) is a point with residual −1 (the C3D convention for an invalid point) and
zero coordinates; a present one has residual 0. With `raw=` (one clip per body, same
topology and frame count, e.g. the unrefined input) the raw skeleton follows as a second set
of points labelled `raw_<joint>`. Coordinates are skeljax's camera coordinates unchanged
(origin at the sensor, +x to the sensor's left, +y up, +z away from it; C3D fixes no axes —
set the lab axes in the reading software, or use TRC for OpenSim's). C3D stores a rate, not
timestamps: a clip's `timestamps` are not kept (frame k is at k / fps on reading).

**One file per body**, as TRC: body 0 to the path given (`out.c3d`), body k ≥ 1 to
`out_body<k>.c3d` (`skeljax._io.trc.body_path`).

Through `skeljax.write("out.c3d", clips, raw=raw_clips)` the `raw=` keyword reaches the
writer; `skeljax refine -o out.c3d` writes the refined skeleton only.

**Reading** (`read_c3d`) gives one clip. The topology: the one passed (its joints taken from
the points of those labels, or `mapping[joint]` when a mapping is given), else the preset
whose joints are exactly the file's point labels (the `raw_` ones left aside). Units `mm`,
`cm` or `m` are converted to metres; residual < 0 or non-finite coordinates are missing
joints (state 0), the others tracked (2). `prefix="raw_"` reads the raw skeleton instead.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from .._clip import Clip
from .._errors import FormatError, InputError
from .._topology import PRESETS, Topology
from ._registry import Format
from .trc import _TEMP_NAME, body_path, discard

UNITS: dict[str, float] = {"mm": 0.001, "cm": 0.01, "m": 1.0}  # metres per file unit
RAW_PREFIX = "raw_"


def _ezc3d(path: Path):
    try:
        import ezc3d
    except ImportError:
        raise InputError(
            "C3D files need the ezc3d package: pip install skeljax[c3d] (or pip install ezc3d)", path=path
        ) from None
    return ezc3d


def _check_names(topology: Topology, path: Path) -> None:
    for name in topology.joints:
        if not name or name != name.strip() or any(ch in name for ch in "\r\n\0"):
            raise InputError(
                f"joint name {name!r} of topology {topology.name!r} cannot be a C3D point label "
                "(empty, line break or edge spaces)", path=path,
            )
    if len(set(topology.joints)) != len(topology.joints):  # pragma: no cover - Topology refuses them
        raise InputError(f"topology {topology.name!r}: duplicate joint names", path=path)


def _check(clips: list[Clip], raw: list[Clip] | None, path: Path) -> None:
    if not clips:
        raise InputError("nothing to write: no clips", path=path)
    if raw is not None and len(raw) != len(clips):
        raise InputError(f"raw: {len(raw)} clips for {len(clips)} bodies", path=path)
    for k, clip in enumerate(clips):
        _check_names(clip.topology, path)
        if clip.n_frames == 0:
            raise InputError(f"body {k}: no frames: a C3D file needs at least one", path=path)
        if raw is not None:
            r = raw[k]
            if r.n_frames != clip.n_frames:
                raise InputError(f"body {k}: raw clip has {r.n_frames} frames, refined {clip.n_frames}", path=path)
            _check_names(r.topology, path)


def _c3d_object(ezc3d, clip: Clip, raw: Clip | None):
    labels = list(clip.topology.joints)
    pos = np.asarray(clip.positions, dtype=np.float64)
    if raw is not None:
        labels += [RAW_PREFIX + j for j in raw.topology.joints]
        pos = np.concatenate([pos, np.asarray(raw.positions, dtype=np.float64)], axis=1)
    missing = ~np.isfinite(pos).all(axis=-1)  # [frames, points]
    mm = np.where(missing[..., None], 0.0, pos * 1000.0)
    n, npts = missing.shape
    points = np.ones((4, npts, n))
    points[:3] = mm.transpose(2, 1, 0)
    residuals = np.where(missing, -1.0, 0.0).T[None]  # [1, points, frames]
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [float(clip.fps)]
    c["parameters"]["POINT"]["LABELS"]["value"] = tuple(labels)
    c["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    c["data"]["points"] = points
    c["data"]["meta_points"] = {"residuals": residuals}
    return c


def _write_one(ezc3d, target: Path, clip: Clip, raw: Clip | None) -> None:
    """Write to exactly `target` (ezc3d appends `.c3d` to other names: written there, renamed)."""
    c = _c3d_object(ezc3d, clip, raw)
    name = os.fspath(target)
    if name.endswith(".c3d"):
        c.write(name)
    else:
        c.write(name + ".c3d")
        os.replace(name + ".c3d", name)


def _write_all(path: Path, final: Path, clips: list[Clip], raw: list[Clip] | None, *, main_is_temp: bool) -> list[Path]:
    import tempfile

    from ._registry import current_umask  # defined after the registry imports this module

    ezc3d = _ezc3d(final)
    pending: list[tuple[Path, Path]] = []
    try:
        for k, clip in enumerate(clips):
            r = None if raw is None else raw[k]
            target = body_path(final, k)
            if k == 0 and main_is_temp:
                _write_one(ezc3d, path, clip, r)
                continue
            fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".c3d")
            os.close(fd)
            pending.append((Path(tmp), target))
            _write_one(ezc3d, Path(tmp), clip, r)
            os.chmod(tmp, 0o666 & ~current_umask())
        for tmp, target in pending:
            os.replace(tmp, target)
    except BaseException:
        discard(pending)
        raise
    return [body_path(final, k) for k in range(len(clips))]


def write_c3d(path: str | os.PathLike, clips: Clip | Sequence[Clip], raw: Clip | Sequence[Clip] | None = None) -> list[Path]:
    """Write each clip as a C3D file: body 0 to `path`, body k to `out_body<k>.c3d`.

    **Arguments:**

    - `path`: the first body's file (`.c3d`).
    - `clips`: one clip per body (e.g. refined).
    - `raw`: optionally one clip per body (same frame count), written as the points
      `raw_<joint>` beside the others.

    Returns the paths written (each atomically). See the module docstring for the layout.
    """
    path = Path(path)
    clips = [clips] if isinstance(clips, Clip) else list(clips)
    raw = None if raw is None else ([raw] if isinstance(raw, Clip) else list(raw))
    _check(clips, raw, path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return _write_all(path, path, clips, raw, main_is_temp=False)


def _write_format(path: Path, clips: list[Clip], *, raw: Sequence[Clip] | None = None) -> None:
    """The registry's writer: `path` is `skeljax.write`'s temporary file for the output."""
    path = Path(path)
    m = _TEMP_NAME.match(path.name)
    final = path.with_name(m.group("name")) if m else path
    raw = None if raw is None else list(raw)
    _check(clips, raw, final)
    _write_all(path, final, clips, raw, main_is_temp=m is not None)


def _parameter(c, group: str, name: str, path: Path):
    try:
        return c["parameters"][group][name]["value"]
    except KeyError:
        raise FormatError(f"no {group}:{name} parameter", path=path) from None


def read_c3d(path: str | os.PathLike, topology: Topology | None = None, *,
             mapping: Mapping[str, str] | None = None, prefix: str = "") -> list[Clip]:
    """Read the points of a C3D file as one clip in metres (see the module docstring).

    **Arguments:**

    - `path`: the file.
    - `topology`: the joints to read; `None`: the preset whose joints are the point labels.
    - `mapping`: joint name → point label, for files whose labels differ from the joint names
      (needs `topology`).
    - `prefix`: read the points labelled `prefix + label` (`"raw_"`: the raw skeleton
      `write_c3d(raw=)` stored).
    """
    path = Path(path)
    ezc3d = _ezc3d(path)
    try:
        c = ezc3d.c3d(os.fspath(path))
    except Exception as e:  # ezc3d raises OSError/RuntimeError with its own texts
        raise FormatError(f"not a readable C3D file: {e}", path=path) from None
    labels = [str(s).strip() for s in _parameter(c, "POINT", "LABELS", path)]
    k = 2
    while f"LABELS{k}" in c["parameters"]["POINT"]:  # more than 255 points
        labels += [str(s).strip() for s in c["parameters"]["POINT"][f"LABELS{k}"]["value"]]
        k += 1
    rate = np.asarray(_parameter(c, "POINT", "RATE", path), dtype=np.float64).ravel()
    if rate.size == 0 or not (np.isfinite(rate[0]) and rate[0] > 0):
        raise FormatError(f"POINT:RATE must be a positive number, got {rate.tolist()}", path=path)
    fps = float(rate[0])
    units_value = c["parameters"]["POINT"].get("UNITS", {}).get("value", ["mm"]) or ["mm"]
    unit = str(units_value[0]).strip().lower()
    if unit not in UNITS:
        raise FormatError(f"POINT:UNITS must be one of {', '.join(UNITS)}, got {unit!r}", path=path)
    points = np.asarray(c["data"]["points"], dtype=np.float64)  # [4, points, frames]
    if points.shape[1] != len(labels):
        raise FormatError(f"{points.shape[1]} points but {len(labels)} labels", path=path)
    residuals = np.asarray(c["data"]["meta_points"]["residuals"], dtype=np.float64)[0]  # [points, frames]
    index = {}
    for i, label in enumerate(labels):
        if label.startswith(prefix):
            index.setdefault(label[len(prefix):], i)
    if topology is None:
        if mapping is not None:
            raise InputError("read_c3d: mapping= needs topology=", path=path)
        names = {n for n in index if not (prefix == "" and n.startswith(RAW_PREFIX))}
        matches = [t for t in PRESETS.values() if set(t.joints) == names]
        if not matches:
            raise FormatError(
                f"the {len(names)} point labels match no preset topology's joints; pass a topology "
                "(--topology) whose joint names are among the labels (or a mapping)", path=path,
            )
        topology = matches[0]
    wanted = [(mapping or {}).get(j, j) for j in topology.joints]
    missing = [w for w in wanted if w not in index]
    if missing:
        raise FormatError(f"topology {topology.name!r}: no points labelled {[prefix + m for m in missing]}", path=path)
    cols = [index[w] for w in wanted]
    pos = points[:3, cols].transpose(2, 1, 0) * UNITS[unit]  # [frames, joints, 3]
    bad = (residuals[cols].T < 0) | ~np.isfinite(pos).all(axis=-1)
    pos[bad] = np.nan
    return [Clip(positions=pos, topology=topology, fps=fps, source=os.fspath(path))]


def _sniff(path: Path, head: bytes) -> bool:
    """The C3D header: byte 1 is 80; byte 0 the parameter section's 512-byte block (1-based),
    whose fourth byte names the processor (84 Intel, 85 DEC, 86 MIPS)."""
    if len(head) < 2 or head[1] != 0x50 or head[0] < 1:
        return False
    at = 512 * (head[0] - 1) + 3
    return at < len(head) and head[at] in (84, 85, 86)


FORMAT = Format(
    name="c3d",
    extensions=(".c3d",),
    read=read_c3d,
    write=_write_format,
    sniff=_sniff,
    description="C3D points via ezc3d (mm; one file per body: out.c3d, out_body1.c3d, ...; raw_ points with raw=)",
    writes_raw=True,
)

__all__ = ["FORMAT", "RAW_PREFIX", "read_c3d", "write_c3d"]
