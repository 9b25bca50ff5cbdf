"""Can a per-tracker pose-dependent joint-centre correction, learned from real pairs, close part of
the real-recording gap (issue 34)? Leave-one-subject-out on the shared lifting pairs.

The pairs, their alignment and the scored targets are `benchmarks/real_gt.py`'s (imported, not
copied). For each trial we cache (under `/tmp/posecorr`) the raw Kinect skeleton, skeljax's
default result and the Savitzky–Golay filter's, the benchmark's target (aligned ground truth +
per-joint offsets cross-fitted on the raw Kinect) and the aligned ground truth without offsets.

**Correction.** `y = A(t) (target_j − x_j)`, the residual of each of the 12 scored joints in the
body frame `A(t)` of the *Kinect* skeleton `x` (`skeljax._anatomy.body_frame`: hip midpoint,
rows left/up/forward), is regressed on features of that same skeleton (so a user can compute
them): every joint relative to the hip midpoint in the body frame, the bone directions in the
body frame, the camera's viewing direction and vertical in the body frame, the hip midpoint's
depth; optionally a ±k-frame window of the body-frame joints. Models: ridge (closed form, its λ
chosen by an inner leave-one-subject-out on the two training subjects), kNN on standardised
features. The correction is `x_j + A(t)ᵀ ŷ`.

**Validation.** Leave-one-subject-out: fitted on two subjects' pairs, scored on the third; the test
subject's ground truth is used only to score. Applied to raw, to the SG filter's output and to
skeljax's result ("after": the model is fitted on skeljax-refined training skeletons) or to the
raw input before refinement ("before": skeljax refines the corrected raw).

**Two targets.** `absorbed`: the benchmark's target (its per-joint constant offsets, fitted on the
test trial's own raw Kinect and ground truth, are absorbed for every method; a correction can
only help with what is left). `gt`: the rigidly aligned marker joint centres, no offsets (the
rigid transform is still fitted per trial on raw vs ground truth, as in the benchmark): what a
user without ground truth would see; here a correction may also learn the constant offsets.

Run: `python lab/pose_correction.py [--before] [--models ridge knn] [--stem pose_correction]`.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import dataclasses
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import skeljax  # noqa: E402
from skeljax import RefineConfig, baselines  # noqa: E402

import real_gt  # noqa: E402
from accuracy import DEFAULT_DATA  # noqa: E402

CACHE = Path("/tmp/posecorr")
GROSS = real_gt.GROSS_M


# ---------------------------------------------------------------------------------------
# Cache
# ---------------------------------------------------------------------------------------

def refine_positions(clip: skeljax.Clip, positions: np.ndarray | None = None) -> np.ndarray:
    if positions is not None:
        clip = dataclasses.replace(clip, positions=positions)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return np.asarray(skeljax.refine(clip, RefineConfig()).positions, float)


def build_cache(data: Path = DEFAULT_DATA, log=print) -> list[dict]:
    """One dict per trial (arrays), cached as `/tmp/posecorr/<trial>.npz`."""
    CACHE.mkdir(parents=True, exist_ok=True)
    index = CACHE / "trials.json"
    if index.exists():
        names = json.loads(index.read_text())
        return [dict(np.load(CACHE / f"{n}.npz"), name=n) for n in names]
    trials = real_gt.load_trials(data)
    out = []
    for t in trials:
        start = time.perf_counter()
        full = np.asarray(t.clip.positions, float)
        d = {
            "raw_full": full, "refined_full": refine_positions(t.clip),
            "sg": baselines.savitzky_golay(full, t.clip.fps)[:, t.kinect_index],
            "target": t.target, "gt": t.gt, "ok": t.ok, "kinect_index": t.kinect_index,
            "subject": np.array(t.subject), "fps": np.array(t.clip.fps),
            "timestamps": np.asarray(t.clip.timestamps, float),
        }
        np.savez(CACHE / f"{t.name}.npz", **d)
        log(f"{t.name}: {full.shape[0]} frames, refined in {time.perf_counter() - start:.1f} s", file=sys.stderr)
        out.append(dict(d, name=t.name))
    index.write_text(json.dumps([t.name for t in trials]))
    return out


def clip_of(trial: dict) -> skeljax.Clip:
    root = DEFAULT_DATA / real_gt.LIFTING / "kinect" / f"{trial['name']}.csv"
    return real_gt.read_kinect(root)


# ---------------------------------------------------------------------------------------
# Features
# ---------------------------------------------------------------------------------------

_LAYOUT = None


def frame_of(full: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`(origin [F, 3], axes [F, 3, 3])` of the Kinect skeleton `full [F, 20, 3]` (rows left, up,
    forward), from `skeljax._anatomy.body_frame`."""
    global _LAYOUT
    from skeljax._anatomy import body_frame, body_layout
    if _LAYOUT is None:
        _LAYOUT = body_layout("kinect_v1")
    o, a = body_frame(np.nan_to_num(full), _LAYOUT)
    return np.asarray(o, float), np.asarray(a, float)


