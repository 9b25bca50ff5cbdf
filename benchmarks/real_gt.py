"""Real Kinect recordings against marker ground truth: raw, filters and skeljax side by side.

Pairs: `../shared/data/real_gt/lifting_kinect_v1/` (Kinect v1 SDK skeletons and Qualisys joint
centres of the same lifting trials, three subjects; its README says what is known about them).
For each trial with both files:

1. **Ground truth cleaned.** The marker export has glitches (joint-frames metres away, a thigh
   segment that flies off, a 63 mm hip width): a joint-frame is kept where it lies within 1.8 m
   of the shoulders' midpoint, moves < 8 m/s, its upper arm and thigh (rigid in the export) are
   within 15 mm of their median length and its forearm and shank within 20 %; hips whose width
   is outside 0.12–0.45 m or varies by > 5 cm (5th–95th percentile) are dropped for the trial.
2. **Time lag** from frame-invariant distances of the arms (wrist–wrist, each wrist to both
   shoulders, elbow–elbow: the legs fail most while lifting): the pooled correlation of the
   de-meaned distance signals (so each weighs by how much it moves) over lags of ±20 s at
   1/60 s, refined to 1/600 s around the peak.
3. **One robust rigid transform** per trial (scale 1; Kabsch, iteratively re-weighted: residuals
   beyond 2.5 × their median get weight 0), marker frame → Kinect camera frame, fitted on the
   raw Kinect and the ground truth at the Kinect frames.
4. **Per-joint offsets**: a Kinect joint is not the anatomical joint centre; its offset is a
   constant in the camera frame plus a constant in a body frame (from the ground truth's
   shoulders and the vertical), 6 numbers per joint fitted by robust least squares on the raw
   Kinect of one fold of frames (alternating 4 s blocks) and applied to the other fold
   (cross-fitting: every scored joint-frame uses offsets fitted on frames it is not in), leaving
   out the raw readings that are their mirror partner's (> 50 mm closer to the partner's
   offset-free marker joint: subject 1 turns away and is read mirrored for seconds, and those
   readings pulled the offsets toward the mirror; up to 0.5.13 they were fitted too). Every
   method is scored against the same target, so no method is favoured.

Scored: mean joint error (MPJPE) of raw, the filters a user would pick (`skeljax.baselines`, their
defaults) and skeljax configurations (`--configs`), over the 12 joints with ground truth
(shoulders, elbows, wrists, hips, knees, ankles), per subject, per joint, on joint-frames with
and without gross raw error (> 100 mm), on those skeljax flags unreliable and those it swaps;
and the swap repair's precision (a repaired joint-frame counts as a true swap where the raw
reading is closer to the mirror partner's target than to its own by > 50 mm).

The alignment's own uncertainty: the lag's correlation; the offsets' fold-to-fold difference;
the raw error with offsets fitted in-fold against cross-fitted.

Run: `python benchmarks/real_gt.py [--configs default learned-prior swap-geometry no-swaps-no-fill paper FILE.toml '{"swaps": false}']
[--quick] [--stem NAME]`; presets: default, no-facing (the swap repair's facing pass off: 0.5.13's default),
learned-prior (`learned_prior = 0.05`), no-swaps, no-fill, no-swaps-no-fill, paper, swap-geometry (0.5.10's swap
repair). Writes `benchmarks/results/real_gt.md` and `.json` (stage ablations: `--stem real_gt_stages`).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import csv
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import skeljax
from skeljax import RefineConfig, ViterbiSwaps, baselines

from accuracy import DEFAULT_DATA, versions, write_results  # noqa: E402

LIFTING = "real_gt/lifting_kinect_v1"
# Marker joint centre -> Kinect v1 joint.
GT_JOINTS = {
    "Lsh": "ShoulderLeft", "Leb": "ElbowLeft", "Lw": "WristLeft", "Lhip": "HipLeft", "Lknee": "KneeLeft",
    "Lank": "AnkleLeft", "Rsh": "ShoulderRight", "Reb": "ElbowRight", "Rw": "WristRight", "Rhip": "HipRight",
    "Rknee": "KneeRight", "Rank": "AnkleRight",
}
SEGMENTS = (("Lsh", "Leb"), ("Leb", "Lw"), ("Rsh", "Reb"), ("Reb", "Rw"), ("Lhip", "Lknee"), ("Lknee", "Lank"),
            ("Rhip", "Rknee"), ("Rknee", "Rank"))
DISTANCES = (("Lw", "Rw"), ("Lw", "Lsh"), ("Rw", "Rsh"), ("Lw", "Rsh"), ("Rw", "Lsh"), ("Leb", "Reb"))
GROSS_M = 0.100
# Each scored joint's left/right partner among the 12 (all trials carry the same 12 joints).
PARTNER = [list(GT_JOINTS).index(("R" if n[0] == "L" else "L") + n[1:]) for n in GT_JOINTS]
SWAP_MARGIN = 0.05  # m: a reading this much closer to the partner's target than to its own is a true swap
BLOCK_S = 4.0
GT_RATE = 60.0

CONFIGS = {
    "default": lambda: RefineConfig(),
    "no-swaps": lambda: RefineConfig(swaps=False),
    "no-fill": lambda: RefineConfig(fill=False),
    "no-swaps-no-fill": lambda: RefineConfig(swaps=False, fill=False),
    "paper": lambda: RefineConfig.paper(),
    # The swap repair's bone-geometry cost as in 0.5.10 (it made real squats read as leg swaps).
    "swap-geometry": lambda: RefineConfig(swaps=ViterbiSwaps(bone_cap=9.0, facing_weight=0.0)),
    # The default without the facing pass (a person turned away read mirrored; 0.5.13's default).
    "no-facing": lambda: RefineConfig(swaps=ViterbiSwaps(facing_weight=0.0)),
    # The learned motion prior (opt-in, docs/learned_prior.md) on the default.
    "learned-prior": lambda: RefineConfig(learned_prior=0.05),
}
WELL_ALIGNED = 0.9  # lag correlation at or above which a trial counts as well aligned
FILTERS = {
    "Butterworth 6 Hz": lambda x, fps: baselines.butterworth(x, fps, cutoff=6.0),
    "Savitzky–Golay 9/2": lambda x, fps: baselines.savitzky_golay(x, fps),
    "One Euro": lambda x, fps: baselines.one_euro(x, fps),
    "Kalman/RTS": lambda x, fps: baselines.kalman_rts(x, fps),
    "Kinect double-exp.": lambda x, fps: baselines.kinect_double_exponential(x, fps),
}


# ---------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------

def read_kinect(path: Path) -> skeljax.Clip:
    """A lifting-set Kinect v1 CSV as a `Clip` (camera axes, timestamps from `Ticks`)."""
    return skeljax.read(path, topology="kinect_v1")[0]


def read_qualisys(path: Path) -> tuple[np.ndarray, list[str], float]:
    """`(positions [frames, joints, 3] m, names, rate Hz)` of a MotionMonitor joint-centre export
    (plain or quoted CSV: a header block with the measurement rate, then `Frame #`, `<name>X,Y,Z`)."""
    rows = list(csv.reader(path.read_text().splitlines()))
    rate = next(float(r[0]) for r in rows if len(r) > 1 and "Measurement rate" in r[1])
    start = next(i for i, r in enumerate(rows) if r and r[0].strip() == "Frame #")
    header = [h.strip() for h in rows[start]]
    names = [h[:-1] for h in header[1:] if h.endswith("X")]
    cols = [header.index(f"{n}{a}") for n in names for a in "XYZ"]
    data = [[float(r[c]) if r[c].strip() else np.nan for c in cols]
            for r in rows[start + 1:] if len(r) > max(cols) and r[0].strip()]
    return np.asarray(data).reshape(len(data), len(names), 3), names, rate


# ---------------------------------------------------------------------------------------
# Ground-truth cleaning and alignment
# ---------------------------------------------------------------------------------------

def clean_ground_truth(q: np.ndarray, names: list[str], rate: float) -> np.ndarray:
    """A bool `[frames, joints]` mask of usable marker joint-frames (rules in the module docstring)."""
    idx = {n: i for i, n in enumerate(names)}
    ok = np.isfinite(q).all(-1)
    shoulders = 0.5 * (q[:, idx["Lsh"]] + q[:, idx["Rsh"]])
    ok &= np.linalg.norm(q - shoulders[:, None], axis=-1) < 1.8
    speed = np.full(ok.shape, np.inf)
    speed[1:] = np.linalg.norm(np.diff(q, axis=0), axis=-1) * rate
    speed[0] = speed[1]
    fast = speed > 8.0
    ok &= ~fast
    ok[:-1] &= ~fast[1:]
    for a, b in SEGMENTS:
        if a not in idx or b not in idx:
            continue
        length = np.linalg.norm(q[:, idx[a]] - q[:, idx[b]], axis=-1)
        both = ok[:, idx[a]] & ok[:, idx[b]]
        if not both.any():
            continue
        # Upper arm and thigh are rigid in the export (exactly constant); forearm and shank vary.
        rigid = a.endswith(("sh", "hip"))
        median = np.median(length[both])
        bad = np.abs(length - median) > (0.015 if rigid else 0.2 * median)
        ok[bad, idx[a]] = ok[bad, idx[b]] = False
    if "Lhip" in idx and "Rhip" in idx:
        # A rigid pelvis: hips whose width is implausible or varies by > 5 cm are not usable.
        both = ok[:, idx["Lhip"]] & ok[:, idx["Rhip"]]
        width = np.linalg.norm(q[:, idx["Lhip"]] - q[:, idx["Rhip"]], axis=-1)[both]
        if not both.any() or not 0.12 <= np.median(width) <= 0.45 or np.ptp(np.percentile(width, [5, 95])) > 0.05:
            ok[:, [idx["Lhip"], idx["Rhip"]]] = False
    return ok


def _interp(times: np.ndarray, rate: float, x: np.ndarray, ok: np.ndarray):
    """`x [frames, ...]` sampled at `rate` Hz, linearly interpolated at `times` (s); invalid where a
    neighbour is invalid or `times` is outside the recording."""
    u = times * rate
    i = np.floor(u).astype(int)
    inside = (i >= 0) & (i + 1 < x.shape[0])
    i = np.clip(i, 0, x.shape[0] - 2)
    f = (u - i).reshape((-1,) + (1,) * (x.ndim - 1))
    out = (1 - f) * x[i] + f * x[i + 1]
    valid = ok[i] & ok[i + 1] & inside.reshape((-1,) + (1,) * (ok.ndim - 1))
    return out, valid


def distance_signals(pos: np.ndarray, ok: np.ndarray, index: dict) -> tuple[np.ndarray, np.ndarray]:
    """Frame-invariant distances `[frames, pairs]` and their validity."""
    pairs = [(index[a], index[b]) for a, b in DISTANCES if a in index and b in index]
    d = np.stack([np.linalg.norm(pos[:, i] - pos[:, j], axis=-1) for i, j in pairs], axis=1)
    v = np.stack([ok[:, i] & ok[:, j] for i, j in pairs], axis=1)
    return d, v


def pooled_correlation(a, va, b, vb) -> float:
    m = va & vb
    if m.sum() < 0.3 * va.shape[0]:
        return -np.inf
    num = den_a = den_b = 0.0
    for s in range(a.shape[1]):
        ms = m[:, s]
        if ms.sum() < 10:
            continue
        x = a[ms, s] - a[ms, s].mean()
        y = b[ms, s] - b[ms, s].mean()
        num += float(x @ y)
        den_a += float(x @ x)
        den_b += float(y @ y)
    return num / np.sqrt(den_a * den_b) if den_a > 0 and den_b > 0 else -np.inf


def find_lag(tk, dk, vk, dq, vq, rate, span=20.0):
    """The lag τ (s) maximising the pooled correlation of Kinect distances at `tk` with marker
    distances at `tk + τ`, and that correlation."""
    def corr(tau):
        b, vb = _interp(tk + tau, rate, dq, vq)
        return pooled_correlation(dk, vk, b, vb)

    coarse = np.arange(-span, span, 1.0 / rate)
    c = np.array([corr(t) for t in coarse])
    best = coarse[int(np.argmax(c))]
    fine = np.arange(best - 2.0 / rate, best + 2.0 / rate, 0.1 / rate)
    cf = np.array([corr(t) for t in fine])
    return float(fine[int(np.argmax(cf))]), float(cf.max())


def robust_rigid(src: np.ndarray, dst: np.ndarray, iterations: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """`(R, t)` with `dst ≈ src @ R.T + t` (points `[n, 3]`), Kabsch re-weighted: points whose
    residual exceeds 2.5 × the median get weight 0."""
    w = np.ones(src.shape[0])
    for _ in range(iterations):
        cs = (w[:, None] * src).sum(0) / w.sum()
        cd = (w[:, None] * dst).sum(0) / w.sum()
        h = ((src - cs) * w[:, None]).T @ (dst - cd)
        u, _, vt = np.linalg.svd(h)
        d = np.sign(np.linalg.det(vt.T @ u.T))
        r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
        t = cd - r @ cs
        res = np.linalg.norm(src @ r.T + t - dst, axis=1)
        w = (res <= 2.5 * np.median(res)).astype(float)
    return r, t


def body_frames(gt: np.ndarray, index: dict) -> np.ndarray:
    """`[frames, 3, 3]` rotations whose columns are the body's lateral (right → left shoulder,
    horizontal), forward and up axes, in camera coordinates (y up)."""
    lateral = gt[:, index["Lsh"]] - gt[:, index["Rsh"]]
    up = np.array([0.0, 1.0, 0.0])
    lateral = lateral - (lateral @ up)[:, None] * up
    lateral /= np.linalg.norm(lateral, axis=1, keepdims=True)
    forward = np.cross(np.broadcast_to(up, lateral.shape), lateral)
    return np.stack([lateral, forward, np.broadcast_to(up, lateral.shape)], axis=-1)


def fit_offsets(raw, gt, ok, frames_r, fold):
    """Per-joint offsets `[joints, 6]` (camera-frame constant, body-frame constant) fitted by
    robust least squares on `raw - gt` over the joint-frames of `fold` (bool `[frames]`)."""
    n_joints = gt.shape[1]
    coef = np.zeros((n_joints, 6))
    for j in range(n_joints):
        m = ok[:, j] & fold & np.isfinite(raw[:, j]).all(-1)
        if m.sum() < 30:
            continue
        # r(t) = c + R(t) d: a linear model in (c, d), 3 equations per frame.
        a = np.concatenate([np.broadcast_to(np.eye(3), (m.sum(), 3, 3)), frames_r[m]], axis=2).reshape(-1, 6)
        y = (raw[m, j] - gt[m, j]).reshape(-1)
        w = np.ones(m.sum())
        for _ in range(5):
            ww = np.repeat(w, 3)
            x, *_ = np.linalg.lstsq(a * ww[:, None], y * ww, rcond=None)
            res = np.linalg.norm((a @ x - y).reshape(-1, 3), axis=1)
            w = (res <= max(2.5 * np.median(res), 0.02)).astype(float)
        coef[j] = x
    return coef


def offset_target(gt, frames_r, coef):
    return gt + coef[None, :, :3] + np.einsum("fab,jb->fja", frames_r, coef[:, 3:])


def closer_to_partner(positions: np.ndarray, target: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Bool `[frames, 12]`: the reading lies `SWAP_MARGIN` closer to its left/right partner's
    target than to its own (a true swap), where both targets are valid."""
    with np.errstate(invalid="ignore"):
        own = np.linalg.norm(positions - target, axis=-1)
        other = np.linalg.norm(positions - target[:, PARTNER], axis=-1)
        return ok & ok[:, PARTNER] & (own - other > SWAP_MARGIN)


