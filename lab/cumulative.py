"""Running sums and extrema along frames: JAX's `cumsum`/`cummax` against `skeljax._cumulative`.

JAX lowers `jnp.cumsum`, `lax.cummax` and `lax.cummin` to a reduce-window as long as the axis;
`skeljax._cumulative` runs one sequential `lax.scan` over the frames instead. Both are timed here
side by side in one process, jitted, warm, best of `--repeats` calls, on the shapes skeljax
uses: `[385, 767]` (the repetition fill's offset diagonals at 384 frames), `[384, 25]` (per
joint, a 300-frame clip in its bucket), `[8192, 25]` (the longest padded bucket).

Run: `python lab/cumulative.py` → `lab/results/cumulative.md/.json`.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import jax
import jax.numpy as jnp
import numpy as np

from skeljax._cumulative import running_max, running_min, running_sum

HERE = Path(__file__).resolve().parent
SHAPES = ((385, 767), (384, 25), (8192, 25))


def best_ms(f, x, repeats: int) -> float:
    jax.block_until_ready(f(x))
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(f(x))
        times.append(time.perf_counter() - t)
    return 1e3 * min(times)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=30)
    p.add_argument("--out", type=Path, default=HERE / "results")
    args = p.parse_args(argv)
    rng = np.random.default_rng(0)
    cases = {
        "sum (float32)": (lambda x: jnp.cumsum(x, axis=0), running_sum, np.float32),
        "max (int32)": (lambda x: jax.lax.cummax(x, axis=0), running_max, np.int32),
        "min, reverse (int32)": (lambda x: jax.lax.cummin(x, axis=0, reverse=True),
                                 lambda x: running_min(x, reverse=True), np.int32),
    }
    rows = []
    for shape in SHAPES:
        for name, (jax_fn, ours, dtype) in cases.items():
            x = rng.normal(size=shape) if dtype == np.float32 else rng.integers(0, 1000, size=shape)
            x = jnp.asarray(x, dtype)
            a, b = jax.jit(jax_fn), jax.jit(ours)
            if dtype == np.int32:
                assert np.array_equal(np.asarray(a(x)), np.asarray(b(x)))
            ta, tb = best_ms(a, x, args.repeats), best_ms(b, x, args.repeats)
            rows.append({"shape": list(shape), "op": name, "jax_ms": ta, "skeljax_ms": tb, "ratio": tb / ta})
            print(f"{str(shape):12s} {name:22s} jax {ta:7.3f} ms  skeljax {tb:7.3f} ms  ({tb / ta:.2f}×)", flush=True)
    load = os.getloadavg()[0]
    result = {"rows": rows, "jax": jax.__version__, "load_avg_1min": load, "repeats": args.repeats}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "cumulative.json").write_text(json.dumps(result, indent=1))
    md = ["# Running sums and extrema along frames", "",
          f"`python lab/cumulative.py` (jax {jax.__version__}, best of {args.repeats} warm jitted calls, one "
          f"process, load average {load:.1f} on {os.cpu_count()} shared cores). `jax`: `jnp.cumsum` / `lax.cummax` / "
          "`lax.cummin` (a reduce-window); `skeljax`: `skeljax._cumulative` (a sequential `lax.scan`). Integer results "
          "are checked equal.", "",
          "| shape | op | jax ms | skeljax ms | skeljax / jax |", "|---|---|---:|---:|---:|"]
    md += [f"| {tuple(r['shape'])} | {r['op']} | {r['jax_ms']:.3f} | {r['skeljax_ms']:.3f} | {r['ratio']:.2f} |" for r in rows]
    (args.out / "cumulative.md").write_text("\n".join(md) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
