"""skeljax NPZ: the exchange format (a NumPy `.npz` archive, never pickled).

Keys of body 0 (every array is a plain numeric, boolean or unicode array):

- `positions`: float `[F, J, 3]`, metres, camera coordinates (x, y up, z away from the camera).
  Required; NaN marks a missing joint.
- `states`: int8 `[F, J]`, 0 not tracked, 1 inferred, 2 tracked. Optional on read (default all
  2); NaN joints are forced to 0.
- `fps`: scalar frames per second. Optional on read (default 30).
- `topology`: unicode scalar, a preset name (`kinect_v2`, ...) or the topology's JSON text
  (`skeljax._topology.topology_to_string`). Optional on read only when J == 25 (then
  `kinect_v2`).
- `timestamps`: float `[F]` seconds, optional.
- `bone_lengths`: float `[bones]` metres, `reliable`: bool `[F, J]`, `confidence`: float
  `[F, J]` (raw source confidence), `body_id`: unicode scalar, `swapped`: bool `[F, J]` (refined
  outputs: the joint-frame's observation was its left/right mirror partner's, a repaired swap) —
  each written when present.
- Refined outputs (`skeljax refine`, `skeljax batch` in-process and on Dask) also hold the
  provenance, unicode scalars written by `skeljax._provenance`: `config` (the `RefineConfig` as
  JSON, the form `--config` reads), `skeljax_version` and `solver` (a JSON list, per body in file
  order: `steps`, `converged`, `terms` (each term's final value by name) and `swaps` (frames
  repaired per swap group)). `skeljax stream` writes `config`, `skeljax_version` and `stream`
  instead of `solver`. `read_npz_metadata` reads them back; `read_npz` ignores them.

More than one body: body `k >= 1` uses the same keys prefixed `body{k}/` (`body1/positions`,
`body1/states`, ...), and the int scalar `n_bodies` is written. Readers that only know the plain
keys see body 0. A file with only `positions` is valid.
"""

from __future__ import annotations

import zipfile
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from .._clip import TRACKED, Clip
from .._errors import FormatError, InputError
from .._topology import Topology, get_topology, topology_to_string
from ._registry import Format

_OPTIONAL_ARRAYS = ("timestamps", "bone_lengths", "reliable", "confidence", "swapped")
_BOOL_ARRAYS = ("reliable", "swapped")


def _prefix(k: int) -> str:
    return "" if k == 0 else f"body{k}/"


def write_npz(path: Path, clips: list[Clip], *, compress: bool = True, metadata: dict[str, str] | None = None) -> None:
    """Write `clips` to `path` in the skeljax NPZ layout (see the module docstring).

    **Arguments:**

    - `path`: the file, written exactly there (no `.npz` is appended).
    - `clips`: one or more clips; body `k` gets the key prefix `body{k}/` for `k >= 1`.
    - `compress`: zip-deflate the arrays (default) or store them.
    - `metadata`: extra unicode-scalar keys, each written under its own name (refined outputs:
      the provenance `skeljax._provenance.provenance` builds: `config`, the `RefineConfig` as
      JSON, readable by `--config`; `skeljax_version`; `solver`, JSON per body: steps,
      converged, term values, swaps repaired). A key that is also a data key is an error.
    """
    if not clips:
        raise InputError("nothing to write: no clips", path=path)
    arrays: dict[str, np.ndarray] = {}
    for k, clip in enumerate(clips):
        p = _prefix(k)
        arrays[p + "positions"] = np.asarray(clip.positions)
        arrays[p + "states"] = np.asarray(clip.states, dtype=np.int8)
        arrays[p + "fps"] = np.asarray(float(clip.fps))
        arrays[p + "topology"] = np.asarray(topology_to_string(clip.topology))
        for name in _OPTIONAL_ARRAYS:
            value = getattr(clip, name)
            if value is not None:
                value = np.asarray(value)
                arrays[p + name] = value.astype(bool) if name in _BOOL_ARRAYS else value
        if clip.body_id is not None:
            arrays[p + "body_id"] = np.asarray(str(clip.body_id))
    if len(clips) > 1:
        arrays["n_bodies"] = np.asarray(len(clips), dtype=np.int64)
    for key, value in (metadata or {}).items():
        if key in arrays:
            raise InputError(f"metadata key {key!r} collides with a data key", path=path)
        arrays[key] = np.asarray(str(value))
    for key, value in arrays.items():
        if value.dtype.kind not in "biufU":
            raise InputError(f"key {key!r}: cannot store dtype {value.dtype} without pickling", path=path)
    save = np.savez_compressed if compress else np.savez
    with open(path, "wb") as fh:
        save(fh, allow_pickle=False, **arrays)


def _scalar_str(data: Any, key: str, path: Path) -> str:
    value = data[key]
    if value.dtype.kind not in "US" or value.shape != ():
        raise FormatError(f"key {key!r}: expected a string scalar, got {value.dtype} {value.shape}", path=path)
    return str(value[()])


