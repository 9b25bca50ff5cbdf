"""`skeljax search FILES…`: choose λ2/λ1 by a batched search (table, JSON, plot)."""

from __future__ import annotations

import sys
from pathlib import Path

from ._common import EXIT_OK, add_config_args, add_strategy_arg, config_from_args, write_json


def parse_ratios(tokens) -> list[float]:
    """`--ratios` values: numbers, or `LO:HI:N` for N log-spaced values from LO to HI."""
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
            raise InputError(f"bad --ratios value {tok!r}: expected a number or LO:HI:N") from None
    if not out or any(not (r > 0 and np.isfinite(r)) for r in out):
        raise InputError(f"--ratios must be positive numbers, got {tokens}")
    return out


def _plot(result, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    scale, unit = (1000.0, " (mm)") if result.criterion in ("mpjpe", "holdout") else (1.0, "")
    ax.semilogx(result.ratios, result.values * scale, "o-", label=result.criterion)
    ax.semilogx([result.best_ratio], [result.best_value * scale], "r*", ms=14, label=f"best λ2/λ1 = {result.best_ratio:.3g}")
    ax.axvline(8.25 / 0.2, color="grey", ls=":", label="paper 8.25 / 0.2")
    ax.set_xlabel("λ2 / λ1")
    ax.set_ylabel(result.criterion + unit)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run_search(
    files,
    *,
    references=None,
    ratios=None,
    criterion: str | None = None,
    output="search.json",
    topology: str | None = None,
    input_format: str | None = None,
    config=None,
    strategy: str = "vmap",
    holdout_fraction: float = 0.1,
    seed: int = 0,
    out=None,
) -> int:
    """`skeljax search`: the λ2/λ1 ratio search over every body of `files`; prints a table,
    writes JSON to `output` and a plot of criterion vs ratio next to it (`.png`).

    `criterion` defaults to `"mpjpe"` with `references` (files of ground-truth positions, one per
    input, same bodies and frames), `"holdout"` without. Returns 0.
    """
    from .. import read
    from .._errors import InputError
    from .._config import RefineConfig
    from ..search import CRITERIA, ratio_grid

    out = sys.stdout if out is None else out
    config = RefineConfig() if config is None else config
    criterion = criterion or ("mpjpe" if references else "holdout")
    if criterion not in CRITERIA:
        raise InputError(f"unknown criterion {criterion!r}; choose one of {', '.join(CRITERIA)}")
    if criterion == "mpjpe" and not references:
        raise InputError("criterion mpjpe needs --reference files (ground truth)")
    if references and len(references) != len(files):
        raise InputError(f"{len(references)} --reference files for {len(files)} inputs: give one per input")
    clips, refs = [], []
    for i, f in enumerate(files):
        cs = read(f, format=input_format, topology=topology)
        if not cs:
            raise InputError("no body track in the file", path=f)
        if references:
            rs = read(references[i], topology=topology)
            if len(rs) != len(cs):
                raise InputError(f"{len(rs)} bodies in the reference but {len(cs)} in {f}", path=references[i])
            for c, r in zip(cs, rs):
                if r.positions.shape != c.positions.shape:
                    raise InputError(
                        f"reference positions {r.positions.shape} do not match {c.positions.shape} in {f}",
                        path=references[i],
                    )
            refs.extend(rs)
        clips.extend(cs)
    if strategy == "auto":
        from .._batch import default_strategy

        strategy = default_strategy()
    result = ratio_grid(
        clips, ratios, criterion, refs or None, config, holdout_fraction=holdout_fraction, seed=seed,
        strategy=strategy,
    )
    names = [k for k in ("mpjpe", "holdout", "bone_variance", "energy") if k in result.all_values]
    heads = {"mpjpe": "MPJPE (mm)", "holdout": "holdout (mm)", "bone_variance": "bone var (m²)", "energy": "energy/frame"}
    print(f"{len(clips)} clips, {sum(c.n_frames for c in clips)} frames; criterion {criterion}; "
          f"λ1 = {float(config.lambda1):g}", file=out)
    print(f"  {'λ2/λ1':>10} {'λ2':>10} " + " ".join(f"{heads[n]:>14}" for n in names) + f" {'converged':>10}", file=out)
    for k in range(result.values.size):
        cells = []
        for n in names:
            v = result.all_values[n][k]
            cells.append(f"{v * 1000:>14.3f}" if n in ("mpjpe", "holdout") else f"{v:>14.4g}")
        mark = "*" if k == result.best_index[0] else " "
        print(f"{mark} {result.ratios[k]:>10.4g} {result.lambda2[k]:>10.4g} " + " ".join(cells)
              + f" {result.converged[k]:>10.0%}", file=out)
    print(f"best: λ2/λ1 = {result.best_ratio:.4g} (λ1 = {result.best_lambda1:g}, λ2 = {result.best_lambda2:.4g}), "
          f"{criterion} = {result.best_value * (1000 if criterion in ('mpjpe', 'holdout') else 1):.4g}"
          f"{' mm' if criterion in ('mpjpe', 'holdout') else ''}; {result.solves} solves in {result.seconds:.1f} s",
          file=out)
    if output:
        output = Path(output)
        output.parent.mkdir(parents=True, exist_ok=True)
        data = result.to_json()
        data.update({
            "files": [str(f) for f in files],
            "references": [str(f) for f in references] if references else None,
            "clips": len(clips),
            "frames": int(sum(c.n_frames for c in clips)),
            "config": config.summary(),
            "holdout_fraction": holdout_fraction if criterion == "holdout" else None,
            "seed": seed,
        })
        write_json(output, data)
        png = output.with_suffix(".png")
        _plot(result, png)
        print(f"wrote {output} and {png}", file=out)
    return EXIT_OK


def run(args) -> int:
    return run_search(
        args.files, references=args.reference, ratios=parse_ratios(args.ratios) if args.ratios else None,
        criterion=args.criterion, output=args.output, topology=args.topology, input_format=args.input_format,
        config=config_from_args(args), strategy=args.strategy, holdout_fraction=args.holdout_fraction, seed=args.seed,
    )


def register_parser(subparsers) -> None:
    """Register `skeljax search FILES… [--reference FILES…] [--ratios …] [-o results.json]`."""
    p = subparsers.add_parser(
        "search", help="choose λ2/λ1: a batched search over log-spaced ratios (table, JSON, plot)",
        description="Refine every body of FILES at each λ2/λ1 ratio (λ1 fixed) in one batched computation "
                    "and score it: against --reference ground truth (MPJPE) or, without one, by hiding a "
                    "random tenth of the tracked observations and scoring their prediction (holdout).",
    )
    p.add_argument("files", nargs="+", type=Path, metavar="FILES")
    p.add_argument("--reference", nargs="+", type=Path, metavar="FILES",
                   help="ground-truth files, one per input (same bodies and frames)")
    p.add_argument("--ratios", nargs="+", metavar="R",
                   help="λ2/λ1 values, or LO:HI:N for N log-spaced ones (default 1:1000:13)")
    p.add_argument("--criterion", choices=("mpjpe", "holdout", "bone_variance", "energy"),
                   help="default: mpjpe with --reference, holdout without")
    p.add_argument("-o", "--output", type=Path, default=Path("search.json"),
                   help="JSON results (default search.json); the plot goes next to it as .png")
    p.add_argument("--input-format", help="input format (default: detected per file)")
    p.add_argument("--topology", help="reduce or map inputs to this topology")
    p.add_argument("--holdout-fraction", type=float, default=0.1, help="share of tracked observations hidden")
    p.add_argument("--seed", type=int, default=0, help="seed of the hidden subset")
    add_config_args(p)
    add_strategy_arg(p)
    p.set_defaults(func=run)
