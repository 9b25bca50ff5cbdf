"""The `skeljax batch` (refine a dataset) and `skeljax search` (choose λ) commands.

Registered by the main CLI through `add_batch_command(subparsers)` and
`add_search_command(subparsers)`; each command function takes the parsed `args` and returns the
exit status: 0 all succeeded, 1 some file failed (`batch`), and user errors raise `InputError`
(the main CLI prints `error: …` and exits 2).
"""

from __future__ import annotations

import glob
import json
import os
import sys
import threading
import time
from pathlib import Path

EXIT_OK, EXIT_FAILED = 0, 1
REPORT_NAME = "batch_report.json"


# ---------------------------------------------------------------------------------------
# Shared helpers


def _config(args):
    from ._cli_config import config_from_args

    return config_from_args(args)


def _config_json(config) -> dict:
    return config.summary()


def _add_config_args(p) -> None:
    from ._cli_config import add_config_args

    add_config_args(p)
    p.add_argument("--strategy", choices=("auto", "threads", "loop", "vmap"), default="auto",
                   help="threads: one compiled solve per clip, one thread per CPU core (fastest on CPU); "
                        "loop: the same on one thread; vmap: one vmapped solve per length bucket, sharded "
                        "over all devices (accelerators); auto (default): threads on CPU, vmap otherwise")


