"""The provenance of a refined output: how it was made, stored beside the clips.

Every refined output written by `skeljax refine`, `skeljax batch` (in-process, `_cli/batch.py`)
and `skeljax batch --dask` (on the workers, `_cli.batch.refine_files_task`, through the same
`_refine_files`) goes through `write_refined`, so the three cannot drift. The provenance is three
strings (`provenance`):

- `config`: the `RefineConfig` as JSON (`RefineConfig.to_json`), the form `--config` reads;
- `skeljax_version`: `skeljax.__version__`;
- `solver`: a JSON list, one object per body in file order: `steps`, `converged`, `terms` (each
  term's final weighted value by name) and `swaps` (frames repaired per swap group).

Where it is stored, by format (`Format.read_metadata` set; `read_metadata` reads it back):

- NPZ: unicode-scalar keys of those names (`write_npz(metadata=)`; the NPZ contract only grows);
- skeljax CSV (`csv`): comment lines `# config=…`, `# skeljax_version=…`, `# solver=…` after the
  first line (`write_csv(metadata=)`);
- MCAP: the metadata record `skeljax.provenance` with those keys (`write_mcap(metadata=)`).

Formats of other tools (`kinect_v2_csv`, `azure_csv`, `nuitrack_csv`) have no place for it and
are written without; `batch_report.json` still records the configuration and version of a batch.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

KEYS = ("config", "skeljax_version", "solver")


def solver_outcome(results: Sequence[Any]) -> list[dict[str, Any]]:
    """Per `Refined` of `results`: `steps`, `converged`, `terms` (final term values), `swaps`
    (frames repaired per group)."""
    return [{"steps": r.steps, "converged": r.converged, "terms": r.term_values, "swaps": r.swap_counts}
            for r in results]


def provenance(results: Sequence[Any], config) -> dict[str, str]:
    """The provenance strings of an output holding `results` (`Refined`s, one per body, in
    file order) refined with `config` (a `RefineConfig`, or its `to_json()` text)."""
    from . import __version__

    config_json = config if isinstance(config, str) else config.to_json()
    return {"config": config_json, "skeljax_version": __version__, "solver": json.dumps(solver_outcome(results))}


def write_refined(path: str | os.PathLike, results: Sequence[Any], config, *, format: str | None = None,
                  **options: Any) -> Path:
    """`skeljax.write(path, [r.clip for r in results], format=format, **options)` with the
    provenance (`provenance(results, config)`) as `metadata=` where the format stores metadata
    (NPZ, skeljax CSV, MCAP); other formats are written without it."""
    from ._io._registry import check_writable, write

    fmt = check_writable(path, format)
    if fmt.read_metadata is not None:
        options["metadata"] = {**provenance(results, config), **options.get("metadata", {})}
    return write(path, [r.clip for r in results], format=fmt.name, **options)


def read_metadata(path: str | os.PathLike, format: str | None = None) -> dict[str, str]:
    """The metadata strings stored in `path` (`{}` for a format that stores none, or a file
    without any); `format` as in `skeljax.read` (detected when `None`)."""
    from ._io._registry import _get, detect_format

    path = Path(path)
    fmt = _get(format, path) if format else detect_format(path)
    return {} if fmt.read_metadata is None else fmt.read_metadata(path)


def read_provenance(path: str | os.PathLike, format: str | None = None) -> dict | None:
    """What a refined output says of its making: `{"skeljax_version": str | None, "config":
    dict, "solver": list | None}`, or `None` for a file without a readable `config`."""
    try:
        meta = read_metadata(path, format)
    except (OSError, ValueError):  # InputError and FormatError are ValueErrors
        return None
    if "config" not in meta:
        return None
    try:
        out = {"skeljax_version": meta.get("skeljax_version"), "config": json.loads(meta["config"]),
               "solver": json.loads(meta["solver"]) if "solver" in meta else None}
    except ValueError:
        return None
    return out


__all__ = ["KEYS", "provenance", "read_metadata", "read_provenance", "solver_outcome", "write_refined"]
