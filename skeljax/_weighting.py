"""How eq. 10's weights are read: the observation weight `w` and the prediction weight `u`.

The paper prints `u = exp(−k²/2σ²)` and `w = 1 − u` (eq. 12–13), with `k` counting consecutive
frames whose forward and backward predictions disagree; read literally, reliable frames (k = 0)
trust the prediction only. `PaperWeighting` is that reading; `TrustedWeighting` (the default,
measured better against ground truth) keeps reliable observations and lets unreliable joints
follow the prediction.
"""

from __future__ import annotations

import abc
import functools

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ._energy import _scalar
from ._topology import Topology
from ._trust import (
    combined_prediction,
    consecutive_count,
    bridge_gaps,
    prediction_weights,
    second_order_predictions,
)


class Evidence(eqx.Module):
    """What trust detection (Sec. 4.3) found, for a weighting to turn into weights.

    **Fields** (`[frames, joints]` unless stated): `positions` `[frames, joints, 3]` (0 where
    missing), `valid`, `tracked` (the sensor's state), `plausible` (passes the bone and jump
    tests), `reliable` (tracked and plausible), `states`, `frame_mask` `[frames]`,
    `raw_prediction` `[frames, joints, 3]` / `raw_available` / `raw_adequate` (eq. 6–8 on the raw
    observations), `reference_lengths` `[groups]`, `prediction_tolerance` (θ_p, metres).
    """

    positions: Float[Array, "frames joints 3"]
    valid: Bool[Array, "frames joints"]
    tracked: Bool[Array, "frames joints"]
    plausible: Bool[Array, "frames joints"]
    reliable: Bool[Array, "frames joints"]
    states: Int[Array, "frames joints"]
    frame_mask: Bool[Array, " frames"]
    raw_prediction: Float[Array, "frames joints 3"]
    raw_available: Bool[Array, "frames joints"]
    raw_adequate: Bool[Array, "frames joints"]
    reference_lengths: Float[Array, " groups"]
    prediction_tolerance: Float[Array, ""]
    topology: Topology = eqx.field(static=True)

    def initial_fill(self, extrapolate: bool) -> Float[Array, "frames joints 3"]:
        """Each joint bridged linearly over its unreliable frames; a joint never reliable uses its
        observations bridged over its gaps; a joint never observed hangs below its parent at the
        reference length (a guess the energy then corrects). With `extrapolate`, unreliable
        frames at the clip's edges continue the line through the two nearest reliable frames
        (for up to 3 frames) instead of holding the nearest one."""
        x, topo = self.positions, self.topology
        filled, has_reliable = bridge_gaps(x, self.reliable, extrapolate)
        observed, has_valid = bridge_gaps(x, self.valid)
        filled = jnp.where(has_reliable[None, :, None], filled, observed)
        # A joint never observed hangs below its nearest observed ancestor (or the root) by the
        # reference lengths of the bones between: one gather for all joints (a walk down the
        # tree was one scatter per joint).
        chain, group = _ancestry(topo)
        step = jnp.where(group >= 0, self.reference_lengths[np.maximum(group, 0)], 0.0)  # [joints, depth]
        stop = has_valid[chain] | (chain == chain[:, -1:])
        first = jnp.argmax(stop, axis=1)[:, None]
        drop = jnp.take_along_axis(jnp.cumsum(step, axis=1) - step, first, axis=1)[:, 0]
        source = jnp.take_along_axis(jnp.asarray(chain), first, axis=1)[:, 0]
        down = jnp.array([0.0, 1.0, 0.0], x.dtype)[None, None, :]
        return filled[:, source] - drop.astype(x.dtype)[None, :, None] * down


@functools.cache
def _ancestry(topology: Topology) -> tuple[np.ndarray, np.ndarray]:
    """Every joint's path to the root: `chain` `[joints, depth + 1]` (the joint, its parent, …,
    the root, the root repeated to the width) and `group` (the length group of the bone into
    each joint of the chain; −1 at the root)."""
    into = {c: topology.bone_group[b] for b, (_, c) in enumerate(topology.bones)}
    paths = []
    for j in range(topology.n_joints):
        path = [j]
        while topology.parents[path[-1]] >= 0:
            path.append(topology.parents[path[-1]])
        paths.append(path)
    width = max(map(len, paths))
    chain = np.array([p + [p[-1]] * (width - len(p)) for p in paths], dtype=np.int32)
    return chain, np.array([[into.get(int(j), -1) for j in row] for row in chain], dtype=np.int32)