def _read_body(data: Any, k: int, path: Path) -> Clip:
    p = _prefix(k)
    keys = set(data.files)

    def need(name: str) -> np.ndarray:
        if p + name not in keys:
            raise FormatError(f"missing key {p + name!r}", path=path)
        return data[p + name]

    def bad(name: str, expected: str, value: np.ndarray) -> FormatError:
        return FormatError(
            f"key {p + name!r}: expected {expected}, got {value.dtype} array of shape {value.shape}",
            path=path,
        )

    pos = need("positions")
    if pos.ndim != 3 or pos.shape[2] != 3 or pos.dtype.kind not in "iuf":
        raise bad("positions", "a float [frames, joints, 3] array (metres)", pos)
    pos = pos.astype(np.float64) if pos.dtype.kind != "f" else pos
    n_frames, n_joints = pos.shape[:2]

    if p + "states" in keys:
        states = data[p + "states"]
        if states.shape != (n_frames, n_joints) or states.dtype.kind not in "iu":
            raise bad("states", f"an integer [{n_frames}, {n_joints}] array", states)
        if states.size and (states.min() < 0 or states.max() > 2):
            raise FormatError(
                f"key {p + 'states'!r}: expected values 0, 1 or 2, found "
                f"{sorted(set(np.unique(states).tolist()) - {0, 1, 2})[:5]}",
                path=path,
            )
        states = states.astype(np.int8)
    else:
        states = np.full((n_frames, n_joints), TRACKED, dtype=np.int8)

    fps = 30.0
    if p + "fps" in keys:
        f = data[p + "fps"]
        if f.shape not in ((), (1,)) or f.dtype.kind not in "iuf" or not (np.isfinite(f).all() and (f > 0).all()):
            raise FormatError(f"key {p + 'fps'!r}: expected a positive number, got {f!r}", path=path)
        fps = float(f.reshape(()))

    if p + "topology" in keys:
        text = _scalar_str(data, p + "topology", path)
        try:
            topology = get_topology(text)
        except InputError as e:
            raise FormatError(f"key {p + 'topology'!r}: {e.message}", path=path) from None
    elif n_joints == 25:
        topology = get_topology("kinect_v2")
    else:
        raise FormatError(
            f"missing key {p + 'topology'!r}: required when there are {n_joints} joints "
            "(only 25-joint files default to kinect_v2)",
            path=path,
        )
    if topology.n_joints != n_joints:
        raise FormatError(
            f"key {p + 'positions'!r} has {n_joints} joints but topology {topology.name!r} has "
            f"{topology.n_joints}",
            path=path,
        )

    extra: dict[str, Any] = {}
    shapes = {
        "timestamps": ((n_frames,), "iuf"),
        "bone_lengths": ((topology.n_bones,), "iuf"),
        "reliable": ((n_frames, n_joints), "biu"),
        "swapped": ((n_frames, n_joints), "biu"),
        "confidence": ((n_frames, n_joints), "biuf"),
    }
    for name, (shape, kinds) in shapes.items():
        if p + name in keys:
            value = data[p + name]
            if value.shape != shape or value.dtype.kind not in kinds:
                raise bad(name, f"an array of shape {shape}", value)
            extra[name] = value.astype(bool) if name in _BOOL_ARRAYS else value
    if p + "body_id" in keys:
        extra["body_id"] = _scalar_str(data, p + "body_id", path)
    return Clip(
        positions=pos, states=states, topology=topology, fps=fps, source=str(path), **extra
    )


def read_npz(path: Path, topology: Topology | None = None) -> list[Clip]:
    """Read every body of a skeljax NPZ file (see the module docstring for the keys).

    `topology` is not needed (the file names its own); the registry reduces to it afterwards.
    """
    if not zipfile.is_zipfile(path):
        raise FormatError("not a readable NPZ archive (not a zip file)", path=path)
    try:
        with np.load(path, allow_pickle=False) as data:
            n = 1
            if "n_bodies" in data.files:
                nb = data["n_bodies"]
                if nb.shape != () or nb.dtype.kind not in "iu" or int(nb) < 1:
                    raise FormatError(f"key 'n_bodies': expected a positive integer, got {nb!r}", path=path)
                n = int(nb)
            else:
                while f"body{n}/positions" in data.files:
                    n += 1
            return [_read_body(data, k, path) for k in range(n)]
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError) as e:  # a damaged or truncated member
        raise FormatError(f"not a readable NPZ archive ({e})", path=path) from None
    except ValueError as e:  # e.g. an object array that would need pickling
        if isinstance(e, InputError):
            raise
        raise FormatError(f"invalid NPZ content: {e}", path=path) from None


# Unicode-scalar data keys of body 0 (not metadata).
_STRING_DATA_KEYS = ("topology", "body_id")


def read_npz_metadata(path: Path) -> dict[str, str]:
    """The metadata keys of a skeljax NPZ file (`write_npz(metadata=)`: a refined output's
    `config`, `skeljax_version`, `solver`): every top-level unicode-scalar key that is not a
    data key, as text; `{}` for a file without any. A file that is not a readable NPZ archive
    is a `FormatError`."""
    if not zipfile.is_zipfile(path):
        raise FormatError("not a readable NPZ archive (not a zip file)", path=path)
    try:
        with np.load(path, allow_pickle=False) as data:
            out = {}
            for key in data.files:
                if "/" in key or key in _STRING_DATA_KEYS:
                    continue
                value = data[key]
                if value.dtype.kind == "U" and value.shape == ():
                    out[key] = str(value[()])
            return out
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError) as e:
        raise FormatError(f"not a readable NPZ archive ({e})", path=path) from None


def _sniff(path: Path, head: bytes) -> bool:
    return head.startswith(b"PK\x03\x04") and b".npy" in head[:4096]


FORMAT = Format(
    name="npz",
    extensions=(".npz",),
    read=read_npz,
    write=write_npz,
    sniff=_sniff,
    description="skeljax NPZ (positions, states, fps, topology, ...; body{k}/ prefixes)",
    read_metadata=read_npz_metadata,
)

__all__ = ["FORMAT", "read_npz", "read_npz_metadata", "write_npz"]
