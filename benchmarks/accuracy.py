"""Accuracy against ground truth: skeljax and the filters a user would otherwise pick.

**Ground truth.** Every `.bvh` clip in `../shared/data/mocap` (CMU, Bandai Namco, PyMO) is read
onto the paper's 21-joint Kinect v2 skeleton (`read_bvh(path, "kinect_v2_21")`, world frame, y up,
metres) and resampled to 30 Hz (`synth.resample`).

**Placement** (`synth.place_in_camera`): a virtual Kinect 0.9 m above the floor looking
horizontally; the person faces the camera on average, then is turned by a yaw that cycles through
0°, +30°, −30° over the clips (so that some bones point along the optical axis, where the
corruption's bone-length "breathing" acts), with the mean root position 2.5 m in front of the
sensor on the optical axis.

**Segments.** A clip longer than 20 s (600 frames) is cut into equal parts of at most 600 frames;
segments shorter than 16 frames are dropped. Every segment is padded (frame mask, inert) to one of
a few bucket lengths so that the whole run compiles each configuration only once per bucket.

**Corruption.** `synth.corrupt(segment, severity, seed)` for each severity in `synth.SEVERITIES`,
with test seed `1000 · s + i` (s the severity index, i the segment index) — recorded in the JSON.

**Methods** (all on the same corrupted clips):

- `raw`: the corrupted input (NaN joint-frames, which only severe has, are skipped by the metrics);
- `skeljax paper`: `RefineConfig.paper()`; `skeljax default`: `RefineConfig()`; extra
  configurations given with `--configs`: configuration files (`RefineConfig.load`, TOML or JSON,
  e.g. the energy variants in `benchmarks/variants/`; row `skeljax <file stem>`), or JSON objects
  of `RefineConfig` fields applied to the default (`{"preset": "paper", ...}`: to the paper
  preset);
- every filter of `skeljax.baselines.BASELINES` with its default parameters (`<name>`), and tuned
  (`<name> tuned`): the `DEFAULT_GRIDS` point with the lowest mean joint error pooled over all
  segments of that severity **corrupted with a different seed** (`test seed + 500`), i.e. tuned
  on the same motions but an independent noise realisation, never on the test noise itself. This
  is an optimistic tuning for the filters (same motions, same severity, oracle ground truth): a
  user without ground truth would do worse. skeljax's configurations are not tuned per severity.

**Metrics** (pooled over segments; per-segment values weighted by frames):

- `mpjpe_mm`: mean per-joint position error over all joint-frames (mm);
- `mpjpe_corrupted_mm`: the same over the joint-frames hit by a gross error
  (`Corrupted.gross`: outlier, swap, inferred or not-tracked occlusion);
- `p95_mm`: 95th percentile of the per-joint errors (all joint-frames);
- `limb_cv_pct`: limb bone-length coefficient of variation (`limb_bone_cv`, %); ground truth ≈ 0;
- `lr_asym_pct`: mean left/right bone-length asymmetry over the symmetric pairs (%);
- `length_err_pct`: mean over bones of |mean length over frames − true length| / true length (%):
  how far the estimated skeleton's proportions are from the true ones;
- `accel_err`: acceleration error (m/s²).

Ratios are method / raw (lower is better).

**Split by failure kind and stretch length** (issue #15; `split` in the JSON, one table per
severity in the Markdown): the mean error over the joint-frames of each kind — `clean` (no gross
error), `outlier`, `swap <arm|leg|body>` (`Corrupted.swap_kind`), `occlusion inferred` /
`occlusion not tracked`, `misplaced <collapse|snap|mirror>` (`Corrupted.failure_kind`) — and over
the grossly corrupted joint-frames by the length of their stretch (`Corrupted.stretch_length`:
1–4, 5–15, 16–60, > 60 frames), for raw, every skeljax configuration and the best tuned filter
(lowest MPJPE of the `<name> tuned` rows), with ratios to raw. The `failures` severity
(`synth.FAILURES`: moderate noise, misplaced limbs 1–60 frames, long occlusions) is run after the
three presets and is not part of `overall` (which keeps its meaning: the presets pooled).
`--set mocap_extra` evaluates on the 40 held-out Bandai Namco clips instead of `mocap`;
`--severities failures` runs a subset.

Run: `python benchmarks/accuracy.py [--quick] [--configs benchmarks/variants/*.toml '{"lambda_accel": 0.5}' ...]
[--severities mild moderate severe failures] [--set mocap|mocap_extra] [--skip-paper] [--stem NAME]
[--data ../shared/data] [--out benchmarks/results]`. The failure-kind results in the README:
`--set mocap --severities failures --skip-paper --configs '{"fill": true}' --stem accuracy_failures_dev`
(development clips, where the fill's parameters were picked; the final run is `--stem accuracy_failures_dev2` with `'{"fill": {"min_frames": 1}}'` beside it) and the same with `--set mocap_extra --stride 4
--stem accuracy_failures` (held out; these three runs' files are in `lab/results/history/`). The gated fill (now the default; README, "Gates"), with the
code of that commit: `--quick --severities mild moderate severe --skip-paper --configs '{"fill": true}'
'{"fill": {"max_relative_cost": 1e9, "min_disagreement": 0.0, "max_end_mismatch": 1e9}}'
--stem accuracy_fill_gated_presets_quick` (also `--set mocap_extra`, stem `..._quick_extra`, in `lab/results/history/`) and
`--set mocap_extra --stride 4 --severities failures` with the same configs (stem
`accuracy_fill_gated_failures`; both in `lab/results/history/`); there `skeljax default` was still the fill-off default (since
the flip, `{"fill": false}` gives that row).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import dataclasses
import importlib.metadata
import itertools
import json
import math
import platform
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np

import skeljax
from skeljax import ClipArrays, RefineConfig, baselines, refine_arrays, synth
from skeljax._cache import enable_compilation_cache
from skeljax._io.bvh import read_bvh
from skeljax._metrics import (
    acceleration_error,
    bone_lengths,
    joint_errors,
    limb_bone_cv,
    lr_asymmetry,
)
from skeljax._refine import unpack

FPS = 30.0
MAX_SEGMENT = 600
MIN_SEGMENT = 16
DISTANCE, HEIGHT, YAWS = 2.5, 0.9, (0.0, 30.0, -30.0)
BUCKETS = (32, 64, 128, 256, 384, 600)
TUNE_SEED_OFFSET = 500
METRICS = ("mpjpe_mm", "mpjpe_corrupted_mm", "p95_mm", "limb_cv_pct", "lr_asym_pct", "length_err_pct", "accel_err")
DEFAULT_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
ALL_SEVERITIES = (*synth.SEVERITIES, "failures")
STRETCH_BINS = ((1, 4), (5, 15), (16, 60), (61, 10**9))


def categories(cor: synth.Corrupted) -> dict[str, np.ndarray]:
    """Bool `[frames, joints]` masks of the split: each failure kind, and the gross joint-frames
    by the length of their stretch (module docstring)."""
    swap_kind = cor.swap_kind if cor.swap_kind is not None else np.zeros(cor.outlier.shape, np.int8)
    failure_kind = cor.failure_kind if cor.failure_kind is not None else np.zeros(cor.outlier.shape, np.int8)
    out = {"clean": ~cor.gross, "outlier": cor.outlier}
    out.update({f"swap {name}": swap_kind == k for k, name in synth.SWAP_KINDS.items() if k})
    out["occlusion inferred"] = cor.inferred
    out["occlusion not tracked"] = cor.not_tracked
    out.update({f"misplaced {name}": failure_kind == k for k, name in synth.FAILURE_KINDS.items() if k})
    length = cor.stretch_length
    for lo, hi in STRETCH_BINS:
        out[f"stretch {lo}-{hi}" if hi < 10**9 else f"stretch >{lo - 1}"] = (length >= lo) & (length <= hi)
    return out


@dataclasses.dataclass
class Segment:
    name: str
    clean: skeljax.Clip


def load_segments(data: Path, quick: bool = False, which: str = "mocap") -> list[Segment]:
    """Ground-truth segments in camera coordinates (see the module docstring)."""
    paths = sorted((data / which).rglob("*.bvh"))
    if not paths:
        raise SystemExit(f"no .bvh files under {data / which}")
    segments = []
    for i, path in enumerate(paths):
        clip = synth.resample(read_bvh(path, "kinect_v2_21"), FPS)
        clip = synth.place_in_camera(clip, distance=DISTANCE, height=HEIGHT, yaw=YAWS[i % len(YAWS)])
        n = clip.n_frames
        parts = max(1, math.ceil(n / MAX_SEGMENT))
        size = math.ceil(n / parts)
        for k in range(parts):
            seg = clip.frames(slice(k * size, min((k + 1) * size, n)))
            if seg.n_frames >= MIN_SEGMENT:
                segments.append(Segment(f"{path.parent.name}/{path.stem}[{k * size}:{k * size + seg.n_frames}]", seg))
    if quick:  # three segments of at most 120 frames: CI and the notebook
        segments = [Segment(s.name + "[:120]", s.clean.frames(slice(0, 120)))
                    for s in segments if s.clean.n_frames >= 120][:3]
    return segments


def _bucket(n: int) -> int:
    return next((b for b in BUCKETS if b >= n), n)


def refine_padded(clip: skeljax.Clip, config: RefineConfig) -> skeljax.Refined:
    """`skeljax.refine`, with the clip padded to a bucket length (inert frames) so that segments
    of different lengths share compiled programs."""
    arrays = ClipArrays.from_clip(clip, _bucket(clip.n_frames))
    start = time.perf_counter()
    out = jax.block_until_ready(refine_arrays(arrays, config, clip.topology))
    return unpack(clip, out, n_frames=clip.n_frames, seconds=time.perf_counter() - start)


def config_fields(config: RefineConfig) -> dict:
    return config.to_dict()


def parse_config(text: str) -> tuple[str, RefineConfig]:
    """A variant: a TOML/JSON file (row named after the file) or a JSON object of fields."""
    path = Path(text)
    if path.suffix.lower() in (".toml", ".json") and path.exists():
        return f"skeljax {path.stem}", RefineConfig.load(path)
    changes = json.loads(text)
    if not isinstance(changes, dict):
        raise SystemExit(f"--configs expects TOML/JSON files or JSON objects, got {text!r}")
    name = "skeljax " + json.dumps(changes, sort_keys=True)
    return name, RefineConfig.from_dict(changes)


class Pool:
    """Accumulates one method's metrics over segments."""

    def __init__(self):
        self.errors, self.gross_errors = [], []
        self.split_sum: dict[str, float] = {}
        self.split_count: dict[str, int] = {}
        self.weighted = {k: 0.0 for k in ("limb_cv", "lr_asym", "length_err", "accel")}
        self.frames = 0
        self.seconds = 0.0

    def add(self, estimate, clean: skeljax.Clip, gross: np.ndarray, seconds: float = 0.0,
            split: dict[str, np.ndarray] | None = None):
        topo = clean.topology
        err = joint_errors(estimate, clean.positions)
        for key, mask in (split or {}).items():
            e = err[mask]
            e = e[np.isfinite(e)]
            self.split_sum[key] = self.split_sum.get(key, 0.0) + float(e.sum())
            self.split_count[key] = self.split_count.get(key, 0) + int(e.size)
        self.errors.append(err[np.isfinite(err)])
        g = err[gross]
        self.gross_errors.append(g[np.isfinite(g)])
        n = clean.n_frames
        self.weighted["limb_cv"] += n * limb_bone_cv(estimate, topo)
        self.weighted["lr_asym"] += n * float(np.nanmean(lr_asymmetry(estimate, topo)))
        self.weighted["accel"] += n * acceleration_error(estimate, clean.positions, clean.fps)
        true = np.nanmean(bone_lengths(clean.positions, topo), axis=0)
        with np.errstate(invalid="ignore"):
            mean = np.nanmean(bone_lengths(np.asarray(estimate, float), topo), axis=0)
        self.weighted["length_err"] += n * float(np.nanmean(np.abs(mean - true) / true))
        self.frames += n
        self.seconds += seconds

    def summary(self) -> dict:
        e = np.concatenate(self.errors)
        g = np.concatenate(self.gross_errors)
        return {
            "mpjpe_mm": 1e3 * float(e.mean()),
            "mpjpe_corrupted_mm": 1e3 * float(g.mean()) if g.size else float("nan"),
            "p95_mm": 1e3 * float(np.percentile(e, 95)),
            "limb_cv_pct": 100 * self.weighted["limb_cv"] / self.frames,
            "lr_asym_pct": 100 * self.weighted["lr_asym"] / self.frames,
            "length_err_pct": 100 * self.weighted["length_err"] / self.frames,
            "accel_err": self.weighted["accel"] / self.frames,
            "seconds": self.seconds,
            "split": {k: {"mm": 1e3 * self.split_sum[k] / n if n else float("nan"), "joint_frames": n}
                      for k, n in self.split_count.items()},
        }

    @staticmethod
    def merge(pools: list[Pool]) -> Pool:
        out = Pool()
        for p in pools:
            out.errors += p.errors
            out.gross_errors += p.gross_errors
            for k in out.weighted:
                out.weighted[k] += p.weighted[k]
            out.frames += p.frames
            out.seconds += p.seconds
            for k, v in p.split_sum.items():
                out.split_sum[k] = out.split_sum.get(k, 0.0) + v
                out.split_count[k] = out.split_count.get(k, 0) + p.split_count[k]
        return out


