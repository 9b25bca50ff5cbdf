"""A Kinect v1 error model fitted to real residuals, and whether the synthetic benchmark predicts the real one.

Data: the lifting pairs of `benchmarks/real_gt.py` (Kinect v1 SDK skeletons and marker joint
centres of the same trials; `real_gt.load_trials` aligns them). The residual is `raw − target` at
the 12 scored joints (shoulders, elbows, wrists, hips, knees, ankles) on valid joint-frames, where
`target` is the ground truth plus the cross-fitted per-joint offsets (a constant in the camera frame
and one in a body frame: those parts of the Kinect's joint offset are already absorbed). Every
statistic that compares the Kinect with the ground truth uses only the trials whose alignment is
good (`lag_corr ≥ 0.8`: 2u, 3l, 3r, 3u, 3w; subject 1's trials have 0.40–0.72, where a residual is
as much misalignment as Kinect error; their numbers are printed beside, never fitted). The
alignment-free statistics (bone lengths) also use the Kinect-only files.

Statistics (the same functions run on the real pairs and on synthetic corruptions, so the two are
compared with one estimator):

- **Gross failures**: joint-frames with an error > 100 mm (`real_gt.GROSS_M`), per joint and per
  group (arms: shoulders, elbows, wrists; legs: hips, knees, ankles).
- **Failure runs**: consecutive gross frames of one joint, gaps of ≤ 2 clean frames merged (an error
  hovering around 100 mm would otherwise split one failure into flickers); invalid frames end a run.
  Their length distribution (frames), by run and by joint-frame.
- **Failure kinds**, per gross joint-frame, the first that applies: *collapse* (the reading lies
  within 100 mm of the mirror partner's reading while the two targets are > 200 mm apart); *swap*
  (closer to the partner's target than to its own by > 50 mm, `real_gt`'s rule); *near the body*
  (within 150 mm of the Kinect's own torso axis, HipCenter–ShoulderCenter, while the target is
  > 250 mm from it); *frozen* (its run, ≥ 3 frames, moves < 25 % of the target's path, which is
  ≥ 100 mm); *rotated* (the bone to its Kinect parent keeps its clean-frame median length within
  50 mm: the limb is misplaced as a whole, bone lengths kept); *displaced* (the rest: bone broken).
- **True swaps**: fraction of joint-frames (partner valid) closer to the partner's target by > 50 mm.
- **Jitter** on non-gross joint-frames (residual minus its mean per joint and trial): per-axis std
  (camera axes: x lateral, y vertical, z depth); the pooled autocorrelation at lags 1–10 and the
  AR(1)+white model of `synth.NoiseModel` fitted to it (`jitter_tau`, `jitter_white`, least squares
  over a grid, analytic autocorrelation, with the high-pass ratio below as a second target); the
  high-pass part (residual minus its centred 7-frame moving average, windows entirely clean: what a
  smoother can remove) and its autocorrelation; the spectrum (Welch, 64-frame segments) as the
  fraction of variance per band.
- **Pose-dependent offsets**: what is left after the constant and body-frame offsets, regressed on
  the direction of the joint's limb segment (upper arm for shoulder and elbow, forearm for wrist,
  thigh for hip and knee, shank for ankle; ridge 1.0), fitted on one fold of `real_gt`'s 4 s blocks
  and scored on the other: the cross-validated R², the rms before and after, and the largest
  correlation of a residual axis with a direction axis.
- **Bone-length breathing**: std and CV of the Kinect's limb bone lengths on frames where both ends
  are non-gross (paired trials) and on all frames of every Kinect file (alignment-free); and the
  length error against the target's bone as a function of |cos θ| to the optical axis (the
  breathing of `NoiseModel`: `L · |cos θ| · (mean + σ s(t))`).

The preset `synth.KINECT_V1_REAL` was set from these numbers (its docstring gives each source), its
failure rates calibrated on `synth.demo_motion` placed at the real mean depth so that the same
estimator returns the real gross rates. The script prints the fitted values beside the preset's,
and every statistic of the preset's corruption of `demo_motion` beside the real one.

**Does the synthetic benchmark predict the real one?** The ratio to raw of the MPJPE of
`RefineConfig()`, the same without the swap repair's facing pass (`no-facing`),
`RefineConfig(swaps=False)`, `RefineConfig(swaps=False, fill=False)`, `RefineConfig.paper()` and
the Butterworth 6 Hz filter: on the real pairs (all trials, as
`real_gt.py` scores them, read from `benchmarks/results/real_gt.json` where it exists and has the
method, else computed with `real_gt.run_methods`/`score`; and on the good-alignment trials only),
beside the same on motion-capture segments (`accuracy.load_segments`, `../shared/data/mocap`)
corrupted with `kinect_v1_real`, and with the old presets `moderate` and `failures` for contrast;
`kinect_v1_real+turned` adds a person turned away read mirrored (`turned_away_heading = 100`, as the
real Kinect v1 does; the preset itself was fitted on trials where nobody turns).
The mocap clips are read onto Kinect v2's 21 joints; here they are mapped onto Kinect v1's 20
(HipCenter = SpineBase, Spine = SpineMid, ShoulderCenter = SpineShoulder, Neck dropped, the rest by
name), so that both sides run on the `kinect_v1` topology and are scored on the same 12 joints
(all 20 joints in a second column). The motions differ: the real trials are lifting (squats with a
box, the box occluding the legs), the mocap clips walking, kicks, punches, waves.

Run: `python benchmarks/kinect_error_model.py [--quick] [--stride K] [--max-segments N]
[--set mocap|mocap_extra] [--presets NAME ... | NAME+turned] [--no-benchmark]`; writes `benchmarks/results/kinect_error_model.md`
and `.json` (`--quick`: the three 120-frame quick segments; the real side then, where it must be
computed, only on the good-alignment trials).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import skeljax
from skeljax import RefineConfig, ViterbiSwaps, baselines, synth
from skeljax._topology import get_topology

import accuracy  # noqa: E402
import real_gt  # noqa: E402
from accuracy import DEFAULT_DATA, versions, write_results  # noqa: E402

GOOD_CORR = 0.8
GROSS_M = real_gt.GROSS_M
MERGE_GAP = 2
HP_WINDOW = 7
GT_NAMES = list(real_gt.GT_JOINTS)  # Lsh, Leb, Lw, Lhip, Lknee, Lank, Rsh, ...
KINECT_NAMES = [real_gt.GT_JOINTS[n] for n in GT_NAMES]
GROUPS = {"arms": [i for i, n in enumerate(GT_NAMES) if n[1:] in ("sh", "eb", "w")],
          "legs": [i for i, n in enumerate(GT_NAMES) if n[1:] in ("hip", "knee", "ank")]}
PARTNER = real_gt.PARTNER
# The joint's limb segment (for the pose-dependent offsets), as (from, to) among the 12.
SEGMENT = {"sh": ("sh", "eb"), "eb": ("sh", "eb"), "w": ("eb", "w"), "hip": ("hip", "knee"),
           "knee": ("hip", "knee"), "ank": ("knee", "ank")}
LIMB_BONES = (("Lsh", "Leb"), ("Leb", "Lw"), ("Rsh", "Reb"), ("Reb", "Rw"), ("Lhip", "Lknee"),
              ("Lknee", "Lank"), ("Rhip", "Rknee"), ("Rknee", "Rank"))
RUN_BINS = ((1, 1), (2, 4), (5, 15), (16, 60), (61, 10**9))
BANDS = ((0.0, 0.5), (0.5, 2.0), (2.0, 5.0), (5.0, 15.0))
V2_TO_V1 = {"HipCenter": "SpineBase", "Spine": "SpineMid", "ShoulderCenter": "SpineShoulder"}

KINECT_V1 = get_topology("kinect_v1")
KIDX = np.array([KINECT_V1.index[n] for n in KINECT_NAMES])
KPARENT = np.array([KINECT_V1.parents[k] for k in KIDX])  # Kinect parent of each scored joint


# ---------------------------------------------------------------------------------------
# Recordings: real trials and synthetic corruptions in one form
# ---------------------------------------------------------------------------------------

@dataclasses.dataclass
class Recording:
    """Kinect-like readings and the truth at the 12 scored joints of one recording."""

    name: str
    raw: np.ndarray  # [frames, 12, 3]
    target: np.ndarray  # [frames, 12, 3]
    ok: np.ndarray  # [frames, 12]
    full: np.ndarray  # [frames, 20, 3], the reading at every Kinect v1 joint
    fps: float
    fold: np.ndarray  # [frames] bool, the cross-validation folds (real_gt's 4 s blocks)

    @property
    def error(self) -> np.ndarray:
        return np.where(self.ok, np.linalg.norm(self.raw - self.target, axis=-1), np.nan)

    @property
    def gross(self) -> np.ndarray:
        with np.errstate(invalid="ignore"):
            return self.ok & (self.error > GROSS_M)

    @property
    def clean(self) -> np.ndarray:
        return self.ok & ~self.gross


def from_trial(t: real_gt.Trial) -> Recording:
    return Recording(t.name, t.raw, t.target, t.ok, np.asarray(t.clip.positions, float), float(t.clip.fps), t.fold)


def to_kinect_v1(clip: skeljax.Clip) -> skeljax.Clip:
    """A `kinect_v2_21` clip on Kinect v1's 20 joints (module docstring)."""
    idx = clip.topology.index
    cols = [idx[V2_TO_V1.get(n, n)] for n in KINECT_V1.joints]
    return skeljax.Clip(positions=np.asarray(clip.positions)[:, cols], topology=KINECT_V1, fps=clip.fps,
                        states=np.asarray(clip.states)[:, cols], source=clip.source)


