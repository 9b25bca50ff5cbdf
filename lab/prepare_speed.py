"""`prepare` (Algorithm 1, steps 1–3: swaps, trust, weights, fill) of this tree beside a baseline tree.

Each round runs one subprocess per tree (this checkout's `skeljax`, then the baseline's, first on
`PYTHONPATH`), alternating, caches off. A subprocess compiles `prepare` of one 300-frame clip
padded to its 384-frame bucket (`synth.kinect_like_demo`, moderate, 21 joints, float32) for the
default configuration, without the fill, and without fill and swaps, through
`skeljax._programs.compile_program` (the program store's compiler options), and times each:
trace + lower + compile (wall s) and the warm run (best of 15 calls, ms).

Run: `python lab/prepare_speed.py --baseline DIR [--rounds 3]` (`DIR` holds a `skeljax`
package: `git archive <commit> skeljax | tar -x -C DIR`) → `lab/results/prepare_speed.md/.json`.
"""

from __future__ import annotations

import json
import os
import sys
import time

from _alternate import alternate, parse

VARIANTS = ("default", "no fill", "no fill, no swaps")


def case() -> dict:
    os.environ["SKELJAX_CACHE_DIR"] = "off"
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    import jax
    import jax.numpy as jnp

    import skeljax
    from skeljax import synth
    from skeljax._programs import compile_program
    from skeljax._refine import ClipArrays, prepare

    _, noisy = synth.kinect_like_demo(seed=1, severity="moderate", seconds=12)
    clip = noisy.clip.frames(slice(0, 300))
    arrays = ClipArrays.from_clip(clip, 384, dtype=jnp.float32)
    base = skeljax.RefineConfig()
    configs = {"default": base, "no fill": base.replace(fill=None), "no fill, no swaps": base.replace(fill=None, swaps=None)}
    out = {}
    for name, cfg in configs.items():
        t0 = time.perf_counter()
        program, _ = compile_program(lambda a, c: prepare(a, c, clip.topology), arrays, cfg)
        compile_s = time.perf_counter() - t0
        jax.block_until_ready(program(arrays, cfg))
        runs = []
        for _ in range(15):
            t0 = time.perf_counter()
            jax.block_until_ready(program(arrays, cfg))
            runs.append(time.perf_counter() - t0)
        out[name] = {"compile_s": compile_s, "run_ms": 1e3 * min(runs)}
    return {"variants": out, "skeljax": skeljax.__file__, "load_avg_1min": os.getloadavg()[0]}


def main(argv=None) -> int:
    args = parse(__doc__.splitlines()[0], argv)
    if args.case:
        print(json.dumps(case()))
        return 0
    import numpy as np

    rows = alternate(__file__, args.baseline, args.rounds, lambda r: "  ".join(
        f"{v}: {r['variants'][v]['compile_s']:.2f} s, {r['variants'][v]['run_ms']:.1f} ms" for v in VARIANTS)
        + f"  load {r['load_avg_1min']:.1f}")
    med = {t: {v: {m: float(np.median([r["variants"][v][m] for r in rows if r["tree"] == t])) for m in ("compile_s", "run_ms")}
               for v in VARIANTS} for t in ("baseline", "this tree")}
    command = "python lab/prepare_speed.py " + " ".join(argv if argv is not None else sys.argv[1:])
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "prepare_speed.json").write_text(json.dumps({"rows": rows, "medians": med, "command": command}, indent=1))
    md = ["# `prepare` beside a baseline tree", "", f"Command: `{command}`  ",
          f"{os.cpu_count()} shared CPU cores; alternating subprocesses, caches off, float32, 300 frames in the 384-frame "
          "bucket, 21 joints. Medians over rounds. See the docstring of `lab/prepare_speed.py`.", "",
          "| configuration | baseline compile s | this tree compile s | ratio | baseline run ms | this tree run ms | ratio |",
          "|---|---:|---:|---:|---:|---:|---:|"]
    for v in VARIANTS:
        b, t = med["baseline"][v], med["this tree"][v]
        md.append(f"| {v} | {b['compile_s']:.2f} | {t['compile_s']:.2f} | {t['compile_s'] / b['compile_s']:.2f} | "
                  f"{b['run_ms']:.1f} | {t['run_ms']:.1f} | {t['run_ms'] / b['run_ms']:.2f} |")
    md += ["", "| round | tree | " + " | ".join(f"{v} compile s / run ms" for v in VARIANTS) + " | load |",
           "|---:|---|" + "---:|" * (len(VARIANTS) + 1)]
    md += [f"| {r['round']} | {r['tree']} | " + " | ".join(f"{r['variants'][v]['compile_s']:.2f} / {r['variants'][v]['run_ms']:.1f}"
                                                         for v in VARIANTS) + f" | {r['load_avg_1min']:.1f} |" for r in rows]
    (args.out / "prepare_speed.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