class Trial:
    """One aligned pair: the raw Kinect clip, the target `[frames, 12, 3]` at the Kinect frames
    (ground truth + cross-fitted offsets), its validity, and the Kinect joint of each target."""

    def __init__(self, name: str, kinect: Path, qualisys: Path):
        self.name, self.subject = name, name[0]
        self.clip = read_kinect(kinect)
        q, names, rate = read_qualisys(qualisys)
        ok_q = clean_ground_truth(q, names, rate)
        self.rate = rate
        topo = self.clip.topology
        # Every trial on the same 12 joints (absent ones, e.g. 2u's legs, never valid).
        full = np.full((q.shape[0], len(GT_JOINTS), 3), np.nan)
        full_ok = np.zeros(full.shape[:2], bool)
        for i, n in enumerate(names):
            if n in GT_JOINTS:
                full[:, list(GT_JOINTS).index(n)], full_ok[:, list(GT_JOINTS).index(n)] = q[:, i], ok_q[:, i]
        q, ok_q, names = full, full_ok, list(GT_JOINTS)
        self.gt_names = names
        self.kinect_index = np.array([topo.joint_index(GT_JOINTS[n]) for n in names])
        qi = {n: i for i, n in enumerate(names)}
        raw = np.asarray(self.clip.positions, float)[:, self.kinect_index]
        ok_k = np.isfinite(raw).all(-1)
        tk = np.asarray(self.clip.timestamps, float) - float(self.clip.timestamps[0])
        dk, vk = distance_signals(raw, ok_k, qi)
        dq, vq = distance_signals(q, ok_q, qi)
        self.lag, self.lag_corr = find_lag(tk, dk, vk, dq, vq, rate)
        gt, ok = _interp(tk + self.lag, rate, q, ok_q)
        ok &= ok_k
        r, t = robust_rigid(gt[ok], raw[ok])
        gt = gt @ r.T + t
        frames_r = body_frames(gt, qi)
        ok &= np.isfinite(frames_r).all((-1, -2))[:, None]
        block = np.floor(tk / BLOCK_S).astype(int) % 2 == 0
        self.fold = block
        # The offsets are fitted only where the raw reading is not its mirror partner's (against
        # the offset-free markers): a person turned away is read mirrored by the Kinect for
        # seconds (subject 1), and those readings would pull every offset toward the mirror.
        fit_ok = ok & ~closer_to_partner(raw, gt, ok)
        self.mirrored_fraction = float(1 - fit_ok[ok].mean()) if ok.any() else 0.0
        coef_a = fit_offsets(raw, gt, fit_ok, frames_r, block)
        coef_b = fit_offsets(raw, gt, fit_ok, frames_r, ~block)
        target_a = offset_target(gt, frames_r, coef_a)  # fitted on fold A: scores fold B
        target_b = offset_target(gt, frames_r, coef_b)
        self.target = np.where(block[:, None, None], target_b, target_a)
        self.target_in_fold = np.where(block[:, None, None], target_a, target_b)
        self.ok = ok
        self.gt, self.body_r = gt, frames_r  # aligned ground truth (no offsets) and its body frames
        self.offset_spread = np.linalg.norm(target_a - target_b, axis=-1)
        self.raw = raw
        self.raw_error = self.errors(raw)
        self.gross = self.raw_error > GROSS_M
        self.true_swap = closer_to_partner(raw, self.target, ok)

    def errors(self, positions_subset: np.ndarray) -> np.ndarray:
        """Per joint-frame error `[frames, 12]` (m) of positions at the 12 scored joints; NaN where
        the target is invalid."""
        e = np.linalg.norm(positions_subset - self.target, axis=-1)
        return np.where(self.ok, e, np.nan)


