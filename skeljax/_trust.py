"""Reference bone lengths (paper Sec. 4.2), prediction and trust detection (Sec. 4.3).

Pure JAX functions on whole clips. Positions are metres, `[frames, joints, 3]`; `valid` marks
joint-frames that hold a finite observation (and, for padded batches, real frames). Bone index
arrays come from `Topology`: bone `b` joins `parents[b]` to `children[b]` and has length
variable `group[b]`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from ._cumulative import running_max, running_min

# Guard for |x_j − x_i| at zero length: sqrt(d·d + ε²) keeps the gradient finite.
LENGTH_EPS = 1e-9


def sum_last(p: Float[Array, "... k"], keepdims: bool = False) -> Float[Array, "..."]:
    """`Σ_k p_k` over the last axis. A short axis (≤ 4: a 3-vector) is summed as explicit
    additions: XLA:CPU (jaxlib 0.10.2) hands a reduction over a minor axis of 3 to a YNNPACK
    fusion that took 2–3× as long as the whole elementwise remainder of a robust term's value and
    gradient (`lab/energy_speed.py`)."""
    if p.shape[-1] > 4:
        return jnp.sum(p, axis=-1, keepdims=keepdims)
    total = p[..., 0]
    for k in range(1, p.shape[-1]):
        total = total + p[..., k]
    return total[..., None] if keepdims else total


def sum_squares(d: Float[Array, "... k"], keepdims: bool = False) -> Float[Array, "..."]:
    """`Σ_k d_k²` over the last axis (explicit additions for a short axis: `sum_last`)."""
    return sum_last(d * d, keepdims)


def matvec3(a: Float[Array, "*#batch 3 3"], v: Float[Array, "*#batch 3"], transpose: bool = False) -> Float[Array, "... 3"]:
    """`a v` (or `aᵀ v`) for batches of 3×3 blocks (batch axes broadcast), as explicit products
    and additions (see `sum_last`): XLA:CPU runs the equivalent `einsum` as a batched dot of 3×3
    blocks, several times slower (`lab/results/tree_preconditioner.md`)."""
    col = (lambda k: a[..., k, :]) if transpose else (lambda k: a[..., :, k])
    return col(0) * v[..., 0:1] + col(1) * v[..., 1:2] + col(2) * v[..., 2:3]


def matmul3(a: Float[Array, "*#batch 3 3"], b: Float[Array, "*#batch 3 3"], transpose: bool = False) -> Float[Array, "... 3 3"]:
    """`a b` (or `aᵀ b`) for batches of 3×3 blocks, column by column (`matvec3`)."""
    return jnp.stack([matvec3(a, b[..., :, k], transpose) for k in range(3)], axis=-1)


def scale_last(d: Float[Array, "... k"], f: Float[Array, "... 1"]) -> Float[Array, "... k"]:
    """`d · f`, `f` broadcast along the last axis. For a short axis (≤ 4) the product is formed
    per component, so that its gradient in `f` is additions rather than the reduction over a minor
    axis of 3 that `sum_squares` explains."""
    if d.shape[-1] > 4:
        return d * f
    return jnp.stack([d[..., k] * f[..., 0] for k in range(d.shape[-1])], axis=-1)


def safe_norm(d: Float[Array, "... 3"], eps: float = LENGTH_EPS) -> Float[Array, "..."]:
    """`sqrt(d·d + eps²)`: the Euclidean norm with a finite gradient at `d = 0`."""
    return jnp.sqrt(sum_squares(d) + eps * eps)


def bone_vectors(
    positions: Float[Array, "frames joints 3"], parents: Int[Array, " bones"], children: Int[Array, " bones"]
) -> Float[Array, "frames bones 3"]:
    """`d_ij = v_j − v_i` for every bone (paper Sec. 3.1)."""
    return positions[:, children] - positions[:, parents]


def angle_weights(
    positions: Float[Array, "frames joints 3"],
    parents: Int[Array, " bones"],
    children: Int[Array, " bones"],
    camera_axis: Float[Array, "3"] | None = None,
) -> Float[Array, "frames bones"]:
    """Eq. 2: `w_angle = 1 − |cos θ|`, θ the angle between a bone and the camera's optical axis.

    A bone perpendicular to the axis (weight 1) is measured best; one along it (weight 0) worst.
    `camera_axis` defaults to +z. Zero-length bones get weight 0.
    """
    axis = jnp.array([0.0, 0.0, 1.0], positions.dtype) if camera_axis is None else camera_axis
    d = bone_vectors(positions, parents, children)
    norm = jnp.sqrt(jnp.sum(d * d, axis=-1))
    cos = jnp.sum(d * axis[None, None, :], axis=-1) / jnp.where(norm > 0, norm, 1.0)
    return jnp.where(norm > 0, 1.0 - jnp.abs(cos), 0.0)


def joint_tracked(states: Int[Array, "frames joints"], inferred_is_tracked: bool) -> Bool[Array, "frames joints"]:
    """Which joint-frames count as *tracked*: state 2, and state 1 (inferred) if `inferred_is_tracked`."""
    return states >= (1 if inferred_is_tracked else 2)


def bone_tracking_factor(
    tracked: Bool[Array, "frames joints"],
    parents: Int[Array, " bones"],
    children: Int[Array, " bones"],
    half_tracked: float | Float[Array, ""] = 0.8,
) -> Float[Array, "frames bones"]:
    """Eq. 5: `T` = 1 if both joints of a bone are tracked, `half_tracked` (0.8) if one is, 0 if none."""
    n = tracked[:, parents].astype(jnp.int32) + tracked[:, children].astype(jnp.int32)
    one = jnp.ones_like(n, dtype=jnp.result_type(half_tracked, jnp.float32))
    return jnp.where(n == 2, one, jnp.where(n == 1, half_tracked * one, 0.0 * one))


def _group_mean(
    values: Float[Array, "frames bones"],
    weights: Float[Array, "frames bones"],
    group: Int[Array, " bones"],
    n_groups: int,
) -> tuple[Float[Array, " groups"], Float[Array, " groups"]]:
    """Weighted mean per length group, pooling symmetric bones; returns (mean, weight sum)."""
    num = jax.ops.segment_sum(jnp.sum(weights * values, axis=0), group, num_segments=n_groups)
    den = jax.ops.segment_sum(jnp.sum(weights, axis=0), group, num_segments=n_groups)
    return num / jnp.where(den > 0, den, 1.0), den


def reference_bone_lengths(
    positions: Float[Array, "frames joints 3"],
    valid: Bool[Array, "frames joints"],
    tracked: Bool[Array, "frames joints"],
    init_mask: Bool[Array, " frames"],
    parents: Int[Array, " bones"],
    children: Int[Array, " bones"],
    group: Int[Array, " bones"],
    n_groups: int,
    *,
    half_tracked: float | Float[Array, ""] = 0.8,
    max_deviation: float | Float[Array, ""] = 0.5,
    literal_eq4: bool = False,
    tracking_in_eq1: bool = True,
    angle_in_eq3: bool = True,
    camera_axis: Float[Array, "3"] | None = None,
) -> Float[Array, " groups"]:
    """Eq. 1–5: robust reference length of each bone group (metres), over the frames `init_mask`.

    Eq. 1 averages observed lengths with the angle weight of eq. 2 (times the tracking factor T
    of eq. 5 when `tracking_in_eq1`); eq. 3 re-averages with `w = T · r(d/l_ref)` (times the angle
    weight when `angle_in_eq3`), where `d = |l − l_ref|` and the deviation weight `r` is 0 beyond
    `max_deviation · l_ref`. The paper writes eq. 4 as `1 − d / (l_ref / 0.5)` (= 1 − d/(2 l_ref),
    which jumps from 0.75 to 0 at the cut-off); `literal_eq4=True` uses that, the default the
    continuous `1 − d / (max_deviation · l_ref)`. Symmetric bones (same `group`) pool their
    observations. A group with no usable observation falls back to the median observed length
    over the whole clip (NaN if it was never observed).
    """
    d = bone_vectors(positions, parents, children)
    full = jnp.sqrt(jnp.sum(d * d, axis=-1))
    seen = (valid[:, parents] & valid[:, children]) & init_mask[:, None]
    lengths = jnp.where(seen, full, 0.0)
    t_factor = bone_tracking_factor(tracked, parents, children, half_tracked)
    w_angle = angle_weights(positions, parents, children, camera_axis)
    w1 = jnp.where(seen, w_angle * (t_factor if tracking_in_eq1 else 1.0), 0.0)
    l_ref, den1 = _group_mean(lengths, w1, group, n_groups)
    ref_b = l_ref[group][None, :]
    dev = jnp.abs(lengths - ref_b) / jnp.where(ref_b > 0, ref_b, 1.0)
    if literal_eq4:
        r = jnp.where(dev > max_deviation, 0.0, 1.0 - dev / (1.0 / max_deviation))
    else:
        r = jnp.clip(1.0 - dev / max_deviation, 0.0, 1.0)
    w3 = jnp.where(seen, t_factor * r * (w_angle if angle_in_eq3 else 1.0), 0.0)
    l_star, den3 = _group_mean(lengths, w3, group, n_groups)
    # Fallback: the median over the whole clip of every finite observation in the group. It
    # sorts frames × bones values per group (most of this function's time), so it is computed
    # only where some group needs it (under `vmap` both branches run).
    def fallback_median():
        all_seen = valid[:, parents] & valid[:, children]
        per_group = jnp.where(
            (group[None, :, None] == jnp.arange(n_groups)[None, None, :]) & all_seen[:, :, None],
            full[:, :, None],
            jnp.nan,
        )
        return jnp.nanmedian(per_group.reshape(-1, n_groups), axis=0).astype(l_star.dtype)

    needs = ~((den3 > 0) | (den1 > 0))
    median = jax.lax.cond(jnp.any(needs), fallback_median, lambda: jnp.full_like(l_star, jnp.nan))
    return jnp.where(den3 > 0, l_star, jnp.where(den1 > 0, l_ref, median))


def second_order_predictions(
    positions: Float[Array, "frames joints 3"], valid: Bool[Array, "frames joints"]
) -> tuple[
    Float[Array, "frames joints 3"], Bool[Array, "frames joints"], Float[Array, "frames joints 3"], Bool[Array, "frames joints"]
]:
    """Eq. 6–7: forward and backward second-order finite-difference predictions.

    `f_F(t) = 2.5 x(t−1) − 2 x(t−2) + 0.5 x(t−3)` (Taylor expansion at t−1 with backward
    differences, constant Δt) and symmetrically `f_B(t)` from t+1, t+2, t+3. Returns
    `(forward, forward_ok, backward, backward_ok)`; a prediction is ok when its three frames are
    valid (so the first and last three frames have only one side).
    """
    zeros = jnp.zeros_like(positions[:3])
    false = jnp.zeros_like(valid[:3])
    xp = jnp.concatenate([zeros, positions, zeros])
    vp = jnp.concatenate([false, valid, false])
    n = positions.shape[0]

    def shifted(a, s):  # a[t + s] for t in 0..n-1, on the padded array
        return jax.lax.dynamic_slice_in_dim(a, 3 + s, n, axis=0)

    fwd = 2.5 * shifted(xp, -1) - 2.0 * shifted(xp, -2) + 0.5 * shifted(xp, -3)
    bwd = 2.5 * shifted(xp, 1) - 2.0 * shifted(xp, 2) + 0.5 * shifted(xp, 3)
    fwd_ok = shifted(vp, -1) & shifted(vp, -2) & shifted(vp, -3)
    bwd_ok = shifted(vp, 1) & shifted(vp, 2) & shifted(vp, 3)
    return fwd, fwd_ok, bwd, bwd_ok


def combined_prediction(
    forward: Float[Array, "frames joints 3"],
    forward_ok: Bool[Array, "frames joints"],
    backward: Float[Array, "frames joints 3"],
    backward_ok: Bool[Array, "frames joints"],
    tolerance: float | Float[Array, ""],
) -> tuple[Float[Array, "frames joints 3"], Bool[Array, "frames joints"], Bool[Array, "frames joints"]]:
    """Eq. 8: the mean of the forward and backward predictions.

    Returns `(prediction, available, adequate)`. Where only one side exists (clip edges, gaps) the
    prediction is that side; where none exists it is 0 and `available` is False. `adequate` is
    True where both sides exist and lie within `tolerance` (θ_p, metres) of each other, or where
    only one side exists (nothing contradicts it).
    """
    both = forward_ok & backward_ok
    mean = 0.5 * (forward + backward)
    pred = jnp.where(
        both[..., None], mean, jnp.where(forward_ok[..., None], forward, jnp.where(backward_ok[..., None], backward, 0.0))
    )
    gap = jnp.sqrt(jnp.sum((forward - backward) ** 2, axis=-1))
    available = forward_ok | backward_ok
    adequate = jnp.where(both, gap <= tolerance, available)
    return pred, available, adequate


def consecutive_count(flags: Bool[Array, "frames joints"]) -> Int[Array, "frames joints"]:
    """The counter `k` of Sec. 4.3: `k_t = k_{t−1} + 1` where `flags` is set, else 0."""
    t = jnp.arange(flags.shape[0])[:, None]
    last_clear = running_max(jnp.where(flags, -1, t))
    return jnp.where(flags, t - last_clear, 0)


def prediction_weights(
    k: Int[Array, "*shape"], sigma: float | Float[Array, ""] = 3.0
) -> tuple[Float[Array, "*shape"], Float[Array, "*shape"]]:
    """Eq. 12–13: `u = exp(−k² / 2σ²)` (weight of the prediction) and `w = 1 − u` (of the observation)."""
    u = jnp.exp(-(k.astype(jnp.result_type(sigma, jnp.float32)) ** 2) / (2.0 * sigma**2))
    return u, 1.0 - u


def mark_bone_joints(
    bone_flags: Bool[Array, "frames bones"], parents: Int[Array, " bones"], children: Int[Array, " bones"], n_joints: int
) -> Bool[Array, "frames joints"]:
    """Joint-frames touched by a flagged bone (either end)."""
    out = jnp.zeros((bone_flags.shape[0], n_joints), jnp.int32)
    f = bone_flags.astype(jnp.int32)
    out = out.at[:, parents].max(f).at[:, children].max(f)
    return out > 0


def bone_deviation_flags(
    positions: Float[Array, "frames joints 3"],
    valid: Bool[Array, "frames joints"],
    reference: Float[Array, " groups"],
    parents: Int[Array, " bones"],
    children: Int[Array, " bones"],
    group: Int[Array, " bones"],
    tolerance: float | Float[Array, ""],
    min_tolerance: float | Float[Array, ""] = 0.0,
) -> Bool[Array, "frames bones"]:
    """Sec. 4.3, second test: bones whose observed length deviates from the reference by more
    than `max(tolerance · l_ref, min_tolerance)` (the paper's θ = 10, read as 10 %; the floor in
    metres keeps short bones such as hand tips from being flagged by millimetre noise)."""
    d = bone_vectors(positions, parents, children)
    lengths = jnp.sqrt(jnp.sum(d * d, axis=-1))
    ref = reference[group][None, :]
    seen = valid[:, parents] & valid[:, children]
    return seen & (jnp.abs(lengths - ref) > jnp.maximum(tolerance * ref, min_tolerance))


def jump_flags(
    positions: Float[Array, "frames joints 3"],
    prediction: Float[Array, "frames joints 3"],
    available: Bool[Array, "frames joints"],
    max_distance: Float[Array, " joints"],
) -> Bool[Array, "frames joints"]:
    """Sec. 4.3, third test: a joint farther from its prediction than its per-joint limit
    (metres per frame: speed limit / fps)."""
    dist = jnp.sqrt(jnp.sum((positions - prediction) ** 2, axis=-1))
    return available & (dist > max_distance[None, :])


def bridge_gaps(
    positions: Float[Array, "frames joints 3"],
    keep: Bool[Array, "frames joints"],
    extrapolate: bool = False,
    max_extrapolation: int = 3,
) -> tuple[Float[Array, "frames joints 3"], Bool[Array, " joints"]]:
    """Linear interpolation of each joint over the frames where `keep` is False; outside the
    first/last kept frame the nearest kept value, or with `extrapolate` the line through the two
    nearest kept frames, followed for at most `max_extrapolation` frames and then held. Returns `(filled, has_any)`; joints never kept are 0."""
    n = positions.shape[0]
    t = jnp.arange(n)[:, None]
    prev = running_max(jnp.where(keep, t, -1))
    nxt = running_min(jnp.where(keep, t, n), reverse=True)
    has_prev, has_next = prev >= 0, nxt < n
    prev_c, next_c = jnp.clip(prev, 0, n - 1), jnp.clip(nxt, 0, n - 1)
    joint = jnp.arange(positions.shape[1])[None, :]
    xa, xb = positions[prev_c, joint], positions[next_c, joint]
    span = jnp.where(has_prev & has_next, nxt - prev, 1)
    alpha = jnp.where(has_prev & has_next, (t - prev) / span, jnp.where(has_prev, 0.0, 1.0)).astype(positions.dtype)
    filled = (1 - alpha)[..., None] * xa + alpha[..., None] * xb
    if extrapolate:
        # Second-nearest kept frame beyond the clip-edge gap, for the slope.
        prev2 = jnp.take_along_axis(jnp.concatenate([jnp.full_like(prev[:1], -1), prev[:-1]]), jnp.clip(prev_c, 0, n - 1), axis=0)
        next2 = jnp.take_along_axis(jnp.concatenate([nxt[1:], jnp.full_like(nxt[:1], n)]), jnp.clip(next_c, 0, n - 1), axis=0)
        lead = ~has_prev & has_next & (next2 < n)
        tail = has_prev & ~has_next & (prev2 >= 0)
        x_n2 = positions[jnp.clip(next2, 0, n - 1), joint]
        x_p2 = positions[jnp.clip(prev2, 0, n - 1), joint]
        slope_lead = (x_n2 - xb) / jnp.maximum(next2 - nxt, 1)[..., None]
        slope_tail = (xa - x_p2) / jnp.maximum(prev - prev2, 1)[..., None]
        filled = jnp.where(lead[..., None], xb + jnp.maximum(t - nxt, -max_extrapolation)[..., None] * slope_lead, filled)
        filled = jnp.where(tail[..., None], xa + jnp.minimum(t - prev, max_extrapolation)[..., None] * slope_tail, filled)
    filled = jnp.where(keep[..., None], positions, filled)
    has_any = jnp.any(keep, axis=0)
    return jnp.where(has_any[None, :, None], filled, 0.0), has_any