def features(full: np.ndarray, window: int = 0, extra: bool = True) -> np.ndarray:
    """`[F, n]` features of the skeleton `full [F, 20, 3]` (module docstring)."""
    o, a = frame_of(full)
    rel = np.einsum("fab,fjb->fja", a, full - o[:, None])  # body coordinates
    parts = [rel.reshape(len(full), -1)]
    if extra:
        parents = _parents()
        bones = rel[:, [c for c, p in parents]] - rel[:, [p for c, p in parents]]
        bones /= np.maximum(np.linalg.norm(bones, axis=-1, keepdims=True), 1e-4)
        parts.append(bones.reshape(len(full), -1))
        # Camera in the body frame: its viewing axis (towards +depth) and vertical, the depth.
        view = a @ np.array([0.0, 0.0, 1.0])
        vert = a @ np.array([0.0, 1.0, 0.0])
        parts += [view, vert, o[:, 2:3]]
    f = np.concatenate(parts, axis=1)
    if window:  # body-frame joints 3 and 10 frames (× window) before and after, as differences
        f = np.concatenate([f] + [np.roll(parts[0], s * window, axis=0) - parts[0]
                                  for s in (-10, -3, 3, 10)], axis=1)
    return f


def _parents() -> list[tuple[int, int]]:
    from skeljax._topology import get_topology
    topo = get_topology("kinect_v1")
    return [(c, p) for c, p in enumerate(topo.parents) if p >= 0]


def residual_body(full: np.ndarray, pos12: np.ndarray, target: np.ndarray) -> np.ndarray:
    """`[F, 12, 3]` target − pos12 in the body frame of `full`."""
    _, a = frame_of(full)
    return np.einsum("fab,fjb->fja", a, target - pos12)


def to_camera(full: np.ndarray, y: np.ndarray) -> np.ndarray:
    _, a = frame_of(full)
    return np.einsum("fba,fjb->fja", a, y)


# ---------------------------------------------------------------------------------------
# Models
# ---------------------------------------------------------------------------------------

class Ridge:
    """Per-joint ridge `y_j ≈ W_j [f; 1]` on standardised features (closed form)."""

    def __init__(self, lam: float):
        self.lam = lam

    def fit(self, f: list[np.ndarray], y: list[np.ndarray], m: list[np.ndarray]):
        F = np.concatenate(f)
        self.mu, self.sd = F.mean(0), F.std(0) + 1e-6
        Z = (F - self.mu) / self.sd
        Y = np.concatenate(y)
        M = np.concatenate(m)
        self.w = np.zeros((Y.shape[1], Z.shape[1], 3))
        self.b = np.zeros((Y.shape[1], 3))
        eye = np.eye(Z.shape[1])
        for j in range(Y.shape[1]):
            z, yy = Z[M[:, j]], Y[M[:, j], j]
            if len(z) < 50:
                continue
            zm, ym = z.mean(0), yy.mean(0)
            zc = z - zm
            self.w[j] = np.linalg.solve(zc.T @ zc + self.lam * len(z) * eye, zc.T @ (yy - ym))
            self.b[j] = ym - zm @ self.w[j]
        return self

    def predict(self, f: np.ndarray) -> np.ndarray:
        z = (f - self.mu) / self.sd
        return np.einsum("fp,jpc->fjc", z, self.w) + self.b[None]