def tune_pooled(name: str, pairs: list[tuple[np.ndarray, np.ndarray]]) -> tuple[dict, float]:
    """The `DEFAULT_GRIDS[name]` point with the lowest mean joint error pooled over `pairs`
    of (noisy, clean) positions (same rule as `baselines.tune_filter`, over several clips)."""
    fn, grid = baselines.BASELINES[name], baselines.DEFAULT_GRIDS[name]
    keys = list(grid)
    best, best_err = {}, math.inf
    for values in itertools.product(*(grid[k] for k in keys)):
        params = dict(zip(keys, values))
        total, count = 0.0, 0
        try:
            for noisy, clean in pairs:
                err = joint_errors(fn(noisy, FPS, **params), clean)
                err = err[np.isfinite(err)]
                total, count = total + err.sum(), count + err.size
        except ValueError:
            continue
        if count and total / count < best_err:
            best, best_err = params, total / count
    return best, float(best_err)


def run(data: Path = DEFAULT_DATA, quick: bool = False, extra: list[str] = (), log=print,
        severities: list[str] | None = None, max_segments: int | None = None, which: str = "mocap",
        paper: bool = True, stride: int = 1) -> dict:
    """The whole benchmark; returns the JSON-ready result (`severities`, `max_segments`: subsets
    for notebooks; `which`: the data set under `data`)."""
    t_start = time.perf_counter()
    enable_compilation_cache()  # reruns and parallel runs share compiled programs
    segments = load_segments(data, quick, which)[::stride][:max_segments]
    log(f"{len(segments)} segments, {sum(s.clean.n_frames for s in segments)} frames at {FPS:g} Hz")
    configs = {"skeljax paper": RefineConfig.paper(), "skeljax default": RefineConfig()}
    if not paper:
        del configs["skeljax paper"]
    configs.update(parse_config(t) for t in extra)
    filters = list(baselines.BASELINES)
    severities = list(ALL_SEVERITIES) if severities is None else list(severities)
    results, pools_by_method, tuned, seeds = {}, {}, {}, {}
    for severity in severities:
        t_sev = time.perf_counter()
        test_seeds = [1000 * ALL_SEVERITIES.index(severity) + i for i in range(len(segments))]
        seeds[severity] = {"test": test_seeds, "tune": [s + TUNE_SEED_OFFSET for s in test_seeds]}
        cors = [synth.corrupt(seg.clean, severity, seed) for seg, seed in zip(segments, test_seeds)]
        tune_cors = [synth.corrupt(seg.clean, severity, seed + TUNE_SEED_OFFSET)
                     for seg, seed in zip(segments, test_seeds)]
        pools = {m: Pool() for m in ["raw", *configs, *filters, *(f + " tuned" for f in filters)]}
        pools["ground truth"] = Pool()
        tuned[severity] = {}
        pairs = [(c.clip.positions, seg.clean.positions) for c, seg in zip(tune_cors, segments)]
        for f in filters:
            params, err = tune_pooled(f, pairs)
            tuned[severity][f] = {"params": params, "tune_mpjpe_mm": 1e3 * err}
        for seg, cor in zip(segments, cors):
            clean, noisy, gross = seg.clean, cor.clip, cor.gross
            split = categories(cor)
            pools["ground truth"].add(clean.positions, clean, gross)
            pools["raw"].add(noisy.positions, clean, gross, split=split)
            for name, cfg in configs.items():
                r = refine_padded(noisy, cfg)
                pools[name].add(r.positions, clean, gross, r.seconds, split=split)
            for f in filters:
                fn = baselines.BASELINES[f]
                t0 = time.perf_counter()
                out = fn(noisy.positions, FPS)
                pools[f].add(out, clean, gross, time.perf_counter() - t0)
                t0 = time.perf_counter()
                out = fn(noisy.positions, FPS, **tuned[severity][f]["params"])
                pools[f + " tuned"].add(out, clean, gross, time.perf_counter() - t0, split=split)
        results[severity] = {m: p.summary() for m, p in pools.items()}
        pools_by_method[severity] = pools
        log(f"{severity}: {time.perf_counter() - t_sev:.1f} s")
        log(format_table(results[severity], f"severity {severity}"))
    presets = [s for s in severities if s in synth.SEVERITIES]
    if presets:
        methods = list(pools_by_method[presets[0]])
        results["overall"] = {m: Pool.merge([pools_by_method[s][m] for s in presets]).summary() for m in methods}
        log(format_table(results["overall"], "overall (all severities pooled)"))
    split_tables = {}
    for title, table in results.items():
        raw = table["raw"]
        for row in table.values():
            row["ratio_to_raw"] = {k: row[k] / raw[k] if raw[k] else float("nan") for k in METRICS}
        split_tables[title] = split_table(table, list(configs))
        log(format_split(split_tables[title], f"{title}: error by failure kind and stretch length"))
    return {
        "quick": quick,
        "segments": [{"name": s.name, "frames": s.clean.n_frames} for s in segments],
        "placement": {"distance_m": DISTANCE, "camera_height_m": HEIGHT, "yaws_deg": YAWS, "face_camera": True,
                      "fps": FPS, "max_segment_frames": MAX_SEGMENT},
        "seeds": seeds,
        "tuning": "DEFAULT_GRIDS, pooled mean joint error on the same segments corrupted with seed + "
                  f"{TUNE_SEED_OFFSET} (independent noise realisation)",
        "tuned_params": tuned,
        "configs": {name: config_fields(cfg) for name, cfg in configs.items()},
        "noise_models": {s: dataclasses.asdict(synth.noise_model(s)) for s in ALL_SEVERITIES},
        "versions": versions(),
        "results": results,
        "split": split_tables,
        "data_set": which,
        "wall_seconds": time.perf_counter() - t_start,
    }


