"""`python -m benchmarks`: list the product benchmarks; `python -m benchmarks NAME [args]`: run one.

The product benchmarks are the scripts in this folder whose result files the documentation shows or
cites (`benchmarks/results/`). Each is also runnable as `python benchmarks/NAME.py [args]`; running
it through this entry point is the same command in a subprocess (arguments, `--quick` included, pass
through unchanged, and the exit status is the script's). One-off investigations (A/B runs against
older trees, diagnoses, bounds) are in `lab/` (`lab/README.md`), not listed here.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent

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


def listing() -> str:
    rows = [summary(n) for n in PRODUCT]
    width = max(map(len, PRODUCT))
    lines = ["Product benchmarks (python -m benchmarks NAME [args], or python benchmarks/NAME.py [args];",
             "NAME --help for its options; results in benchmarks/results/, investigations in lab/):", ""]
    for name, (first, quick) in zip(PRODUCT, rows):
        lines.append(f"  {name:<{width}}  {'--quick' if quick else '       '}  {first}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help", "list"):
        print(__doc__.splitlines()[0] + "\n")
        print(listing())
        return 0
    name, rest = argv[0].removesuffix(".py"), argv[1:]
    if name not in PRODUCT:
        lab = HERE.parent / "lab" / f"{name}.py"
        hint = f" (a lab investigation: python lab/{name}.py)" if lab.exists() else ""
        print(f"error: no product benchmark {argv[0]!r}{hint}\n\n{listing()}", file=sys.stderr)
        return 2
    if "--quick" in rest and not summary(name)[1]:
        print(f"error: benchmarks/{name}.py has no --quick mode", file=sys.stderr)
        return 2
    return subprocess.call([sys.executable, str(HERE / f"{name}.py"), *rest])


if __name__ == "__main__":
    raise SystemExit(main())
