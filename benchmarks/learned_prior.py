"""The learned motion prior (`LearnedPriorTerm`, issue 35) on held-out motion capture.

On the held-out Bandai Namco clips (`../shared/data/mocap_extra`, never trained on; segments,
placement and corruption exactly as in `benchmarks/accuracy.py`: `load_segments`, `synth.corrupt`
with its test seeds), every configuration refines the same corrupted clips, and the mean joint
error (mm) is reported over:

- `clean`: the joint-frames without a gross error (what the prior must not hurt);
- `occluded ≥16`: the occluded joint-frames (inferred or not tracked) in stretches of ≥ 16 frames;
- `gross 5-15`, `gross 16-60`, `gross >60`: all grossly corrupted joint-frames by stretch length;
- `all`: every joint-frame (MPJPE);

with ratios to raw and to the default, and the refinement's cost per frame (warm: each program is
compiled on the first segment of its bucket length, whose time is reported apart as `compile`).

Configurations: `default` (`RefineConfig()`), with `--pose-prior W` the default plus the static
pose prior `PosePriorTerm(weight=W)` fitted on the learned prior's own training clips (`--prior-data`), and `default + learned_prior w, min_frames m` for
each weight in `--weights` and stretch threshold in `--min-frames` (`LearnedPriorTerm(weight=w,
min_frames=m)` added to the default, the packaged weights), and the same with `--model PATH` for
another file. Severities: `failures` (long occlusions and misplaced limbs) and `severe` (the preset
noise at its worst); `moderate` has no untrusted stretch of 45 frames (the term is inactive).

Run: `python benchmarks/learned_prior.py [--quick] [--stride K] [--weights 0.05 0.1] [--min-frames 45]
[--severities failures severe] [--set mocap] [--pose-prior W [--prior-data DIR]] [--stem NAME]` (the defaults: all 40 held-out segments; `--set mocap`
the development clips); writes `benchmarks/results/<stem>.json` and `.md`
(default stem `learned_prior`, `learned_prior_quick` with `--quick`).

`--cost` measures instead what the term costs a user, in float32 as the CLI runs: for each clip
length (`--cost-frames`, default 300 and 1200; `synth.kinect_like_demo` at `failures`, so the term is
active), the default configuration and the default with `LearnedPriorTerm()` (weight 0.05, `min_frames`
45), each in a fresh subprocess with empty caches (program store off, a new JAX cache directory):
`first_s` (the first `refine`: tracing, compilation and the solve, what a fresh machine's first
run meets), `warm_s` (median of `--repeats` later calls), `infill_s` (the network's forward pass on
the clip alone, jitted, warm) and ms per frame. The two configurations alternate over `--rounds`
rounds (this machine is shared: compare the ratios within a round). Writes `learned_prior_cost.*`.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax

# A cost case (`--cost-case`, a subprocess of `--cost`) runs as the CLI does, in float32.
COST_CASE = "--cost-case" in sys.argv
if not COST_CASE:
    jax.config.update("jax_enable_x64", True)

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from skeljax import LearnedPriorTerm, RefineConfig, synth
from skeljax._cache import enable_compilation_cache
from skeljax._metrics import joint_errors

if COST_CASE:  # the accuracy helpers turn on float64
    ALL_SEVERITIES, DEFAULT_DATA = (), None
else:
    from accuracy import ALL_SEVERITIES, DEFAULT_DATA, _bucket, _json_safe, load_segments, refine_padded, versions  # noqa: E402

CATEGORIES = ("clean", "occluded ≥16", "gross 1-4", "gross 5-15", "gross 16-60", "gross >60", "all")


def masks(cor: synth.Corrupted) -> dict[str, np.ndarray]:
    """Bool `[frames, joints]` masks of the reported categories (module docstring)."""
    length = cor.stretch_length
    occluded = cor.inferred | cor.not_tracked
    return {
        "clean": ~cor.gross,
        "occluded ≥16": occluded & (length >= 16),
        "gross 1-4": cor.gross & (length >= 1) & (length <= 4),
        "gross 5-15": cor.gross & (length >= 5) & (length <= 15),
        "gross 16-60": cor.gross & (length >= 16) & (length <= 60),
        "gross >60": cor.gross & (length > 60),
        "all": np.ones_like(cor.gross),
    }


def pose_prior_config(weight: float, prior_data: Path, log=print) -> RefineConfig:
    """The default plus `PosePriorTerm(weight)`, its PPCA (`fit_pose_prior`, 12 components,
    mirrored) fitted on the learned prior's own training clips (`train_prior.load`: the same
    data, so the comparison is of the models, not of what they saw)."""
    from skeljax import PosePriorTerm, fit_pose_prior
    from train_prior import DEFAULT_DATA, load

    train, _, _ = load(prior_data or DEFAULT_DATA)
    prior = fit_pose_prior(train, "kinect_v2_21", n_components=12)
    log(f"pose prior: {len(train)} training clips, {prior.frames} frames (mirrored), k = 12")
    base = RefineConfig()
    return base.replace(terms=(*base.terms, PosePriorTerm(prior, weight=weight)))


def run(data: Path, which: str, stride: int, quick: bool, weights: list[float], model: str | None,
        severities: list[str], min_frames: list[float] = (16.0,), log=print, pose_prior: float | None = None,
        prior_data: Path | None = None) -> dict:
    enable_compilation_cache()
    segments = load_segments(data, quick, which)[::stride]
    log(f"{len(segments)} segments, {sum(s.clean.n_frames for s in segments)} frames")
    base = RefineConfig()
    configs = {"default": base}
    if pose_prior is not None:
        configs[f"default + pose_prior {pose_prior:g}"] = pose_prior_config(pose_prior, prior_data, log)
    for mf in min_frames:
        for w in weights:
            for label, m in (("", "packaged"), *(((f" ({Path(model).name})", model),) if model else ())):
                term = LearnedPriorTerm(weight=w, min_frames=mf, model=m)
                configs[f"default + learned_prior {w:g}, min_frames {mf:g}{label}"] = base.replace(terms=(*base.terms, term))
    out = {}
    for severity in severities:
        seeds = [1000 * ALL_SEVERITIES.index(severity) + i for i in range(len(segments))]
        cors = [synth.corrupt(seg.clean, severity, seed) for seg, seed in zip(segments, seeds)]
        sums = {m: {k: 0.0 for k in CATEGORIES} for m in ["raw", *configs]}
        counts = {k: 0 for k in CATEGORIES}
        cost = {m: {"seconds": 0.0, "frames": 0, "compile_seconds": 0.0} for m in configs}
        for seg, cor in zip(segments, cors):
            mk = masks(cor)
            estimates = {"raw": cor.clip.positions}
            for name, cfg in configs.items():
                seen = cost[name].setdefault("_buckets", set())
                bucket = _bucket(seg.clean.n_frames)
                t0 = time.perf_counter()
                r = refine_padded(cor.clip, cfg)
                dt = time.perf_counter() - t0
                if bucket in seen:
                    cost[name]["seconds"] += r.seconds
                    cost[name]["frames"] += seg.clean.n_frames
                else:  # the first segment of a bucket compiles its program
                    seen.add(bucket)
                    cost[name]["compile_seconds"] += dt
                estimates[name] = r.positions
            for name, est in estimates.items():
                err = joint_errors(est, seg.clean.positions)
                for k, m in mk.items():
                    e = err[m]
                    sums[name][k] += float(np.nansum(e))
            for k, m in mk.items():
                counts[k] += int(m.sum())
        table = {}
        for name in sums:
            row = {}
            for k in CATEGORIES:
                mm = 1e3 * sums[name][k] / counts[k] if counts[k] else float("nan")
                row[k] = {"mm": mm, "joint_frames": counts[k]}
            table[name] = row
        for name, row in table.items():
            for k, cell in row.items():
                raw, dft = table["raw"][k]["mm"], table["default"][k]["mm"]
                cell["ratio_to_raw"] = cell["mm"] / raw if raw else float("nan")
                cell["ratio_to_default"] = cell["mm"] / dft if dft else float("nan")
        for name, c in cost.items():
            c.pop("_buckets", None)
            c["ms_per_frame"] = 1e3 * c["seconds"] / c["frames"] if c["frames"] else float("nan")
        out[severity] = {"table": table, "cost": cost, "seeds": seeds}
        log(format_table(severity, out[severity]))
    return {"segments": [{"name": s.name, "frames": s.clean.n_frames} for s in segments], "data_set": which,
            "stride": stride, "quick": quick, "configs": {n: c.to_dict() for n, c in configs.items()},
            "results": out, "versions": versions()}


def format_table(severity: str, res: dict) -> str:
    table, cost = res["table"], res["cost"]
    lines = [f"### {severity}", "",
             "| method | " + " | ".join(f"{k} mm (/ raw, / default)" for k in CATEGORIES) + " | ms / frame | compile s |",
             "|---|" + "---:|" * (len(CATEGORIES) + 2)]
    lines.append("| joint-frames | " + " | ".join(str(table["raw"][k]["joint_frames"]) for k in CATEGORIES) + " | | |")
    for name, row in table.items():
        cells = []
        for k in CATEGORIES:
            c = row[k]
            cells.append(f"{c['mm']:.1f}" if name == "raw" else f"{c['mm']:.1f} ({c['ratio_to_raw']:.3f}, {c['ratio_to_default']:.3f})")
        co = cost.get(name)
        tail = f" | {co['ms_per_frame']:.2f} | {co['compile_seconds']:.1f} |" if co else " | | |"
        lines.append(f"| {name} | " + " | ".join(cells) + tail)
    return "\n".join(lines) + "\n"


def cost_case(frames: int, with_prior: bool, repeats: int) -> dict:
    """One cost measurement (`--cost`), in this (fresh) process."""
    import skeljax
    from skeljax._prior import infill

    _, noisy = synth.kinect_like_demo(seed=0, severity="failures", seconds=frames / 30)
    clip = noisy.clip
    base = RefineConfig()
    config = base.replace(terms=(*base.terms, LearnedPriorTerm())) if with_prior else base
    t0 = time.perf_counter()
    first = skeljax.refine(clip, config)
    first_s = time.perf_counter() - t0
    warm = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        r = skeljax.refine(clip, config)
        warm.append(time.perf_counter() - t0)
    out = {"frames": frames, "prior": with_prior, "first_s": first_s, "warm_s": float(np.median(warm)),
           "steps": int(r.steps), "converged": bool(r.converged),
           "term_value": float(first.term_values.get("learned_prior", float("nan")))}
    if with_prior:
        prior = LearnedPriorTerm().prior
        x = jax.numpy.asarray(np.nan_to_num(clip.positions[:, :21]), jax.numpy.float32)
        trusted = jax.numpy.asarray(np.ones(x.shape[:2], bool))
        fn = jax.jit(lambda x, m: infill(prior, x, m))
        jax.block_until_ready(fn(x, trusted))
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(x, trusted))
            times.append(time.perf_counter() - t0)
        out["infill_s"] = float(np.median(times))
    out["ms_per_frame"] = 1e3 * out["warm_s"] / frames
    return out


def run_cost(frames: list[int], rounds: int, repeats: int, log=print) -> dict:
    rows = []
    for rnd in range(rounds):
        for n in frames:
            order = (False, True) if rnd % 2 == 0 else (True, False)
            for with_prior in order:
                with tempfile.TemporaryDirectory() as cache:
                    env = {**os.environ, "SKELJAX_PROGRAM_CACHE": "off", "SKELJAX_CACHE_DIR": cache}
                    cmd = [sys.executable, __file__, "--cost-case", f"{n},{int(with_prior)},{repeats}"]
                    done = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
                row = json.loads(done.stdout.strip().splitlines()[-1])
                row["round"] = rnd
                row["load"] = os.getloadavg()[0]
                rows.append(row)
                log(f"round {rnd} {n} frames prior={with_prior}: first {row['first_s']:.1f} s, warm {row['warm_s']:.3f} s")
    return {"rows": rows, "versions": versions()}


def format_cost(result: dict) -> str:
    rows = result["rows"]
    lines = ["| frames | round | load | default: first s | warm s | ms / frame | + prior: first s | warm s | ms / frame | "
             "infill s | warm × default | first × default |", "|" + "---:|" * 12]
    for rnd in sorted({r["round"] for r in rows}):
        for n in sorted({r["frames"] for r in rows}):
            a = next(r for r in rows if r["round"] == rnd and r["frames"] == n and not r["prior"])
            b = next(r for r in rows if r["round"] == rnd and r["frames"] == n and r["prior"])
            lines.append(f"| {n} | {rnd} | {b['load']:.1f} | {a['first_s']:.1f} | {a['warm_s']:.3f} | {a['ms_per_frame']:.2f} | "
                         f"{b['first_s']:.1f} | {b['warm_s']:.3f} | {b['ms_per_frame']:.2f} | {b['infill_s']:.3f} | "
                         f"{b['warm_s'] / a['warm_s']:.2f} | {b['first_s'] / a['first_s']:.2f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, default=DEFAULT_DATA)
    p.add_argument("--set", dest="which", default="mocap_extra", choices=("mocap", "mocap_extra"))
    p.add_argument("--stride", type=int, default=1, help="every K-th segment (default: all 40)")
    p.add_argument("--quick", action="store_true", help="three 120-frame segments")
    p.add_argument("--weights", type=float, nargs="+", default=[0.05, 0.1])
    p.add_argument("--min-frames", type=float, nargs="+", default=[45.0])
    p.add_argument("--model", default=None, help="another motion prior file, beside the packaged one")
    p.add_argument("--severities", nargs="+", default=["failures", "severe"], choices=ALL_SEVERITIES)
    p.add_argument("--stem", default=None)
    p.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results")
    p.add_argument("--cost", action="store_true", help="the term's cost in float32, fresh processes (docstring)")
    p.add_argument("--cost-frames", type=int, nargs="+", default=[300, 1200])
    p.add_argument("--rounds", type=int, default=2, help="with --cost")
    p.add_argument("--repeats", type=int, default=3, help="with --cost: warm calls per case")
    p.add_argument("--cost-case", help=argparse.SUPPRESS)
    p.add_argument("--pose-prior", type=float, default=None, metavar="W",
                   help="also the default + PosePriorTerm(W), fitted on the learned prior's training clips")
    p.add_argument("--prior-data", type=Path, default=None,
                   help="with --pose-prior: the training BVH files (docs/learned_prior.md, the data card; default: train_prior's)")
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    if args.cost_case:
        n, with_prior, repeats = (int(v) for v in args.cost_case.split(","))
        print(json.dumps(cost_case(n, bool(with_prior), repeats)))
        return 0
    if args.cost:
        frames = [300] if args.quick else args.cost_frames
        result = run_cost(frames, 1 if args.quick else args.rounds, args.repeats)
        result["wall_seconds"] = time.perf_counter() - t0
        command = " ".join(["python benchmarks/learned_prior.py", *(argv if argv is not None else sys.argv[1:])])
        result["command"] = command
        v = result["versions"]
        text = "\n".join([
            "# What the learned motion prior costs (float32, fresh processes)", "",
            f"Command: `{command}`  ",
            f"Wall time: {result['wall_seconds']:.0f} s on {v['cpu_count']} CPU cores (shared; load average at each "
            f"pair's end in the table); jax {v['jax']}.", "",
            "`synth.kinect_like_demo(severity=\"failures\")` clips; `refine` with the default configuration and with "
            "`LearnedPriorTerm()` (0.05, `min_frames` 45, the packaged weights) added; each case in a new process "
            "with empty caches. first: the first call (tracing, compilation, solve); warm: median of later calls; "
            "infill: the network alone on the clip, warm.", "",
            format_cost(result)])
        stem = args.stem or ("learned_prior_cost_quick" if args.quick else "learned_prior_cost")
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / f"{stem}.md").write_text(text + "\n")
        (args.out / f"{stem}.json").write_text(json.dumps(_json_safe(result), indent=1) + "\n")
        print(text)
        return 0
    result = run(args.data, args.which, args.stride, args.quick, args.weights, args.model, args.severities, args.min_frames,
                 pose_prior=args.pose_prior, prior_data=args.prior_data)
    result["wall_seconds"] = time.perf_counter() - t0
    command = " ".join(["python benchmarks/learned_prior.py", *(argv if argv is not None else sys.argv[1:])])
    result["command"] = command
    stem = args.stem or ("learned_prior_quick" if args.quick else "learned_prior")
    v = result["versions"]
    text = "\n".join([
        "# Learned motion prior on held-out motion capture", "",
        f"Command: `{command}`  ",
        f"Wall time: {result['wall_seconds']:.0f} s on {v['cpu_count']} CPU cores (shared); jax {v['jax']}, float64.", "",
        f"{len(result['segments'])} segments ({sum(s['frames'] for s in result['segments'])} frames at 30 Hz) of "
        f"`../shared/data/{args.which}`, corrupted as in `benchmarks/accuracy.py`. Mean joint error (mm); in brackets "
        "the ratio to raw and to the default. Cost: warm refinement time per frame (the first segment of each "
        "bucket length compiles; its wall time is the compile column).", "",
        *(format_table(s, r) for s, r in result["results"].items())])
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"{stem}.md").write_text(text + "\n")
    (args.out / f"{stem}.json").write_text(json.dumps(_json_safe(result), indent=1) + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
