# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Joint angles through OpenSim inverse kinematics, raw and refined
#
# Needs the `opensim` extra (`pip install 'skeljax[opensim]'`); `tests/test_notebooks.py` skips
# this notebook without it. For each real Kinect v2 recording in `../shared/data/kinect_v2/ntu`
# (NTU RGB+D, body 0 of each clip): refine it, write the raw and the refined skeleton as TRC
# (OpenSim axes, mm), scale the shipped joint-centre model (`skeljax/_data/opensim/`) to each,
# run OpenSim's inverse kinematics on both and compare the IK marker RMS error and the angle
# jitter (RMS of the second difference, degrees per frame²). Then the same on a real Kinect v1
# lifting trial with Qualisys joint centres (`../shared/data/real_gt/lifting_kinect_v1`):
# knee and elbow flexion against the flexion of the marker system's joint centres.
# See `docs/biomechanics.md` for the model and the numbers of a full run.

# %%
import os
import sys
import time
import warnings

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
from pathlib import Path

import numpy as np

import skeljax
from skeljax import _opensim as so
from skeljax._io.trc import write_trc

import opensim  # noqa: F401  (the extra; ImportError here: pip install 'skeljax[opensim]')

ROOT = Path(os.environ["SKELJAX_ROOT"]) if "SKELJAX_ROOT" in os.environ else next(
    p for p in [Path.cwd(), *Path.cwd().parents] if (p / "benchmarks" / "real_gt.py").exists())
DATA = Path(os.environ.get("SKELJAX_DATA", ROOT.parent / "shared" / "data"))
OUT = Path("opensim_out")
OUT.mkdir(exist_ok=True)
SHOWN = ("knee flexion", "elbow flexion", "shoulder flexion")


def jitter(result):
    """Mean over right and left of each shown angle's second-difference RMS (deg/frame²)."""
    return {k: float(np.mean([so.second_difference_rms(s) for s in result.angle(k)])) for k in SHOWN}


def ik_both(clip, stem):
    """Refine `clip`, write raw and refined TRC, IK on both: {kind: IKResult}, the refined clip."""
    start = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        refined = skeljax.refine(clip).clip
    seconds = time.perf_counter() - start
    out = {}
    for kind, c in (("raw", clip), ("refined", refined)):
        folder = OUT / f"{stem}_{kind}"
        out[kind] = so.joint_angles(c, folder)
        # The TRC file opens in OpenSim's own reader with every frame and the 21 markers.
        table = opensim.TRCFileAdapter().read(str(folder / "markers.trc"))["markers"]
        assert (table.getNumRows(), table.getNumColumns()) == (clip.n_frames, 21)
    out["refine_seconds"] = seconds
    return out, refined


# %%
rows = {}
for path in sorted((DATA / "kinect_v2" / "ntu").glob("*.skeleton")):
    clip = skeljax.read(path)[0]
    res, _ = ik_both(clip, path.stem)
    res.pop("refine_seconds")
    rows[path.stem] = res
    for kind, r in res.items():
        j = jitter(r)
        print(f"{path.stem[-4:]} {kind:8s} {clip.n_frames:4d} frames  IK marker RMS {1e3 * np.mean(r.marker_rms):5.1f} mm"
              f" (max {1e3 * np.max(r.marker_max):5.1f})  jitter knee {j['knee flexion']:5.2f} elbow "
              f"{j['elbow flexion']:5.2f} shoulder {j['shoulder flexion']:5.2f}  warnings {len(r.warnings)}"
              f"  IK vs centre flexion > 20°: {sum(r.centre_disagreement.values())} joint-frames")

summary = {kind: {"marker_rms_mm": float(np.mean([1e3 * np.mean(v[kind].marker_rms) for v in rows.values()])),
                  **{k: float(np.mean([jitter(v[kind])[k] for v in rows.values()])) for k in SHOWN}}
           for kind in ("raw", "refined")}
print("\nmean over the NTU clips:")
for kind, s in summary.items():
    print(f"  {kind:8s} IK marker RMS {s['marker_rms_mm']:5.1f} mm; jitter (deg/frame²) "
          + ", ".join(f"{k} {s[k]:.2f}" for k in SHOWN))

# %%
from IPython.display import Image, display
from matplotlib.figure import Figure

