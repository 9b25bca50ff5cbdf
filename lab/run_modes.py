"""Does a clip's refined result depend on how it is run (issue 36)? The shared NTU and Labanotation
recordings refined by `refine` and by `refine_batch` in its run modes, float32, default config.

Per clip, the largest joint-frame distance (mm) from `skeljax.refine`'s result of:

- `batch`: `refine_batch(all clips)` with its defaults (each clip at `refine_length`, threads);
- `batch, BucketPlan()`: the cost-optimal plan (0.5.3–0.5.11's default; a small batch is
  padded into one long bucket);
- `batch, vmap`: one vmapped program per bucket;
- `padded ×4/3`: the clip alone at a third more frames than `refine` pads it to.

(`skeljax batch --dask` runs `refine_batch` per task: `tests/test_dask.py` compares it with the
in-process batch.) Program store off, so that every program is compiled here, by this tree.

`--solver '{"newton_steps": 3}'` runs every mode with `ResolvedLBFGS(rtol=1e-6, atol=1e-6, **options)`
instead of the default solver; `--clips S004 joints` keeps the clips whose names contain one of the words.

Run: `python lab/run_modes.py [--stem run_modes] [--solver JSON] [--clips WORD ...]` → `lab/results/STEM.md/.json`.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("SKELJAX_PROGRAM_CACHE", "off")

import numpy as np

import skeljax
from skeljax._batch import refine_batch
from skeljax._host import refine_length

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "kinect_v2"


def clips() -> list[tuple[str, skeljax.Clip]]:
    out = []
    for path in sorted(DATA.glob("ntu/*.skeleton")) + sorted(DATA.glob("labanotation/*.csv")):
        read = skeljax.read(path)
        for k, clip in enumerate(read if isinstance(read, list) else [read]):
            out.append((f"{path.name}" + (f" body {k + 1}" if k else ""), clip))
    return out


def gap(a: skeljax.Refined, b: skeljax.Refined) -> float:
    return float(1e3 * np.nanmax(np.linalg.norm(a.positions - b.positions, axis=-1)))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--stem", default="run_modes")
    p.add_argument("--solver", default=None, help="JSON of ResolvedLBFGS options (module docstring)")
    p.add_argument("--clips", nargs="*", default=None)
    args = p.parse_args()
    t0 = time.perf_counter()
    named = [(n, c) for n, c in clips() if not args.clips or any(w in n for w in args.clips)]
    items = [c for _, c in named]
    config = skeljax.RefineConfig()
    if args.solver:
        from skeljax._solve import ResolvedLBFGS

        config = config.replace(solver=ResolvedLBFGS(rtol=1e-6, atol=1e-6, **json.loads(args.solver)))
    single = [skeljax.refine(c, config) for c in items]
    modes = {
        "batch": refine_batch(items, config),
        "batch, BucketPlan()": refine_batch(items, config, plan=skeljax.BucketPlan()),
        "batch, vmap": refine_batch(items, config, strategy="vmap"),
        "padded ×4/3": [refine_batch([c], config, bucket_sizes=[refine_length(c.n_frames) * 4 // 3])[0] for c in items],
    }
    rows = [{"clip": name, "frames": c.n_frames, **{m: gap(r[i], single[i]) for m, r in modes.items()}}
            for i, (name, c) in enumerate(named)]
    lines = [f"# Run modes against `refine` (issue 36)\n",
             f"`python lab/run_modes.py{' --solver ' + repr(args.solver) if args.solver else ''}`; skeljax {skeljax.__version__}, float32, default configuration, program "
             f"store off; {time.perf_counter() - t0:.0f} s on 2 shared cores. Largest joint-frame distance from "
             f"`refine`'s result, mm (0: bit for bit).\n",
             "| clip | frames | " + " | ".join(modes) + " |", "|---|---:|" + "---:|" * len(modes)]
    for r in rows:
        lines.append(f"| {r['clip']} | {r['frames']} | " + " | ".join(f"{r[m]:.4f}" for m in modes) + " |")
    text = "\n".join(lines) + "\n"
    print(text)
    out = ROOT / "lab" / "results"
    (out / f"{args.stem}.md").write_text(text)
    (out / f"{args.stem}.json").write_text(json.dumps({"version": skeljax.__version__, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