class Constant:
    """A body-frame constant per joint (the mean training residual): the pose-free baseline."""

    def fit(self, f, y, m):
        Y, M = np.concatenate(y), np.concatenate(m)
        self.b = np.stack([Y[M[:, j], j].mean(0) if M[:, j].any() else np.zeros(3) for j in range(Y.shape[1])])
        return self

    def predict(self, f):
        return np.broadcast_to(self.b, (len(f),) + self.b.shape)


class KNN:
    """Mean residual of the k nearest training frames (standardised features, per joint valid)."""

    def __init__(self, k: int = 50, max_train: int = 20000):
        self.k, self.max_train = k, max_train

    def fit(self, f, y, m):
        F, Y, M = np.concatenate(f), np.concatenate(y), np.concatenate(m)
        keep = np.random.default_rng(0).permutation(len(F))[: self.max_train]
        F, Y, M = F[keep], Y[keep], M[keep]
        self.mu, self.sd = F.mean(0), F.std(0) + 1e-6
        self.Z, self.Y, self.M = (F - self.mu) / self.sd, np.where(M[..., None], Y, 0.0), M.astype(float)
        self.n2 = (self.Z ** 2).sum(1)
        return self

    def predict(self, f):
        z = (f - self.mu) / self.sd
        out = np.zeros((len(z),) + self.Y.shape[1:])
        for s in range(0, len(z), 2000):
            d = self.n2[None] - 2 * z[s:s + 2000] @ self.Z.T
            nn = np.argpartition(d, self.k, axis=1)[:, : self.k]
            cnt = self.M[nn].sum(1)
            out[s:s + 2000] = self.Y[nn].sum(1) / np.maximum(cnt, 1)[..., None]
        return out


# ---------------------------------------------------------------------------------------
# Study
# ---------------------------------------------------------------------------------------

def base_positions(t: dict, base: str) -> np.ndarray:
    """The full `[F, 20, 3]` skeleton a correction is fitted on / applied to."""
    if base == "raw":
        return t["raw_full"]
    if base == "refined":
        return t["refined_full"]
    if base == "sg":
        if "sg_full" not in t:
            t["sg_full"] = baselines.savitzky_golay(t["raw_full"], float(t["fps"]))
        return t["sg_full"]
    raise ValueError(base)


def training_set(trials, base, target, window, clean_only):
    fs, ys, ms = [], [], []
    for t in trials:
        full = base_positions(t, base)
        p12 = full[:, t["kinect_index"]]
        tgt = t[target]
        f = features(full, window)
        y = residual_body(full, p12, tgt)
        m = t["ok"] & np.isfinite(y).all(-1)
        if clean_only:
            with np.errstate(invalid="ignore"):
                m &= np.linalg.norm(t["raw_full"][:, t["kinect_index"]] - tgt, axis=-1) <= GROSS
        fs.append(f), ys.append(np.nan_to_num(y)), ms.append(m)
    return fs, ys, ms


def corrected(model, t, base, window):
    full = base_positions(t, base)
    p12 = full[:, t["kinect_index"]]
    return p12 + to_camera(full, model.predict(features(full, window)))


def errors(t, p12, target):
    e = np.linalg.norm(p12 - t[target], axis=-1)
    return np.where(t["ok"], e, np.nan)


def mean_err(trials, preds, target) -> float:
    e = np.concatenate([errors(t, p, target).ravel() for t, p in zip(trials, preds)])
    return float(np.nanmean(e))