def from_synthetic(name: str, clean: skeljax.Clip, noisy: skeljax.Clip) -> Recording:
    """A recording of a clean clip and its corruption (any topology with the Kinect joint names)."""
    topo = clean.topology
    names = [V2_TO_V1.get(n, n) if topo.name == "kinect_v1" else n for n in KINECT_NAMES]
    cols = [topo.index[n] for n in names]
    raw = np.asarray(noisy.positions, float)
    full = raw if topo.name == "kinect_v1" else to_kinect_v1(noisy).positions
    n = clean.n_frames
    fold = np.floor(np.arange(n) / clean.fps / real_gt.BLOCK_S).astype(int) % 2 == 0
    return Recording(name, raw[:, cols], np.asarray(clean.positions, float)[:, cols],
                     np.isfinite(raw[:, cols]).all(-1), np.asarray(full, float), float(clean.fps), fold)


# ---------------------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------------------

def runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """`(start, stop)` of the runs of True in a 1-d bool array."""
    m = np.concatenate([[False], np.asarray(mask, bool), [False]])
    e = np.flatnonzero(m[1:] != m[:-1])
    return list(zip(e[0::2].tolist(), e[1::2].tolist()))


def merged_runs(gross: np.ndarray, ok: np.ndarray, gap: int = MERGE_GAP) -> list[tuple[int, int]]:
    """Runs of `gross` (1-d) with gaps of ≤ `gap` valid frames merged; an invalid frame ends a run."""
    out: list[list[int]] = []
    for a, b in runs(gross):
        if out and a - out[-1][1] <= gap and ok[out[-1][1]:a].all():
            out[-1][1] = b
        else:
            out.append([a, b])
    return [(a, b) for a, b in out]


def highpass(x: np.ndarray, valid: np.ndarray, k: int = HP_WINDOW) -> tuple[np.ndarray, np.ndarray]:
    """`x [frames, ...]` minus its centred k-frame moving average, where the whole window is valid."""
    n, h = x.shape[0], k // 2
    out = np.full(x.shape, np.nan)
    ok = np.zeros(n, bool)
    if n < k:
        return out, ok
    xs = np.where(valid.reshape((-1,) + (1,) * (x.ndim - 1)), x, 0.0)
    cs = np.concatenate([np.zeros((1,) + x.shape[1:]), np.cumsum(xs, 0)])
    cv = np.concatenate([[0], np.cumsum(valid)])
    i = np.arange(h, n - h)
    full = cv[i + h + 1] - cv[i - h] == k
    i = i[full]
    out[i] = x[i] - (cs[i + h + 1] - cs[i - h]) / k
    ok[i] = True
    return out, ok


class ACF:
    """Pooled autocorrelation over many series with gaps (each series de-meaned by the caller)."""

    def __init__(self, maxlag: int):
        self.num = np.zeros(maxlag + 1)
        self.cnt = np.zeros(maxlag + 1)

    def add(self, x: np.ndarray, valid: np.ndarray):
        for k in range(len(self.num)):
            m = valid[:len(valid) - k] & valid[k:]
            self.num[k] += float(np.sum(x[:len(x) - k][m] * x[k:][m]))
            self.cnt[k] += int(m.sum())

    def value(self) -> np.ndarray:
        c = self.num / np.maximum(self.cnt, 1)
        return c / c[0] if c[0] > 0 else c


def _fraction(num, den) -> float:
    return float(num) / float(den) if den else float("nan")


# ---------------------------------------------------------------------------------------
# Statistics
# ---------------------------------------------------------------------------------------

def gross_stats(recs: list[Recording]) -> dict:
    out = {"per_group": {}, "per_joint": {}, "per_recording": {}}
    for g, js in GROUPS.items():
        out["per_group"][g] = _fraction(sum(r.gross[:, js].sum() for r in recs), sum(r.ok[:, js].sum() for r in recs))
    for j, n in enumerate(GT_NAMES):
        out["per_joint"][n] = _fraction(sum(r.gross[:, j].sum() for r in recs), sum(r.ok[:, j].sum() for r in recs))
    for r in recs:
        out["per_recording"][r.name] = {g: _fraction(r.gross[:, js].sum(), r.ok[:, js].sum()) for g, js in GROUPS.items()}
    out["all"] = _fraction(sum(r.gross.sum() for r in recs), sum(r.ok.sum() for r in recs))
    return out


def _all_runs(rec: Recording, j: int) -> list[tuple[int, int]]:
    return merged_runs(rec.gross[:, j], rec.ok[:, j])


def run_stats(recs: list[Recording]) -> dict:
    out = {}
    for g, js in GROUPS.items():
        lengths, peaks = [], []
        for r in recs:
            e = r.error
            for j in js:
                for a, b in _all_runs(r, j):
                    lengths.append(b - a)
                    peaks.append(float(np.nanmax(e[a:b, j])))
        n = np.array(lengths)
        if not n.size:
            out[g] = {"runs": 0}
            continue
        bins = {}
        for lo, hi in RUN_BINS:
            m = (n >= lo) & (n <= hi)
            key = f"{lo}" if lo == hi else (f"{lo}-{hi}" if hi < 10**9 else f">{lo - 1}")
            bins[key] = {"runs": _fraction(m.sum(), n.size), "joint_frames": _fraction(n[m].sum(), n.sum())}
        out[g] = {
            "runs": int(n.size), "joint_frames": int(n.sum()),
            "median": float(np.median(n)), "p90": float(np.percentile(n, 90)), "max": int(n.max()),
            "frame_weighted_median": float(np.median(np.repeat(n, n))),
            "median_peak_mm": 1e3 * float(np.median(peaks)),
            "bins": bins,
        }
    return out


