"""The warm path of `skeljax refine`: a stored program run without JAX's solver stack.

On a warm cache most of a `skeljax refine` was importing equinox, optimistix and lineax and
building the configuration (benchmarks/results/cli_startup.md); the stored executable itself needs
only JAX, the clip's arrays and the configuration's array leaves. So after a full run `record`
writes two small files next to the program store's (`<cache>/programs/cli/`, no pickles):

- per configuration *request* (`config_request`: the `--config` file's table, `--preset` and the
  flags), keyed with `_programs._environment()` (skeljax's source hash, the versions, the CPU,
  the backend) and the JAX flags: `<key>.npz`, the configuration's array leaves (the program's
  inputs after the clip's), its JSON (the NPZ output's provenance) and whether it repairs swaps;
- per request, topology (its full description) and clip shapes: `<key>.json`, the program
  store's key of that clip's program and where each of its outputs sits in the `RefinedArrays`
  tree.

`refine_clips` reads them, loads the executable (`ProgramStore.load_executable`), calls it on
`_host.padded_fields` of the clip and the stored leaves, and unpacks the outputs with `refine`'s
own `_host.unpack`: the same program on the same arguments, so the same bits
(tests/test_cli_lean.py). Anything else returns `None` and the CLI takes the full path as
before, silently: no record, one that does not read, a request naming a file (a pose prior is
read afresh each run), timestamps off their grid, a program file missing or failing to run.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

FORMAT = "skeljax-cli-lean-1"
_OFF = {"0", "off", "no", "false", "none"}


def enabled() -> bool:
    """Whether the warm path may be tried: the program store on, `SKELJAX_CLI_LEAN` not `off`."""
    if os.environ.get("SKELJAX_CLI_LEAN", "on").strip().lower() in _OFF:
        return False
    from .._programs import program_store

    return program_store() is not None


def _directory() -> Path:
    from .._programs import program_store

    return program_store().directory / "cli"


def _names_a_file(value: Any) -> bool:
    if isinstance(value, str):
        return bool(value) and os.path.exists(value)
    if isinstance(value, Mapping):
        return any(_names_a_file(v) for v in value.values())
    if isinstance(value, (list, tuple)):
        return any(_names_a_file(v) for v in value)
    return False


def _key(kind: str, *parts: Any) -> str:
    import jax

    from .._programs import _FLAGS, _environment

    flags = tuple((f, str(getattr(jax.config, f, None))) for f in _FLAGS)
    return hashlib.sha256(repr((FORMAT, kind, _environment(), flags, parts)).encode()).hexdigest()


def request_key(request: Mapping[str, Any]) -> str | None:
    """The key of a configuration request (`None`: not one the warm path takes)."""
    if _names_a_file(request):
        return None
    try:
        text = json.dumps(request, sort_keys=True, allow_nan=True)
    except (TypeError, ValueError):  # a TOML date or the like: only the full path reads it
        return None
    return _key("config", text)


def _float_dtype() -> np.dtype:
    import jax

    return np.dtype(np.float64 if jax.config.jax_enable_x64 else np.float32)


def clip_fields(clip) -> dict[str, np.ndarray]:
    """`_refine.solved_arrays(clip)`'s fields (numpy, padded to `refine_length`), in the field order."""
    from .._host import padded_fields, refine_length

    fields = padded_fields([clip], refine_length(clip.n_frames), _float_dtype())
    return {k: np.asarray(v[0]) for k, v in fields.items()}


def clip_key(rkey: str, clip, fields: Mapping[str, np.ndarray]) -> str | None:
    """The key of one clip's record under request key `rkey`."""
    from .._programs import _describe, _Unkeyable

    try:
        topology = _describe(clip.topology)
    except _Unkeyable:
        return None
    shapes = tuple((k, v.shape, str(v.dtype)) for k, v in fields.items())
    return _key("clip", rkey, topology, shapes)


def _regular(clip, time_grid: bool) -> bool:
    """Whether `refine` would solve `clip` as it is (no time grid, or already on it, without
    warnings or errors: anything else is the full path's to report)."""
    if not time_grid:
        return True
    from .._timegrid import to_time_grid

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            grid = to_time_grid(clip)
        except ValueError:
            return False
    return grid.regular and not caught


def _write_atomic(path: Path, write) -> None:
    """Write `write(file)`'s bytes to `path` atomically, private (0600; 0640 with a trusted
    group: `skeljax._cache`'s trust model) whatever the umask."""
    import io

    from .._cache import make_private_dirs, shared_trust, write_private

    buf = io.BytesIO()
    write(buf)
    group = shared_trust()
    make_private_dirs(path.parent, group=group)
    write_private(path, buf.getvalue(), mode=0o640 if group else 0o600)


def _paths(template) -> list[list]:
    """Each array leaf of a program's output template as a path of `["a", name]` (attribute),
    `["i", index]` (sequence) and `["k", key]` (dict) steps, in the order of the outputs."""
    import jax

    from .._programs import is_array

    out = []
    for path, leaf in jax.tree_util.tree_flatten_with_path(template)[0]:
        if not is_array(leaf):
            continue
        steps = []
        for p in path:
            if isinstance(p, jax.tree_util.GetAttrKey):
                steps.append(["a", p.name])
            elif isinstance(p, jax.tree_util.SequenceKey):
                steps.append(["i", p.idx])
            elif isinstance(p, jax.tree_util.DictKey) and isinstance(p.key, str):
                steps.append(["k", p.key])
            else:
                raise TypeError(f"unsupported output path {path}")
        out.append(steps)
    return out


