"""`skeljax search FILES…`: choose the weights (λ2/λ1, λ_accel/λ1) by a batched search: table with
the ready flags, JSON, plot, optionally the picked configuration as a file `--config` reads."""

from __future__ import annotations

import contextlib
import re
import sys
import threading
import time
from pathlib import Path

from ._common import (
    EXIT_OK,
    add_config_args,
    add_strategy_arg,
    config_from_args,
    write_json,
)

# `skeljax.search.CRITERIA`, spelled out so that building the parser does not import skeljax.search
# (~130 ms of every CLI start); tests/test_search.py checks that the two agree.
CRITERION_NAMES = ("mpjpe", "gcv", "sure", "discrepancy", "block_holdout", "holdout", "bracket", "bone_variance",
                   "energy")

# A trailing role word a file stem may carry: `take_raw.npz` pairs with `take_clean.npz` (and with `take.npz`).
_ROLE_SUFFIX = re.compile(r"[_\-.](raw|noisy|input|clean|gt|truth|ground_truth|groundtruth|reference|ref)$", re.IGNORECASE)


def parse_ratios(tokens, flag: str = "--ratios") -> list[float]:
    """`--ratios`-style values: numbers, or `LO:HI:N` for N log-spaced values from LO to HI."""
    import numpy as np

    from .._errors import InputError

    out: list[float] = []
    for tok in tokens:
        try:
            if ":" in tok:
                lo, hi, n = tok.split(":")
                out.extend(float(v) for v in np.geomspace(float(lo), float(hi), int(n)))
            else:
                out.append(float(tok))
        except ValueError:
            raise InputError(f"bad {flag} value {tok!r}: expected a number or LO:HI:N") from None
    if not out or any(not (r > 0 and np.isfinite(r)) for r in out):
        raise InputError(f"{flag} must be positive numbers, got {tokens}")
    return out


def pair_key(path) -> str:
    """The stem a file is paired by: its stem without a trailing role word (`_raw`, `_clean`, `_gt`, …)."""
    stem = Path(path).stem
    return _ROLE_SUFFIX.sub("", stem) or stem


def pair_references(files, references, by_position: bool = False) -> list:
    """The reference file of each input: by position (`by_position`) or by file stem, exact stems
    first, then stems without a role word (`pair_key`). Raises `InputError` naming the file without
    a partner, or two files claiming one partner."""
    from .._errors import InputError

    files, references = [Path(f) for f in files], [Path(r) for r in references]
    if by_position:
        if len(references) != len(files):
            raise InputError(f"{len(references)} --reference files for {len(files)} inputs: give one per input")
        return references
    out = []
    for f in files:
        exact = [r for r in references if r.stem == f.stem]
        match = exact or [r for r in references if pair_key(r) == pair_key(f)]
        if not match:
            raise InputError(
                f"no --reference file with the stem {f.stem!r} (or {pair_key(f)!r} with a role word such as "
                f"_clean/_gt); references: {', '.join(r.name for r in references)}; or pass --pair-by-position",
                path=f,
            )
        if len(match) > 1:
            raise InputError(f"several --reference files match: {', '.join(map(str, match))}", path=f)
        out.append(match[0])
    for r in set(out):
        users = [str(f) for f, o in zip(files, out) if o == r]
        if len(users) > 1:
            raise InputError(f"one reference for several inputs ({', '.join(users)})", path=r)
    unused = [str(r) for r in references if r not in out]
    if unused:
        raise InputError(f"--reference files without an input: {', '.join(unused)}")
    return out