stem = max(rows, key=lambda s: len(rows[s]["raw"].times))
fig = Figure(figsize=(10, 7), layout="constrained")
axes = fig.subplots(3, 2, sharex=True)
for i, label in enumerate(SHOWN):
    for k, side in enumerate(("right", "left")):
        ax = axes[i, k]
        for kind, style in (("raw", dict(color="0.6", lw=1)), ("refined", dict(color="C0", lw=1.6))):
            r = rows[stem][kind]
            ax.plot(r.times, r.angle(label)[k], label=kind, **style)
        ax.set_title(f"{label}, {side}", fontsize=9)
        ax.set_ylabel("degrees")
axes[0, 0].legend(fontsize=8)
for ax in axes[-1]:
    ax.set_xlabel("time (s)")
fig.suptitle(f"NTU {stem}: OpenSim IK on the raw and the refined Kinect v2 skeleton", fontsize=10)
fig.savefig("opensim_ntu.png", dpi=80)
display(Image(filename="opensim_ntu.png"))

# %%
# IK runs without marker warnings on the refined skeleton (every marker in every frame).
assert all(not v["refined"].warnings for v in rows.values())
assert all(all(n == len(v["refined"].times) for n in v["refined"].marker_frames.values()) for v in rows.values())
# The refined angles are smoother than the raw ones, and the model fits them better.
assert all(summary["refined"][k] < summary["raw"][k] for k in SHOWN)
assert summary["refined"]["marker_rms_mm"] < summary["raw"]["marker_rms_mm"]

# %% [markdown]
# ## Against marker ground truth (Kinect v1, lifting)
#
# `benchmarks/real_gt.py` aligns each lifting trial's Qualisys joint centres to the Kinect frames
# (time lag, one rigid transform). The Kinect v1 skeleton maps onto the model by
# `skeljax._opensim.KINECT_V1` (it has no Neck: that marker stays empty and IK leaves it out,
# which `IKResult.warnings` states). Ground truth here is the flexion angle at the marker
# system's joint centres, 180° − ∠(shoulder, elbow, wrist) and 180° − ∠(hip, knee, ankle): the
# model's knee and elbow are hinges whose plane the 3-DOF hip and shoulder turn freely, so IK's
# knee and elbow flexion is that angle for joint-centre markers. A Kinect joint is not the
# anatomical joint centre, so a constant bias is expected; the bias-removed RMS and the
# correlation say how well the angle's course is followed. "centres" rows are the same flexion
# computed directly from the Kinect joint centres (raw or refined), without OpenSim: what the
# refinement does to the angle, apart from what IK adds. Trial `3r` (both knees and elbows
# valid, lag correlation 0.92), its first 900 frames; `SKELJAX_FULL=1`: the five trials with a
# lag correlation ≥ 0.9, whole.

# %%
sys.path.insert(0, str(ROOT / "benchmarks"))
import real_gt  # noqa: E402

FULL = bool(os.environ.get("SKELJAX_FULL"))
GT_FRAMES = None if FULL else 900
# With SKELJAX_FULL=1: every trial with both files whose lag correlation is ≥ 0.9 (real_gt.WELL_ALIGNED).
GT_TRIALS = ["2u", "3l", "3r", "3u", "3w"] if FULL else ["3r"]
LIFT = DATA / real_gt.LIFTING


flexion = so.centre_flexion  # 180° − ∠(a, b, c) at joint b


GT_ANGLES = {"knee_angle_r": ("Rhip", "Rknee", "Rank"), "knee_angle_l": ("Lhip", "Lknee", "Lank"),
             "elbow_flex_r": ("Rsh", "Reb", "Rw"), "elbow_flex_l": ("Lsh", "Leb", "Lw")}


def agreement(a, g, ok):
    d = (a - g)[ok]
    return {"bias": float(d.mean()), "rms": float(np.sqrt((d**2).mean())), "rms_debiased": float(d.std()),
            "corr": float(np.corrcoef(a[ok], g[ok])[0, 1]), "jitter": so.second_difference_rms(a)}


def gt_agreement(stem, frames=None):
    """IK (and the joint centres' own flexion) of raw and refined Kinect against the ground truth."""
    trial = real_gt.Trial(stem, LIFT / "kinect" / f"{stem}.csv", LIFT / "qualisys" / f"{stem}c.csv")
    n = slice(None, frames)
    clip = trial.clip
    if frames is not None:
        clip = clip.replace(positions=clip.positions[n], states=clip.states[n], timestamps=clip.timestamps[n])
    res, refined = ik_both(clip, f"lifting_{stem}")
    res.pop("refine_seconds")
    centres = {"raw": np.asarray(clip.positions)[:, trial.kinect_index],
               "refined": np.asarray(refined.positions)[:, trial.kinect_index]}
    names = trial.gt_names
    table = {}
    for coord, joints in GT_ANGLES.items():
        idx = [names.index(j) for j in joints]
        ok = trial.ok[n][:, idx].all(-1)
        if ok.sum() < 30:
            continue
        g = flexion(trial.gt[n], *idx)
        t = table[coord] = {"frames": int(ok.sum()), "gt_jitter": so.second_difference_rms(np.where(ok, g, np.nan))}
        for kind, r in res.items():
            t[f"IK {kind}"] = agreement(r.coordinates[coord], g, ok)
        for kind, p in centres.items():
            t[f"centres {kind}"] = agreement(flexion(p, *idx), g, ok & np.isfinite(flexion(p, *idx)))
    return trial, res, table


