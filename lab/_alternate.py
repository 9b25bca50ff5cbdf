"""Shared harness of the benchmarks that compare this tree with a baseline tree (`refine_ab.py`,
`prepare_speed.py`, `tree_preconditioner.py`): one subprocess per tree and round, alternating, so
that the shared machine's load hits both alike. Each script's `--case` prints one JSON object."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def parse(description: str, argv=None, rounds: int = 3) -> argparse.Namespace:
    """`--baseline DIR`, `--rounds`, `--out` and the internal `--case`; `--baseline` is checked
    (it must hold a `skeljax` package) unless `--case` is given."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--baseline", type=Path)
    p.add_argument("--rounds", type=int, default=rounds)
    p.add_argument("--out", type=Path, default=ROOT / "lab" / "results")
    p.add_argument("--case", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if not args.case and (args.baseline is None or not (args.baseline / "skeljax").is_dir()):
        p.error("--baseline DIR must hold a skeljax package")
    return args


def alternate(script: str, baseline: Path, rounds: int, summary: Callable[[dict], str]) -> list[dict]:
    """Run `script --case` under the baseline tree, then this tree, `rounds` times; returns their
    JSON objects with `round` and `tree` ("baseline" / "this tree") added, printing `summary(row)`."""
    rows = []
    for k in range(rounds):
        for label, tree in (("baseline", baseline), ("this tree", ROOT)):
            env = dict(os.environ, PYTHONPATH=str(tree))
            res = subprocess.run([sys.executable, script, "--case"], capture_output=True, text=True, check=True, env=env)
            rows.append({"round": k, "tree": label, **json.loads(res.stdout.strip().splitlines()[-1])})
            print(f"round {k} {label:10s} {summary(rows[-1])}", flush=True)
    return rows
