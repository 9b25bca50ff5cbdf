"""Influence criteria: risk estimates from the residual to the observations and the trace of the
influence matrix `∂x̂/∂y`, estimated by Hutchinson probes through the differentiable solve
(`GCV`, `SURE`, `Discrepancy`; `noise_variance`, the noise level they assume; `_probed`, the
probe itself).
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._config import RefineConfig
from .._refine import ClipArrays, refine_arrays
from .._topology import Topology
from ._criteria import AbstractCriterion, Lanes
from ._pick import MinimumPick


def noise_variance(observed: np.ndarray, mask: np.ndarray, rho: float = 0.0) -> np.ndarray:
    """Robust estimate of the observation noise variance per coordinate (m²) of each lane, from the
    second differences over time of the masked observations: for white noise of variance σ²,
    `y(t+1) − 2y(t) + y(t−1)` has variance 6σ² (for AR(1) noise of lag-one correlation `rho`,
    `2(1 − ρ)(3 − ρ)σ²`), and the median of its square is 0.455 of that (χ² with one degree of
    freedom); the median ignores motion bursts and outliers.

    **Arguments:** `observed` `[lanes, frames, joints, 3]` (m), `mask` bool `[lanes, frames, joints]`,
    `rho` in (−1, 1) (0: white noise).

    **Returns:** `[lanes]` σ² (m²); NaN where fewer than three consecutive masked frames exist.
    """
    if not -1.0 < rho < 1.0:
        raise ValueError(f"rho is a lag-one correlation in (-1, 1), got {rho}")
    d2 = observed[:, 2:] - 2.0 * observed[:, 1:-1] + observed[:, :-2]
    ok = mask[:, 2:] & mask[:, 1:-1] & mask[:, :-2]
    out = np.full(observed.shape[0], np.nan)
    for k in range(observed.shape[0]):
        v = d2[k][ok[k]]
        if v.size:
            out[k] = float(np.median(v**2)) / (0.4549 * 2.0 * (1.0 - rho) * (3.0 - rho))
    return out


def influence_probes(criterion: AbstractCriterion) -> int:
    """The Hutchinson probes `criterion` takes through the solve, its components' included (0: none).

    Those probes are linear solves of the implicit adjoint, and in float32 they do not converge
    (on the demo clip CG, GMRES and BiCGStab all ran to their caps, whatever the tolerance down
    to 1e-4): such criteria need 64-bit JAX (`jax_enable_x64`), which `skeljax search` turns on
    for them."""
    return criterion.probes()


class AbstractInfluenceCriterion(AbstractCriterion):
    """A risk estimate from the residual to the observations and the trace of the influence matrix
    `A = ∂x̂/∂y` (the refinement's effective degrees of freedom), estimated with `probes`
    Rademacher probes through the differentiable solve (forward mode, implicit function theorem):
    `tr A ≈ mean_k z_kᵀ A z_k`. Scored on the trusted observations (`prepare`'s `reliable`), so
    detected outliers and occlusions do not enter the residual."""

    probes_: eqx.AbstractVar[int]

    def probes(self) -> int:
        return self.probes_

    def statistics(self, lanes: Lanes) -> np.ndarray:
        """`[L, 4 + 4·joints]`: the residual sum of squares (m²), the count of scored coordinates,
        the influence trace and `n σ²` over the trusted joint-frames, then the same per joint with
        each joint's own noise variance (`noise_variance` of that joint alone)."""
        m = lanes.reliable & lanes.valid
        r2 = ((lanes.positions - lanes.observed) ** 2).sum(axis=-1)
        rss_j = np.where(m, r2, 0.0).sum(axis=1)
        n_j = 3.0 * m.sum(axis=1)
        div_j = np.where(m, lanes.divergence, 0.0).sum(axis=1)
        n_lanes, n_joints = m.shape[0], m.shape[2]
        s2_j = noise_variance(lanes.observed.transpose(0, 2, 1, 3).reshape(n_lanes * n_joints, -1, 1, 3),
                              m.transpose(0, 2, 1).reshape(n_lanes * n_joints, -1, 1)).reshape(n_lanes, n_joints)
        s2_j = np.where(np.isfinite(s2_j), s2_j, self.noise_variance(lanes)[:, None])
        s2_j = self.per_joint_noise(lanes, s2_j)
        n = n_j.sum(axis=1)
        total = np.stack([rss_j.sum(axis=1), n, div_j.sum(axis=1), n * self.noise_variance(lanes)], axis=-1)
        per_joint = np.stack([rss_j, n_j, div_j, np.where(n_j > 0, n_j * s2_j, 0.0)], axis=-1)
        return np.concatenate([total, per_joint.reshape(n_lanes, -1)], axis=-1)

    def noise_variance(self, lanes: Lanes) -> np.ndarray:
        """Per-lane noise variance per coordinate (m²) that the criterion assumes."""
        return noise_variance(lanes.observed, lanes.reliable & lanes.valid)

    def per_joint_noise(self, lanes: Lanes, estimate: np.ndarray) -> np.ndarray:
        """`[L, joints]` noise variance per coordinate (m²) of each joint the criterion assumes
        (default `estimate`: each joint's own `noise_variance`, the lane's where it has none)."""
        return estimate

    @staticmethod
    def joint_sums(stats: np.ndarray) -> tuple[np.ndarray, ...]:
        """`(rss_j, n_j, div_j, nσ²_j)` `[..., joints]` from statistics `[..., 4 + 4·joints]`."""
        j = stats[..., 4:]
        return j[..., 0::4], j[..., 1::4], j[..., 2::4], j[..., 3::4]


class GCV(AbstractInfluenceCriterion):
    """`"gcv"`: generalised cross-validation, `(RSS/n) / (1 − tr A/n)²`, reported as the RMS joint
    distance `sqrt(3·GCV)` (m) (its floor is the noise level, not 0). Needs no noise level."""

    probes_: int = 2
    name: ClassVar[str] = "gcv"

    def value(self, stats):
        rss, n, div = stats[..., 0], stats[..., 1], stats[..., 2]
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.sqrt(3.0 * (rss / n) / (1.0 - div / n) ** 2)


class AbstractNoiseLevelCriterion(AbstractInfluenceCriterion):
    """An influence criterion that needs the noise level: `sigma` (m, per coordinate) where given,
    else the estimate from the observations (`noise_variance`; per joint, each joint's own)."""

    sigma: eqx.AbstractVar[float | None]

    def noise_variance(self, lanes):
        if self.sigma is not None:
            return np.full(lanes.positions.shape[0], float(self.sigma) ** 2)
        return super().noise_variance(lanes)

    def per_joint_noise(self, lanes, estimate):
        return estimate if self.sigma is None else np.full_like(estimate, float(self.sigma) ** 2)


class SURE(AbstractNoiseLevelCriterion):
    """`"sure"`: Stein's unbiased risk estimate of the mean squared error to the truth,
    `(RSS − nσ² + 2σ² tr A)/n`, reported as the RMS joint error `sqrt(3·max(SURE, 0))` (m); σ is
    `sigma` (m, per coordinate) or estimated from the observations (`noise_variance`). With
    `per_joint`, each joint has its own σ_j (`noise_variance` of that joint; hands are noisier than
    the torso): `Σ_j (RSS_j − n_j σ_j² + 2 σ_j² tr A_j) / n`."""

    probes_: int = 2
    sigma: float | None = None
    per_joint: bool = False
    name: ClassVar[str] = "sure"

    def value(self, stats):
        if self.per_joint:  # heteroscedastic: Σ_j (RSS_j − n_j σ_j² + 2 σ_j² div_j) / n
            rss, n, div, ns2 = self.joint_sums(stats)
            with np.errstate(invalid="ignore", divide="ignore"):
                s2 = np.where(n > 0, ns2 / n, 0.0)
                risk = (rss - ns2 + 2.0 * s2 * div).sum(axis=-1) / n.sum(axis=-1)
                return np.sqrt(3.0 * np.maximum(risk, 0.0))
        rss, n, div, ns2 = stats[..., 0], stats[..., 1], stats[..., 2], stats[..., 3]
        with np.errstate(invalid="ignore", divide="ignore"):
            s2 = ns2 / n
            return np.sqrt(3.0 * np.maximum(rss / n - s2 + 2.0 * s2 * div / n, 0.0))

    def baseline(self, scored):
        return None


class Discrepancy(AbstractNoiseLevelCriterion):
    """`"discrepancy"`: Morozov's discrepancy principle: of the points whose mean squared residual
    to the trusted observations (m² per coordinate) stays within `tau` times the noise variance
    estimated from the data (`noise_variance`, or `sigma` m), the one with the fewest effective
    degrees of freedom `tr A / n` (the strongest regularisation; `tr A` from Hutchinson probes as
    in `GCV`; with `per_joint`, the noise
    level is each joint's own, as `SURE`'s). Value: `tr A / n` where admissible, else `1 + RSS / (n · tau · σ²)` (above every
    admissible value, and lower the nearer the residual is to the noise level): a rule, not an
    estimate of the error, so its pick is the minimum (`MinimumPick`)."""

    probes_: int = 2
    tau: float = 1.0
    sigma: float | None = None
    per_joint: bool = False
    name: ClassVar[str] = "discrepancy"
    unit: ClassVar[str] = ""

    def __check_init__(self):
        if not self.tau > 0.0:
            raise ValueError(f"discrepancy tau must be > 0, got {self.tau}")

    def default_pick(self):
        return MinimumPick()

    def value(self, stats):
        rss, n, div, ns2 = stats[..., 0], stats[..., 1], stats[..., 2], stats[..., 3]
        if self.per_joint:  # the noise level Σ_j n_j σ_j² of each joint's own σ_j
            ns2 = self.joint_sums(stats)[3].sum(axis=-1)
        with np.errstate(invalid="ignore", divide="ignore"):
            excess = rss / (self.tau * ns2)
            return np.where(excess <= 1.0, div / n, 1.0 + excess)


@eqx.filter_jit
def _probed(arrays: ClipArrays, config: RefineConfig, topology: Topology, probes, directions=None):
    """`refine_arrays` and the influence of the observations on the refined joints along `probes`
    `z` `[P, frames, joints, 3]`: `Σ_xyz z ⊙ (∂x̂/∂y) u` averaged over the probes, `[frames, joints]`,
    with `u = directions` (same shape; default `z`: the diagonal blocks of `∂x̂/∂y`; `u = Σz` those
    of `(∂x̂/∂y) Σ`, for correlated noise of covariance `Σ`). Forward mode through the solve:
    optimistix's implicit function theorem."""

    def refined(p):
        out = refine_arrays(eqx.tree_at(lambda a: a.positions, arrays, p), config, topology)
        return out.solution.y[0], out

    _, lin, out = jax.linearize(refined, jnp.asarray(arrays.positions), has_aux=True)
    div = jnp.mean(jnp.sum(probes * jax.vmap(lin)(probes if directions is None else directions), axis=-1), axis=0)
    return out, div


@eqx.filter_jit
def _probed_lanes(arrays: ClipArrays, configs: RefineConfig, topology: Topology, probes):
    return eqx.filter_vmap(lambda a, c, z: _probed(a, c, topology, z))(arrays, configs, probes)


def _rademacher(shape, valid: np.ndarray, seed: int) -> np.ndarray:
    z = np.random.default_rng(seed).choice(np.asarray([-1.0, 1.0]), size=shape)
    return z * valid[None, :, :, None]