def make_model(kind, lam=None, k=None):
    if kind == "ridge":
        return Ridge(lam)
    if kind == "knn":
        return KNN(k)
    return Constant()


LAMS = (1e-3, 1e-2, 1e-1, 1.0, 10.0, 100.0)
KS = (20, 50, 150)


def inner_select(train, kind, base, target, window, clean_only):
    """The λ (ridge) or k (kNN) with the least error on inner leave-one-subject-out of `train`."""
    grid = LAMS if kind == "ridge" else KS if kind == "knn" else (None,)
    subjects = sorted({str(t["subject"]) for t in train})
    if len(grid) == 1 or len(subjects) < 2:
        return grid[0], {}
    scores = {}
    for g in grid:
        err, n = 0.0, 0
        for s in subjects:
            tr = [t for t in train if str(t["subject"]) != s]
            te = [t for t in train if str(t["subject"]) == s]
            model = make_model(kind, g, g).fit(*training_set(tr, base, target, window, clean_only))
            e = np.concatenate([errors(t, corrected(model, t, base, window), target).ravel() for t in te])
            # Each inner held-out subject weighs equally.
            err += float(np.nanmean(e))
            n += 1
        scores[g] = err / n
    return min(scores, key=scores.get), scores


def loso(trials, kind, base, target, window=0, clean_only=False):
    """Per trial the corrected 12 joints `[F, 12, 3]` (each from the fold holding its subject out),
    and the selected hyper-parameter per held-out subject."""
    preds, chosen = {}, {}
    for s in sorted({str(t["subject"]) for t in trials}):
        train = [t for t in trials if str(t["subject"]) != s]
        g, _ = inner_select(train, kind, base, target, window, clean_only)
        model = make_model(kind, g, g).fit(*training_set(train, base, target, window, clean_only))
        chosen[s] = g
        for t in trials:
            if str(t["subject"]) == s:
                preds[t["name"]] = corrected(model, t, base, window)
    return [preds[t["name"]] for t in trials], chosen


def summary(trials, preds, target) -> dict:
    raw = [t["raw_full"][:, t["kinect_index"]] for t in trials]
    gross = [errors(t, r, target) > GROSS for t, r in zip(trials, raw)]
    errs = [errors(t, p, target) for t, p in zip(trials, preds)]
    subjects = sorted({str(t["subject"]) for t in trials})

    def mm(es):
        e = np.concatenate([x.ravel() for x in es])
        return 1e3 * float(np.nanmean(e))

    return {
        "all": mm(errs),
        "gross": mm([e[g] for e, g in zip(errs, gross)]),
        "clean": mm([e[~g] for e, g in zip(errs, gross)]),
        **{f"s{s}": mm([e for t, e in zip(trials, errs) if str(t["subject"]) == s]) for s in subjects},
        **{f"s{s}_clean": mm([e[~g] for t, e, g in zip(trials, errs, gross) if str(t["subject"]) == s])
           for s in subjects},
    }


def refine_corrected(trials, preds, tag: str, log=print) -> list[np.ndarray]:
    """skeljax default on the raw Kinect with its 12 scored joints replaced by `preds` ("before"),
    cached as `/tmp/posecorr/before_<tag>_<trial>.npy`."""
    out = []
    for t, p in zip(trials, preds):
        path = CACHE / f"before_{tag}_{t['name']}.npy"
        if not path.exists():
            full = t["raw_full"].copy()
            full[:, t["kinect_index"]] = p
            start = time.perf_counter()
            np.save(path, refine_positions(clip_of(t), full)[:, t["kinect_index"]])
            log(f"  before/{tag} {t['name']}: {time.perf_counter() - start:.1f} s", file=sys.stderr)
        out.append(np.load(path))
    return out