def load_trials(data: Path, quick: bool = False) -> list[Trial]:
    root = data / LIFTING
    trials = []
    for kinect in sorted((root / "kinect").glob("*.csv")):
        qualisys = root / "qualisys" / f"{kinect.stem}c.csv"
        if qualisys.exists():
            trials.append(Trial(kinect.stem, kinect, qualisys))
    if quick:  # one trial per subject
        seen, kept = set(), []
        for t in trials:
            if t.subject not in seen:
                seen.add(t.subject)
                kept.append(t)
        trials = kept
    return trials


# ---------------------------------------------------------------------------------------
# Methods and scores
# ---------------------------------------------------------------------------------------

def parse_config(text: str) -> tuple[str, RefineConfig]:
    if text in CONFIGS:
        return f"skeljax {text}", CONFIGS[text]()
    path = Path(text)
    if path.suffix.lower() in (".toml", ".json") and path.exists():
        return f"skeljax {path.stem}", RefineConfig.load(path)
    try:
        changes = json.loads(text)
    except json.JSONDecodeError:
        raise SystemExit(f"--configs: {text!r} is neither a preset ({', '.join(CONFIGS)}), a TOML/JSON file "
                         "nor a JSON object of fields") from None
    return "skeljax " + json.dumps(changes, sort_keys=True), RefineConfig.from_dict(changes)