def _pair_bodies(cs, rs, f, ref):
    """Reference bodies for the bodies `cs` of input `f`: by `body_id` where both files have them, else in order."""
    from .._errors import InputError

    if len(rs) != len(cs):
        raise InputError(f"{len(rs)} bodies in the reference but {len(cs)} in {f}", path=ref)
    ids = {r.body_id: r for r in rs}
    if all(c.body_id is not None for c in cs) and len(ids) == len(rs) and None not in ids:
        missing = [c.body_id for c in cs if c.body_id not in ids]
        if not missing:
            rs = [ids[c.body_id] for c in cs]
        elif len(cs) > 1:
            raise InputError(f"no body {missing[0]!r} of {f} in the reference (bodies {sorted(map(str, ids))})",
                             path=ref)
    for k, (c, r) in enumerate(zip(cs, rs)):
        if r.positions.shape != c.positions.shape:
            raise InputError(
                f"body {k}: reference positions {r.positions.shape} do not match {c.positions.shape} in {f}", path=ref
            )
    return rs


def _fmt(v: float, unit: str) -> str:
    return f"{v * 1000:.3f} mm" if unit == "m" else f"{v:.4g}{(' ' + unit) if unit else ''}"


def _plot(result, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    scale, unit = (1000.0, " (mm)") if result.unit == "m" else (1.0, f" ({result.unit})" if result.unit else "")
    l1 = float(np.ravel(result.lambda1)[0])
    x = np.asarray(result.weights["lambda2"]) / l1
    v = np.asarray(result.values) * scale
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4))
    if v.ndim == 1:
        x, v = x[:, None], v[:, None]
        labels = [result.criterion]
    else:
        a = np.asarray(result.weights["lambda_accel"])[0] / l1
        labels = [f"λ_accel/λ1 = {r:.3g}" for r in a]
    for k in range(v.shape[1]):
        ax.semilogx(x[:, k], v[:, k], "o-", ms=3, label=labels[k])
    if result.selects:
        ax.semilogx([result.best_ratio], [result.best_value * scale], "r*", ms=14,
                    label=f"best λ2/λ1 = {result.best_ratio:.3g}")
    for name, style in (("raw input", "--"), ("start config", ":")):
        val = (result.baseline if name == "raw input" else result.at_config).get(result.criterion)
        if val is not None and np.isfinite(val):
            ax.axhline(val * scale, color="grey", ls=style, label=f"{name}: {val * scale:.4g}")
    ax.set_xlabel("λ2 / λ1")
    ax.set_ylabel(result.criterion + unit)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    # Per clip: each clip's curve relative to its own best, and its best point.
    pc = np.asarray(result.per_clip) * scale
    flat = pc.reshape(-1, pc.shape[-1])
    rel = flat / np.nanmin(flat, axis=0) - 1.0
    order = np.argsort(np.ravel(result.weights["lambda2"]), kind="stable")
    xs = np.ravel(x)[order]
    for c in range(rel.shape[1]):
        bx.semilogx(xs, 100 * rel[order, c], ".", ms=3, alpha=0.5)
    for b in result.per_clip_best():
        if b["weights"]:
            bx.semilogx([b["weights"]["lambda2"] / l1], [0.0], "kx", ms=8)
    bx.set_xlabel("λ2 / λ1")
    bx.set_ylabel("per clip: % above the clip's own best (x: its best)")
    bx.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _toml_value(v) -> str:
    import json
    import math

    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        return ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items() if x is not None) + " }"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _toml_key(k: str) -> str:
    import json

    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else json.dumps(k)


def to_toml(data: dict) -> str:
    """A `RefineConfig.to_dict()` (nested dicts, lists of dicts, scalars) as TOML text."""
    scalars = [(k, v) for k, v in data.items() if v is not None and not isinstance(v, (dict, list))]
    lines = [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in scalars]
    for k, v in data.items():
        if isinstance(v, dict):
            lines += ["", f"[{_toml_key(k)}]"] + [f"{_toml_key(a)} = {_toml_value(b)}" for a, b in v.items() if b is not None]
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            for item in v:
                lines += ["", f"[[{_toml_key(k)}]]"] + [
                    f"{_toml_key(a)} = {_toml_value(b)}" for a, b in item.items() if b is not None
                ]
        elif isinstance(v, list):
            lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
    return "\n".join(lines) + "\n"