class Weights(eqx.Module):
    """A weighting's output: `prediction` `[frames, joints, 3]` (eq. 8), `obs_weight` (w),
    `pred_weight` (u), `k` (the counter of eq. 12) and `adequate`, all `[frames, joints]`."""

    prediction: Float[Array, "frames joints 3"]
    obs_weight: Float[Array, "frames joints"]
    pred_weight: Float[Array, "frames joints"]
    k: Int[Array, "frames joints"]
    adequate: Bool[Array, "frames joints"]


class AbstractWeighting(eqx.Module):
    """Turns trust evidence into the predictions and the weights `w`, `u` of eq. 10."""

    @abc.abstractmethod
    def __call__(self, evidence: Evidence) -> Weights:
        """The weights for one clip."""


class PaperWeighting(AbstractWeighting):
    """Eq. 12–13 as printed: `u = exp(−k²/2σ²)` on the prediction and `w = 1 − u` on the
    observation everywhere, `k` counting consecutive frames whose forward and backward
    predictions disagree by more than θ_p (so reliable frames, k = 0, trust the prediction).

    **Fields:** `sigma` (σ, frames; paper 3), `extrapolate_edges` (see `Evidence.initial_fill`).
    """

    sigma: Float[Array, ""] = eqx.field(default=3.0, converter=_scalar)
    extrapolate_edges: bool = eqx.field(default=False, static=True)

    def __call__(self, evidence):
        e = evidence
        filled = e.initial_fill(self.extrapolate_edges)
        prediction = jnp.where((e.raw_available & e.raw_adequate)[..., None], e.raw_prediction, filled)
        k = consecutive_count(~e.raw_adequate & e.frame_mask[:, None])
        u, w = prediction_weights(k, self.sigma)
        w = jnp.where(e.valid, w, 0.0)
        u = jnp.where(e.valid, u, 1.0)  # nothing observed: the prediction is all there is
        return Weights(prediction=prediction, obs_weight=w, pred_weight=u, k=k, adequate=e.raw_adequate)


class TrustedWeighting(AbstractWeighting):
    """Reliable joints keep their observation (`w = 1`, `u = 0`); unreliable ones drop it
    (`w = unreliable_weight`, or `inferred_weight` when their only fault is the sensor's inferred
    state) and follow the prediction with `u = prediction_scale · exp(−k²/2σ²)`, `k` counting
    consecutive unreliable frames. Predictions (eq. 6–8) come from the reliable observations only,
    gaps bridged linearly, so that an outlier does not spoil its neighbours' predictions; they are
    also the unreliable joints' initial guess.

    The default `prediction_scale = 0` leaves unreliable joints to the acceleration prior, the bone
    lengths and their down-weighted observation: the trust tests also flag fast but roughly right
    joints, which the extrapolated prediction pulled off course (measured on held-out ground truth:
    README, "Interpretation choices"). The fill stage (`RepetitionFill`) sets its own `u` on the
    joint-frames it fills. `prediction_scale = 1` is eq. 12's weight (the default up to skeljax 0.2).

    **Fields:** `sigma` (σ, frames), `unreliable_weight`, `inferred_weight`, `prediction_scale`,
    `extrapolate_edges`.
    """

    sigma: Float[Array, ""] = eqx.field(default=3.0, converter=_scalar)
    unreliable_weight: Float[Array, ""] = eqx.field(default=0.1, converter=_scalar)
    inferred_weight: Float[Array, ""] = eqx.field(default=0.1, converter=_scalar)
    prediction_scale: Float[Array, ""] = eqx.field(default=0.0, converter=_scalar)
    extrapolate_edges: bool = eqx.field(default=True, static=True)

    def __call__(self, evidence):
        e = evidence
        filled = e.initial_fill(self.extrapolate_edges)
        has = jnp.ones_like(e.valid) & e.frame_mask[:, None]
        f2, f2_ok, b2, b2_ok = second_order_predictions(filled, has)
        pred, avail, adequate = combined_prediction(f2, f2_ok, b2, b2_ok, e.prediction_tolerance)
        prediction = jnp.where((avail & adequate)[..., None], pred, filled)
        k = consecutive_count(~e.reliable & e.frame_mask[:, None])
        u_k, _ = prediction_weights(k, self.sigma)
        u = jnp.where(e.reliable, 0.0, self.prediction_scale * u_k)
        inferred_only = e.plausible & ~e.tracked & (e.states == 1)
        w = jnp.where(
            e.reliable, 1.0, jnp.where(inferred_only, self.inferred_weight, self.unreliable_weight * e.valid)
        )
        return Weights(prediction=prediction, obs_weight=w, pred_weight=u, k=k, adequate=adequate)
