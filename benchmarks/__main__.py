"""`python -m benchmarks`: list the product benchmarks; `python -m benchmarks NAME [args]`: run one.

The listing shows each benchmark's last measured run times: a run through this entry point with
no arguments (the full run) or with `--quick` alone is timed, wall clock, and recorded in
`benchmarks/results/run_times.json` with the date, the skeljax version and the load average;
a full time the entry point has not measured falls back to the `wall_seconds` the script wrote
in its own result JSON. `python -m benchmarks time-quick` runs every `--quick` mode in turn.

The product benchmarks are the scripts in this folder whose result files the documentation shows or
cites (`benchmarks/results/`). Each is also runnable as `python benchmarks/NAME.py [args]`; running
it through this entry point is the same command in a subprocess (arguments, `--quick` included, pass
through unchanged, and the exit status is the script's). One-off investigations (A/B runs against
older trees, diagnoses, bounds) are in `lab/` (`lab/README.md`), not listed here.
"""

from __future__ import annotations

import ast
import datetime
import json
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
RUN_TIMES = HERE / "results" / "run_times.json"

# Order: what a reader of the docs meets first. Every entry is `benchmarks/<name>.py`.
PRODUCT = (
    "accuracy", "real_gt", "kinect_error_model", "real_kinect", "speed", "batch", "memory", "stream",
    "swaps", "swaps_real", "time_grid", "lambda_selection", "anatomy", "cli_startup", "batch_report",
    "dask_batch", "dask_search", "speed_limits", "learned_prior",
)


def summary(name: str) -> tuple[str, bool]:
    """The first sentence of the script's docstring, and whether it has a `--quick` flag (read, not imported)."""
    text = (HERE / f"{name}.py").read_text()
    doc = ast.get_docstring(ast.parse(text)) or ""
    first = " ".join(doc.split("\n\n")[0].split())
    return first, '"--quick"' in text


def run_times() -> dict:
    """The recorded run times (`RUN_TIMES`): `{name: {"quick" | "full": {"seconds", "date", "version", "load"}}}`."""
    try:
        return json.loads(RUN_TIMES.read_text())
    except (OSError, ValueError):
        return {}


def _duration(seconds: float | None) -> str:
    if seconds is None:
        return "–"
    return f"{seconds:.0f} s" if seconds < 120 else f"{seconds / 60:.0f} min"


def _full_seconds(name: str, times: dict) -> float | None:
    if "full" in times.get(name, {}):
        return times[name]["full"]["seconds"]
    try:  # the script's own record of its last full run
        recorded = json.loads((HERE / "results" / f"{name}.json").read_text()).get("wall_seconds")
        return float(recorded) if isinstance(recorded, (int, float)) else None
    except (OSError, ValueError, AttributeError):
        return None


def listing() -> str:
    rows = [summary(n) for n in PRODUCT]
    times = run_times()
    width = max(map(len, PRODUCT))
    lines = ["Product benchmarks (python -m benchmarks NAME [args], or python benchmarks/NAME.py [args];",
             "NAME --help for its options; results in benchmarks/results/, investigations in lab/).",
             "Last measured wall time of the full run and of --quick, on the machine that ran them",
             "(benchmarks/results/run_times.json; – not measured):", ""]
    for name, (first, quick) in zip(PRODUCT, rows):
        full = _duration(_full_seconds(name, times))
        fast = _duration(times.get(name, {}).get("quick", {}).get("seconds")) if quick else "no --quick"
        lines.append(f"  {name:<{width}}  {full:>7}  {fast:>10}  {first}")
    return "\n".join(lines)


def record(name: str, mode: str, seconds: float) -> None:
    """Add one measured run time to `RUN_TIMES` (written atomically)."""
    from skeljax import __version__

    times = run_times()
    times.setdefault(name, {})[mode] = {
        "seconds": round(seconds, 1), "date": datetime.date.today().isoformat(), "version": __version__,
        "load": round(os.getloadavg()[0], 1)}
    tmp = RUN_TIMES.with_suffix(".tmp")
    tmp.write_text(json.dumps(dict(sorted(times.items())), indent=1) + "\n")
    tmp.replace(RUN_TIMES)


def run(name: str, rest: list[str]) -> int:
    """Run `benchmarks/<name>.py rest` in a subprocess; a full run (no arguments) or a `--quick`
    run that succeeds has its wall time recorded."""
    start = time.perf_counter()
    status = subprocess.call([sys.executable, str(HERE / f"{name}.py"), *rest])
    mode = {(): "full", ("--quick",): "quick"}.get(tuple(rest))
    if status == 0 and mode is not None:
        record(name, mode, time.perf_counter() - start)
    return status


def time_quick() -> int:
    """Every product benchmark's `--quick` mode in turn, timed and recorded; a table at the end."""
    results = []
    for name in PRODUCT:
        if not summary(name)[1]:
            continue
        print(f"== {name} --quick", flush=True)
        start = time.perf_counter()
        status = run(name, ["--quick"])
        results.append((name, time.perf_counter() - start, status))
    print("\n| benchmark | --quick wall s | exit |\n|---|---:|---:|")
    for name, seconds, status in results:
        print(f"| {name} | {seconds:.0f} | {status} |")
    return max((status for *_, status in results), default=0)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help", "list"):
        print(__doc__.splitlines()[0] + "\n")
        print(listing())
        return 0
    if argv[0] == "time-quick":
        return time_quick()
    name, rest = argv[0].removesuffix(".py"), argv[1:]
    if name not in PRODUCT:
        lab = HERE.parent / "lab" / f"{name}.py"
        hint = f" (a lab investigation: python lab/{name}.py)" if lab.exists() else ""
        print(f"error: no product benchmark {argv[0]!r}{hint}\n\n{listing()}", file=sys.stderr)
        return 2
    if "--quick" in rest and not summary(name)[1]:
        print(f"error: benchmarks/{name}.py has no --quick mode", file=sys.stderr)
        return 2
    return run(name, rest)


if __name__ == "__main__":
    raise SystemExit(main())