gt_runs = {stem: gt_agreement(stem, GT_FRAMES) for stem in GT_TRIALS}
KINDS = ("IK raw", "IK refined", "centres raw", "centres refined")
for stem, (trial, gt_res, gt_table) in gt_runs.items():
    print(f"\ntrial {stem}, {len(gt_res['raw'].times)} frames, lag correlation {trial.lag_corr:.3f}")
    for kind, r in gt_res.items():
        print(f"  {kind:8s} IK marker RMS {1e3 * np.nanmean(r.marker_rms):5.1f} mm; warnings: {r.warnings}")
        print(f"  {'':8s} frames where IK's flexion is > 20° from the joint centres': {r.centre_disagreement}")
    print(f"  {'angle':13s} {'source':16s} {'bias':>6s} {'RMS':>6s} {'RMS-bias':>8s} {'corr':>5s} {'jitter':>6s}")
    for coord, t in gt_table.items():
        print(f"  {coord:13s} {'ground truth':16s} {'':6s} {'':6s} {'':8s} {'':5s} {t['gt_jitter']:6.2f}")
        for kind in KINDS:
            s = t[kind]
            print(f"  {'':13s} {kind:16s} {s['bias']:6.1f} {s['rms']:6.1f} {s['rms_debiased']:8.1f} {s['corr']:5.2f}"
                  f" {s['jitter']:6.2f}")

# Pooled over trials and the four angles (frame-weighted RMS, mean jitter).
pooled = {}
for kind in KINDS:
    rows_ = [(t["frames"], t[kind]) for _, _, table in gt_runs.values() for t in table.values()]
    w = np.array([f for f, _ in rows_], float)
    pooled[kind] = {m: float(np.sqrt(np.average([s[m] ** 2 for _, s in rows_], weights=w))) for m in ("rms", "rms_debiased")}
    pooled[kind]["jitter"] = float(np.mean([s["jitter"] for _, s in rows_]))
    pooled[kind]["corr"] = float(np.median([s["corr"] for _, s in rows_]))
print("\npooled (knee and elbow flexion, all trials shown):")
for kind, s in pooled.items():
    print(f"  {kind:16s} RMS {s['rms']:5.1f}°  RMS-bias {s['rms_debiased']:5.1f}°  median corr {s['corr']:.2f}"
          f"  jitter {s['jitter']:.2f} deg/frame²")
trial, gt_res, gt_table = gt_runs[GT_TRIALS[-1] if not FULL else "3r"]

# %%
names = trial.gt_names
fig = Figure(figsize=(10, 5), layout="constrained")
axes = fig.subplots(2, 1, sharex=True)
n = slice(None, len(gt_res["raw"].times))
for ax, coord in zip(axes, ("knee_angle_r", "elbow_flex_r")):
    idx = [names.index(j) for j in GT_ANGLES[coord]]
    ok = trial.ok[n][:, idx].all(-1)
    t = gt_res["raw"].times
    ax.plot(t, np.where(ok, flexion(trial.gt[n], *idx), np.nan), color="k", lw=1.2, label="Qualisys joint centres")
    ax.plot(t, gt_res["raw"].coordinates[coord], color="0.6", lw=1, label="IK, raw Kinect")
    ax.plot(t, gt_res["refined"].coordinates[coord], color="C0", lw=1.4, label="IK, refined")
    ax.set_ylabel(f"{coord} (deg)")
axes[0].legend(fontsize=8)
axes[-1].set_xlabel("time (s)")
fig.savefig("opensim_gt.png", dpi=80)
display(Image(filename="opensim_gt.png"))

# %%
# Refined angles are smoother than raw ones against the same ground truth.
assert pooled["IK refined"]["jitter"] < pooled["IK raw"]["jitter"]
assert pooled["centres refined"]["jitter"] < pooled["centres raw"]["jitter"]