class _Node:
    """An attribute node of a rebuilt output tree; a field with no array in the program's output
    (`None` in its template, such as `swapped` without the swap repair) reads as `None`."""

    def __getattr__(self, name: str) -> Any:
        if name.startswith("__"):
            raise AttributeError(name)


def _rebuild(paths: Sequence[Sequence], leaves: Sequence) -> Any:
    """The tree `_paths` described, its leaves `leaves` (attributes as `_Node`s, sequences as
    tuples, dicts in the outputs' order)."""

    def build(items: list[tuple[list, Any]]) -> Any:
        if len(items) == 1 and not items[0][0]:
            return items[0][1]
        kind = items[0][0][0][0]
        groups: dict[Any, list] = {}
        for steps, leaf in items:
            groups.setdefault(steps[0][1], []).append((steps[1:], leaf))
        children = {name: build(group) for name, group in groups.items()}
        if kind == "a":
            node = _Node()
            for name, child in children.items():
                object.__setattr__(node, name, child)
            return node
        if kind == "i":
            return tuple(children[i] for i in sorted(children))
        return dict(children)

    return build([(list(map(list, p)), leaf) for p, leaf in zip(paths, leaves, strict=True)])


@dataclasses.dataclass(frozen=True)
class ConfigRecord:
    """What the warm path keeps of one configuration: its array leaves, JSON and swap stage."""

    leaves: tuple[np.ndarray, ...]
    config_json: str
    swaps: bool
    time_grid: bool


def record(request: Mapping[str, Any], config, clip) -> None:
    """After the full path refined `clip` with `config` (built from `request`): write the records
    that let the next run take the warm path. Does nothing where that path cannot serve it."""
    from .._programs import array_leaves
    from .._refine import refine_program_key, solved_arrays

    if not _regular(clip, config.time_grid):
        return
    store, pkey = refine_program_key(solved_arrays(clip), config, clip.topology)
    rkey = None if store is None else request_key(request)
    if rkey is None:
        return
    fields = clip_fields(clip)
    ckey = clip_key(rkey, clip, fields)
    template = None if pkey is None else store.template(pkey)
    if ckey is None or template is None:
        return
    try:
        paths = _paths(template)
    except TypeError:
        return
    directory = _directory()
    leaves = [np.asarray(x) for x in array_leaves(config)]
    meta = json.dumps({"config": config.to_json(), "swaps": config.swaps is not None,
                       "time_grid": config.time_grid, "leaves": len(leaves)})
    arrays = {"meta": np.asarray(meta), **{f"leaf_{i}": x for i, x in enumerate(leaves)}}
    try:
        if not (directory / f"{rkey}.npz").is_file():
            _write_atomic(directory / f"{rkey}.npz", lambda f: np.savez(f, **arrays))
        entry = json.dumps({"program": pkey, "outputs": paths}).encode()
        _write_atomic(directory / f"{ckey}.json", lambda f: f.write(entry))
    except OSError:
        return


def load_config(request: Mapping[str, Any]) -> tuple[str, ConfigRecord] | None:
    """The request's key and record, or `None` (no record: the full path builds the config)."""
    rkey = request_key(request)
    if rkey is None:
        return None
    try:
        with np.load(_directory() / f"{rkey}.npz", allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            leaves = tuple(z[f"leaf_{i}"] for i in range(int(meta["leaves"])))
        return rkey, ConfigRecord(leaves, str(meta["config"]), bool(meta["swaps"]), bool(meta["time_grid"]))
    except (OSError, KeyError, ValueError, TypeError):
        return None


def refine_clips(rkey: str, config: ConfigRecord, clips: Sequence) -> list | None:
    """`[refine(clip, config) for clip in clips]` (`_host.Refined`s, bit for bit) from stored
    programs, or `None` at the first clip that has none (then nothing is returned, and the full
    path refines them all)."""
    import jax

    from .._host import unpack
    from .._programs import program_store

    store = program_store()
    plans = []
    for clip in clips:
        if clip.n_frames < 1 or not _regular(clip, config.time_grid):
            return None
        fields = clip_fields(clip)
        ckey = clip_key(rkey, clip, fields)
        try:
            entry = json.loads((_directory() / f"{ckey}.json").read_bytes())
        except (OSError, ValueError, TypeError):
            return None
        plans.append((clip, fields, entry))
    executables: dict[str, Any] = {}
    results = []
    for clip, fields, entry in plans:
        start = time.perf_counter()
        key = entry["program"]
        if key not in executables:
            loaded = store.load_executable(key)
            if loaded is None:
                return None
            executables[key] = loaded[0]
        try:
            outputs = jax.block_until_ready(executables[key](*fields.values(), *config.leaves))
            tree = _rebuild(entry["outputs"], outputs)
        except (jax.errors.JaxRuntimeError, TypeError, ValueError, KeyError, IndexError):
            return None
        results.append(unpack(clip, tree, seconds=time.perf_counter() - start))
    return results
