"""Per-joint speed limits for trust detection (paper Sec. 4.3), derived from motion capture.

The paper flags a joint whose position is too far from its forward/backward second-order
prediction, with per-joint thresholds from HDM05. We derive ours from the clips in
`../shared/data/mocap` (CMU, Bandai Namco, PyMO): each clip is read onto `kinect_v2_21`,
resampled to 30 Hz, and for every joint and frame we compute

- the prediction deviation `|x_t − p_t| · fps` (m/s), with `p_t` the mean of the forward
  prediction `2.5 x(t−1) − 2 x(t−2) + 0.5 x(t−3)` and the backward one
  `2.5 x(t+1) − 2 x(t+2) + 0.5 x(t+3)` (eqs. 6–8, as `skeljax._trust.second_order_predictions`);
- the same with the exact quadratic extrapolation `3 x(t−1) − 3 x(t−2) + x(t−3)` (for reference);
- the plain speed `|x_t − x(t−1)| · fps` (m/s).

Samples are pooled over clips per joint role (torso, head, shoulder, ...). The table gives the
99th and 99.9th percentiles and the maximum; `suggested` is 1.5 × the 99.9th percentile of the
prediction deviation (the rule quoted in `skeljax/_topology.py`), rounded up to 0.5 m/s.

Run: `python benchmarks/speed_limits.py [--quick] [--data ../shared/data] [--out benchmarks/results]`
(`--quick`: the first clip of each source and 20 s of the corrupted demo, printed, nothing written).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np

import skeljax
from skeljax import synth
from skeljax._topology import _role

ROLES = ("torso", "head", "shoulder", "elbow", "wrist", "hand", "hip", "knee", "ankle", "foot")
FPS = 30.0
SAFETY = 1.5


def deviations(x: np.ndarray, fps: float, coeffs=(2.5, -2.0, 0.5)) -> np.ndarray:
    """`|x_t − (f_F + f_B)/2| · fps` for frames 3 .. F−4, shape `[F − 6, joints]`."""
    a, b, c = coeffs
    n = x.shape[0]
    t = np.arange(3, n - 3)
    fwd = a * x[t - 1] + b * x[t - 2] + c * x[t - 3]
    bwd = a * x[t + 1] + b * x[t + 2] + c * x[t + 3]
    return np.linalg.norm(x[t] - 0.5 * (fwd + bwd), axis=-1) * fps


def speeds(x: np.ndarray, fps: float) -> np.ndarray:
    return np.linalg.norm(np.diff(x, axis=0), axis=-1) * fps


def stats(values: np.ndarray) -> dict:
    values = np.asarray(values)
    return {
        "p99": float(np.percentile(values, 99)),
        "p99.9": float(np.percentile(values, 99.9)),
        "max": float(values.max()),
        "samples": int(values.size),
    }


def main(argv=None):
    here = Path(__file__).resolve().parent
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=here.parents[1] / "shared" / "data")
    parser.add_argument("--out", type=Path, default=here / "results")
    parser.add_argument("--quick", action="store_true",
                        help="the first clip of each source, 20 s of the demo; printed, nothing written")
    args = parser.parse_args(argv)

    files = sorted((args.data / "mocap").glob("*/*.bvh"))
    if not files:
        raise SystemExit(f"no BVH files under {args.data / 'mocap'}")
    if args.quick:
        files = [f for i, f in enumerate(files) if i == 0 or f.parent != files[i - 1].parent]
    demo_seconds = 20.0 if args.quick else 120.0
    t0 = time.perf_counter()
    topo = skeljax.get_topology("kinect_v2_21")
    roles = [_role(n) for n in topo.joints]
    kinds = ("prediction", "prediction_quadratic", "speed")
    pooled = {k: {r: [] for r in ROLES} for k in kinds}
    per_joint = {k: {n: [] for n in topo.joints} for k in kinds}
    clips_info = []
    for path in files:
        clip = skeljax.read(path)[0]
        clip30 = synth.resample(clip, FPS)
        x = clip30.positions
        values = {
            "prediction": deviations(x, FPS),
            "prediction_quadratic": deviations(x, FPS, (3.0, -3.0, 1.0)),
            "speed": speeds(x, FPS),
        }
        for kind, v in values.items():
            for j, name in enumerate(topo.joints):
                per_joint[kind][name].append(v[:, j])
                pooled[kind][roles[j]].append(v[:, j])
        clips_info.append({
            "file": str(path.relative_to(args.data)),
            "source_fps": clip.fps,
            "frames_30hz": clip30.n_frames,
            "max_speed": float(values["speed"].max()),
            "max_prediction": float(values["prediction"].max()),
        })
    result = {
        "description": "Per-role distributions (m/s) of |x_t - p_t|*fps (p_t = mean of the forward "
                       "prediction 2.5x(t-1)-2x(t-2)+0.5x(t-3) and the backward one), of the same with "
                       "the quadratic extrapolation 3x(t-1)-3x(t-2)+x(t-3), and of plain speeds "
                       "|x_t-x(t-1)|*fps, over the mocap clips mapped to kinect_v2_21 at 30 Hz.",
        "fps": FPS,
        "safety_factor": SAFETY,
        "clips": clips_info,
        "roles": {},
        "joints": {},
        "suggested_speed_limits": {},
        "seconds": None,
    }
    for role in ROLES:
        result["roles"][role] = {k: stats(np.concatenate(pooled[k][role])) for k in kinds}
        p999 = result["roles"][role]["prediction"]["p99.9"]
        result["suggested_speed_limits"][role] = math.ceil(2 * SAFETY * p999) / 2
    for name in topo.joints:
        result["joints"][name] = {k: stats(np.concatenate(per_joint[k][name])) for k in kinds}
    # The same statistic on sensor-like data: demo_motion at 3 m, corrupted at each severity.
    # Jitter alone moves x_t − p_t: for white noise of std σ its std is 2.5 σ (coefficients
    # 1, −1.25, 1, −0.25 each side), i.e. 0.75 m/s at 30 Hz for σ = 1 cm.
    limits = np.array([result["suggested_speed_limits"][r] for r in roles])
    clean = synth.place_in_camera(synth.demo_motion(seconds=demo_seconds, fps=FPS, seed=0), distance=3.0)
    result["corrupted_demo"] = {}
    for severity in synth.SEVERITIES:
        noisy = synth.corrupt(clean, severity, seed=0)
        x = noisy.clip.positions
        dev = deviations(x, FPS)
        gross = noisy.gross
        # A frame's deviation involves frames t−3 .. t+3: "clean" needs all seven free of gross errors.
        near = np.zeros_like(gross[3:-3])
        for k in range(-3, 4):
            near |= gross[3 + k: gross.shape[0] - 3 + k]
        ok = ~near & np.isfinite(dev)
        hit = gross[3:-3] & (noisy.outlier[3:-3] | noisy.swapped[3:-3])
        entry = {}
        for r, role in enumerate(ROLES):
            cols = [j for j in range(len(roles)) if roles[j] == role]
            v = dev[:, cols][ok[:, cols]]
            entry[role] = {
                "p99": float(np.percentile(v, 99)),
                "false_flag_rate": float(np.mean(v > limits[cols[0]])),
                "outlier_or_swap_detected": float(np.mean(dev[:, cols][hit[:, cols]] > limits[cols[0]]))
                if hit[:, cols].any() else None,
            }
        result["corrupted_demo"][severity] = entry
    result["seconds"] = round(time.perf_counter() - t0, 2)

    lines = [
        "# Speed limits from motion capture",
        "",
        f"Generated by `benchmarks/speed_limits.py` in {result['seconds']:.1f} s.",
        "",
        f"{len(files)} clips from `shared/data/mocap` "
        f"({', '.join(f.stem for f in files) if args.quick else 'CMU 01_01, Bandai Namco ×6, PyMO walk'}), read onto "
        f"`kinect_v2_21` by `skeljax.read`, resampled to {FPS:g} Hz ({sum(c['frames_30hz'] for c in clips_info)} frames). "
        "Values in m/s, pooled over the joints of each role. *prediction*: `|x_t − p_t|·fps` with `p_t` the mean "
        "of the forward `2.5x(t−1) − 2x(t−2) + 0.5x(t−3)` and backward predictions (eqs. 6–8); *speed*: "
        f"`|x_t − x(t−1)|·fps`. *suggested* = {SAFETY:g} × prediction p99.9, rounded up to 0.5 m/s.",
        "",
        "| role | prediction p99 | p99.9 | max | speed p99 | p99.9 | max | suggested |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for role in ROLES:
        p, s = result["roles"][role]["prediction"], result["roles"][role]["speed"]
        lines.append(
            f"| {role} | {p['p99']:.2f} | {p['p99.9']:.2f} | {p['max']:.2f} | {s['p99']:.2f} | "
            f"{s['p99.9']:.2f} | {s['max']:.2f} | {result['suggested_speed_limits'][role]:.1f} |"
        )
    lines += [
        "",
        "With the exact quadratic extrapolation `3x(t−1) − 3x(t−2) + x(t−3)` instead (reference only):",
        "",
        "| role | p99 | p99.9 | max |",
        "|---|---:|---:|---:|",
    ]
    for role in ROLES:
        q = result["roles"][role]["prediction_quadratic"]
        lines.append(f"| {role} | {q['p99']:.2f} | {q['p99.9']:.2f} | {q['max']:.2f} |")
    lines += [
        "",
        f"Against sensor-like data: `demo_motion` ({demo_seconds:g} s) at 3 m corrupted by `skeljax.synth.corrupt` at each "
        "severity. *p99* and *false* (the share above *suggested*) over joint-frames whose ±3-frame window "
        "has no gross error; *detected*: share of outlier/swap joint-frames above *suggested*. Jitter alone "
        "adds to the deviation: for white noise of std σ its std is 2.5σ, 0.75 m/s at 30 Hz for σ = 1 cm.",
        "",
        "| role | " + " | ".join(f"{s} p99 | false | detected" for s in synth.SEVERITIES) + " |",
        "|---|" + "---:|" * (3 * len(synth.SEVERITIES)),
    ]
    for role in ROLES:
        cells = []
        for severity in synth.SEVERITIES:
            e = result["corrupted_demo"][severity][role]
            det = "–" if e["outlier_or_swap_detected"] is None else f"{e['outlier_or_swap_detected']:.0%}"
            cells.append(f"{e['p99']:.2f} | {e['false_flag_rate']:.1%} | {det}")
        lines.append(f"| {role} | " + " | ".join(cells) + " |")
    lines += ["", "| clip | source fps | frames at 30 Hz | max speed | max prediction deviation |",
              "|---|---:|---:|---:|---:|"]
    for c in clips_info:
        lines.append(f"| {c['file']} | {c['source_fps']:g} | {c['frames_30hz']} | {c['max_speed']:.2f} | "
                     f"{c['max_prediction']:.2f} |")
    md = "\n".join(lines) + "\n"

    if not args.quick:  # a subset never replaces the full tables
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "speed_limits.json").write_text(json.dumps(result, indent=2) + "\n")
        (args.out / "speed_limits.md").write_text(md)
    print(md)
    return result


if __name__ == "__main__":
    main()