def run_methods(trial: Trial, configs: list[tuple[str, RefineConfig]]) -> dict[str, dict]:
    """Per method: positions at the 12 scored joints, flags and swaps (skeljax only), seconds."""
    clip = trial.clip
    full = np.asarray(clip.positions, float)
    out = {"raw": {"positions": trial.raw}}
    for name, fn in FILTERS.items():
        out[name] = {"positions": fn(full, clip.fps)[:, trial.kinect_index]}
    for name, config in configs:
        start = time.perf_counter()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            result = skeljax.refine(clip, config)
        out[name] = {
            "positions": np.asarray(result.positions, float)[:, trial.kinect_index],
            "flagged": ~np.asarray(result.reliable)[:, trial.kinect_index],
            "swapped": (np.zeros(trial.ok.shape, bool) if result.swapped is None
                        else np.asarray(result.swapped)[:, trial.kinect_index]),
            "seconds": time.perf_counter() - start,
            "warnings": [str(w.message) for w in caught],
        }
    return out


def _mean_mm(e: np.ndarray, mask: np.ndarray | None = None) -> float:
    e = e if mask is None else e[mask]
    e = e[np.isfinite(e)]
    return 1e3 * float(e.mean()) if e.size else float("nan")


def score(trials: list[Trial], results: list[dict], configs: list[str]) -> dict:
    methods = list(results[0])
    names = trials[0].gt_names
    table: dict = {"methods": {}, "subjects": sorted({t.subject for t in trials})}
    for m in methods:
        errs = [t.errors(r[m]["positions"]) for t, r in zip(trials, results)]
        row = {
            "mpjpe_mm": _mean_mm(np.concatenate([e.ravel() for e in errs])),
            "gross_mm": _mean_mm(np.concatenate([e[t.gross] for t, e in zip(trials, errs)])),
            "clean_mm": _mean_mm(np.concatenate([e[~t.gross] for t, e in zip(trials, errs)])),
            "per_subject_mm": {s: _mean_mm(np.concatenate([e.ravel() for t, e in zip(trials, errs) if t.subject == s]))
                               for s in table["subjects"]},
            "per_subject_gross_mm": {s: _mean_mm(np.concatenate([e[t.gross] for t, e in zip(trials, errs)
                                                                 if t.subject == s])) for s in table["subjects"]},
            "per_trial_mm": {t.name: _mean_mm(e) for t, e in zip(trials, errs)},
            "well_aligned_mm": _mean_mm(np.concatenate(
                [e.ravel() for t, e in zip(trials, errs) if t.lag_corr >= WELL_ALIGNED] or [np.full(1, np.nan)])),
            "per_joint_mm": {n: _mean_mm(np.concatenate([e[:, j] for e in errs])) for j, n in enumerate(names)},
        }
        table["methods"][m] = row
    # On the joint-frames each skeljax configuration flags or swaps: every method's error there.
    for c in configs:
        for what in ("flagged", "swapped"):
            masks = [r[c][what] & t.ok for t, r in zip(trials, results)]
            n = int(sum(m.sum() for m in masks))
            entry = {"joint_frames": n, "fraction": n / max(1, sum(int(t.ok.sum()) for t in trials))}
            for m in methods:
                e = np.concatenate([t.errors(r[m]["positions"])[k] for t, r, k in zip(trials, results, masks)])
                entry[m] = _mean_mm(e)
                entry.setdefault("per_subject_mm", {})[m] = {
                    sub: _mean_mm(np.concatenate([t.errors(r[m]["positions"])[k]
                                                  for t, r, k in zip(trials, results, masks) if t.subject == sub]))
                    for sub in table["subjects"]}
            if what == "swapped" and n:
                # A repaired joint-frame is a true swap where the raw reading is > 50 mm closer to
                # the partner's target than to its own.
                true = np.concatenate([t.true_swap[k] for t, k in zip(trials, masks)])
                entry["precision"] = float(np.mean(true))
            table["methods"][c][what] = entry
    raw_true_swaps = np.concatenate([t.true_swap[t.ok].ravel() for t in trials])
    table["raw_true_swap_fraction"] = float(np.mean(raw_true_swaps))
    table["alignment"] = {
        t.name: {"lag_s": t.lag, "lag_correlation": t.lag_corr,
                 "offset_fold_difference_mm": _mean_mm(t.offset_spread, t.ok),
                 "raw_in_fold_mm": _mean_mm(np.where(t.ok, np.linalg.norm(t.raw - t.target_in_fold, axis=-1), np.nan)),
                 "raw_cross_fitted_mm": _mean_mm(t.raw_error),
                 "scored_joint_frames": int(t.ok.sum()), "frames": int(t.ok.shape[0]),
                 "gross_fraction": float(np.mean(t.gross[t.ok])),
                 "mirrored_fraction": t.mirrored_fraction}
        for t in trials
    }
    table["joints"] = names
    return table


