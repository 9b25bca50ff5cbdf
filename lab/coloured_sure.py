"""Stein's unbiased risk estimate for temporally correlated noise: does it pick λ_accel as ground truth would?

`search.SURE` assumes white observation noise, and the benchmark's jitter is coloured (an AR(1)
process, `synth.NoiseModel.jitter_tau`, plus a white part): `lambda_selection.md` found the
influence criteria under-smoothing. For noise of covariance `Σ` the estimate of the mean squared
error on the trusted coordinates `S` is

    SURE_Σ = (‖x̂_S − y_S‖² − tr Σ_SS + 2 Σ_{i∈S} (A Σ)_ii) / |S|,     A = ∂x̂/∂y,

and `(A Σ)_ii` has the Hutchinson estimate `z_i (A Σ z)_i` (Rademacher `z`): the existing probe
through the differentiable solve with the direction `Σ z` instead of `z`. Here `Σ` is per joint an
AR(1) covariance `σ_j² ρ_j^|t−s|`, applied by two exponential recurrences. Where `σ_j`, `ρ_j` come
from (`--noise`):

- `oracle`: the true errors (noisy − clean) on the trusted joint-frames: what the criterion could
  do with a perfect noise model (not available on real data);
- `residual`: the residual `y − x̂` of the default configuration's fit on the trusted joint-frames;
- `fixed`: `ρ` given (`--rho`), `σ_j` from the second differences of the trusted observations
  (`search.noise_variance`'s median rule, divided by AR(1)'s `2(1 − ρ)(3 − ρ)` instead of white
  noise's 6).

Clips as `lambda_selection.py`'s (`--which mocap`: the accuracy benchmark's three 120-frame
`--quick` segments; `--which mocap_extra --stride 7 --offset K`: its held-out sets, cut to 112
frames), seeds `1000·severity + i`, float64. One axis: λ_accel/λ1 × `FACTORS` of the default, the
other weights at the default. Per severity, pooled over the clips: the ground truth's MPJPE at
each point, the criterion at each point, its pick's MPJPE over the grid's best and over the
default (the issue's goal: ≤ 1.02 and ≤ 1), and the same for white-noise SURE with the same `σ_j`
(`ρ = 0`).

Run: `python lab/coloured_sure.py [--noise oracle|residual|fixed] [--rho 0.5] [--which mocap_extra
--offset 3] [--stem NAME]` → `lab/results/NAME.md/.json` (default `coloured_sure_<noise>`).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp
import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "benchmarks"))  # the benchmarks' shared helpers (lab/ sits beside benchmarks/)
import accuracy  # clip generation shared with the accuracy benchmark

import skeljax
from skeljax import search, synth
from skeljax._host import refine_length
from skeljax._refine import pad_clips, refine_arrays
from skeljax.search import _probed  # the library's probe through the solve, with a direction Σz

FACTORS = (0.25, 0.5, 1.0, 2.0, 4.0)
PROBES = 4


def ar1_covariance_apply(v: np.ndarray, rho: np.ndarray, s2: np.ndarray) -> np.ndarray:
    """`(Σ v)_t = σ_j² Σ_s ρ_j^|t−s| v_s` for `v` `[probes, frames, joints, 3]`, `rho`, `s2` `[joints]`."""
    f, b = np.zeros_like(v), np.zeros_like(v)
    r = rho[None, :, None]
    for t in range(v.shape[1]):
        f[:, t] = v[:, t] + (r * f[:, t - 1] if t else 0.0)
    for t in range(v.shape[1] - 1, -1, -1):
        b[:, t] = v[:, t] + (r * b[:, t + 1] if t < v.shape[1] - 1 else 0.0)
    return s2[None, None, :, None] * (f + b - v)


def noise_model(e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per joint `(ρ_j, σ_j²)` of errors `e` `[frames, joints, 3]` (NaN where not trusted): the
    lag-one correlation over consecutive trusted frames (clipped to [0, 0.99]) and the mean square."""
    s2 = np.nanmean(e**2, axis=(0, 2))
    lag = e[1:] * e[:-1]
    rho = np.nansum(lag, axis=(0, 2)) / np.nansum(np.where(np.isfinite(lag), e[:-1] ** 2, np.nan), axis=(0, 2))
    s2 = np.where(np.isfinite(s2), s2, np.nanmean(s2))
    return np.where(np.isfinite(rho), np.clip(rho, 0.0, 0.99), 0.0), s2