def write_config(path: Path, config, note: str) -> None:
    """Write `config` atomically as TOML (`.toml`) or JSON (any other suffix), the format `--config` reads."""
    import os
    import threading

    path = Path(path)
    if path.parent != Path():
        path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".toml":
        text = "".join(f"# {line}\n" for line in note.splitlines()) + to_toml(config.to_dict())
    else:
        text = config.to_json() + "\n"
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def run_search(
    files,
    *,
    references=None,
    ratios=None,
    accel_ratios=None,
    criterion: str | None = None,
    output="search.json",
    topology: str | None = None,
    input_format: str | None = None,
    config=None,
    strategy: str = "vmap",
    holdout_fraction: float = 0.1,
    seed: int = 0,
    probes: int | None = None,
    block: int | None = None,
    widen: int = 2,
    pair_by_position: bool = False,
    write_config_to=None,
    out=None,
    dask=None,
    pick_alpha: float | None = None,
    pick_minimum: bool = False,
) -> int:
    """`skeljax search`: a grid over λ2/λ1 × λ_accel/λ1 (λ1 fixed) over every body of `files`;
    prints a table and the picked flags, writes JSON to `output` and a plot next to it (`.png`),
    and the picked configuration to `write_config_to`.

    `criterion` defaults to `"mpjpe"` with `references` (files of ground-truth positions, paired
    with the inputs by file stem, or by position with `pair_by_position`), `DEFAULT_CRITERION`
    (`"bracket"`) without.
    `ratios`/`accel_ratios`: λ2/λ1 and λ_accel/λ1 values (`accel_ratios` of one value fixes it;
    default `DEFAULT_SEARCH_RATIOS` × `DEFAULT_ACCEL_RATIOS`). When the best sits on the grid's
    edge the grid is widened there up to `widen` times. `dask`: solve on a Dask cluster (`local:N`,
    `tcp://HOST:PORT`, a scheduler file or a `distributed.Client`, as `skeljax batch --dask`;
    one connection for every widening round): the same table, JSON and picked config.
    `pick_alpha`: the level of the pick rule `SignificancePick` (stay at the start config's weights
    unless a point is better by a paired test); `pick_minimum`: the plain minimum instead; default
    the criterion's own rule (`AbstractCriterion.default_pick`). Returns 0.
    """
    import dataclasses

    import numpy as np

    from .. import read
    from .._config import RefineConfig
    from .._errors import InputError
    from ..search import (
        CRITERIA,
        CRITERION_TYPES,
        DEFAULT_ACCEL_RATIOS,
        DEFAULT_SEARCH_RATIOS,
        MinimumPick,
        SignificancePick,
    )

    out = sys.stdout if out is None else out
    config = RefineConfig() if config is None else config
    criterion = criterion_name(criterion, references)
    if criterion not in CRITERIA:
        raise InputError(f"unknown criterion {criterion!r}; choose one of {', '.join(CRITERIA)}")
    crit_type = CRITERION_TYPES[criterion]
    if crit_type.needs_references and not references:
        raise InputError(f"criterion {criterion} needs --reference files (ground truth)")
    if write_config_to is not None and not crit_type.selects:
        raise InputError(f"criterion {criterion} is report-only (it cannot select): nothing to --write-config")
    ref_files = pair_references(files, references, pair_by_position) if references else None
    clips, refs, names = [], [], []
    for i, f in enumerate(files):
        cs = read(f, format=input_format, topology=topology)
        if not cs:
            raise InputError("no body track in the file", path=f)
        names += [str(f) if len(cs) == 1 else f"{f} body {b}" for b in range(len(cs))]
        if ref_files:
            rs = read(ref_files[i], topology=topology)
            refs.extend(_pair_bodies(cs, rs, f, ref_files[i]))
        clips.extend(cs)
    if strategy == "auto":
        from .._batch import default_strategy

        strategy = default_strategy()
    crit = _criterion(crit_type, holdout_fraction, probes, block)
    if pick_alpha is not None and not 0.0 < pick_alpha <= 0.5:
        raise InputError(f"--pick-alpha must be in (0, 0.5], got {pick_alpha}")
    pick = None  # the criterion's own rule
    if pick_minimum:
        pick = MinimumPick()
    elif pick_alpha is not None:
        own = crit.default_pick()
        pick = (dataclasses.replace(own, alpha=float(pick_alpha)) if isinstance(own, SignificancePick)
                else SignificancePick(alpha=float(pick_alpha)))
    l1 = float(config.lambda1)
    r2 = list(DEFAULT_SEARCH_RATIOS if ratios is None else ratios)
    ra = list(DEFAULT_ACCEL_RATIOS if accel_ratios is None else accel_ratios)
    if "acceleration" not in config.weight_names():
        ra = []
    engine = "in-process" if dask is None else f"dask:{dask if isinstance(dask, str) else 'client'}"
    with contextlib.ExitStack() as stack:
        if dask is not None:
            from .._dask import connected

            dask = stack.enter_context(connected(dask))
        result, rounds, config = _rounds(clips, refs, crit, config, l1, r2, ra, widen, seed, strategy, dask, out,
                                         pick)
    _print_table(result, clips, crit, config, l1, out)
    picked = None
    if result.selects:
        picked = config
        for k, v in result.weights.items():
            picked = picked.with_weight(k, float(v[result.best_index]))
        flags = _flags(result)
        print(f"flags: {flags}", file=out)
        edges = result.edges()
        if edges:
            print(f"warning: the best {', '.join(f'{_label(k)} is at the grid’s {s} edge' for k, s in edges.items())}"
                  f" (after {len(rounds) - 1} widening(s)); widen it (--ratios / --accel-ratios LO:HI:N)", file=out)
        if write_config_to is not None:
            note = (f"skeljax search: picked by {criterion} over {len(clips)} clips ({', '.join(map(str, files))})\n"
                    f"{flags}")
            write_config(Path(write_config_to), picked, note)
            print(f"wrote {write_config_to} (skeljax refine/batch --config {write_config_to})", file=out)
    if output:
        output = Path(output)
        output.parent.mkdir(parents=True, exist_ok=True)
        data = result.to_json()
        data.update({
            "files": [str(f) for f in files],
            "references": [str(f) for f in ref_files] if ref_files else None,
            "pairing": None if not ref_files else ("position" if pair_by_position else "stem"),
            "clips": len(clips),
            "clip_names": names,
            "frames": int(sum(c.n_frames for c in clips)),
            "config": config.summary(),
            "criterion_options": {k: v for k, v in _options(crit).items()},
            "holdout_fraction": holdout_fraction if criterion in ("holdout", "block_holdout", "bracket") else None,
            "seed": seed,
            "engine": engine,
            "rounds": rounds,
            "flags": _flags(result) if result.selects else None,
            "picked_config": picked.to_dict() if picked is not None else None,
            "accel_ratio": [float(v) / l1 for v in np.ravel(result.weights["lambda_accel"])]
            if "lambda_accel" in result.weights else None,
        })
        write_json(output, data)
        png = output.with_suffix(".png")
        _plot(result, png)
        print(f"wrote {output} and {png}", file=out)
    return EXIT_OK