def format_tables(table: dict, configs: list[str]) -> str:
    methods = table["methods"]
    raw = methods["raw"]["mpjpe_mm"]
    best_filter = min(methods[f]["mpjpe_mm"] for f in FILTERS)
    lines = ["## Real Kinect v1 vs marker joint centres (lifting, shared subjects)", "",
             "| method | MPJPE mm | × raw | × best filter | raw > 100 mm: mm (× raw) | others mm | "
             f"lag r ≥ {WELL_ALIGNED}: mm (× raw) | " + " | ".join(f"subject {s}" for s in table["subjects"]) + " |",
             "|---|---:|---:|---:|---:|---:|---:|" + "---:|" * len(table["subjects"])]
    raw_gross = methods["raw"]["gross_mm"]
    raw_row_gross = methods["raw"]["per_subject_gross_mm"]
    for m, row in methods.items():
        lines.append(
            f"| {m} | {row['mpjpe_mm']:.1f} | {row['mpjpe_mm'] / raw:.3f} | {row['mpjpe_mm'] / best_filter:.3f} | "
            f"{row['gross_mm']:.1f} ({row['gross_mm'] / raw_gross:.2f}) | {row['clean_mm']:.1f} | "
            f"{row['well_aligned_mm']:.1f} ({row['well_aligned_mm'] / methods['raw']['well_aligned_mm']:.3f}) | "
            + " | ".join(f"{row['per_subject_mm'][s]:.1f}" for s in table["subjects"]) + " |")
    lines += ["", "Per subject on raw > 100 mm joint-frames (mm, × raw):", "",
              "| method | " + " | ".join(f"subject {s}" for s in table["subjects"]) + " |",
              "|---|" + "---:|" * len(table["subjects"])]
    for m, row in methods.items():
        g = row["per_subject_gross_mm"]
        lines.append(f"| {m} | " + " | ".join(f"{g[s]:.1f} ({g[s] / raw_row_gross[s]:.3f})" for s in table["subjects"])
                     + " |")
    lines += ["", "Per joint (mm):", "",
              "| method | " + " | ".join(table["joints"]) + " |", "|---|" + "---:|" * len(table["joints"])]
    for m, row in methods.items():
        lines.append(f"| {m} | " + " | ".join(f"{row['per_joint_mm'][j]:.1f}" for j in table["joints"]) + " |")
    lines += ["", "Per trial (mm):", "", "| method | " + " | ".join(table["alignment"]) + " |",
              "|---|" + "---:|" * len(table["alignment"])]
    for m, row in methods.items():
        lines.append(f"| {m} | " + " | ".join(f"{row['per_trial_mm'][t]:.1f}" for t in table["alignment"]) + " |")
    for c in configs:
        for what in ("flagged", "swapped"):
            e = methods[c].get(what)
            if not e or not e["joint_frames"]:
                continue
            extra = f", precision {e['precision']:.2f}" if "precision" in e else ""
            lines += ["", f"On the {e['joint_frames']} joint-frames {c} {what} ({100 * e['fraction']:.1f} %{extra}): "
                      + ", ".join(f"{m} {e[m]:.1f}" for m in methods) + " mm"]
            if what == "flagged":
                lines += ["", "  per subject (mm): " + "; ".join(
                    f"subject {s}: raw {e['per_subject_mm']['raw'][s]:.1f}, "
                    + ", ".join(f"{k} {e['per_subject_mm'][k][s]:.1f}" for k in configs) for s in table["subjects"])]
    lines += ["", f"Raw joint-frames > 50 mm closer to the mirror partner's target: "
              f"{100 * table['raw_true_swap_fraction']:.2f} %.", "",
              "Alignment (its uncertainty: lag correlation; the offsets' fold-to-fold difference; raw error with "
              "offsets fitted in-fold vs cross-fitted; the raw joint-frames left out of the offset fit as their mirror "
              "partner's):", "",
              "| trial | lag s | correlation | offset fold diff mm | raw in-fold mm | raw cross-fitted mm | "
              "scored joint-frames | raw > 100 mm | mirrored (not fitted) |", "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for t, a in table["alignment"].items():
        lines.append(f"| {t} | {a['lag_s']:.3f} | {a['lag_correlation']:.3f} | {a['offset_fold_difference_mm']:.1f} | "
                     f"{a['raw_in_fold_mm']:.1f} | {a['raw_cross_fitted_mm']:.1f} | {a['scored_joint_frames']} | "
                     f"{100 * a['gross_fraction']:.1f} % | {100 * a['mirrored_fraction']:.1f} % |")
    return "\n".join(lines) + "\n"


def run(data: Path = DEFAULT_DATA, configs: list[str] = ("default",), quick: bool = False, log=print) -> dict:
    parsed = [parse_config(c) for c in configs]
    trials = load_trials(data, quick)
    if not trials:
        raise SystemExit(f"no pairs under {data / LIFTING}")
    results = []
    for t in trials:
        log(f"{t.name}: {t.clip.n_frames} frames, lag {t.lag:.3f} s (r = {t.lag_corr:.3f})", file=sys.stderr)
        results.append(run_methods(t, parsed))
    names = [n for n, _ in parsed]
    table = score(trials, results, names)
    table["warnings"] = {t.name: {n: r[n]["warnings"] for n in names} for t, r in zip(trials, results)}
    table["versions"] = versions()
    return table


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", type=Path, default=DEFAULT_DATA)
    p.add_argument("--configs", nargs="+", default=["default", "no-facing", "learned-prior", "swap-geometry", "no-swaps-no-fill", "paper"],
                   help=f"presets ({', '.join(CONFIGS)}), TOML/JSON files or JSON objects of fields")
    p.add_argument("--quick", action="store_true", help="one trial per subject")
    p.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results")
    p.add_argument("--stem", default=None, help="output file stem (default real_gt, real_gt_quick with --quick)")
    a = p.parse_args(argv)
    a.stem = a.stem or ("real_gt_quick" if a.quick else "real_gt")
    table = run(a.data, a.configs, a.quick)
    names = [parse_config(c)[0] for c in a.configs]
    text = format_tables(table, names)
    command = "python benchmarks/real_gt.py " + " ".join(sys.argv[1:] if argv is None else argv)
    write_results(a.out, a.stem, f"`{command}`\n\n" + text, table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