KINDS = ("collapse", "swap", "near body", "frozen", "rotated", "displaced")


def kind_labels(rec: Recording) -> np.ndarray:
    """int `[frames, 12]`: the failure kind (index into `KINDS`) of every gross joint-frame, −1 elsewhere."""
    raw, tgt, ok, gross = rec.raw, rec.target, rec.ok, rec.gross
    err = rec.error
    n = raw.shape[0]
    lab = np.full(ok.shape, -1, np.int8)
    a, b = rec.full[:, KINECT_V1.index["HipCenter"]], rec.full[:, KINECT_V1.index["ShoulderCenter"]]

    def axis_distance(x):
        ab = b - a
        u = np.clip(np.sum((x - a) * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-12), 0, 1)
        return np.linalg.norm(x - (a + u[:, None] * ab), axis=-1)

    for j in range(12):
        if not gross[:, j].any():
            continue
        p = PARTNER[j]
        with np.errstate(invalid="ignore"):
            mirror = np.linalg.norm(raw[:, j] - tgt[:, p], axis=-1)
            d_raw = np.linalg.norm(raw[:, j] - raw[:, p], axis=-1)
            d_tgt = np.linalg.norm(tgt[:, j] - tgt[:, p], axis=-1)
            collapse = ok[:, p] & (d_raw < 0.10) & (d_tgt > 0.20)
            swap = ok[:, p] & (err[:, j] - mirror > 0.05)
            body = (axis_distance(raw[:, j]) < 0.15) & (axis_distance(tgt[:, j]) > 0.25)
            bone = np.linalg.norm(raw[:, j] - rec.full[:, KPARENT[j]], axis=-1)
        clean = rec.clean[:, j] & np.isfinite(bone)
        median = np.median(bone[clean]) if clean.sum() > 10 else np.nan
        with np.errstate(invalid="ignore"):
            kept = np.abs(bone - median) < 0.05
        frozen = np.zeros(n, bool)
        for s, e in _all_runs(rec, j):
            if e - s >= 3:
                path_raw = np.linalg.norm(np.diff(raw[s:e, j], axis=0), axis=-1).sum()
                path_tgt = np.linalg.norm(np.diff(tgt[s:e, j], axis=0), axis=-1).sum()
                frozen[s:e] = path_tgt >= 0.10 and path_raw < 0.25 * path_tgt
        kind = np.select([collapse, swap, body, frozen, kept], [0, 1, 2, 3, 4], 5)
        lab[gross[:, j], j] = kind[gross[:, j]]
    return lab


def kind_stats(recs: list[Recording]) -> dict:
    out = {}
    labels = [kind_labels(r) for r in recs]
    for g, js in GROUPS.items():
        lab = np.concatenate([lb[:, js].ravel() for lb in labels])
        lab = lab[lab >= 0]
        res = np.concatenate([(r.raw - r.target)[:, js][r.gross[:, js]] for r in recs])
        row = {k: _fraction((lab == i).sum(), lab.size) for i, k in enumerate(KINDS)}
        row["gross_joint_frames"] = int(lab.size)
        if res.size:
            e = np.linalg.norm(res, axis=-1)
            row["mostly_depth"] = _fraction((np.abs(res[:, 2]) > 0.8 * e).sum(), e.size)
            row["depth_towards_camera"] = _fraction((res[:, 2] < 0).sum(), e.size)
        out[g] = row
    return out


def swap_stats(recs: list[Recording]) -> dict:
    out = {}
    for g, js in GROUPS.items():
        num = den = 0
        for r in recs:
            true = real_gt.closer_to_partner(r.raw, r.target, r.ok)
            v = r.ok & r.ok[:, PARTNER]
            num += int((true & v)[:, js].sum())
            den += int(v[:, js].sum())
        out[g] = _fraction(num, den)
    return out