class _Progress:
    """`weight_grid`'s progress on stderr: the solves a round runs, then how many are done, at
    most every `every` seconds and when the last one is (a search of real files takes minutes)."""

    def __init__(self, label: str, every: float = 15.0, stream=None):
        self.label, self.every, self.stream = label, every, stream or sys.stderr
        self.last, self.lock = time.perf_counter(), threading.Lock()

    def __call__(self, event: dict) -> None:
        with self.lock:
            now = time.perf_counter()
            if event["event"] == "start":
                line = f"{self.label}: {event['total']} solves (the first of each length bucket compiles)…"
            elif event["done"] >= event["total"] or now - self.last >= self.every:
                line = f"{self.label}: {event['done']}/{event['total']} solved, {event['seconds']:.0f} s"
            else:
                return
            self.last = now
            print(line, file=self.stream, flush=True)


def _rounds(clips, refs, crit, config, l1, r2, ra, widen, seed, strategy, dask, out, pick=None):
    """The grid search, widened where the best sits on the edge: `(result, rounds, config)`."""
    from ..search import weight_grid, widened

    rounds = []
    while True:
        axes = {"lambda2": [r * l1 for r in r2]}
        if len(ra) > 1:
            axes["lambda_accel"] = [r * l1 for r in ra]
        elif ra:
            config = config.replace(lambda_accel=ra[0] * l1)
        result = weight_grid(clips, axes, crit, refs or None, config, seed=seed, strategy=strategy,
                             dask=dask, pick=pick, progress=_Progress(f"round {len(rounds) + 1}"))
        rounds.append({"axes": {k: list(map(float, v)) for k, v in axes.items()}, "edges": result.edges(),
                       "solves": result.solves, "seconds": result.seconds})
        more = widened(result, axes) if result.selects and len(rounds) <= widen else None
        if more is None:
            break
        print(f"best on the grid's edge ({', '.join(f'{k} {s}' for k, s in result.edges().items())}): widening",
              file=out)
        r2 = [v / l1 for v in more["lambda2"]]
        if "lambda_accel" in more:
            ra = [v / l1 for v in more["lambda_accel"]]
    return result, rounds, config