def run(noise: str, rho_fixed: float, which: str, stride: int, offset: int, log=print) -> dict:
    segments = accuracy.load_segments(accuracy.DEFAULT_DATA, which == "mocap", which)[offset::stride]
    if which != "mocap":
        segments = [accuracy.Segment(s.name, s.clean.frames(slice(0, 112))) for s in segments]
    base = skeljax.RefineConfig()
    accel = float(base.weight("lambda_accel"))
    out = {}
    for si, severity in enumerate(synth.SEVERITIES):
        acc = {k: np.zeros(len(FACTORS)) for k in ("err", "count", "rss", "n", "tr_col", "tr_white", "s2")}
        for i, seg in enumerate(segments):
            clip = synth.corrupt(seg.clean, severity, 1000 * si + i).clip
            clean, obs = np.asarray(seg.clean.positions), np.asarray(clip.positions)
            topo, n = clip.topology, clip.n_frames
            arrays = jax.tree.map(lambda a: a[0] if getattr(a, "ndim", 0) else a, pad_clips([clip], refine_length(n)))
            valid = np.isfinite(obs).all(-1)
            fit = refine_arrays(arrays, base, topo)
            trusted = np.asarray(fit.prepared.reliable)[:n] & valid
            if noise == "oracle":
                rho, s2 = noise_model(np.where(trusted[..., None], obs - clean, np.nan))
            elif noise == "residual":
                rho, s2 = noise_model(np.where(trusted[..., None], np.nan_to_num(obs) - np.asarray(fit.solution.y[0])[:n], np.nan))
            else:
                per_joint = np.nan_to_num(obs).transpose(1, 0, 2)[:, :, None, :]  # [joints, frames, 1, 3]
                rho = np.full(topo.n_joints, rho_fixed)
                s2 = search.noise_variance(per_joint, trusted.T[:, :, None], rho_fixed)
            z = np.random.default_rng(7919 * i + 1).choice([-1.0, 1.0], size=(PROBES, *arrays.positions.shape))
            z = z * np.asarray(arrays.valid)[None, :, :, None]
            for k, factor in enumerate(FACTORS):
                config = base.replace(lambda_accel=accel * factor)
                res, div_col = _probed(arrays, config, topo, jnp.asarray(z), jnp.asarray(ar1_covariance_apply(z, rho, s2)))
                _, div_white = _probed(arrays, config, topo, jnp.asarray(z), jnp.asarray(s2[None, None, :, None] * z))
                x = np.asarray(res.solution.y[0])[:n]
                m = np.asarray(res.prepared.reliable)[:n] & valid
                acc["err"][k] += np.linalg.norm(x - clean, axis=-1).sum()
                acc["count"][k] += x.shape[0] * x.shape[1]
                acc["rss"][k] += np.where(m, ((x - np.nan_to_num(obs)) ** 2).sum(-1), 0.0).sum()
                acc["n"][k] += 3 * m.sum()
                acc["tr_col"][k] += np.where(m, np.asarray(div_col)[:n], 0.0).sum()
                acc["tr_white"][k] += np.where(m, np.asarray(div_white)[:n], 0.0).sum()
                acc["s2"][k] += 3 * (m * s2[None, :]).sum()
            log(f"{severity} clip {i}: median ρ {np.median(rho):.2f}, median σ {1e3 * np.sqrt(np.median(s2)):.2f} mm")
        truth = acc["err"] / acc["count"]
        best, default = truth.min(), truth[FACTORS.index(1.0)]
        row = {"mpjpe_mm": (1e3 * truth).tolist()}
        for name, tr in (("coloured", acc["tr_col"]), ("white", acc["tr_white"])):
            sure = (acc["rss"] - acc["s2"] + 2.0 * tr) / acc["n"]
            k = int(np.argmin(sure))
            row[name] = {"rms_mm": (1e3 * np.sqrt(3 * np.maximum(sure, 0))).tolist(), "pick": FACTORS[k],
                         "over_best": truth[k] / best, "over_default": truth[k] / default}
        out[severity] = row
        log(f"{severity}: coloured pick {row['coloured']['pick']} ({row['coloured']['over_best']:.3f} / "
            f"{row['coloured']['over_default']:.3f}), white {row['white']['pick']} "
            f"({row['white']['over_best']:.3f} / {row['white']['over_default']:.3f})")
    return {"segments": [s.name for s in segments], "results": out}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--noise", choices=("oracle", "residual", "fixed"), default="oracle")
    p.add_argument("--rho", type=float, default=0.5)
    p.add_argument("--which", choices=("mocap", "mocap_extra"), default="mocap")
    p.add_argument("--stride", type=int, default=7)
    p.add_argument("--offset", type=int, default=0)
    p.add_argument("--stem")
    p.add_argument("--out", type=Path, default=HERE / "results")
    args = p.parse_args(argv)
    stride = 1 if args.which == "mocap" else args.stride
    start = time.perf_counter()
    result = run(args.noise, args.rho, args.which, stride, args.offset)
    command = "python lab/coloured_sure.py " + " ".join(argv if argv is not None else sys.argv[1:])
    md = [f"# SURE with AR(1) noise, noise model `{args.noise}`" + (f" (ρ = {args.rho})" if args.noise == "fixed" else ""), "",
          f"Command: `{command}`; {time.perf_counter() - start:.0f} s on {os.cpu_count()} shared CPU cores, float64. "
          f"Clips: {', '.join(result['segments'])}. See the script's docstring.", "",
          "λ_accel/λ1 × " + ", ".join(str(f) for f in FACTORS) + " of the default; pick's MPJPE / the grid's best "
          "and / the default (goal ≤ 1.02 and ≤ 1).", "",
          "| severity | MPJPE mm at each point | coloured SURE: pick | / best | / default | white SURE: pick | / best | / default |",
          "|---|---|---:|---:|---:|---:|---:|---:|"]
    for severity, row in result["results"].items():
        c, w = row["coloured"], row["white"]
        md.append(f"| {severity} | {', '.join(f'{v:.2f}' for v in row['mpjpe_mm'])} | {c['pick']} | {c['over_best']:.3f} | "
                  f"{c['over_default']:.3f} | {w['pick']} | {w['over_best']:.3f} | {w['over_default']:.3f} |")
    accuracy.write_results(args.out, args.stem or f"coloured_sure_{args.noise}", "\n".join(md) + "\n",
                           {"command": command, **result})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