def study(models=("ridge",), before=False, variants=True, log=print) -> dict:
    trials = build_cache(log=log)
    rows: dict = {}
    for target in ("target", "gt"):
        label = "absorbed" if target == "target" else "gt"
        r = rows[label] = {}
        r["raw"] = summary(trials, [t["raw_full"][:, t["kinect_index"]] for t in trials], target)
        r["SG 9/2"] = summary(trials, [base_positions(t, "sg")[:, t["kinect_index"]] for t in trials], target)
        r["skeljax default"] = summary(trials, [t["refined_full"][:, t["kinect_index"]] for t in trials], target)
        runs = [("constant", "raw", 0, c) for c in (False, True)]
        runs += [(m, b, 0, c) for c in (False, True) for m in models for b in ("raw", "sg", "refined")]
        if variants:
            runs += [("constant", "refined", 0, True), ("ridge", "refined", 1, True)]
        for kind, base, window, clean in runs:
            start = time.perf_counter()
            preds, chosen = loso(trials, kind, base, target, window, clean)
            name = f"{ {'raw': 'raw', 'sg': 'SG', 'refined': 'skeljax'}[base]} + {kind}" + \
                (" (window)" if window else "") + (" (clean-fitted)" if clean else "")
            r[name] = dict(summary(trials, preds, target), chosen={k: v for k, v in chosen.items()})
            log(f"{label} {name}: {r[name]['all']:.1f} mm (chosen {chosen}, {time.perf_counter() - start:.0f} s)",
                file=sys.stderr)
            if before and kind == "ridge" and base == "raw" and not window and clean:
                ref = refine_corrected(trials, preds, f"{label}_{kind}", log)
                r[f"skeljax on (raw + {kind}) [before]"] = summary(trials, ref, target)
                log(f"{label} before: {r[f'skeljax on (raw + {kind}) [before]']['all']:.1f} mm", file=sys.stderr)
    return rows


def format_rows(rows: dict) -> str:
    lines = []
    for label, r in rows.items():
        raw = r["raw"]
        best = r["SG 9/2"]
        subjects = sorted(k for k in raw if k.startswith("s") and "_" not in k)
        lines += ["", f"### Target: {label}", "",
                  "| method | mean mm | × raw | × SG | raw > 100 mm: mm (× raw) | others mm | "
                  + " | ".join(f"subject {s[1:]} mm (× raw)" for s in subjects) + " | "
                  + " | ".join(f"subject {s[1:]} others" for s in subjects) + " | chosen |",
                  "|---|---:|---:|---:|---:|---:|" + "---:|" * (2 * len(subjects)) + "---|"]
        for name, x in r.items():
            lines.append(
                f"| {name} | {x['all']:.1f} | {x['all'] / raw['all']:.3f} | {x['all'] / best['all']:.3f} | "
                f"{x['gross']:.1f} ({x['gross'] / raw['gross']:.2f}) | {x['clean']:.1f} | "
                + " | ".join(f"{x[s]:.1f} ({x[s] / raw[s]:.3f})" for s in subjects) + " | "
                + " | ".join(f"{x[s + '_clean']:.1f}" for s in subjects) + " | "
                + (", ".join(f"{k}: {v}" for k, v in x.get("chosen", {}).items())) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--models", nargs="+", default=["ridge"], choices=["ridge", "knn"])
    p.add_argument("--before", action="store_true", help="also refine the corrected raw (8 refines per target)")
    p.add_argument("--no-variants", action="store_true")
    p.add_argument("--stem", default="pose_correction")
    p.add_argument("--out", type=Path, default=ROOT / "lab" / "results")
    a = p.parse_args(argv)
    rows = study(a.models, a.before, not a.no_variants)
    command = "python lab/pose_correction.py " + " ".join(sys.argv[1:] if argv is None else argv)
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / f"{a.stem}.json").write_text(json.dumps(rows, indent=1))
    (a.out / f"{a.stem}.md").write_text(f"`{command}` (skeljax {skeljax.__version__})\n" + format_rows(rows))
    print(format_rows(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