def _write_json(path: Path, data) -> None:
    """Write JSON atomically (temporary file in the same folder + rename)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    tmp.write_text(json.dumps(data, indent=2, allow_nan=False) + "\n")
    os.replace(tmp, path)


def _mean_cv(positions, topology) -> float:
    import numpy as np

    from ._metrics import bone_length_cv

    cv = bone_length_cv(np.asarray(positions, dtype=np.float64), topology)
    cv = cv[np.isfinite(cv)]
    return float(cv.mean()) if cv.size else float("nan")


def _nan_to_none(x):
    import math

    return None if x is None or (isinstance(x, float) and not math.isfinite(x)) else x


# ---------------------------------------------------------------------------------------
# skeljax batch


def _readable_extensions() -> set[str]:
    from ._io import FORMATS

    return {ext for f in FORMATS.values() if f.read is not None for ext in f.extensions}


def find_inputs(specs, output_dir: Path | None = None) -> list[Path]:
    """The input files of `skeljax batch`: each spec is a folder (its files with a readable
    extension, not recursive), a file, or a glob pattern (`**` recursive). Sorted, de-duplicated;
    files inside `output_dir` are left out of folders and globs. Raises `InputError` when a spec
    matches nothing."""
    from ._errors import InputError

    exts = _readable_extensions()
    out_resolved = output_dir.resolve() if output_dir is not None else None
    found: list[Path] = []
    for spec in specs:
        path = Path(spec)
        if path.is_dir():
            matches = sorted(p for p in path.iterdir()
                             if p.is_file() and not p.name.startswith(".") and p.suffix.lower() in exts)
            from_pattern = True
        elif path.is_file():
            matches, from_pattern = [path], False
        else:
            matches = sorted(Path(p) for p in glob.glob(str(spec), recursive=True) if Path(p).is_file())
            from_pattern = True
        if from_pattern and out_resolved is not None:
            matches = [p for p in matches if p.resolve().parent != out_resolved]
        if not matches:
            what = "folder has no readable files" if path.is_dir() else "no such file, and no file matches the pattern"
            raise InputError(f"{what} (readable extensions: {', '.join(sorted(exts))})", path=spec)
        found.extend(matches)
    unique, seen = [], set()
    for p in found:
        key = p.resolve()
        if key not in seen:
            seen.add(key)
            unique.append(p)
    return unique


def _output_format(name: str | None):
    from ._errors import InputError
    from ._io import FORMATS

    name = name or "npz"
    fmt = FORMATS.get(name)
    if fmt is None or fmt.write is None:
        writable = ", ".join(f"{n} ({'/'.join(f.extensions)})" for n, f in FORMATS.items() if f.write)
        raise InputError(f"cannot write format {name!r}; writable formats: {writable}")
    return fmt


class _Progress:
    """One stderr status line: rewritten in place on a terminal, one line per update otherwise."""

    def __init__(self, total_files: int, enabled: bool = True):
        self.total = total_files
        self.enabled = enabled
        self.tty = sys.stderr.isatty()
        self.start = time.perf_counter()

    def update(self, files: int, clips: int, frames: int, refine_seconds: float) -> None:
        if not self.enabled:
            return
        rate = frames / refine_seconds if refine_seconds > 0 else 0.0
        line = (f"[{files}/{self.total} files] {clips} clips, {frames} frames, {rate:,.0f} frames/s, "
                f"{time.perf_counter() - self.start:.0f} s")
        if self.tty:
            print("\r" + line.ljust(79), end="", file=sys.stderr, flush=True)
        else:
            print(line, file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.enabled and self.tty:
            print(file=sys.stderr, flush=True)


def run_batch(
    inputs,
    output_dir,
    *,
    format: str | None = None,
    batch_size: int = 64,
    overwrite: bool = False,
    topology: str | None = None,
    input_format: str | None = None,
    config=None,
    strategy: str = "auto",
    progress: bool = True,
    out=None,
) -> int:
    """Refine every body track of every input file, writing one output file per input.

    **Arguments:**

    - `inputs`: folders, files or glob patterns (see `find_inputs`).
    - `output_dir`: where `<input stem>.<ext>` outputs and `batch_report.json` go (created).
    - `format`: output format name (default `"npz"`; the extension is the format's first).
    - `batch_size`: clips collected before one `refine_batch` call (whole files are kept together).
    - `overwrite`: refine inputs whose output already exists (default: skip them, so an
      interrupted run resumes where it stopped; every output is written atomically).
    - `topology`, `input_format`: passed to `skeljax.read`.
    - `config`: a `RefineConfig` (default `RefineConfig()`); `strategy`: as in `refine_batch`.
    - `progress`: print a status line on stderr; `out`: where the summary goes (default stdout).

    **Returns:** 0 when every file has its output (written now or skipped), 1 when any failed;
    failures (file, stage, reason, per-body codes) are in `OUTPUT_DIR/batch_report.json` and the
    run goes on. A file fails when it cannot be read, holds no body, or a body cannot be refined
    (no data, non-finite result); a body whose solve ran out of steps is kept (its result is
    finite and close) and listed under `not_converged` in the report.
    Raises `InputError` for usage errors (no input matches, unknown format, two inputs with the
    same output name).
    """
    from . import __version__, read, write
    from ._batch import BatchFailure, refine_batch
    from ._errors import InputError
    from ._config import RefineConfig

    out = sys.stdout if out is None else out
    config = RefineConfig() if config is None else config
    if batch_size < 1:
        raise InputError(f"--batch-size must be ≥ 1, got {batch_size}")
    fmt = _output_format(format)
    output_dir = Path(output_dir)
    if output_dir.exists() and not output_dir.is_dir():
        raise InputError("output path exists and is not a folder", path=output_dir)
    files = find_inputs(inputs, output_dir)
    ext = fmt.extensions[0]
    targets: dict[Path, Path] = {}
    by_output: dict[Path, Path] = {}
    for f in files:
        target = output_dir / (f.stem + ext)
        if target in by_output:
            raise InputError(f"two inputs would write the same output {target}: {by_output[target]} and {f}", path=f)
        if target.resolve() == f.resolve():
            raise InputError("the output would overwrite this input; choose another output folder", path=f)
        by_output[target] = f
        targets[f] = target
    output_dir.mkdir(parents=True, exist_ok=True)

    started = time.time()
    wall0 = time.perf_counter()
    done, skipped, failed, not_converged = [], [], [], []
    totals = {"clips": 0, "frames": 0, "refine_seconds": 0.0}
    cv_before, cv_after = [], []
    report_path = output_dir / REPORT_NAME
    bar = _Progress(len(files), progress)
    processed = 0

    def report(finished: bool) -> dict:
        rate = totals["frames"] / totals["refine_seconds"] if totals["refine_seconds"] > 0 else None
        mean = (lambda xs: _nan_to_none(sum(xs) / len(xs)) if xs else None)
        return {
            "command": "batch",
            "skeljax_version": __version__,
            "finished": finished,
            "started_unix": started,
            "wall_seconds": time.perf_counter() - wall0,
            "output_dir": str(output_dir),
            "format": fmt.name,
            "strategy": strategy,
            "config": _config_json(config),
            "files": {"total": len(files), "done": len(done), "skipped": len(skipped), "failed": len(failed)},
            "clips": totals["clips"],
            "frames": totals["frames"],
            "refine_seconds": totals["refine_seconds"],
            "frames_per_second": rate,
            "mean_bone_length_cv": {"before": mean(cv_before), "after": mean(cv_after)},
            "not_converged": not_converged,
            "done": done,
            "skipped": skipped,
            "failed": failed,
        }

    def flush(pending):
        if not pending:
            return
        clips = [c for _, cs in pending for c in cs]
        t = time.perf_counter()
        try:
            results = refine_batch(clips, config, strategy=strategy)
        except Exception as e:  # refine_batch isolates clips; this is a last resort
            results = [BatchFailure(i, c, "error", f"{type(e).__name__}: {e}") for i, c in enumerate(clips)]
        seconds = time.perf_counter() - t
        k = 0
        for f, cs in pending:
            res = results[k : k + len(cs)]
            k += len(cs)
            # A solve that ran out of steps still holds a finite, nearly converged result: keep it
            # (as `skeljax refine` does) and say so in the report.
            slow = [(i, r) for i, r in enumerate(res)
                    if isinstance(r, BatchFailure) and r.code == "not_converged" and r.result is not None]
            res = [r.result if isinstance(r, BatchFailure) and r.code == "not_converged" and r.result is not None
                   else r for r in res]
            bad = [(i, r) for i, r in enumerate(res) if isinstance(r, BatchFailure)]
            if bad:
                failed.append({
                    "file": str(f), "stage": "refine",
                    "reason": "; ".join(f"body {i}: {r.reason}" for i, r in bad),
                    "bodies": [{"body": i, "code": r.code, "reason": r.reason} for i, r in bad],
                })
                continue
            try:
                write(targets[f], [r.clip for r in res], format=fmt.name)
            except Exception as e:
                failed.append({"file": str(f), "stage": "write", "reason": f"{type(e).__name__}: {e}"})
                continue
            n_frames = sum(c.n_frames for c in cs)
            done.append({"file": str(f), "output": str(targets[f]), "bodies": len(cs), "frames": n_frames,
                         "steps": [r.steps for r in res], "converged": [r.converged for r in res]})
            for i, r in slow:
                not_converged.append({"file": str(f), "body": i, "steps": r.result.steps, "reason": r.reason})
            totals["clips"] += len(cs)
            totals["frames"] += n_frames
            for c, r in zip(cs, res):
                cv_before.append(_mean_cv(c.positions, c.topology))
                cv_after.append(_mean_cv(r.positions, c.topology))
        totals["refine_seconds"] += seconds
        _write_json(report_path, report(False))

    pending, n_pending = [], 0
    for f in files:
        processed += 1
        target = targets[f]
        if target.exists() and not overwrite:
            skipped.append({"file": str(f), "output": str(target)})
            continue
        try:
            clips = read(f, format=input_format, topology=topology)
        except Exception as e:  # an unreadable file is logged, the run goes on
            failed.append({"file": str(f), "stage": "read", "reason": str(e) if isinstance(e, InputError)
                           else f"{type(e).__name__}: {e}"})
            continue
        if not clips:
            failed.append({"file": str(f), "stage": "read", "reason": "no body track in the file"})
            continue
        pending.append((f, clips))
        n_pending += len(clips)
        if n_pending >= batch_size:
            flush(pending)
            pending, n_pending = [], 0
            bar.update(processed, totals["clips"], totals["frames"], totals["refine_seconds"])
    flush(pending)
    bar.update(processed, totals["clips"], totals["frames"], totals["refine_seconds"])
    bar.close()
    final = report(True)
    _write_json(report_path, final)
    _print_summary(final, report_path, out)
    return EXIT_FAILED if failed else EXIT_OK


def _print_summary(rep: dict, report_path: Path, out) -> None:
    files = rep["files"]
    done_clips = rep["clips"]
    print(f"\n{'':<10} {'files':>7} {'clips':>7} {'frames':>9}", file=out)
    print(f"{'done':<10} {files['done']:>7} {done_clips:>7} {rep['frames']:>9}", file=out)
    print(f"{'skipped':<10} {files['skipped']:>7}", file=out)
    print(f"{'failed':<10} {files['failed']:>7}", file=out)
    rate = rep["frames_per_second"]
    print(f"throughput: {'–' if rate is None else f'{rate:,.0f}'} frames/s refining "
          f"({rep['refine_seconds']:.1f} s), {rep['wall_seconds']:.1f} s in all", file=out)
    cv = rep["mean_bone_length_cv"]
    if cv["before"] is not None and cv["after"] is not None:
        print(f"mean bone-length CV: {cv['before']:.2%} → {cv['after']:.2%}", file=out)
    if rep["not_converged"]:
        print(f"not converged within max_steps (result kept, listed in the report): "
              f"{len(rep['not_converged'])} clips", file=out)
    for f in rep["failed"][:10]:
        print(f"failed: {f['file']} ({f['stage']}): {f['reason']}", file=out)
    if len(rep["failed"]) > 10:
        print(f"… and {len(rep['failed']) - 10} more", file=out)
    print(f"report: {report_path}", file=out)


def _cmd_batch(args) -> int:
    return run_batch(
        args.inputs, args.output, format=args.output_format, batch_size=args.batch_size,
        overwrite=args.overwrite, topology=args.topology, input_format=args.input_format,
        config=_config(args), strategy=args.strategy, progress=not args.quiet,
    )


def add_batch_command(subparsers) -> None:
    """Register `skeljax batch INPUT… -o OUTPUT_DIR [--format …] [--batch-size …] [--overwrite]`."""
    p = subparsers.add_parser(
        "batch", help="refine a dataset: every file of a folder or glob, one output per input, resumable",
        description="Refine every body track of every input file. Outputs are OUTPUT_DIR/<input stem>.npz "
                    "(or the --format's extension), written atomically; existing outputs are skipped "
                    "unless --overwrite, so a rerun resumes. Failures are logged to "
                    f"OUTPUT_DIR/{REPORT_NAME} and the run goes on. Exit status: 0 all succeeded, "
                    "1 some file failed, 2 usage error.",
    )
    p.add_argument("inputs", nargs="+", metavar="INPUT_DIR_OR_GLOB", help="folders, files or glob patterns")
    p.add_argument("-o", "--output", type=Path, required=True, metavar="OUTPUT_DIR")
    p.add_argument("--format", dest="output_format", default="npz",
                   help="output format name (default npz; e.g. kinect_v2_csv, csv, mcap)")
    p.add_argument("--input-format", help="input format (default: detected per file)")
    p.add_argument("--topology", help="reduce or map inputs to this topology (e.g. kinect_v2_21)")
    p.add_argument("--batch-size", type=int, default=64, help="clips per refine_batch call (default 64)")
    p.add_argument("--overwrite", action="store_true", help="refine again where an output exists")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress line")
    _add_config_args(p)
    p.set_defaults(func=_cmd_batch)


# ---------------------------------------------------------------------------------------
# skeljax search


def parse_ratios(tokens) -> list[float]:
    """`--ratios` values: numbers, or `LO:HI:N` for N log-spaced values from LO to HI."""
    import numpy as np

    from ._errors import InputError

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
    from . import read
    from ._errors import InputError
    from ._config import RefineConfig
    from .search import CRITERIA, ratio_grid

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
        from ._batch import default_strategy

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
            "config": _config_json(config),
            "holdout_fraction": holdout_fraction if criterion == "holdout" else None,
            "seed": seed,
        })
        _write_json(output, data)
        png = output.with_suffix(".png")
        _plot(result, png)
        print(f"wrote {output} and {png}", file=out)
    return EXIT_OK


def _cmd_search(args) -> int:
    return run_search(
        args.files, references=args.reference, ratios=parse_ratios(args.ratios) if args.ratios else None,
        criterion=args.criterion, output=args.output, topology=args.topology, input_format=args.input_format,
        config=_config(args), strategy=args.strategy, holdout_fraction=args.holdout_fraction, seed=args.seed,
    )


def add_search_command(subparsers) -> None:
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
    _add_config_args(p)
    p.set_defaults(func=_cmd_search)