def criterion_name(criterion: str | None, references) -> str:
    """The criterion `skeljax search` selects by: the one named, else `mpjpe` with references and
    `DEFAULT_CRITERION` without."""
    from ..search import DEFAULT_CRITERION

    return criterion or ("mpjpe" if references else DEFAULT_CRITERION)


def influence_probed(args) -> str | None:
    """The name of the criterion `skeljax search` will select by when it probes the influence
    matrix through the solve (gcv, sure, discrepancy, the default bracket), else None: those
    run in float64 (`search.influence_probes`)."""
    from ..search import CRITERION_TYPES, influence_probes

    name = criterion_name(args.criterion, args.reference)
    if name not in CRITERION_TYPES:
        return None  # run_search reports the unknown name
    crit = _criterion(CRITERION_TYPES[name], args.holdout_fraction, args.probes, args.block_frames)
    return name if influence_probes(crit) else None


def _criterion(crit_type, holdout_fraction, probes, block):
    from ..search import (
        GCV,
        AbstractInfluenceCriterion,
        BlockHoldout,
        Bracket,
        PointHoldout,
    )

    if crit_type is Bracket:
        return Bracket(under=_criterion(GCV, holdout_fraction, probes, block),
                       over=_criterion(BlockHoldout, holdout_fraction, probes, block))
    if crit_type is BlockHoldout:
        return BlockHoldout(fraction=holdout_fraction, **({} if block is None else {"block": block}))
    if crit_type is PointHoldout:
        return PointHoldout(fraction=holdout_fraction)
    if issubclass(crit_type, AbstractInfluenceCriterion) and probes is not None:
        return crit_type(probes_=probes)
    return crit_type()


def _options(crit) -> dict:
    import dataclasses

    import equinox as eqx

    from ..search import AbstractCriterion

    # a part that is itself a criterion (a Bracket's): its name and options; another module (a
    # Bracket's level rule): its class and fields
    def one(v):
        if isinstance(v, AbstractCriterion):
            return {"criterion": v.name, **_options(v)}
        return {"rule": type(v).__name__, **_options(v)} if isinstance(v, eqx.Module) else v

    return {f.name: one(getattr(crit, f.name)) for f in dataclasses.fields(crit)}


def _label(name: str) -> str:
    return {"lambda2": "λ2/λ1", "lambda_accel": "λ_accel/λ1"}.get(name, name)


def _flags(result) -> str:
    flag = {"lambda2": "--lambda2", "lambda_accel": "--lambda-accel", "lambda1": "--lambda1"}
    parts = [f"{flag[k]} {float(v[result.best_index]):.6g}" for k, v in result.weights.items() if k in flag]
    return " ".join(parts)