def versions() -> dict:
    out = {"python": platform.python_version(), "platform": platform.platform(), "skeljax": skeljax.__version__,
           "cpu_count": os.cpu_count(), "jax_backend": jax.default_backend()}
    for pkg in ("jax", "jaxlib", "optimistix", "equinox", "lineax", "numpy", "scipy", "filterpy", "OneEuroFilter"):
        try:
            out[pkg] = importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            out[pkg] = None
    return out


HEADERS = ("MPJPE mm", "gross mm", "P95 mm", "limb CV %", "L/R asym %", "length err %", "accel m/s²")


def split_table(table: dict, configs: list[str]) -> dict:
    """`{category: {method: {"mm", "ratio_to_raw", "joint_frames"}}}` for raw, the skeljax
    configurations and the best tuned filter (`best tuned filter` names which)."""
    tuned = [m for m in table if m.endswith(" tuned") and table[m]["split"]]
    best = min(tuned, key=lambda m: table[m]["mpjpe_mm"]) if tuned else None
    methods = ["raw", *configs] + ([best] if best else [])
    out = {"best tuned filter": best, "methods": methods, "categories": {}}
    for key, cell in table["raw"]["split"].items():
        if not cell["joint_frames"]:
            continue
        raw = cell["mm"]
        out["categories"][key] = {m: {"mm": table[m]["split"][key]["mm"], "ratio_to_raw": table[m]["split"][key]["mm"] / raw if raw else float("nan"),
                                      "joint_frames": table[m]["split"][key]["joint_frames"]} for m in methods}
    return out


