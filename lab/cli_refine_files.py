"""`skeljax refine` file after file, as a shell loop over a dataset runs it: this tree beside another.

Each round, for each tree (this checkout's `skeljax`, then `--baseline DIR`'s, put first on
`PYTHONPATH`; alternating), starts from an empty cache directory and runs one fresh process
`python -m skeljax refine FILE -o OUT` per input file, in order, timing each launch to exit. Clips
of different lengths compile a program each unless they share one (since 0.5.3 `refine` pads a
clip to its default bucket: 16, 24, 32, 48, 64, 96, … frames).

Run: `python lab/cli_refine_files.py [--baseline DIR] [--rounds 1] [FILES…]` (default:
the shared NTU recordings) → `lab/results/cli_refine_files.{md,json}`.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
DATA = HERE.parents[1] / "shared" / "data"


def run_tree(files: list[Path], tree: Path | None, tmp: Path, tag: str) -> list[float]:
    """Wall seconds of `skeljax refine` of each file, in order, from an empty cache."""
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", SKELJAX_CACHE_DIR=str(tmp / f"cache_{tag}"))
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    if tree is not None:
        env["PYTHONPATH"] = str(tree) + os.pathsep + env.get("PYTHONPATH", "")
    walls = []
    for i, f in enumerate(files):
        out = tmp / f"out_{tag}_{i}.npz"
        start = time.perf_counter()
        proc = subprocess.run([sys.executable, "-m", "skeljax", "refine", str(f), "-o", str(out)], env=env,
                              cwd=tmp, capture_output=True, text=True, check=False)
        walls.append(time.perf_counter() - start)
        if proc.returncode != 0:
            raise SystemExit(f"skeljax refine {f} failed ({tag}):\n{proc.stderr}")
    return walls


def frames_of(f: Path) -> int:
    import skeljax

    return max(c.n_frames for c in skeljax.read(f))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("files", nargs="*", type=Path)
    p.add_argument("--baseline", type=Path, default=None, help="a folder holding another `skeljax` package")
    p.add_argument("--rounds", type=int, default=1)
    p.add_argument("--out", type=Path, default=HERE / "results")
    args = p.parse_args(argv)
    files = args.files or sorted((DATA / "kinect_v2" / "ntu").glob("*.skeleton"))
    trees = [("this tree", None)] + ([("baseline", args.baseline.resolve())] if args.baseline else [])
    walls: dict[str, list[list[float]]] = {name: [] for name, _ in trees}
    begin = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            for name, tree in (trees if r % 2 == 0 else trees[::-1]):
                walls[name].append(run_tree(files, tree, Path(tmp), f"{r}_{name.replace(' ', '_')}"))
                print(f"round {r} {name}: " + " ".join(f"{w:.1f}" for w in walls[name][-1])
                      + f" = {sum(walls[name][-1]):.1f} s", flush=True)
    lengths = [frames_of(f) for f in files]
    med = {name: [statistics.median(w[i] for w in ws) for i in range(len(files))] for name, ws in walls.items()}
    head = "| file | frames | " + " | ".join(f"{n} s" for n in walls) + " |"
    lines = [head, "|---|---:|" + "---:|" * len(walls)]
    for i, f in enumerate(files):
        lines.append(f"| {f.name} | {lengths[i]} | " + " | ".join(f"{med[n][i]:.1f}" for n in walls) + " |")
    lines.append("| **all, in order** | | " + " | ".join(f"**{sum(med[n]):.1f}**" for n in walls) + " |")
    load = os.getloadavg()[0]
    text = "\n".join(lines)
    if len(walls) == 2:
        text += f"\n\nThis tree / baseline, all files: {sum(med['this tree']) / sum(med['baseline']):.2f}×."
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    command = "python lab/cli_refine_files.py" + (" --baseline DIR" if args.baseline else "") + (
        f" --rounds {args.rounds}" if args.rounds != 1 else "") + "".join(f" {f}" for f in args.files)
    (args.out / "cli_refine_files.json").write_text(json.dumps(
        {"files": [str(f) for f in files], "frames": lengths, "walls": walls, "load_average": load,
         "platform": platform.platform(), "baseline": str(args.baseline) if args.baseline else None}, indent=1))
    (args.out / "cli_refine_files.md").write_text(
        "# `skeljax refine`, file after file, from an empty cache\n\n"
        f"Command: `{command}`; {time.perf_counter() - begin:.0f} s on {os.cpu_count()} CPU cores "
        f"({platform.platform()}), load average at the end {load:.1f}. Each file a fresh process "
        "(launch to exit, float32, default configuration); each tree and round its own empty cache; the "
        "trees alternate per round. Medians over rounds.\n\n" + text + "\n")
    print(f"wrote {args.out / 'cli_refine_files.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
