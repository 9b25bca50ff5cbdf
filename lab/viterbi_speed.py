"""The swap repair's Viterbi pass: the group-factored step beside the step over the whole matrix.

`ViterbiSwaps` runs an exact Viterbi pass over the product of the swap groups' states (64 on
Kinect v2: arms × legs, 8 options each). Every cost into a frame is a sum of per-group parts, so
`SwapCosts.push` takes the minimum over the previous state one group at a time. This script times
the whole repair (`ViterbiSwaps()(...)`, costs included) with that step and with the step over the
whole `[states, states]` transition (`viterbi_push(message, costs.transition(t), …)`: version
0.5.0's step), jitted, in one process, the two alternating, on a noisy 25-joint motion of each
length; float32 (as the CLI), median of `--repeats` calls after a warm-up call. It also checks that
the two give the same state path.

Run: `python lab/viterbi_speed.py [--frames 300 3000] [--repeats 10]`
→ `lab/results/viterbi_speed.md/.json`.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
HERE = Path(__file__).resolve().parent


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, nargs="*", default=[300, 3000])
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--rounds", type=int, default=2, help="alternations of the two forms")
    p.add_argument("--out", type=Path, default=HERE / "results")
    args = p.parse_args(argv)

    import jax
    import jax.numpy as jnp
    import numpy as np

    import skeljax
    from skeljax import synth
    from skeljax._swaps import ViterbiSwaps, _tables, viterbi, viterbi_backtrack, viterbi_push

    def whole_matrix(costs):
        """`viterbi` with the step over the whole transition matrix."""
        emission = costs.emission

        def forward(message, t):
            return viterbi_push(message, costs.transition(t), emission[t])

        last, back = jax.lax.scan(forward, emission[0], jnp.arange(1, emission.shape[0]))
        return viterbi_backtrack(last, jnp.concatenate([jnp.zeros_like(back[:1]), back]))

    det = ViterbiSwaps()
    rows = []
    t_start = time.perf_counter()
    for n in args.frames:
        clip = synth.corrupt(synth.demo_motion(n / 30, 30, seed=1), "moderate", seed=2).clip
        topology = clip.topology
        x = jnp.asarray(np.nan_to_num(clip.positions), jnp.float32)
        valid = jnp.asarray(np.isfinite(clip.positions).all(-1))
        mask = jnp.ones(clip.n_frames, bool)
        forms = {
            "group-factored step": jax.jit(lambda x, v, m: viterbi(det.costs(x, v, m, topology))),
            "whole-matrix step": jax.jit(lambda x, v, m: whole_matrix(det.costs(x, v, m, topology))),
        }
        paths = {k: np.asarray(f(x, valid, mask)) for k, f in forms.items()}
        times = {k: [] for k in forms}
        for _ in range(args.rounds):
            for k, f in forms.items():
                for _ in range(args.repeats):
                    t0 = time.perf_counter()
                    jax.block_until_ready(f(x, valid, mask))
                    times[k].append(time.perf_counter() - t0)
        med = {k: float(np.median(v)) for k, v in times.items()}
        rows.append({
            "frames": clip.n_frames, "joints": clip.n_joints, "states": int(_tables(topology, det.max_depth).choice.shape[0]),
            "ms": {k: 1e3 * v for k, v in med.items()},
            "ratio": med["group-factored step"] / med["whole-matrix step"],
            "same_path": bool(np.array_equal(*paths.values())),
        })
        r = rows[-1]
        print(f"{r['frames']:6d} frames: factored {r['ms']['group-factored step']:8.2f} ms, whole matrix "
              f"{r['ms']['whole-matrix step']:8.2f} ms, ratio {r['ratio']:.2f}, same path {r['same_path']}", flush=True)

    command = "python lab/viterbi_speed.py " + " ".join(argv if argv is not None else sys.argv[1:])
    result = {"rows": rows, "command": command, "wall_seconds": time.perf_counter() - t_start,
              "jax": jax.__version__, "skeljax": skeljax.__version__, "load_avg_1min": os.getloadavg()[0]}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "viterbi_speed.json").write_text(json.dumps(result, indent=1))
    md = ["# The swap repair's Viterbi pass: group-factored step beside the whole-matrix step", "",
          f"Command: `{command}`  ",
          f"Wall time {result['wall_seconds']:.0f} s on {os.cpu_count()} shared CPU cores (load {result['load_avg_1min']:.1f}); "
          "float32, jitted, the two forms alternating in one process; median per call (costs included). "
          "See the docstring of `lab/viterbi_speed.py`.", "",
          "| frames | states | group-factored ms | whole-matrix ms | ratio | same path |", "|---:|---:|---:|---:|---:|---|"]
    md += [f"| {r['frames']} | {r['states']} | {r['ms']['group-factored step']:.2f} | {r['ms']['whole-matrix step']:.2f} | "
           f"{r['ratio']:.2f} | {'yes' if r['same_path'] else 'NO'} |" for r in rows]
    (args.out / "viterbi_speed.md").write_text("\n".join(md) + "\n")
    print(f"wrote {args.out / 'viterbi_speed.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
