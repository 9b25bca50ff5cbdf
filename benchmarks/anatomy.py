"""Ablation of the anatomical terms and the learned pose prior (`skeljax._anatomy`).

**Ground truth and corruption**: the segments of `benchmarks/accuracy.py` (every `.bvh` in
`../shared/data/mocap` on `kinect_v2_21`, 30 Hz, same placement), corrupted with `synth.corrupt`
at the same test seeds (`1000 · severity + segment`).

**Pose prior**: fitted at run time (`fit_pose_prior`, mirrored, `--components` principal
directions) on every clip of `../shared/data/mocap_extra/bandai` (Bandai Namco, CC BY-NC 4.0: the
fitted file goes to `--prior` outside the repository, never into the package). Those clips are
not among the evaluation clips (held out by clip).

**Methods**: raw input; `RefineConfig()`; the default plus each term alone; the default plus all.

**Metrics** (mean per-joint error, mm, pooled over segments and severities): all joint-frames;
clean ones (no gross error, `~Corrupted.gross`); grossly corrupted ones, all and by the length of
the stretch of consecutive corrupted frames of that joint they belong to (1–4, 5–15, 16–60, > 60
frames). Ratios to raw and to the default.

**Real recordings** (`--real`, no ground truth): every NTU RGB+D and LabanotationSuite Kinect v2
body track in `../shared/data` (on its own 25-joint topology; on `kinect_v2_21` for the prior),
default vs default + terms: the paper's plausibility measures, limb bone-length CV and left/right
bone-length asymmetry (%), and the mean distance the terms move the joints from the default (mm).

Run: `python benchmarks/anatomy.py [--quick] [--real] [--weights joint_limits=1 torso=1 pose_prior=1e-4]`.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from accuracy import (
    DEFAULT_DATA,
    FPS,
    _json_safe,
    load_segments,
    refine_padded,
    versions,
)

import skeljax
from skeljax import JointLimitTerm, PosePriorTerm, RefineConfig, TorsoTerm, synth
from skeljax._io.bvh import read_bvh
from skeljax._metrics import joint_errors, limb_bone_cv, lr_asymmetry

STRETCHES = ((1, 4), (5, 15), (16, 60), (61, 10**9))
STRETCH_NAMES = ("1-4", "5-15", "16-60", ">60")


def stretch_lengths(mask: np.ndarray) -> np.ndarray:
    """For every True joint-frame of `mask` `[frames, joints]`, the length of its run of
    consecutive True frames (0 elsewhere)."""
    out = np.zeros(mask.shape, int)
    for j in range(mask.shape[1]):
        col = np.concatenate([[False], mask[:, j], [False]]).astype(int)
        starts, stops = np.flatnonzero(np.diff(col) == 1), np.flatnonzero(np.diff(col) == -1)
        for a, b in zip(starts, stops):
            out[a:b, j] = b - a
    return out


def fit_prior(data: Path, path: Path, components: int, refit: bool = True, log=print) -> skeljax.PosePrior:
    if not refit and path.exists():
        prior = skeljax.PosePrior.load(path)
        if prior.components.shape[0] == components:
            log(f"pose prior: reusing {path} ({prior.frames} frames, k = {components})")
            return prior
    paths = sorted((data / "mocap_extra" / "bandai").glob("*.bvh"))
    if not paths:
        raise SystemExit(f"no training clips under {data / 'mocap_extra' / 'bandai'}")
    t0 = time.perf_counter()
    clips = [synth.resample(read_bvh(p, "kinect_v2_21"), FPS) for p in paths]
    prior = skeljax.fit_pose_prior(clips, "kinect_v2_21", n_components=components)
    prior.save(path)
    log(f"pose prior: {len(paths)} clips, {prior.frames} frames (mirrored), k = {components}, "
        f"{time.perf_counter() - t0:.1f} s → {path}")
    return prior


def configs(prior: skeljax.PosePrior, weights: dict[str, list[float]]) -> dict[str, RefineConfig]:
    """The default, the default plus each term at each of its weights, and plus all three (each
    at its first weight). Configurations differing only in weights share a compiled program."""
    base = RefineConfig()
    make = {
        "joint_limits": lambda w: JointLimitTerm(w),
        "torso": lambda w: TorsoTerm(w),
        "pose_prior": lambda w: PosePriorTerm(prior, weight=w),
    }
    out = {"default": base}
    for name, values in weights.items():
        for w in values:
            out[f"+ {name} {w:g}"] = base.replace(terms=(*base.terms, make[name](w)))
    out["+ all three"] = base.replace(terms=(*base.terms, *(make[n](v[0]) for n, v in weights.items())))
    return out


class Pool:
    def __init__(self):
        self.err, self.clean, self.gross, self.stretch = [], [], [], []

    def add(self, estimate, clean, gross, stretch):
        e = joint_errors(estimate, clean)
        ok = np.isfinite(e)
        self.err.append(e[ok])
        self.clean.append(e[ok & ~gross])
        self.gross.append(e[ok & gross])
        self.stretch.append(stretch[ok & gross])

    def summary(self) -> dict:
        err, cl, gr, st = (np.concatenate(v) for v in (self.err, self.clean, self.gross, self.stretch))
        out = {"all": 1e3 * err.mean(), "clean": 1e3 * cl.mean(), "gross": 1e3 * gr.mean()}
        for (lo, hi), name in zip(STRETCHES, STRETCH_NAMES):
            sel = (st >= lo) & (st <= hi)
            out[name] = 1e3 * gr[sel].mean() if sel.any() else float("nan")
            out[f"n {name}"] = int(sel.sum())
        return out


COLUMNS = ("all", "clean", "gross", *STRETCH_NAMES)


def run_synthetic(data: Path, cfgs: dict[str, RefineConfig], quick: bool, log=print) -> dict:
    segments = load_segments(data)
    severities = ["moderate", "severe"] if quick else list(synth.SEVERITIES)
    if quick:  # four segments of 256 frames (one compiled program per configuration)
        segments = [s for s in segments if s.clean.n_frames >= 256][:4]
        segments = [type(s)(s.name + "[:256]", s.clean.frames(slice(0, 256))) for s in segments]
    log(f"{len(segments)} segments, {sum(s.clean.n_frames for s in segments)} frames; severities {severities}")
    pools = {m: Pool() for m in ["raw", *cfgs]}
    seconds = {m: 0.0 for m in cfgs}
    steps = {m: 0 for m in cfgs}
    for s_idx, severity in enumerate(synth.SEVERITIES):
        if severity not in severities:
            continue
        t0 = time.perf_counter()
        for i, seg in enumerate(segments):
            cor = synth.corrupt(seg.clean, severity, 1000 * s_idx + i)
            gross, truth = cor.gross, seg.clean.positions
            stretch = stretch_lengths(gross)
            pools["raw"].add(cor.clip.positions, truth, gross, stretch)
            for name, cfg in cfgs.items():
                r = refine_padded(cor.clip, cfg)
                pools[name].add(r.positions, truth, gross, stretch)
                seconds[name] += r.seconds
                steps[name] += r.steps
        log(f"{severity}: {time.perf_counter() - t0:.0f} s")
    table = {m: p.summary() for m, p in pools.items()}
    for m in cfgs:
        table[m]["seconds"], table[m]["steps"] = seconds[m], steps[m]
    return {"segments": [s.name for s in segments], "severities": severities, "table": table}


def format_synthetic(result: dict, markdown: bool = False) -> str:
    t = result["table"]
    raw, base = t["raw"], t["default"]
    head = ["method", *(f"{c} mm" for c in COLUMNS), *(f"{c} /raw" for c in COLUMNS), "all /default", "clean /default", "steps"]
    rows = []
    for m, row in t.items():
        vals = [f"{row[c]:.2f}" for c in COLUMNS] + [f"{row[c] / raw[c]:.3f}" for c in COLUMNS]
        vals += [f"{row['all'] / base['all']:.3f}", f"{row['clean'] / base['clean']:.3f}", str(row.get("steps", ""))]
        rows.append([m, *vals])
    counts = "joint-frames per stretch: " + ", ".join(f"{c}: {raw['n ' + c]}" for c in STRETCH_NAMES)
    return _table(head, rows, markdown) + "\n" + counts + "\n"


def _table(head, rows, markdown):
    if markdown:
        lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
        lines += ["| " + " | ".join(r) + " |" for r in rows]
    else:
        w = [max(len(str(x)) for x in col) for col in zip(head, *rows)]
        lines = ["  ".join(f"{x:>{n}}" for x, n in zip(r, w)) for r in [head, *rows]]
    return "\n".join(lines)


def run_real(data: Path, prior: skeljax.PosePrior, weights: dict[str, float], log=print) -> dict:
    paths = sorted((data / "kinect_v2" / "ntu").glob("*.skeleton")) + sorted((data / "kinect_v2" / "labanotation").glob("*.csv"))
    rows = {}
    for path in paths:
        for b, clip in enumerate(skeljax.read(path)):
            if clip.n_frames < 30:
                continue
            name = f"{path.name}#{b}"
            c21 = clip.to_topology("kinect_v2_21")
            variants = {
                "default": (clip, RefineConfig()),
                "+ joint_limits + torso": (clip, RefineConfig(joint_limits=weights["joint_limits"][0], torso=weights["torso"][0])),
                "default (21)": (c21, RefineConfig()),
                "+ pose_prior (21)": (c21, RefineConfig().replace(terms=(*RefineConfig().terms, PosePriorTerm(prior, weight=weights["pose_prior"][0])))),
            }
            out = {}
            for v, (c, cfg) in variants.items():
                r = refine_padded(c, cfg)
                out[v] = {"limb_cv_pct": 100 * limb_bone_cv(r.positions, c.topology),
                          "lr_asym_pct": 100 * float(np.nanmean(lr_asymmetry(r.positions, c.topology))),
                          "positions": r.positions}
            out["raw"] = {"limb_cv_pct": 100 * limb_bone_cv(clip.positions, clip.topology),
                          "lr_asym_pct": 100 * float(np.nanmean(lr_asymmetry(clip.positions, clip.topology)))}
            for v, ref in (("+ joint_limits + torso", "default"), ("+ pose_prior (21)", "default (21)")):
                out[v]["moved_mm"] = 1e3 * float(np.nanmean(np.linalg.norm(out[v]["positions"] - out[ref]["positions"], axis=-1)))
            for v in variants:
                out[v].pop("positions")
            rows[name] = out
            log(f"{name}: " + ", ".join(f"{v} CV {d['limb_cv_pct']:.2f} asym {d['lr_asym_pct']:.2f}" for v, d in out.items()))
    return rows


def format_real(rows: dict, markdown: bool = False) -> str:
    methods = ["raw", "default", "+ joint_limits + torso", "default (21)", "+ pose_prior (21)"]
    head = ["recording", *(f"{m} CV/asym %" for m in methods), "moved mm (limits+torso / prior)"]
    body = []
    for name, out in rows.items():
        body.append([name, *(f"{out[m]['limb_cv_pct']:.2f} / {out[m]['lr_asym_pct']:.2f}" for m in methods),
                     f"{out['+ joint_limits + torso']['moved_mm']:.2f} / {out['+ pose_prior (21)']['moved_mm']:.2f}"])
    mean = {m: (np.mean([o[m]["limb_cv_pct"] for o in rows.values()]), np.mean([o[m]["lr_asym_pct"] for o in rows.values()])) for m in methods}
    body.append(["mean", *(f"{mean[m][0]:.2f} / {mean[m][1]:.2f}" for m in methods), ""])
    return _table(head, body, markdown) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", type=Path, default=DEFAULT_DATA)
    p.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results")
    p.add_argument("--prior", type=Path, default=Path(tempfile.gettempdir()) / "skeljax_bandai_pose_prior.npz",
                   help="where the fitted prior is written (outside the repository: Bandai data is non-commercial)")
    p.add_argument("--components", type=int, default=12)
    p.add_argument("--reuse-prior", action="store_true", help="load --prior if it exists instead of refitting")
    p.add_argument("--quick", action="store_true", help="4 segments of 256 frames, moderate and severe")
    p.add_argument("--real", action="store_true", help="also the real Kinect v2 recordings (plausibility)")
    p.add_argument("--weights", nargs="*", default=[], metavar="NAME=V1[,V2...]",
                   help="weights of joint_limits, torso, pose_prior (several: one row each; the first for 'all three')")
    p.add_argument("--no-write", action="store_true")
    args = p.parse_args(argv)
    weights = {"joint_limits": [1.0], "torso": [1.0], "pose_prior": [1e-4]}
    for kv in args.weights:
        k, _, v = kv.partition("=")
        if k not in weights:
            raise SystemExit(f"--weights: unknown {k!r}; expected {sorted(weights)}")
        weights[k] = [float(x) for x in v.split(",")]
    t0 = time.perf_counter()
    prior = fit_prior(args.data, args.prior, args.components, refit=not args.reuse_prior)
    result = {"quick": args.quick, "weights": weights, "components": args.components, "versions": versions(),
              "prior_frames": prior.frames}
    result["synthetic"] = run_synthetic(args.data, configs(prior, weights), args.quick)
    print(format_synthetic(result["synthetic"]))
    if args.real:
        result["real"] = run_real(args.data, prior, weights)
        print(format_real(result["real"]))
    result["wall_seconds"] = time.perf_counter() - t0
    if not args.no_write:
        args.out.mkdir(parents=True, exist_ok=True)
        stem = "anatomy_quick" if args.quick else "anatomy"
        (args.out / f"{stem}.json").write_text(json.dumps(_json_safe(result), indent=1))
        cmd = "python benchmarks/anatomy.py " + " ".join(argv if argv is not None else sys.argv[1:])
        synthetic = result["synthetic"]
        md = [
            "# Anatomical terms and pose prior: ablation", "", f"Command: `{cmd}`  ",
            (f"Wall time {result['wall_seconds']:.0f} s on {os.cpu_count()} shared CPU cores; float64; weights "
             f"{json.dumps(weights)}; prior: {prior.frames} mirrored frames of mocap_extra/bandai, k = {args.components}."),
            "", f"## Synthetic ({', '.join(synthetic['severities'])}; {len(synthetic['segments'])} segments)", "",
            ("Mean per-joint error (mm) on all / clean / grossly corrupted joint-frames, and on the corrupted ones by "
             "the length of their stretch of consecutive corrupted frames; ratios to raw and to the default."),
            "", format_synthetic(synthetic, markdown=True),
        ]
        if args.real:
            md += ["## Real Kinect v2 recordings", "",
                   ("Limb bone-length CV / left–right asymmetry (%), and how far the terms move the joints from the "
                    "default's result (mm)."), "", format_real(result["real"], markdown=True)]
        (args.out / f"{stem}.md").write_text("\n".join(md) + "\n")
        print(f"wrote {args.out / (stem + '.md')} and .json ({result['wall_seconds']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