def ar1_white_fit(acf: np.ndarray, hp_ratio: float, fps: float = 30.0) -> dict:
    """`jitter_tau`, `jitter_white` of `NoiseModel` (lag-k correlation `(1 − white) φ^k`, φ =
    exp(−1 / (fps τ))) fitted to an autocorrelation at lags 1… and to the ratio of the high-passed
    std to the std (weight 0.1), by a grid; analytic, no simulation."""
    k = np.arange(1, len(acf))
    c = -np.ones(HP_WINDOW) / HP_WINDOW
    c[HP_WINDOW // 2] += 1
    lags = np.subtract.outer(np.arange(HP_WINDOW), np.arange(HP_WINDOW))
    best = None
    for tau in np.arange(0.05, 1.5, 0.01):
        phi = math.exp(-1.0 / (fps * tau))
        for white in np.arange(0.0, 0.61, 0.01):
            model = (1 - white) * phi**k
            rho = lambda lag: np.where(lag == 0, 1.0, (1 - white) * phi ** np.abs(lag))  # noqa: E731
            hp_var = float(c @ rho(lags) @ c)
            hp_acf = [float(c @ rho(lags + s) @ c) / hp_var for s in (1, 2, 3)]
            cost = float(np.mean((model - acf[1:]) ** 2)) + 0.1 * (math.sqrt(hp_var) / hp_ratio - 1) ** 2
            if best is None or cost < best["cost"]:
                best = {"cost": cost, "tau_s": round(float(tau), 2), "white": round(float(white), 2), "phi": phi,
                        "acf_model": model.tolist(), "hp_ratio_model": math.sqrt(hp_var), "hp_acf_model": hp_acf}
    return best


def jitter_stats(recs: list[Recording], fit: bool = True) -> dict:
    """Per-axis residual statistics on non-gross joint-frames (module docstring)."""
    tot, hps, depth = [], [], []
    per_joint_tot = {n: [] for n in GT_NAMES}
    per_joint_hp = {n: [] for n in GT_NAMES}
    acf_tot = [ACF(10) for _ in range(3)]
    acf_hp = [ACF(3) for _ in range(3)]
    psd_sum, psd_w, freqs = None, 0.0, None
    from scipy.signal import welch

    for r in recs:
        res = r.raw - r.target
        clean = r.clean
        for j, n in enumerate(GT_NAMES):
            m = clean[:, j]
            if m.sum() < 50:
                continue
            x = np.where(m[:, None], res[:, j] - res[m, j].mean(0), 0.0)
            tot.append(x[m])
            depth.append(r.raw[m, j, 2])
            per_joint_tot[n].append(x[m])
            h, v = highpass(res[:, j], m)
            hps.append(h[v])
            per_joint_hp[n].append(h[v])
            for a in range(3):
                acf_tot[a].add(x[:, a], m)
                acf_hp[a].add(np.nan_to_num(h[:, a]), v)
            for s, e in runs(m):
                if e - s >= 64:
                    f, p = welch(x[s:e], fs=r.fps, nperseg=64, axis=0)
                    psd_sum = p * (e - s) if psd_sum is None else psd_sum + p * (e - s)
                    psd_w += e - s
                    freqs = f
    tot, hps = np.concatenate(tot), np.concatenate(hps)
    std, hp_std = tot.std(0), hps.std(0)
    # Correlation of the two ends of each limb bone (non-gross, de-meaned), mean over bones and axes.
    adjacent = []
    for a, b in LIMB_BONES:
        i, k = GT_NAMES.index(a), GT_NAMES.index(b)
        num = np.zeros(3)
        den_i = np.zeros(3)
        den_k = np.zeros(3)
        for r in recs:
            m = r.clean[:, i] & r.clean[:, k]
            if m.sum() < 50:
                continue
            res = r.raw - r.target
            xi = res[m, i] - res[m, i].mean(0)
            xk = res[m, k] - res[m, k].mean(0)
            num += (xi * xk).sum(0)
            den_i += (xi * xi).sum(0)
            den_k += (xk * xk).sum(0)
        if den_i.all():
            adjacent.append(num / np.sqrt(den_i * den_k))
    out = {
        "joint_frames": int(tot.shape[0]),
        "std_mm": (1e3 * std).tolist(),
        "hp_std_mm": (1e3 * hp_std).tolist(),
        "hp_ratio": (hp_std / std).tolist(),
        "rms_3d_mm": 1e3 * float(np.sqrt((tot**2).sum(1).mean())),
        "adjacent_corr": float(np.mean(adjacent)) if adjacent else float("nan"),
        "adjacent_corr_xyz": np.mean(adjacent, axis=0).tolist() if adjacent else None,
        "acf": [a.value().tolist() for a in acf_tot],
        "hp_acf": [a.value().tolist() for a in acf_hp],
        "lateral_ratio": float(std[0] / std[2]),
        "vertical_ratio": float(std[1] / std[2]),
        "mean_depth_m": float(np.mean(np.concatenate(depth))),
        "mean_depth_sq_m2": float(np.mean(np.concatenate(depth) ** 2)),
        "per_joint": {n: {"std_mm": (1e3 * np.concatenate(v).std(0)).tolist(),
                          "rms_3d_mm": 1e3 * float(np.sqrt((np.concatenate(v) ** 2).sum(1).mean())),
                          "hp_rms_3d_mm": 1e3 * float(np.sqrt((np.concatenate(per_joint_hp[n]) ** 2).sum(1).mean()))}
                      for n, v in per_joint_tot.items() if v},
    }
    if psd_sum is not None:
        psd = psd_sum / psd_w
        df = freqs[1] - freqs[0]
        total = psd.sum(0) * df
        out["spectrum_bands"] = {f"{lo:g}-{hi:g} Hz": ((psd[(freqs >= lo) & (freqs < hi)].sum(0) * df) / total).tolist()
                                 for lo, hi in BANDS}
    mean_acf = np.mean([a.value() for a in acf_tot], axis=0)
    out["acf_mean"] = mean_acf.tolist()
    if fit:
        out["ar1_fit"] = ar1_white_fit(mean_acf, float(np.mean(hp_std / std)))
    return out


def pose_stats(recs: list[Recording]) -> dict:
    out = {}
    for j, n in enumerate(GT_NAMES):
        side = n[0]
        a, b = (GT_NAMES.index(side + s) for s in SEGMENT[n[1:]])
        ys, ps, corr = [], [], []
        for r in recs:
            m = r.clean[:, j] & r.ok[:, a] & r.ok[:, b]
            if m.sum() < 200:
                continue
            u = r.target[m, b] - r.target[m, a]
            u /= np.linalg.norm(u, axis=-1, keepdims=True)
            y = (r.raw - r.target)[m, j]
            y = y - y.mean(0)
            x = np.c_[np.ones(m.sum()), u - u.mean(0)]
            fold = r.fold[m]
            pred = np.zeros_like(y)
            for tr in (fold, ~fold):
                if tr.sum() < 50 or (~tr).sum() < 1:
                    continue
                coef = np.linalg.solve(x[tr].T @ x[tr] + np.diag([0.0, 1.0, 1.0, 1.0]), x[tr].T @ y[tr])
                pred[~tr] = x[~tr] @ coef
            ys.append(y)
            ps.append(pred)
            with np.errstate(invalid="ignore", divide="ignore"):
                corr.append([[np.corrcoef(y[:, k], u[:, l])[0, 1] for l in range(3)] for k in range(3)])
        if not ys:
            continue
        y, p = np.concatenate(ys), np.concatenate(ps)
        c = np.nanmean(np.array(corr), axis=0)
        out[n] = {"r2_cv": 1 - float(((y - p) ** 2).sum() / (y**2).sum()),
                  "rms_mm": 1e3 * float(np.sqrt((y**2).sum(1).mean())),
                  "rms_after_mm": 1e3 * float(np.sqrt(((y - p) ** 2).sum(1).mean())),
                  "max_abs_corr": float(np.nanmax(np.abs(c))), "corr": c.tolist()}
    return out


def breathing_stats(recs: list[Recording], kinect_only: list[skeljax.Clip] = ()) -> dict:
    """Limb bone lengths of the Kinect: std / CV per bone on non-gross frames, and the length error
    against the target's bone as a function of |cos θ| to the optical axis."""
    out = {"bones": {}}
    err, cz, lz = [], [], []
    for a, b in LIMB_BONES:
        i, j = GT_NAMES.index(a), GT_NAMES.index(b)
        stds, cvs = [], []
        for r in recs:
            m = r.clean[:, i] & r.clean[:, j]
            if m.sum() < 100:
                continue
            length = np.linalg.norm(r.raw[m, j] - r.raw[m, i], axis=-1)
            stds.append(length.std())
            cvs.append(length.std() / length.mean())
            v = r.target[m, j] - r.target[m, i]
            lt = np.linalg.norm(v, axis=-1)
            e = length - lt
            err.append(e - np.median(e))
            cz.append(np.abs(v[:, 2]) / lt)
            lz.append(np.abs(v[:, 2]))
        if stds:
            out["bones"][f"{a}-{b}"] = {"std_mm": 1e3 * float(np.median(stds)), "cv": float(np.median(cvs))}
    if err:
        e, c, x = map(np.concatenate, (err, cz, lz))
        slope = np.linalg.lstsq(np.c_[np.ones_like(x), x], e, rcond=None)[0]
        out["length_error_vs_cos"] = {
            f"{lo:g}-{hi:g}": {"n": int(((c >= lo) & (c < hi)).sum()),
                                "mean_mm": 1e3 * float(e[(c >= lo) & (c < hi)].mean()),
                                "std_mm": 1e3 * float(e[(c >= lo) & (c < hi)].std()),
                                "mean_l_cos_m": float(x[(c >= lo) & (c < hi)].mean())}
            for lo, hi in ((0, 0.2), (0.2, 0.4), (0.4, 0.6), (0.6, 0.8), (0.8, 1.01)) if ((c >= lo) & (c < hi)).sum() > 30}
        out["slope_vs_l_cos"] = float(slope[1])  # ≈ NoiseModel.breathing_mean
        rows = list(out["length_error_vs_cos"].values())
        lo, hi = rows[0], rows[-1]
        excess = max(hi["std_mm"] ** 2 - lo["std_mm"] ** 2, 0.0)
        # ≈ NoiseModel.breathing_sigma: the std that grows with L |cos θ| beyond the |cos θ| ≈ 0 level.
        out["sigma_from_cos"] = 1e-3 * math.sqrt(excess) / max(hi["mean_l_cos_m"] - lo["mean_l_cos_m"], 1e-9)
    if kinect_only:
        rows = {}
        for a, b in LIMB_BONES:
            ka, kb = KINECT_V1.index[real_gt.GT_JOINTS[a]], KINECT_V1.index[real_gt.GT_JOINTS[b]]
            cvs = []
            for clip in kinect_only:
                x = np.asarray(clip.positions, float)
                length = np.linalg.norm(x[:, kb] - x[:, ka], axis=-1)
                length = length[np.isfinite(length)]
                cvs.append((length.std(), length.std() / length.mean()))
            rows[f"{a}-{b}"] = {"std_mm": 1e3 * float(np.median([s for s, _ in cvs])), "cv": float(np.median([c for _, c in cvs]))}
        out["all_frames_all_files"] = rows
    return out


def all_stats(recs: list[Recording], kinect_only=(), fit: bool = True) -> dict:
    return {"gross": gross_stats(recs), "runs": run_stats(recs), "kinds": kind_stats(recs),
            "true_swaps": swap_stats(recs), "jitter": jitter_stats(recs, fit), "pose": pose_stats(recs),
            "breathing": breathing_stats(recs, kinect_only)}


# ---------------------------------------------------------------------------------------
# The preset: fitted values and calibration
# ---------------------------------------------------------------------------------------

ROLE_OF = {"sh": "shoulder", "eb": "elbow", "w": "wrist", "hip": "hip", "knee": "knee", "ank": "ankle"}


def fitted_parameters(real: dict) -> dict:
    """The `NoiseModel` numbers that follow directly from the real statistics (no simulation)."""
    j = real["jitter"]
    lat, vert = j["lateral_ratio"], j["vertical_ratio"]
    norm = math.sqrt(lat**2 + vert**2 + 1.0)
    # Per role: the 3-D rms of the non-gross residual → its depth-axis std at the mean z².
    role_rms = {}
    for n, row in j["per_joint"].items():
        role_rms.setdefault(ROLE_OF[n[1:]], []).append(row["rms_3d_mm"])
    role_sigma_z = {k: 1e-3 * float(np.mean(v)) / norm for k, v in role_rms.items()}
    base = role_sigma_z["hip"]
    return {
        "jitter_sigma": base / j["mean_depth_sq_m2"],
        "jitter_lateral": lat,
        "jitter_vertical": vert,
        "jitter_tau": j["ar1_fit"]["tau_s"],
        "jitter_white": j["ar1_fit"]["white"],
        "jitter_parent_corr": j["adjacent_corr"],
        "role_factor": {k: v / base for k, v in role_sigma_z.items()},
        "breathing_mean": real["breathing"].get("slope_vs_l_cos"),
        "breathing_sigma": real["breathing"].get("sigma_from_cos"),
        "mean_depth_m": j["mean_depth_m"],
    }


def demo_recordings(model, seconds: float = 60.0, seeds=tuple(range(6)), distance: float = 2.4) -> list[Recording]:
    """`demo_motion` placed at `distance` and corrupted with `model`, one recording per seed."""
    out = []
    for s in seeds:
        clean = synth.place_in_camera(synth.demo_motion(seconds=seconds, fps=30.0, seed=s), distance=distance)
        out.append(from_synthetic(f"demo seed {s}", clean, synth.corrupt(clean, model, seed=s).clip))
    return out


def calibrate_rates(real: dict, model: synth.NoiseModel, distance: float, iterations: int = 8) -> dict:
    """The rotation rates of arms and legs that give the real gross rates on `demo_motion` (log-bisection)."""
    target = real["gross"]["per_group"]
    out = {}
    for group, field in (("arms", "rotate_arm_rate"), ("legs", "rotate_leg_rate")):
        lo, hi = 1e-3, 3.0
        for _ in range(iterations):
            mid = math.sqrt(lo * hi)
            recs = demo_recordings(dataclasses.replace(model, **{field: mid}), distance=distance)
            rate = gross_stats(recs)["per_group"][group]
            lo, hi = (mid, hi) if rate < target[group] else (lo, mid)
        out[field] = math.sqrt(lo * hi)
    return out


# ---------------------------------------------------------------------------------------
# Synthetic vs real benchmark
# ---------------------------------------------------------------------------------------

COMPARED = {  # row -> real_gt method name, config
    "skeljax default": ("skeljax default", "default", lambda: RefineConfig()),
    "skeljax no-facing": ("skeljax no-facing", "no-facing", lambda: RefineConfig(swaps=ViterbiSwaps(facing_weight=0.0))),
    "skeljax no-swaps": ("skeljax no-swaps", "no-swaps", lambda: RefineConfig(swaps=False)),
    "skeljax no-swaps-no-fill": ("skeljax no-swaps-no-fill", "no-swaps-no-fill",
                                 lambda: RefineConfig(swaps=False, fill=False)),
    "skeljax paper": ("skeljax paper", "paper", lambda: RefineConfig.paper()),
    "Butterworth 6 Hz": ("Butterworth 6 Hz", None, None),
}


def _div(a, b) -> float:
    return a / b if a is not None and b else float("nan")


def _pooled_ratio(per_trial: dict, frames: dict, names: list[str], method: str) -> float:
    num = sum(per_trial[method][t] * frames[t] for t in names)
    raw = sum(per_trial["raw"][t] * frames[t] for t in names)
    return num / raw if raw else float("nan")


def real_ratios(trials: list[real_gt.Trial], data: Path, json_path: Path, quick: bool, log=print) -> dict:
    """Ratio to raw of each compared method on the real pairs: all trials and good-alignment ones."""
    good = [t.name for t in trials if t.lag_corr >= GOOD_CORR]
    per_trial, frames, mpjpe, source, split = {}, {}, {}, {}, {}
    if json_path.exists():
        table = json.loads(json_path.read_text())
        methods = table.get("methods", {})
        for row, (name, _, _) in COMPARED.items():
            if name in methods and "raw" in methods:
                mpjpe[row] = methods[name]["mpjpe_mm"]
                per_trial[row] = methods[name]["per_trial_mm"]
                split[row] = (methods[name].get("gross_mm"), methods[name].get("clean_mm"))
                source[row] = str(json_path.name)
        if mpjpe:
            mpjpe["raw"] = methods["raw"]["mpjpe_mm"]
            per_trial["raw"] = methods["raw"]["per_trial_mm"]
            split["raw"] = (methods["raw"].get("gross_mm"), methods["raw"].get("clean_mm"))
            frames = {t: a["scored_joint_frames"] for t, a in table["alignment"].items()}
    missing = [row for row in COMPARED if row not in mpjpe]
    if missing:
        use = [t for t in trials if t.lag_corr >= GOOD_CORR] if quick else trials
        configs = [real_gt.parse_config(COMPARED[r][1]) for r in missing if COMPARED[r][1]]
        results = []
        for t in use:
            start = time.perf_counter()
            results.append(real_gt.run_methods(t, configs))
            log(f"real {t.name}: {time.perf_counter() - start:.0f} s", file=sys.stderr)
        table = real_gt.score(use, results, [n for n, _ in configs])
        for row in missing + ["raw"]:
            name = COMPARED[row][0] if row in COMPARED else "raw"
            if row == "raw" and "raw" in mpjpe:
                continue
            mpjpe[row] = table["methods"][name]["mpjpe_mm"]
            per_trial[row] = table["methods"][name]["per_trial_mm"]
            split[row] = (table["methods"][name]["gross_mm"], table["methods"][name]["clean_mm"])
            source[row] = "computed" + (" (good-alignment trials only)" if quick else "")
        if not frames:
            frames = {t: a["scored_joint_frames"] for t, a in table["alignment"].items()}
        elif set(frames) != set(table["alignment"]):
            log("warning: real_gt.json and the computed rows cover different trials", file=sys.stderr)
    out = {}
    everything = {t.name for t in trials}
    for row in COMPARED:
        names = [t for t in per_trial[row] if t in per_trial["raw"] and t in frames]
        good_names = [t for t in good if t in names]
        out[row] = {"mpjpe_mm": mpjpe[row],
                    "ratio_all": _pooled_ratio(per_trial, frames, names, row) if set(names) >= everything else float("nan"),
                    "ratio_good": _pooled_ratio(per_trial, frames, good_names, row), "source": source[row],
                    "trials": names, "gross_mm": split[row][0], "clean_mm": split[row][1],
                    "gross_ratio": _div(split[row][0], split["raw"][0]), "clean_ratio": _div(split[row][1], split["raw"][1])}
    good_raw = [t for t in good if t in per_trial["raw"] and t in frames]
    out["raw"] = {"gross_mm": split["raw"][0], "clean_mm": split["raw"][1],"mpjpe_good_mm": sum(per_trial["raw"][t] * frames[t] for t in good_raw) / sum(frames[t] for t in good_raw),
                  "mpjpe_mm": mpjpe["raw"], "trials": "all trials" if set(per_trial["raw"]) >= everything
                  else "r ≥ 0.8 trials"}
    return out


TURNED_AWAY = 100.0  # degrees: the Kinect v1 of the pairs reads a person turned beyond it mirrored (real_gt.py)


def turned_frames(trials: list[real_gt.Trial]) -> float:
    """Fraction of the real pairs' scored frames read mirrored by the markers (at least half of the
    frame's valid joints closer to their partner's target by > 50 mm; at least 6 valid)."""
    n = sum(int((t.ok.sum(1) >= 6).sum()) for t in trials)
    k = sum(int(((t.true_swap.sum(1) >= t.ok.sum(1) / 2) & (t.ok.sum(1) >= 6)).sum()) for t in trials)
    return k / max(n, 1)


def synthetic_ratios(segments, preset: str, seed0: int, log=print) -> dict:
    """Ratio to raw of each compared method on mocap segments mapped to Kinect v1 and corrupted;
    `NAME+turned`: the preset with `turned_away_heading = TURNED_AWAY` (a person turned away read
    mirrored)."""
    # 12-joint sum, count, 20-joint sum, count; 12-joint sums over raw error > 100 mm and ≤ 100 mm, counts
    sums = {m: [0.0, 0, 0.0, 0, 0.0, 0, 0.0, 0] for m in ["raw", *COMPARED]}
    name, _, variant = preset.partition("+")
    model = synth.noise_model(name)
    if variant == "turned":
        model = dataclasses.replace(model, turned_away_heading=TURNED_AWAY)
    elif variant:
        raise SystemExit(f"--presets: unknown variant {variant!r} of {name!r} (only NAME+turned)")
    start = time.perf_counter()
    turned, frames = 0, 0
    for i, seg in enumerate(segments):
        clean = to_kinect_v1(seg.clean)
        turned += int(np.sum(np.abs(np.degrees(synth.heading(clean))) > TURNED_AWAY))
        frames += clean.n_frames
        noisy = synth.corrupt(clean, model, seed=seed0 + i).clip
        outs = {"raw": np.asarray(noisy.positions, float)}
        for row, (_, _, make) in COMPARED.items():
            if make is None:
                outs[row] = baselines.butterworth(np.asarray(noisy.positions, float), noisy.fps, cutoff=6.0)
            else:
                outs[row] = np.asarray(accuracy.refine_padded(noisy, make()).positions, float)
        truth = np.asarray(clean.positions, float)
        gross = np.linalg.norm(outs["raw"] - truth, axis=-1)[:, KIDX] > GROSS_M
        for m, x in outs.items():
            e = np.linalg.norm(x - truth, axis=-1)
            e12 = e[:, KIDX]
            s = sums[m]
            s[0] += float(np.nansum(e12)); s[1] += int(np.isfinite(e12).sum())
            s[2] += float(np.nansum(e)); s[3] += int(np.isfinite(e).sum())
            s[4] += float(np.nansum(e12[gross])); s[5] += int(np.isfinite(e12[gross]).sum())
            s[6] += float(np.nansum(e12[~gross])); s[7] += int(np.isfinite(e12[~gross]).sum())
    log(f"synthetic {preset}: {len(segments)} segments, {time.perf_counter() - start:.0f} s", file=sys.stderr)
    raw = sums["raw"]
    out = {m: {"mpjpe_mm": 1e3 * s[0] / s[1], "ratio": (s[0] / s[1]) / (raw[0] / raw[1]),
               "ratio_20": (s[2] / s[3]) / (raw[2] / raw[3]),
               "gross_mm": 1e3 * s[4] / s[5] if s[5] else float("nan"), "clean_mm": 1e3 * s[6] / s[7],
               "gross_ratio": (s[4] / s[5]) / (raw[4] / raw[5]) if s[5] else float("nan"),
               "clean_ratio": (s[6] / s[7]) / (raw[6] / raw[7]), "gross_fraction": s[5] / s[1]} for m, s in sums.items()}
    out["turned_fraction"] = turned / max(frames, 1)
    return out


# ---------------------------------------------------------------------------------------
# Report
# ---------------------------------------------------------------------------------------

def _pct(x) -> str:
    return "–" if x is None or not np.isfinite(x) else f"{100 * x:.1f} %"


def _ratio(x) -> str:
    return "–" if x is None or not np.isfinite(x) else f"{x:.3f}"


def _mm(x) -> str:
    return "–" if x is None or not np.isfinite(x) else f"{x:.1f}"


def format_report(res: dict) -> str:
    real, poor, syn = res["real"], res.get("poor"), res["synthetic_demo"]
    cols = [("real (lag r ≥ 0.8)", real), ("synthetic kinect_v1_real on demo_motion", syn)]
    if poor:
        cols.append(("real, subject 1 (r < 0.8; not fitted)", poor))
    head = "| statistic | " + " | ".join(c for c, _ in cols) + " |"
    sep = "|---|" + "---:|" * len(cols)
    L = ["## Kinect v1 error statistics: real residuals vs the fitted preset", "",
         f"Real: trials {', '.join(res['good_trials'])} (alignment r ≥ {GOOD_CORR}); subject 1 "
         f"({', '.join(res['poor_trials'])}) beside for contrast. Synthetic: `demo_motion` 6 × 60 s (seeds 0–5) at "
         f"{res['synthetic_distance_m']:.2f} m (the real mean depth), `synth.corrupt(…, \"kinect_v1_real\", seed)`, "
         "the same estimators.", "", head, sep]

    def row(label, fn):
        L.append(f"| {label} | " + " | ".join(fn(s) for _, s in cols) + " |")

    for g in GROUPS:
        row(f"gross (> 100 mm) rate, {g}", lambda s, g=g: _pct(s["gross"]["per_group"][g]))
    for n in GT_NAMES:
        row(f"gross rate {n}", lambda s, n=n: _pct(s["gross"]["per_joint"][n]))
    for g in GROUPS:
        row(f"failure runs, {g}: count / median / p90 / max frames",
            lambda s, g=g: (f"{s['runs'][g]['runs']} / {s['runs'][g]['median']:.0f} / {s['runs'][g]['p90']:.0f} / "
                            f"{s['runs'][g]['max']}") if s["runs"][g]["runs"] else "–")
        row(f"failure runs, {g}: frame-weighted median frames",
            lambda s, g=g: f"{s['runs'][g]['frame_weighted_median']:.0f}" if s["runs"][g]["runs"] else "–")
        for b in [f"{lo}" if lo == hi else (f"{lo}-{hi}" if hi < 10**9 else f">{lo - 1}") for lo, hi in RUN_BINS]:
            row(f"  gross joint-frames in runs of {b} frames, {g}",
                lambda s, g=g, b=b: _pct(s["runs"][g]["bins"][b]["joint_frames"]) if s["runs"][g]["runs"] else "–")
    for g in GROUPS:
        for k in KINDS:
            row(f"kind {k}, {g} (of gross)", lambda s, g=g, k=k: _pct(s["kinds"][g][k]))
        row(f"gross residual mostly along depth, {g}", lambda s, g=g: _pct(s["kinds"][g].get("mostly_depth")))
    for g in GROUPS:
        row(f"true swaps (closer to partner's target by > 50 mm), {g}", lambda s, g=g: _pct(s["true_swaps"][g]))
    for a, axis in enumerate("xyz"):
        row(f"non-gross residual std {axis} mm", lambda s, a=a: _mm(s["jitter"]["std_mm"][a]))
    for a, axis in enumerate("xyz"):
        row(f"high-passed (− 7-frame mean) std {axis} mm", lambda s, a=a: _mm(s["jitter"]["hp_std_mm"][a]))
    row("non-gross residual 3-D rms mm", lambda s: _mm(s["jitter"]["rms_3d_mm"]))
    row("correlation of a limb bone's two ends (x, y, z)",
        lambda s: ", ".join(f"{v:.2f}" for v in s["jitter"]["adjacent_corr_xyz"]) if s["jitter"]["adjacent_corr_xyz"] else "–")
    row("autocorrelation lags 1, 2, 5, 10 (mean of axes)",
        lambda s: ", ".join(f"{s['jitter']['acf_mean'][k]:.2f}" for k in (1, 2, 5, 10)))
    row("high-passed autocorrelation lags 1, 2, 3 (z)",
        lambda s: ", ".join(f"{v:.2f}" for v in s["jitter"]["hp_acf"][2][1:]))
    if "spectrum_bands" in real["jitter"]:
        for band in real["jitter"]["spectrum_bands"]:
            row(f"variance in {band} (z)", lambda s, b=band: _pct(s["jitter"].get("spectrum_bands", {}).get(b, [None] * 3)[2]))
    for n in GT_NAMES:
        row(f"non-gross 3-D rms {n} mm (high-passed)",
            lambda s, n=n: (f"{s['jitter']['per_joint'][n]['rms_3d_mm']:.1f} ({s['jitter']['per_joint'][n]['hp_rms_3d_mm']:.1f})"
                            if n in s["jitter"]["per_joint"] else "–"))
    for n in GT_NAMES:
        row(f"limb-direction offset {n}: CV R² / rms before → after mm / max |corr|",
            lambda s, n=n: (f"{s['pose'][n]['r2_cv']:.2f} / {s['pose'][n]['rms_mm']:.0f} → {s['pose'][n]['rms_after_mm']:.0f}"
                            f" / {s['pose'][n]['max_abs_corr']:.2f}" if n in s["pose"] else "–"))
    for b in (f"{a}-{c}" for a, c in LIMB_BONES):
        row(f"bone {b}: length std mm (CV), non-gross frames",
            lambda s, b=b: (f"{s['breathing']['bones'][b]['std_mm']:.1f} ({100 * s['breathing']['bones'][b]['cv']:.1f} %)"
                            if b in s["breathing"]["bones"] else "–"))
    for k in real["breathing"].get("length_error_vs_cos", {}):
        row(f"bone-length error std mm at |cos θ| {k}",
            lambda s, k=k: _mm(s["breathing"].get("length_error_vs_cos", {}).get(k, {}).get("std_mm")))
    row("bone-length error slope on L·|cos θ| (≈ breathing_mean)", lambda s: f"{s['breathing'].get('slope_vs_l_cos', float('nan')):.3f}")
    if "all_frames_all_files" in real["breathing"]:
        L += ["", "Kinect limb bone lengths over all frames of all 12 lifting Kinect files (alignment-free, failures "
              "included): " + ", ".join(f"{b} {v['std_mm']:.0f} mm ({100 * v['cv']:.1f} %)"
                                        for b, v in real["breathing"]["all_frames_all_files"].items()) + "."]
    fit = res["fitted"]
    j = real["jitter"]
    L += ["", "## Fitted parameters and the preset", "",
          f"AR(1)+white fit to the non-gross residual's autocorrelation (lags 1–10: "
          + ", ".join(f"{v:.2f}" for v in j["acf_mean"][1:]) + f") and high-pass ratio {np.mean(j['hp_ratio']):.2f}: "
          f"τ = {j['ar1_fit']['tau_s']:.2f} s, white = {j['ar1_fit']['white']:.2f} (model lags: "
          + ", ".join(f"{v:.2f}" for v in j["ar1_fit"]["acf_model"]) + f"; high-pass ratio {j['ar1_fit']['hp_ratio_model']:.2f}).", "",
          "Direct estimates from the real statistics beside the preset's values; where mechanisms interact (the length "
          "factor removes part of the jitter along bones, the failures add to the tails) the preset's values were "
          "adjusted by simulation until the synthetic column of the table above matched the real one.", "",
          "| parameter | direct estimate from the real statistics | `synth.KINECT_V1_REAL` |", "|---|---:|---:|"]
    preset = res["preset"]
    for k in ("jitter_sigma", "jitter_lateral", "jitter_vertical", "jitter_tau", "jitter_white", "jitter_parent_corr",
              "breathing_mean",
              "breathing_sigma"):
        v = fit.get(k)
        L.append(f"| {k} | {v:.4g} | {preset[k]} |" if v is not None else f"| {k} | – | {preset[k]} |")
    pf = dict(preset["jitter_role_factor"])
    for role, v in fit["role_factor"].items():
        L.append(f"| role factor {role} | {v:.2f} | {pf.get(role)} |")
    for k, v in res.get("calibrated", {}).items():
        L.append(f"| {k} (calibrated on demo_motion) | {v:.3g} | {preset[k]} |")
    L.append(f"| jitter_length_factor (bone-length std matched by simulation) | | {preset['jitter_length_factor']} |")
    for k in ("rotate_angle", "limb_swap_rate", "limb_swap_frames", "rotate_arm_frames", "rotate_leg_frames", "outlier_rate", "swap_rate", "occlusion_rate"):
        L.append(f"| {k} | | {preset[k]} |")
    if "benchmark" in res:
        b = res["benchmark"]
        presets = list(b["synthetic"])
        L += ["", "## Does the synthetic benchmark predict the real one? (MPJPE / raw)", "",
              f"Real: {b['real_note']}. Synthetic: {b['synthetic_note']}", "",
              "| method | real, all trials | real, r ≥ 0.8 trials | " + " | ".join(f"synthetic {p}" for p in presets)
              + " | " + " | ".join(f"{p}, 20 joints" for p in presets) + " |",
              "|---|---:|---:|" + "---:|" * (2 * len(presets))]
        for m in COMPARED:
            r = b["real"][m]
            L.append(f"| {m} | {_ratio(r['ratio_all'])} | {_ratio(r['ratio_good'])} | "
                     + " | ".join(f"{b['synthetic'][p][m]['ratio']:.3f}" for p in presets) + " | "
                     + " | ".join(f"{b['synthetic'][p][m]['ratio_20']:.3f}" for p in presets) + " |")
        L.append(f"| raw MPJPE mm | {b['real']['raw']['mpjpe_mm']:.1f} ({b['real']['raw'].get('trials', '')}) | {b['real']['raw']['mpjpe_good_mm']:.1f} | "
                 + " | ".join(f"{b['synthetic'][p]['raw']['mpjpe_mm']:.1f}" for p in presets) + " | " + " | " * (len(presets) - 1) + " |")
        if "real_turned_fraction" in b:
            turned = next((b["synthetic"][p]["turned_fraction"] for p in presets if "turned_fraction" in b["synthetic"][p]), None)
            L += ["", f"Turned away: {100 * b['real_turned_fraction']:.1f} % of the real pairs' frames are read mirrored "
                  "(by the markers: at least half of a frame's joints closer to their partner's target by > 50 mm; all "
                  f"of them subject 1's). `NAME+turned` is the preset with `turned_away_heading = {TURNED_AWAY:g}`: "
                  "every frame of a segment turned beyond it is read mirrored"
                  + (f" ({100 * turned:.1f} % of the segments' frames)." if turned is not None else ".")]
        L += ["", "Split by the raw error (> 100 mm: the gross failures; ≤ 100 mm: the rest), MPJPE × raw there "
              "(real: all trials, as real_gt.py scores them):", "",
              "| method | real > 100 mm | real ≤ 100 mm | " + " | ".join(f"{p} > 100 mm | {p} ≤ 100 mm" for p in presets) + " |",
              "|---|---:|---:|" + "---:|---:|" * len(presets)]
        for m in COMPARED:
            r = b["real"][m]
            L.append(f"| {m} | {_ratio(r['gross_ratio'])} | {_ratio(r['clean_ratio'])} | "
                     + " | ".join(f"{_ratio(b['synthetic'][p][m]['gross_ratio'])} | {_ratio(b['synthetic'][p][m]['clean_ratio'])}"
                                  for p in presets) + " |")
        L.append(f"| raw mm | {_mm(b['real']['raw']['gross_mm'])} | {_mm(b['real']['raw']['clean_mm'])} | "
                 + " | ".join(f"{_mm(b['synthetic'][p]['raw']['gross_mm'])} | {_mm(b['synthetic'][p]['raw']['clean_mm'])}"
                              for p in presets) + " |")
        L.append("| raw joint-frames > 100 mm | | | " + " | ".join(f"{100 * b['synthetic'][p]['raw']['gross_fraction']:.1f} % | "
                                                                for p in presets) + " |")
        L += ["", "Order, best first (ties within 0.001 are listed as `=`):", ""]

        def order(key):
            ranked = sorted(COMPARED, key=key)
            text = ranked[0]
            for a, c in zip(ranked, ranked[1:]):
                text += (" = " if abs(key(c) - key(a)) < 0.001 else " < ") + c
            return text

        L.append(f"- real (all trials): {order(lambda m: b['real'][m]['ratio_all'])}")
        L.append(f"- real (r ≥ 0.8): {order(lambda m: b['real'][m]['ratio_good'])}")
        for p in presets:
            L.append(f"- synthetic {p}: {order(lambda m, p=p: b['synthetic'][p][m]['ratio'])}")
    return "\n".join(L) + "\n"


def run(data: Path = DEFAULT_DATA, quick: bool = False, benchmark: bool = True, stride: int = 1,
        max_segments: int | None = None, which: str = "mocap", presets=("kinect_v1_real", "moderate", "failures", "kinect_v1_real+turned"),
        real_json: Path | None = None, calibrate: bool = False, log=print) -> dict:
    t0 = time.perf_counter()
    trials = real_gt.load_trials(data)
    good = [t for t in trials if t.lag_corr >= GOOD_CORR]
    poor = [t for t in trials if t.lag_corr < GOOD_CORR]
    root = data / real_gt.LIFTING / "kinect"
    kinect_only = [real_gt.read_kinect(p) for p in sorted(root.glob("*.csv"))]
    real = all_stats([from_trial(t) for t in good], kinect_only)
    poor_stats = all_stats([from_trial(t) for t in poor], fit=False) if poor else None
    fitted = fitted_parameters(real)
    distance = round(fitted["mean_depth_m"], 2)
    preset = synth.KINECT_V1_REAL
    syn = all_stats(demo_recordings(preset, distance=distance))
    out = {"good_trials": [t.name for t in good], "poor_trials": [t.name for t in poor],
           "lag_correlation": {t.name: t.lag_corr for t in trials},
           "real": real, "poor": poor_stats, "synthetic_demo": syn, "synthetic_distance_m": distance,
           "fitted": fitted, "preset": dataclasses.asdict(preset)}
    if calibrate:
        out["calibrated"] = calibrate_rates(real, preset, distance)
    if benchmark:
        accuracy.enable_compilation_cache()
        json_path = real_json or Path(__file__).resolve().parent / "results" / "real_gt.json"
        ratios = real_ratios(trials, data, json_path, quick, log)
        segments = accuracy.load_segments(data, quick, which)[::stride][:max_segments]
        real_turned = turned_frames(trials)
        syn_b = {p: synthetic_ratios(segments, p, 7000 + 100 * i, log) for i, p in enumerate(presets)}
        sources = sorted({r["source"] for m, r in ratios.items() if m != "raw"})
        out["benchmark"] = {
            "real": ratios, "synthetic": syn_b, "real_turned_fraction": real_turned,
            "segments": [{"name": s.name, "frames": s.clean.n_frames} for s in segments],
            "real_note": f"MPJPE pooled over scored joint-frames, {len(trials)} trials (all) and the "
                         f"{len(good)} with r ≥ {GOOD_CORR}; source: {', '.join(sources)}",
            "synthetic_note": f"{len(segments)} `{which}` segments ({sum(s.clean.n_frames for s in segments)} frames at 30 Hz"
                              f"{', quick' if quick else ''}), mapped to Kinect v1 joints, seeds 7000 + 100·preset + segment; "
                              "MPJPE over the 12 scored joints (and all 20).",
        }
    out["versions"] = versions()
    out["wall_seconds"] = time.perf_counter() - t0
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", type=Path, default=DEFAULT_DATA)
    p.add_argument("--quick", action="store_true", help="the three 120-frame quick mocap segments")
    p.add_argument("--stride", type=int, default=1, help="every k-th mocap segment")
    p.add_argument("--max-segments", type=int, default=None)
    p.add_argument("--set", dest="which", default="mocap", choices=("mocap", "mocap_extra"))
    p.add_argument("--presets", nargs="+", default=["kinect_v1_real", "moderate", "failures", "kinect_v1_real+turned"],
                   help="noise presets of synth; NAME+turned: with turned_away_heading = 100 (a person turned away read mirrored)")
    p.add_argument("--real-json", type=Path, default=None, help="real_gt results (default benchmarks/results/real_gt.json)")
    p.add_argument("--no-benchmark", action="store_true", help="the statistics only")
    p.add_argument("--calibrate", action="store_true", help="re-run the rotation-rate calibration on demo_motion")
    p.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results")
    p.add_argument("--stem", default=None, help="output file stem (default kinect_error_model, kinect_error_model_quick with --quick)")
    a = p.parse_args(argv)
    a.stem = a.stem or ("kinect_error_model_quick" if a.quick else "kinect_error_model")
    res = run(a.data, a.quick, not a.no_benchmark, a.stride, a.max_segments, a.which, a.presets, a.real_json,
              a.calibrate)
    command = "python benchmarks/kinect_error_model.py " + " ".join(sys.argv[1:] if argv is None else argv)
    try:
        text = f"`{command}` ({res['wall_seconds']:.0f} s)\n\n" + format_report(res)
    except Exception:
        write_results(a.out, a.stem, "(report failed)", res)
        raise
    write_results(a.out, a.stem, text, res)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
