"""What the commands share: exit codes, reading inputs, atomic JSON, the configuration flags."""

from __future__ import annotations

import json
import os
import threading
from pathlib import Path

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2


def read_clips(path, fmt=None, topology=None):
    from .. import read

    clips = read(path, format=fmt, topology=topology)
    if not clips:
        from .._errors import InputError

        raise InputError("no body track found in the file", path=path)
    return clips


def add_io_args(p, topology_help="reduce or map to this topology (preset name or .json/.toml file)"):
    p.add_argument("--format", "--input-format", dest="format",
                   help="input format (default: detected from extension and content)")
    p.add_argument("--topology", help=topology_help)


TRC_UNITS = ("mm", "m")


def add_units_arg(p) -> None:
    """`--units mm|m`: the marker units of a TRC output (`skeljax._io.trc`)."""
    p.add_argument("--units", choices=TRC_UNITS, default=None,
                   help="TRC output only: marker units, mm (default, OpenSim's) or m")


def write_options(args, fmt, path=None) -> dict:
    """The writer keywords the output flags give (`units=` for TRC); an `InputError` naming
    `path` when a flag does not apply to the output's format."""
    units = getattr(args, "units", None)
    if units is None:
        return {}
    from .._errors import InputError

    if fmt.name != "trc":
        raise InputError(f"--units applies to TRC output (.trc) only, not to format {fmt.name!r}", path=path)
    return {"units": units}


def write_json(path: Path, data) -> None:
    """Write JSON atomically (temporary file in the same folder + rename)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    tmp.write_text(json.dumps(data, indent=2, allow_nan=False) + "\n")
    os.replace(tmp, path)


def mean_cv(positions, topology) -> float:
    import numpy as np

    from .._metrics import bone_length_cv

    cv = bone_length_cv(np.asarray(positions, dtype=np.float64), topology)
    cv = cv[np.isfinite(cv)]
    return float(cv.mean()) if cv.size else float("nan")


def nan_to_none(x):
    import math

    return None if x is None or (isinstance(x, float) and not math.isfinite(x)) else x


# Flag → RefineConfig.replace keyword.
_FLAGS = ("lambda1", "lambda2", "lambda_accel", "solver", "init_frames", "rtol", "atol", "max_steps")


def add_config_args(p) -> None:
    """`--config`, `--preset` and the flags that override single fields."""
    p.add_argument("--config", help="TOML/JSON file: a RefineConfig (terms, weighting, solver, ...) "
                                    "or flat fields, optionally with preset = 'paper' (docs/configuration.md)")
    p.add_argument("--preset", choices=("default", "paper"), default=None,
                   help="RefineConfig() (default) or RefineConfig.paper()")
    p.add_argument("--lambda1", type=float, help="weight of the data term E1 (eq. 9)")
    p.add_argument("--lambda2", type=float, help="weight of the bone-length term E2 (eq. 9)")
    p.add_argument("--lambda-accel", dest="lambda_accel", type=float, help="weight of the acceleration penalty")
    p.add_argument("--solver", choices=("lbfgs", "bfgs", "nonlinear_cg", "gauss_newton"), help="minimiser (default lbfgs: L-BFGS finished by a Newton step; gauss_newton: GaussNewtonCG, slower here)")
    p.add_argument("--init-frames", dest="init_frames", type=int,
                   help="N: frames used for the reference lengths (default all)")
    p.add_argument("--rtol", type=float, help="solver relative tolerance (default 1e-6)")
    p.add_argument("--atol", type=float, help="solver absolute tolerance (default 1e-6)")
    p.add_argument("--max-steps", dest="max_steps", type=int, help="solver step cap (default 3000)")


def config_request(args) -> dict:
    """The plain table the flags describe: the `--config` file's (TOML or JSON), then `preset`
    and the single-field flags over it (what `RefineConfig.from_dict` reads). Raises
    `InputError` naming the file where it cannot be read or is not a table."""
    from .._errors import InputError

    data: dict = {}
    path = getattr(args, "config", None)
    if path:
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as e:
            raise InputError(f"cannot read config: {e.strerror}", path=path) from None
        try:
            if path.suffix.lower() == ".toml":
                import tomllib

                data = tomllib.loads(text)
            else:
                data = json.loads(text)
        except ValueError as e:
            raise InputError(f"invalid config: {e}", path=path) from None
        if not isinstance(data, dict):
            raise InputError("invalid config: expected a table of fields", path=path)
    if getattr(args, "preset", None):
        data["preset"] = args.preset
    for name in _FLAGS:
        value = getattr(args, name, None)
        if value is not None:
            data[name] = value
    return data


def config_from_args(args, request: dict | None = None):
    """The `RefineConfig` the flags describe (`config_request`, or `request` when already read).
    Raises `InputError` naming the file for anything invalid."""
    from .._config import RefineConfig
    from .._errors import InputError

    data = config_request(args) if request is None else dict(request)
    try:
        return RefineConfig.from_dict(data)
    except (TypeError, ValueError) as e:
        raise InputError(f"invalid refinement configuration: {e}", path=getattr(args, "config", None)) from None


def add_strategy_arg(p) -> None:
    p.add_argument("--strategy", choices=("auto", "threads", "loop", "vmap"), default="auto",
                   help="threads: one compiled solve per clip, one thread per CPU core (fastest on CPU); "
                        "loop: the same on one thread; vmap: one vmapped solve per length bucket, sharded "
                        "over all devices (accelerators); auto (default): threads on CPU, vmap otherwise")