def _print_table(result, clips, crit, config, l1, out) -> None:
    import numpy as np

    unit = result.unit
    parts = ("block_holdout", "gcv") if result.criterion == "bracket" else ()  # what the bracket combines
    names = [result.criterion] + [k for k in (*parts, "mpjpe", "bone_variance", "energy")
                                  if k in result.all_values and k != result.criterion]
    heads = {"mpjpe": "MPJPE (mm)", "holdout": "holdout (mm)", "block_holdout": "block hold (mm)",
             "gcv": "GCV (mm)", "sure": "SURE (mm)", "bracket": "bracket (mm)", "bone_variance": "bone var (m²)",
             "energy": "energy/frame"}
    in_mm = {"mpjpe", "holdout", "block_holdout", "gcv", "sure", "bracket"}
    accel = "lambda_accel" in result.weights
    print(f"{len(clips)} clips, {sum(c.n_frames for c in clips)} frames; criterion {result.criterion}"
          f"{'' if result.selects else ' (report only: it cannot select)'}; λ1 = {l1:g}", file=out)
    print(f"  {'λ2/λ1':>10}" + (f" {'λacc/λ1':>8}" if accel else "") + f" {'λ2':>10} "
          + " ".join(f"{heads.get(n, n):>15}" for n in names) + f" {'converged':>10}", file=out)
    near = result.near_best(0.01) if result.selects else np.zeros(result.values.shape, bool)
    for idx in np.ndindex(result.values.shape):
        cells = []
        for n in names:
            v = result.all_values[n][idx]
            cells.append(f"{v * 1000:>15.3f}" if n in in_mm else f"{v:>15.4g}")
        mark = "*" if result.selects and idx == result.best_index else ("~" if near[idx] else " ")
        a = f" {float(result.weights['lambda_accel'][idx]) / l1:>8.3g}" if accel else ""
        print(f"{mark} {result.ratios[idx]:>10.4g}{a} {result.lambda2[idx]:>10.4g} " + " ".join(cells)
              + f" {result.converged[idx]:>10.0%}", file=out)
    for name, vals in (("raw input", result.baseline), ("start config", result.at_config)):
        shown = [f"{n} {_fmt(vals[n], 'm' if n in in_mm else '')}" for n in names if vals.get(n) is not None]
        if shown:
            print(f"{name}: " + ", ".join(shown), file=out)
    if not result.selects:
        print(f"({result.criterion} is monotone in the weights: report only, no best)", file=out)
        return
    best = ", ".join(f"{_label(k)} = {float(v[result.best_index]) / l1:.4g}" for k, v in result.weights.items()
                     if k != "lambda1")
    print(f"best: {best} (λ1 = {result.best_lambda1:g}, λ2 = {result.best_lambda2:.4g}), "
          f"{result.criterion} = {_fmt(result.best_value, unit)}; {result.solves} solves in {result.seconds:.1f} s",
          file=out)
    if result.minimum_index is not None and result.minimum_index != result.best_index:
        low = ", ".join(f"{_label(k)} = {float(v[result.minimum_index]) / l1:.4g}" for k, v in result.weights.items()
                        if k != "lambda1")
        print(f"picked by {result.pick!r}: the lowest value ({low}, "
              f"{_fmt(float(result.values[result.minimum_index]), unit)}) is not better than the start config's "
              "point beyond the criterion's noise (--pick-minimum: take it anyway)", file=out)
    rng = result.near_best_range(0.01)
    print("within 1 % of the best (~): " + ", ".join(
        f"{_label(k)} {lo / l1:.3g}…{hi / l1:.3g}" for k, (lo, hi) in rng.items() if k != "lambda1"), file=out)
    pcb = result.per_clip_best()
    spread = []
    for k in result.weights:
        if k == "lambda1":
            continue
        vals = [b["weights"][k] / l1 for b in pcb if b["weights"]]
        if vals:
            spread.append(f"{_label(k)} {min(vals):.3g}…{max(vals):.3g}")
    print(f"per-clip bests: {', '.join(spread)} (JSON: per_clip_best)", file=out)