def format_split(split: dict, title: str, markdown: bool = False) -> str:
    methods = split["methods"]
    names = [m if m != split["best tuned filter"] else f"{m} (best filter)" for m in methods]
    if markdown:
        lines = [f"### {title}", "", "| joint-frames | n | " + " | ".join(f"{m} mm (/ raw)" for m in names) + " |",
                 "|---|---:|" + "---:|" * len(methods)]
        for key, row in split["categories"].items():
            n = row["raw"]["joint_frames"]
            cells = [f"{row[m]['mm']:.1f}" + ("" if m == "raw" else f" ({row[m]['ratio_to_raw']:.3f})") for m in methods]
            lines.append(f"| {key} | {n} | " + " | ".join(cells) + " |")
        return "\n".join(lines) + "\n"
    lines = [title, f"{'joint-frames':<24}{'n':>8}" + "".join(f"{m[:26]:>28}" for m in names)]
    for key, row in split["categories"].items():
        cells = "".join(f"{row[m]['mm']:>16.1f} ({row[m]['ratio_to_raw']:.3f})" + " " * 3 for m in methods)
        lines.append(f"{key:<24}{row['raw']['joint_frames']:>8}" + cells)
    return "\n".join(lines) + "\n"


def format_table(table: dict, title: str, markdown: bool = False) -> str:
    raw = table["raw"]
    name_w = max(len(m) for m in table) + 1
    if markdown:
        lines = [f"### {title}", "", "| method | " + " | ".join(HEADERS) + " | MPJPE / raw | gross / raw |",
                 "|---|" + "---:|" * (len(HEADERS) + 2)]
    else:
        lines = [title, f"{'method':<{name_w}}" + "".join(f"{h:>12}" for h in HEADERS) + f"{'MPJPE/raw':>11}{'gross/raw':>11}"]
    for m, row in table.items():
        vals = [row[k] for k in METRICS]
        r1 = row["mpjpe_mm"] / raw["mpjpe_mm"]
        r2 = row["mpjpe_corrupted_mm"] / raw["mpjpe_corrupted_mm"] if raw["mpjpe_corrupted_mm"] else float("nan")
        if markdown:
            lines.append(f"| {m} | " + " | ".join(f"{v:.2f}" for v in vals) + f" | {r1:.3f} | {r2:.3f} |")
        else:
            lines.append(f"{m:<{name_w}}" + "".join(f"{v:12.2f}" for v in vals) + f"{r1:11.3f}{r2:11.3f}")
    return "\n".join(lines) + "\n"


