"""The online refinement (`skeljax.Stream`): per-frame latency, and accuracy beside the offline one.

**Latency** (each case in its own subprocess, float32 as the CLI, or `--dtype float64`): a real
25-joint Kinect v2 recording (`../shared/data/kinect_v2/ntu/S001C001P001R001A011.skeleton`, body
0), replayed as fast as possible through one `Stream` (default configuration, `StreamOptions(delay=d)`)
`--repeats` times back to back (timestamps continued, so it is one long stream). `latency` is the
wall time of each `Stream.push` (host → compiled fixed-lag solve → host, the emitted frame
included), after the first `window` frames (the first push compiles); `cpu` the process CPU time of
the same calls (the machine is shared: wall-clock tails include time spent waiting for a core).
`load` is the 1-minute load average when the case started (this machine has 2 cores).

**Accuracy** (float64, as `benchmarks/accuracy.py`): the same ground-truth segments, placement,
corruption and seeds as `benchmarks/accuracy.py` (its `load_segments`, `synth.corrupt(seg,
severity, 1000·s + i)`), the offline default (`refine`, whole segment at once, padded to the same
buckets) and the online result (`Stream` at delay 0, 1, 3, 10, and at delay 3 with `prediction_scale=1`, the
prediction term as offline: every frame as emitted, the last
`delay` frames from the final flush) on the same corrupted clips. Metrics: mean per-joint error
(MPJPE) over all joint-frames and over the grossly corrupted ones, limb bone-length CV, as there;
ratios to raw and to offline.

**Against a baseline tree** (`--baseline DIR`): the delay-3 latency case of this tree and of the
source tree `DIR` (e.g. `git archive <commit> skeljax | tar -x -C DIR`) in alternating
subprocesses, `--rounds` times (`compare_trees`).

Run: `python benchmarks/stream.py [--quick] [--delays 0 1 3 10] [--repeats 3] [--out benchmarks/results]`
(`--quick`: three 120-frame segments, one severity, one repeat).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
DEFAULT_DATA = HERE.parents[1] / "shared" / "data"
NTU = "kinect_v2/ntu/S001C001P001R001A011.skeleton"


def latency_case(delay: int, dtype: str, repeats: int, data: Path, steps: int | None = None) -> dict:
    """One latency case (run in a subprocess: its own dtype)."""
    import jax

    if dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    import numpy as np

    import skeljax

    clip = skeljax.read(data / NTU)[0]
    options = skeljax.StreamOptions(delay=delay)
    options = options if steps is None else skeljax.StreamOptions(delay=delay, max_steps=steps)
    stream = skeljax.Stream(clip.topology, options=options, fps=clip.fps, dtype=dtype)
    load = os.getloadavg()[0]
    wall, cpu, steps = [], [], []
    period = clip.n_frames / clip.fps
    for r in range(repeats):
        for i in range(clip.n_frames):
            w0, c0 = time.perf_counter(), time.process_time()
            out = stream.push(clip.positions[i], clip.states[i], r * period + clip.times[i])
            wall.append(time.perf_counter() - w0)
            cpu.append(time.process_time() - c0)
            steps += [f.steps for f in out]
    warm = stream.options.frames
    lat, cp = 1e3 * np.asarray(wall[warm:]), 1e3 * np.asarray(cpu[warm:])
    return {
        "delay": delay, "dtype": dtype, "window": stream.options.frames, "max_steps": stream.options.steps,
        "joints": clip.n_joints, "frames": len(wall), "first_push_s": wall[0], "load_avg_1min": load,
        "latency_ms": {"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)), "max": float(lat.max())},
        "cpu_ms": {"p50": float(np.percentile(cp, 50)), "p99": float(np.percentile(cp, 99)), "max": float(cp.max())},
        "mean_steps": float(np.mean(steps)),
    }


def solver_variants(cases: list[int] | None = None) -> dict:
    """The window solvers compared side by side (`--solvers`): `{label: StreamOptions}` at delay 3
    (`cases`: the indices to keep; default all)."""
    import skeljax

    variants = {
        "L-BFGS, 15 steps (before)": skeljax.StreamOptions(delay=3, solver=skeljax.WindowLBFGS(), max_steps=15),
        "L-BFGS, 5 steps": skeljax.StreamOptions(delay=3, solver=skeljax.WindowLBFGS(), max_steps=5),
        "Gauss-Newton-CG 2 x 8": skeljax.StreamOptions(delay=3, solver=skeljax.WindowGaussNewtonCG(cg_steps=8), max_steps=2),
        "Gauss-Newton-CG 3 x 8": skeljax.StreamOptions(delay=3, solver=skeljax.WindowGaussNewtonCG(cg_steps=8), max_steps=3),
        "Gauss-Newton-CG 2 x 16": skeljax.StreamOptions(delay=3, solver=skeljax.WindowGaussNewtonCG(cg_steps=16), max_steps=2),
        "Gauss-Newton-CG 5 x 8": skeljax.StreamOptions(delay=3, solver=skeljax.WindowGaussNewtonCG(cg_steps=8), max_steps=5),
        "Gauss-Newton-CG 3 x 4": skeljax.StreamOptions(delay=3, solver=skeljax.WindowGaussNewtonCG(cg_steps=4), max_steps=3),
        "Gauss-Newton-CG 3 x 6": skeljax.StreamOptions(delay=3, solver=skeljax.WindowGaussNewtonCG(cg_steps=6), max_steps=3),
        "Gauss-Newton-CG 2 x 6": skeljax.StreamOptions(delay=3, solver=skeljax.WindowGaussNewtonCG(cg_steps=6), max_steps=2),
    }
    return {k: v for i, (k, v) in enumerate(variants.items()) if cases is None or i in cases}


def solver_latency(repeats: int, data: Path, cases: list[int] | None = None) -> list[dict]:
    """The window solvers' cost per frame side by side: one `Stream` per `solver_variants()` entry
    (float32, default configuration), fed the same frames in turn in one process; wall and CPU
    time of each `push`, after the first `window` frames."""
    import numpy as np

    import skeljax

    clip = skeljax.read(data / NTU)[0]
    variants = solver_variants(cases)
    streams = {k: skeljax.Stream(clip.topology, options=o, fps=clip.fps, dtype="float32") for k, o in variants.items()}
    wall, cpu = {k: [] for k in streams}, {k: [] for k in streams}
    load = os.getloadavg()[0]
    period = clip.n_frames / clip.fps
    for r in range(repeats):
        for i in range(clip.n_frames):
            for k, stream in streams.items():
                w0, c0 = time.perf_counter(), time.process_time()
                stream.push(clip.positions[i], clip.states[i], r * period + clip.times[i])
                wall[k].append(time.perf_counter() - w0)
                cpu[k].append(time.process_time() - c0)
    out = []
    for k, stream in streams.items():
        warm = stream.options.frames
        w, c = 1e3 * np.asarray(wall[k][warm:]), 1e3 * np.asarray(cpu[k][warm:])
        out.append({"case": k, "frames": len(w), "load_avg_1min": load,
                    "latency_ms": {q: float(f(w)) for q, f in (("p50", np.median), ("p99", lambda a: np.percentile(a, 99)), ("max", np.max))},
                    "cpu_ms": {q: float(f(c)) for q, f in (("p50", np.median), ("p99", lambda a: np.percentile(a, 99)), ("max", np.max))}})
    for row in out:
        row["cpu_p50_vs_first"] = row["cpu_ms"]["p50"] / out[0]["cpu_ms"]["p50"]
    return out


def format_solvers(rows: list[dict], markdown: bool = False) -> str:
    heads = ("p50 ms", "p99 ms", "max ms", "CPU p50 ms", "CPU p99 ms", "CPU max ms", "CPU p50 / first")
    vals = [(r["case"], r["latency_ms"]["p50"], r["latency_ms"]["p99"], r["latency_ms"]["max"], r["cpu_ms"]["p50"],
             r["cpu_ms"]["p99"], r["cpu_ms"]["max"], r["cpu_p50_vs_first"]) for r in rows]
    if markdown:
        out = ["| delay 3, float32 | " + " | ".join(heads) + " |", "|---|" + "---:|" * len(heads)]
        out += ["| " + v[0] + " | " + " | ".join(f"{x:.2f}" for x in v[1:]) + " |" for v in vals]
    else:
        out = [f"{'solver':<28}" + "".join(f"{h:>16}" for h in heads)]
        out += [f"{v[0]:<28}" + "".join(f"{x:16.2f}" for x in v[1:]) for v in vals]
    return "\n".join(out) + "\n"


def latency_ablation(repeats: int, data: Path) -> list[dict]:
    """What each stage costs per frame, side by side: four `Stream`s at delay 3 (float32) fed the
    same frames in turn in one process, so that the machine's load hits them alike: the default;
    the swap repair rerun over the window on every frame (a `ViterbiSwaps` without its online form);
    the prediction term as offline (`prediction_scale=1`); both (the options before 2026-12-16)."""
    import dataclasses

    import numpy as np

    import skeljax

    class WindowSwaps(skeljax.ViterbiSwaps):
        def online_init(self, topology, window, dtype):
            return None

    clip = skeljax.read(data / NTU)[0]
    base = skeljax.RefineConfig()
    window = dataclasses.replace(base, swaps=WindowSwaps())
    cases = {"default": (base, {}), "swap repair over the window": (window, {}),
             "prediction term as offline": (base, {"prediction_scale": 1.0}),
             "both (before)": (window, {"prediction_scale": 1.0})}
    streams = {k: skeljax.Stream(clip.topology, c, skeljax.StreamOptions(delay=3, **o), fps=clip.fps, dtype="float32")
               for k, (c, o) in cases.items()}
    cpu = {k: [] for k in streams}
    load = os.getloadavg()[0]
    period = clip.n_frames / clip.fps
    for r in range(repeats):
        for i in range(clip.n_frames):
            for k, stream in streams.items():
                c0 = time.process_time()
                stream.push(clip.positions[i], clip.states[i], r * period + clip.times[i])
                cpu[k].append(time.process_time() - c0)
    warm = 16
    out = []
    for k, v in cpu.items():
        c = 1e3 * np.asarray(v[warm:])
        out.append({"case": k, "cpu_ms": {"p50": float(np.percentile(c, 50)), "p99": float(np.percentile(c, 99))},
                    "frames": len(v), "load_avg_1min": load})
    for row in out:
        row["p50_vs_default"] = row["cpu_ms"]["p50"] / out[0]["cpu_ms"]["p50"]
    return out


def compare_trees(baseline: Path, rounds: int, repeats: int, data: Path) -> list[dict]:
    """The default stream of this tree beside that of another source tree (`baseline`: a
    directory holding a `skeljax` package, e.g. `git archive <commit> skeljax | tar -x -C DIR`):
    the latency case at delay 3 (float32) in a subprocess of each, alternating, `rounds` times
    (the machine's load hits both alike); per round wall and CPU p50/p99/max of `Stream.push`."""
    rows = []
    for k in range(rounds):
        for label, tree in (("baseline", baseline), ("this tree", HERE.parent)):
            env = dict(os.environ, PYTHONPATH=str(tree))
            cmd = [sys.executable, __file__, "--case", "3", "--dtype", "float32", "--repeats", str(repeats), "--data", str(data)]
            res = subprocess.run(cmd, capture_output=True, text=True, check=True, env=env)
            row = json.loads(res.stdout.strip().splitlines()[-1])
            rows.append({"round": k, "case": label, "tree": str(tree), **row})
            print(format_compare(rows[-1:]), end="", flush=True)
    return rows


def format_compare(rows: list[dict], markdown: bool = False) -> str:
    heads = ("round", "tree", "p50 ms", "p99 ms", "max ms", "CPU p50 ms", "CPU p99 ms", "CPU max ms", "frames", "load")
    vals = [(str(r["round"]), r["case"], r["latency_ms"]["p50"], r["latency_ms"]["p99"], r["latency_ms"]["max"],
             r["cpu_ms"]["p50"], r["cpu_ms"]["p99"], r["cpu_ms"]["max"], r["frames"], r["load_avg_1min"]) for r in rows]
    if markdown:
        out = ["| " + " | ".join(heads) + " |", "|---|---|" + "---:|" * (len(heads) - 2)]
        out += ["| " + " | ".join([v[0], v[1]] + [f"{x:.2f}" for x in v[2:8]] + [str(v[8]), f"{v[9]:.1f}"]) + " |" for v in vals]
    else:
        out = ["".join(f"{h:>12}" for h in heads)] if len(rows) != 1 else []
        out += ["".join([f"{v[0]:>12}", f"{v[1]:>12}"] + [f"{x:12.2f}" for x in v[2:8]] + [f"{v[8]:>12}", f"{v[9]:12.1f}"]) for v in vals]
    return "\n".join(out) + "\n"


def summarise_compare(rows: list[dict]) -> str:
    """Median over rounds of each tree's p50/p99 (wall and CPU), and this tree's over the baseline's."""
    import numpy as np

    out = []
    stats = {}
    for label in ("baseline", "this tree"):
        rs = [r for r in rows if r["case"] == label]
        stats[label] = {f"{kind} {q}": float(np.median([r[key][q] for r in rs]))
                        for kind, key in (("wall", "latency_ms"), ("CPU", "cpu_ms")) for q in ("p50", "p99", "max")}
    heads = list(stats["baseline"])
    out = ["| median over rounds | " + " | ".join(h + " ms" for h in heads) + " |", "|---|" + "---:|" * len(heads)]
    for label, st in stats.items():
        out.append(f"| {label} | " + " | ".join(f"{st[h]:.2f}" for h in heads) + " |")
    out.append("| this tree / baseline | " + " | ".join(f"{stats['this tree'][h] / stats['baseline'][h]:.2f}" for h in heads) + " |")
    return "\n".join(out) + "\n"


def list_severities() -> list[str]:
    from skeljax import synth

    return list(synth.SEVERITIES)


def format_ablation(rows: list[dict], markdown: bool = False) -> str:
    if markdown:
        out = ["| delay 3, float32 | CPU p50 ms | CPU p99 ms | p50 / default |", "|---|---:|---:|---:|"]
        out += [f"| {r['case']} | {r['cpu_ms']['p50']:.2f} | {r['cpu_ms']['p99']:.2f} | {r['p50_vs_default']:.2f} |" for r in rows]
    else:
        out = [f"{'case':<32}{'CPU p50 ms':>12}{'CPU p99 ms':>12}{'p50/default':>12}"]
        out += [f"{r['case']:<32}{r['cpu_ms']['p50']:12.2f}{r['cpu_ms']['p99']:12.2f}{r['p50_vs_default']:12.2f}" for r in rows]
    return "\n".join(out) + "\n"


def accuracy(delays: list[int], quick: bool, data: Path, severities: list[str] | None = None, log=print,
             partial=None, online: dict | None = None) -> dict:
    """Offline vs online on `benchmarks/accuracy.py`'s ground-truth benchmark (float64); `online`:
    `{label: StreamOptions}` instead of the delays' defaults."""
    sys.path.insert(0, str(HERE))
    import accuracy as acc  # sets jax_enable_x64, as for the offline benchmark
    import numpy as np

    import skeljax
    from skeljax import synth

    segments = acc.load_segments(data, quick)
    all_severities = list(synth.SEVERITIES)
    severities = severities or (["moderate"] if quick else all_severities)
    config = skeljax.RefineConfig()
    # Each delay with the default options, and delay 3 with the prediction term as offline (the ablation
    # of StreamOptions.prediction_scale).
    if online is None:
        online = {f"online delay {d}": skeljax.StreamOptions(delay=d) for d in delays}
        online["online delay 3, prediction as offline"] = skeljax.StreamOptions(delay=3, prediction_scale=1.0)
    methods = ["raw", "offline", *online]
    results, pools_all = {}, {m: [] for m in methods}
    seconds = {m: 0.0 for m in methods}
    for severity in severities:
        s_idx = all_severities.index(severity)  # the seeds of benchmarks/accuracy.py
        pools = {m: acc.Pool() for m in methods}
        for i, seg in enumerate(segments):
            cor = synth.corrupt(seg.clean, severity, 1000 * s_idx + i)
            noisy, clean, gross = cor.clip, seg.clean, cor.gross
            pools["raw"].add(noisy.positions, clean, gross)
            r = acc.refine_padded(noisy, config)
            pools["offline"].add(r.positions, clean, gross, r.seconds)
            for label, options in online.items():
                stream = skeljax.Stream(noisy.topology, config, options, fps=noisy.fps)
                t0 = time.perf_counter()
                frames = []
                for k in range(noisy.n_frames):
                    frames += stream.push(noisy.positions[k], noisy.states[k], noisy.times[k])
                frames += stream.flush()
                assert [f.index for f in frames] == list(range(noisy.n_frames))
                pools[label].add(np.stack([f.positions for f in frames]), clean, gross, time.perf_counter() - t0)
        results[severity] = {m: p.summary() for m, p in pools.items()}
        for m in methods:
            pools_all[m].append(pools[m])
        log(format_accuracy(results[severity], severity))
        if partial is not None:  # results so far, written after each severity
            partial({"segments": [{"name": s.name, "frames": s.clean.n_frames} for s in segments],
                     "severities": list(results), "results": dict(results), "seconds": {}, "partial": True})
    results["overall"] = {m: acc.Pool.merge(pools_all[m]).summary() for m in methods}
    for table in results.values():
        for row in table.values():
            row["mpjpe_vs_raw"] = row["mpjpe_mm"] / table["raw"]["mpjpe_mm"]
            row["mpjpe_vs_offline"] = row["mpjpe_mm"] / table["offline"]["mpjpe_mm"]
            row["gross_vs_raw"] = row["mpjpe_corrupted_mm"] / table["raw"]["mpjpe_corrupted_mm"]
    for m in methods:
        seconds[m] = results["overall"][m]["seconds"]
    return {"segments": [{"name": s.name, "frames": s.clean.n_frames} for s in segments], "severities": severities,
            "results": results, "seconds": seconds}


def format_accuracy(table: dict, title: str, markdown: bool = False) -> str:
    raw, off = table["raw"], table["offline"]
    rows = []
    for m, r in table.items():
        rows.append((m, r["mpjpe_mm"], r["mpjpe_corrupted_mm"], r["limb_cv_pct"], r["mpjpe_mm"] / raw["mpjpe_mm"],
                     r["mpjpe_mm"] / off["mpjpe_mm"], r["mpjpe_corrupted_mm"] / raw["mpjpe_corrupted_mm"]))
    heads = ("MPJPE mm", "gross mm", "limb CV %", "MPJPE/raw", "MPJPE/offline", "gross/raw")
    if markdown:
        out = [f"### {title}", "", "| method | " + " | ".join(heads) + " |", "|---|" + "---:|" * len(heads)]
        out += [f"| {m} | {a:.2f} | {b:.2f} | {c:.2f} | {d:.3f} | {e:.3f} | {f:.3f} |" for m, a, b, c, d, e, f in rows]
    else:
        out = [title, f"{'method':<38}" + "".join(f"{h:>14}" for h in heads)]
        out += [f"{m:<38}{a:14.2f}{b:14.2f}{c:14.2f}{d:14.3f}{e:14.3f}{f:14.3f}" for m, a, b, c, d, e, f in rows]
    return "\n".join(out) + "\n"


def format_latency(cases: list[dict], markdown: bool = False) -> str:
    heads = ("delay", "window", "steps cap", "dtype", "p50 ms", "p99 ms", "max ms", "CPU p50 ms", "CPU p99 ms", "steps", "first push s", "load")
    rows = [(c["delay"], c["window"], c["max_steps"], c["dtype"], c["latency_ms"]["p50"], c["latency_ms"]["p99"], c["latency_ms"]["max"],
             c["cpu_ms"]["p50"], c["cpu_ms"]["p99"], c["mean_steps"], c["first_push_s"], c["load_avg_1min"]) for c in cases]
    if markdown:
        out = ["| " + " | ".join(heads) + " |", "|" + "---:|" * len(heads)]
        out += ["| " + " | ".join([str(r[0]), str(r[1]), str(r[2]), r[3]] + [f"{v:.2f}" for v in r[4:9]]
                                  + [f"{r[9]:.1f}", f"{r[10]:.1f}", f"{r[11]:.1f}"]) + " |" for r in rows]
    else:
        out = ["".join(f"{h:>13}" for h in heads)]
        out += ["".join([f"{r[0]:>13}", f"{r[1]:>13}", f"{r[2]:>13}", f"{r[3]:>13}"] + [f"{v:13.2f}" for v in r[4:9]]
                        + [f"{r[9]:13.1f}", f"{r[10]:13.1f}", f"{r[11]:13.1f}"]) for r in rows]
    return "\n".join(out) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--delays", type=int, nargs="*", default=[0, 1, 3, 10])
    p.add_argument("--repeats", type=int, default=3, help="replays of the recording per latency case")
    p.add_argument("--dtype", default="float32", choices=("float32", "float64"))
    p.add_argument("--data", type=Path, default=DEFAULT_DATA)
    p.add_argument("--out", type=Path, default=HERE / "results")
    p.add_argument("--skip-accuracy", action="store_true")
    p.add_argument("--stem", default=None, help="output file stem (default stream[_quick])")
    p.add_argument("--severities", nargs="*", default=None, help="subset of synth.SEVERITIES (default all; --quick: moderate)")
    p.add_argument("--case", type=int, default=None, help=argparse.SUPPRESS)  # internal: one latency case
    p.add_argument("--steps", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--fast-steps", type=int, default=5, help="also time delay 3 with this step cap (0: skip)")
    p.add_argument("--ablation", action="store_true",
                   help="only the side-by-side cost of the stages (writes stream_latency_ablation.md/.json)")
    p.add_argument("--solvers", action="store_true",
                   help="only the window solvers side by side: latency (float32) and accuracy at delay 3 "
                        "(writes stream_solvers[_quick].md/.json)")
    p.add_argument("--solver-cases", dest="solver_cases", type=int, nargs="*", default=None,
                   help="with --solvers: the indices of solver_variants() to run (default all)")
    p.add_argument("--baseline", type=Path, default=None,
                   help="only the latency at delay 3 beside another source tree's (a directory with a skeljax "
                        "package), alternating subprocesses (writes stream_latency[_quick].md/.json)")
    p.add_argument("--rounds", type=int, default=3, help="with --baseline: alternations")
    args = p.parse_args(argv)
    if args.baseline is not None:
        t0 = time.perf_counter()
        command = "python benchmarks/stream.py " + " ".join(argv if argv is not None else sys.argv[1:])
        stem = args.stem or ("stream_latency_quick" if args.quick else "stream_latency")
        rows = compare_trees(args.baseline, 1 if args.quick else args.rounds, 1 if args.quick else args.repeats, args.data)
        summary = summarise_compare(rows)
        print(summary)
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / f"{stem}.json").write_text(json.dumps({"rows": rows, "command": command,
                                                           "wall_seconds": time.perf_counter() - t0}, indent=1))
        md = ["# Online refinement: latency beside a baseline tree", "", f"Command: `{command}`  ",
              (f"Wall time {time.perf_counter() - t0:.0f} s on {os.cpu_count()} CPU cores (shared). See `compare_trees` "
               "in `benchmarks/stream.py`: delay 3, float32, 25 joints (NTU recording), after the first window; the two "
               "trees run in alternating subprocesses, so the ratios hold under load better than the absolute times."),
              "", summary, "## Per round", "", format_compare(rows, markdown=True)]
        (args.out / f"{stem}.md").write_text("\n".join(md) + "\n")
        print(f"wrote {args.out / (stem + '.md')}", flush=True)
        return 0
    if args.solvers:
        t0 = time.perf_counter()
        command = "python benchmarks/stream.py " + " ".join(argv if argv is not None else sys.argv[1:])
        stem = args.stem or ("stream_solvers_quick" if args.quick else "stream_solvers")
        rows = solver_latency(args.repeats, args.data, args.solver_cases)
        print(format_solvers(rows), flush=True)
        acc_result = None if args.skip_accuracy else accuracy(
            [3], args.quick, args.data, args.severities or ([] if not args.quick else list_severities()),
            online=solver_variants(args.solver_cases))
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / f"{stem}.json").write_text(json.dumps({"latency": rows, "accuracy": acc_result, "command": command,
                                                           "wall_seconds": time.perf_counter() - t0}, indent=1))
        md = ["# Online refinement: the window solvers side by side", "", f"Command: `{command}`  ",
              (f"Wall time {time.perf_counter() - t0:.0f} s on {os.cpu_count()} CPU cores (shared; 1-minute load average "
               f"{rows[0]['load_avg_1min']:.1f}). See `solver_latency` in `benchmarks/stream.py`: the streams take the same "
               "frames in turn in one process, so the ratios hold under load; absolute times do not."), "",
              "## Latency per frame (25 joints, NTU recording, after the first window)", "", format_solvers(rows, markdown=True)]
        if acc_result:
            md += ["## Accuracy against ground truth (float64; benchmarks/accuracy.py's segments and seeds)", ""]
            md += [format_accuracy(t, title, markdown=True) for title, t in acc_result["results"].items()]
        (args.out / f"{stem}.md").write_text("\n".join(md) + "\n")
        print(f"wrote {args.out / (stem + '.md')}", flush=True)
        return 0
    if args.ablation:
        t0 = time.perf_counter()
        rows = latency_ablation(args.repeats, args.data)
        print(format_ablation(rows))
        command = "python benchmarks/stream.py " + " ".join(argv if argv is not None else sys.argv[1:])
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "stream_latency_ablation.json").write_text(json.dumps({"rows": rows, "command": command}, indent=1))
        md = ["# Online refinement: what each stage costs per frame", "", f"Command: `{command}`  ",
              (f"Wall time {time.perf_counter() - t0:.0f} s on {os.cpu_count()} CPU cores (shared; 1-minute load average "
               f"{rows[0]['load_avg_1min']:.1f}). See `latency_ablation` in `benchmarks/stream.py`: the four streams take "
               "the same frames in turn in one process, so the ratios hold under load; absolute times do not."), "",
              format_ablation(rows, markdown=True)]
        (args.out / "stream_latency_ablation.md").write_text("\n".join(md) + "\n")
        return 0
    if args.case is not None:
        print(json.dumps(latency_case(args.case, args.dtype, args.repeats, args.data, args.steps)))
        return 0
    t_start = time.perf_counter()
    repeats = 1 if args.quick else args.repeats
    cases = []
    runs = [(d, None) for d in args.delays] + ([(3, args.fast_steps)] if args.fast_steps else [])
    for d, steps in runs:
        cmd = [sys.executable, __file__, "--case", str(d), "--dtype", args.dtype, "--repeats", str(repeats), "--data", str(args.data)]
        cmd += [] if steps is None else ["--steps", str(steps)]
        res = subprocess.run(cmd, capture_output=True, text=True, check=True)
        cases.append(json.loads(res.stdout.strip().splitlines()[-1]))
        print(format_latency(cases[-1:]), flush=True)
    print(format_latency(cases))
    command = "python benchmarks/stream.py " + " ".join(argv if argv is not None else sys.argv[1:])

    def write(acc_result):
        result = {"quick": args.quick, "latency": cases, "accuracy": acc_result,
                  "wall_seconds": time.perf_counter() - t_start, "command": command}
        args.out.mkdir(parents=True, exist_ok=True)
        stem = args.stem or ("stream_quick" if args.quick else "stream")
        (args.out / f"{stem}.json").write_text(json.dumps(result, indent=1))
        md = ["# Online refinement (`skeljax.Stream`)", "", f"Command: `{command}`  ",
              (f"Wall time {result['wall_seconds']:.0f} s on {os.cpu_count()} CPU cores (shared). See the docstring "
               "of `benchmarks/stream.py` for every choice."), "", "## Latency per frame (25 joints, NTU recording)", "",
              format_latency(cases, markdown=True)]
        if acc_result:
            md += ["## Accuracy against ground truth (float64; benchmarks/accuracy.py's segments and seeds)", ""]
            md += [format_accuracy(t, title, markdown=True) for title, t in acc_result["results"].items()]
        (args.out / f"{stem}.md").write_text("\n".join(md) + "\n")
        print(f"wrote {args.out / (stem + '.md')} and .json ({result['wall_seconds']:.0f} s)", flush=True)

    write(None)
    if not args.skip_accuracy:
        acc_result = accuracy(args.delays, args.quick, args.data, args.severities, partial=write)
        print(format_accuracy(acc_result["results"]["overall"], "overall"))
        write(acc_result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