def run(args) -> int:
    return run_search(
        args.files, references=args.reference, ratios=parse_ratios(args.ratios) if args.ratios else None,
        accel_ratios=parse_ratios(args.accel_ratios, "--accel-ratios") if args.accel_ratios else None,
        criterion=args.criterion, output=args.output, topology=args.topology, input_format=args.input_format,
        config=config_from_args(args), strategy=args.strategy, holdout_fraction=args.holdout_fraction, seed=args.seed,
        probes=args.probes, block=args.block_frames, widen=args.widen, pair_by_position=args.pair_by_position,
        write_config_to=args.write_config, dask=args.dask, pick_alpha=args.pick_alpha,
        pick_minimum=args.pick_minimum,
    )


def register_parser(subparsers) -> None:
    """Register `skeljax search FILES… [--reference FILES…] [--ratios …] [--accel-ratios …] [-o results.json]`."""
    p = subparsers.add_parser(
        "search", help="choose λ2/λ1 and λ_accel/λ1: a batched grid search, with or without ground truth",
        description="Refine every body of FILES at each point of a λ2/λ1 × λ_accel/λ1 grid (λ1 fixed) in one "
                    "batched computation and score it: against --reference ground truth (MPJPE) or, without "
                    "one, by bracket: λ_accel/λ1 from the picks of block_holdout (hidden blocks of 10 frames of "
                    "single joints) and gcv (the risk through the solve; it shortens a move of block_holdout's "
                    "that it agrees with), λ2/λ1 by block_holdout there.",
    )
    p.add_argument("files", nargs="+", type=Path, metavar="FILES")
    p.add_argument("--reference", nargs="+", type=Path, metavar="FILES",
                   help="ground-truth files, paired with the inputs by file stem (a trailing _raw/_clean/_gt "
                        "is ignored); same bodies and frames")
    p.add_argument("--pair-by-position", action="store_true",
                   help="pair --reference files with the inputs by position instead of by stem")
    p.add_argument("--ratios", nargs="+", metavar="R",
                   help="λ2/λ1 values, or LO:HI:N for N log-spaced ones (default 0.5:50:7)")
    p.add_argument("--accel-ratios", nargs="+", metavar="R",
                   help="λ_accel/λ1 values or LO:HI:N (default 0.25:4:5; one value fixes it)")
    p.add_argument("--criterion", choices=CRITERION_NAMES,
                   help="default: mpjpe with --reference, bracket without (bone_variance, energy: report only)")
    p.add_argument("--write-config", type=Path, metavar="FILE",
                   help="write the picked configuration (TOML for .toml, else JSON) for refine/batch --config")
    p.add_argument("--widen", type=int, default=2, metavar="N",
                   help="widen the grid up to N times where the best sits on its edge (default 2)")
    p.add_argument("-o", "--output", type=Path, default=Path("search.json"),
                   help="JSON results (default search.json); the plot goes next to it as .png")
    p.add_argument("--input-format", help="input format (default: detected per file)")
    p.add_argument("--topology", help="reduce or map inputs to this topology")
    p.add_argument("--holdout-fraction", type=float, default=0.1, help="share of tracked observations a holdout hides")
    p.add_argument("--block-frames", type=int, help="frames per hidden block of block_holdout (default 10)")
    p.add_argument("--probes", type=int, help="Hutchinson probes of gcv/sure (default 2)")
    p.add_argument("--seed", type=int, default=0, help="seed of the hidden subset and the probes")
    p.add_argument("--pick-alpha", type=float, metavar="A",
                   help="without --reference: leave the start config's weights only for a point better by a "
                        "one-sided paired t test at level A over the clips (default 0.05)")
    p.add_argument("--pick-minimum", action="store_true",
                   help="pick the criterion's lowest value, however small its lead (the rule with --reference)")
    p.add_argument("--dask", metavar="CLUSTER",
                   help="solve on Dask: local:N (N worker processes here), tcp://HOST:PORT or a scheduler file; "
                        "the same results (extra: skeljax[dask])")
    add_config_args(p)
    add_strategy_arg(p)
    p.set_defaults(func=run)