def write_markdown(result: dict, path: Path, command: str) -> None:
    v = result["versions"]
    lines = [
        "# Accuracy against motion-capture ground truth",
        "",
        f"Command: `{command}`  ",
        (f"Wall time: {result['wall_seconds']:.0f} s on {v['cpu_count']} CPU cores ({v['platform']}); "
        f"jax {v['jax']}, optimistix {v['optimistix']}, numpy {v['numpy']}, float64."),
        "",
        (f"{len(result['segments'])} segments ({sum(s['frames'] for s in result['segments'])} frames at 30 Hz) from "
        f"`../shared/data/{result.get('data_set', 'mocap')}`, placed 2.5 m in front of a virtual Kinect at 0.9 m height, yaw cycling 0°, +30°, "
        "−30°; corrupted with `synth.corrupt` per severity (test seeds 1000·severity + segment; filters tuned on "
        f"seed + {TUNE_SEED_OFFSET}). See the docstring of `benchmarks/accuracy.py` for every choice."),
        "",
        ("Columns: mean per-joint error over all joint-frames; over the grossly corrupted joint-frames only "
        "(outliers, swaps, occlusions); 95th percentile; limb bone-length CV; left/right length asymmetry; "
        "mean relative error of each bone's mean length against the true length; acceleration error. `ground truth` is the clean motion (the floor of the two length metrics)."),
        "",
    ]
    for title, table in result["results"].items():
        lines.append(format_table(table, title, markdown=True))
    lines += ["## Error by failure kind and stretch length", "",
              ("Mean per-joint error (mm) over the joint-frames of each kind, and over the grossly corrupted "
               "joint-frames by the length of their stretch; in brackets the ratio to raw."), ""]
    for title, split in result.get("split", {}).items():
        lines.append(format_split(split, title, markdown=True))
    lines += ["## Tuned filter parameters", "", "| severity | filter | parameters | tuning MPJPE mm |", "|---|---|---|---:|"]
    for sev, d in result["tuned_params"].items():
        for f, t in d.items():
            lines.append(f"| {sev} | {f} | `{json.dumps(t['params'])}` | {t['tune_mpjpe_mm']:.2f} |")
    lines += ["", "## Segments", ""] + [f"- {s['name']}: {s['frames']} frames" for s in result["segments"]]
    path.write_text("\n".join(lines) + "\n")


