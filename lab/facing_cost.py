"""What the swap repair's facing pass (0.5.14) costs: the whole repair (`ViterbiSwaps()(...)`,
costs, Viterbi pass and facing pass) beside the facing pass alone (`ViterbiSwaps.facing`) and a
whole `skeljax.refine`, jitted, float32 (as the CLI), median of `--repeats` warm calls, on a
moderately corrupted `demo_motion` of each length (Kinect v2, 25 joints).

The pass runs whatever `facing_weight` is (it is an array field, so a jitted or vmapped repair
cannot skip it), so its cost is paid with it off too.

Run: `python lab/facing_cost.py [--frames 300 3000] [--repeats 10]` → `lab/results/facing_cost.md/.json`.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
HERE = Path(__file__).resolve().parent


def _median_seconds(fn, repeats: int) -> float:
    import jax

    jax.block_until_ready(fn())  # compile and warm
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return sorted(times)[len(times) // 2]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, nargs="*", default=[300, 3000])
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--out", type=Path, default=HERE / "results")
    args = p.parse_args(argv)

    import equinox as eqx
    import jax.numpy as jnp
    import numpy as np

    import skeljax
    from skeljax import ViterbiSwaps, synth
    from skeljax._swaps import _tables

    rows = []
    for n in args.frames:
        clip = synth.corrupt(synth.demo_motion(n / 30.0), "moderate", seed=0).clip
        topo = clip.topology
        x = np.asarray(clip.positions, np.float32)
        valid = np.isfinite(x).all(-1)
        x = jnp.asarray(np.where(valid[..., None], x, 0.0))
        valid, mask = jnp.asarray(valid), jnp.ones(n, bool)
        det = ViterbiSwaps()
        repair = eqx.filter_jit(lambda d, a, v, m: d(a, v, m, topo))
        ident = jnp.broadcast_to(jnp.arange(topo.n_joints, dtype=jnp.int32), valid.shape)
        alone = eqx.filter_jit(lambda d, a, v, m: d.facing(ident, a, v, m, topo))
        t_repair = _median_seconds(lambda: repair(det, x, valid, mask).state, args.repeats)
        t_facing = _median_seconds(lambda: alone(det, x, valid, mask), args.repeats)
        config = skeljax.RefineConfig()
        skeljax.refine(clip, config)  # compile
        t0 = time.perf_counter()
        for _ in range(3):
            skeljax.refine(clip, config)
        t_refine = (time.perf_counter() - t0) / 3
        rows.append({"frames": n, "repair_ms": 1e3 * t_repair, "facing_ms": 1e3 * t_facing, "refine_ms": 1e3 * t_refine,
                     "states": int(_tables(topo, 3).choice.shape[0])})
        print(rows[-1], flush=True)
    load = os.getloadavg()
    lines = ["# The facing pass's cost", "", f"`python lab/facing_cost.py {' '.join(argv or [])}`".replace("  ", " "),
             f"(jitted, float32, median of {args.repeats} warm calls; refine: mean of 3 warm calls; load {load[0]:.1f})", "",
             "| frames | whole swap repair ms | facing pass alone ms | facing / repair | refine ms | facing / refine |",
             "|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['frames']} | {r['repair_ms']:.2f} | {r['facing_ms']:.2f} | {r['facing_ms'] / r['repair_ms']:.2f} | "
                     f"{r['refine_ms']:.0f} | {r['facing_ms'] / r['refine_ms']:.3f} |")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "facing_cost.md").write_text("\n".join(lines) + "\n")
    (args.out / "facing_cost.json").write_text(json.dumps({"rows": rows, "load": load}, indent=1) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