def write_results(out: Path, stem: str, text: str, payload: dict) -> None:
    """Print a benchmark's Markdown table and write it as `out/stem.md`, beside `out/stem.json`
    (the payload, non-finite floats as null)."""
    print(text)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{stem}.md").write_text(text)
    (out / f"{stem}.json").write_text(json.dumps(_json_safe(payload), indent=1))


def _json_safe(x):
    if isinstance(x, dict):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", type=Path, default=DEFAULT_DATA)
    p.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results")
    p.add_argument("--quick", action="store_true", help="three 120-frame segments (CI, notebook)")
    p.add_argument("--configs", nargs="*", default=[], metavar="TOML|JSON",
                   help="extra RefineConfig variants side by side: TOML/JSON files (rows named after the "
                        "file, e.g. benchmarks/variants/*.toml) or JSON objects of fields, e.g. "
                        "'{\"lambda_accel\": 0.5}' (rows \"skeljax {...}\")")
    p.add_argument("--severities", nargs="+", default=None, choices=ALL_SEVERITIES,
                   help="severities to run (default: all, `failures` last)")
    p.add_argument("--set", dest="which", default="mocap", choices=("mocap", "mocap_extra"),
                   help="ground-truth clips: mocap (default) or the held-out mocap_extra")
    p.add_argument("--stride", type=int, default=1, help="every k-th segment only (a shorter held-out run)")
    p.add_argument("--skip-paper", action="store_true", help="leave out the paper preset's row (faster)")
    p.add_argument("--stem", default=None, help="output file stem (default accuracy[_quick])")
    p.add_argument("--no-write", action="store_true", help="print only")
    args = p.parse_args(argv)
    result = run(args.data, args.quick, args.configs, severities=args.severities, which=args.which,
                 paper=not args.skip_paper, stride=args.stride)
    if not args.no_write:
        args.out.mkdir(parents=True, exist_ok=True)
        stem = args.stem or ("accuracy_quick" if args.quick else "accuracy")
        (args.out / f"{stem}.json").write_text(json.dumps(_json_safe(result), indent=1))
        write_markdown(result, args.out / f"{stem}.md", "python benchmarks/accuracy.py " + " ".join(
            a if " " not in a else repr(a) for a in (argv if argv is not None else sys.argv[1:])))
        print(f"wrote {args.out / (stem + '.md')} and .json ({result['wall_seconds']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
