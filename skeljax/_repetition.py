"""Repetition within the clip: fill a limb's failed stretch from a matching reliable cycle.

Rehabilitation exercises, walks and waves repeat. Where trust detection (Sec. 4.3) marks a limb
chain unreliable for a stretch of frames, smoothing and bone lengths cannot say where a moving
arm was for a second; another repetition of the same motion elsewhere in the clip can. This
stage (not in the paper) runs after trust detection and before the solve:

1. **Chains**: each side of each group of symmetric pairs (`swap_groups`: an arm from the
   shoulder down, a leg from the hip down, …). A chain has *failed* at a frame where any of its
   joints is unreliable; a *stretch* is a maximal run of failed frames.
2. **Body frame**: per frame, an orthonormal frame `R(t)` at the root (left-minus-right of the
   groups' top pairs, the root-to-shoulders direction made orthogonal to it, and their cross
   product), from the reliable observations bridged linearly over gaps. Poses are compared in
   it, so a repetition performed facing another way still matches.
3. **Matching**: for a stretch `[s, e)` and an offset `d`, the cost is the mean squared distance
   between the body-frame, root-relative positions of the joints reliable at both `τ` and
   `τ + d`, over the window `τ ∈ [s − margin, e + margin)`: the rest of the body during the
   stretch and the chain itself around it. Offsets whose source `[s + d, e + d)` holds a failed
   frame of the chain, whose window is covered by less than `min_coverage` of the target's
   reliable joint-frames, or whose RMS cost exceeds `max_cost` are refused; the best remaining
   offset wins (a stretch shorter than `min_frames` or longer than `max_frames`, or without an
   acceptable offset, is left to the solve).
4. **Transplant**: the chain's unreliable joints take the source frame's parent-relative
   vectors, rotated from the source's body frame into the target's (`R(t) R(t + d)ᵀ`) and
   chained from the nearest reliable ancestor; the mismatch against the reliable observations
   just before and just after the stretch is blended in linearly (so the fill meets them).
5. **Gates** (evidence that the stretch is a failure and the match a repetition): the best
   cost must be at most `max_relative_cost` times the mean cost over all offsets that fit (a
   sharp minimum: the clip repeats there); the transplanted bone vectors must meet the observed
   ones just outside the stretch within `max_end_mismatch` (RMS, m); and the observation must lie
   on average at least `min_disagreement` (m) from the fill over the joint-frames to fill (a limb
   that is really elsewhere; the trust tests also flag noisy but roughly right limbs, which the
   solve handles better than a transplant from a noisy other cycle). Measured: README,
   "Tracking failures".

The fill enters the energy as the prediction of those joint-frames (`PredictionTerm`'s `p`) with
weight `u = weight`, and as their initial guess. Everything is a pure function of arrays
(jittable, `vmap`-able; O(frames² · joints) time and O(frames²) memory for the matching, its
offset search run only at the first frame of each stretch that may be filled); padded frames
are never sources. Per-joint
loops over the chains are static index tables (`_tables`), not updates unrolled into the traced
program: XLA compiles one kernel per unfused update, and compile time follows the kernel count.
"""

from __future__ import annotations

import abc
import functools
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ._cumulative import running_max, running_min, running_sum
from ._energy import _scalar
from ._swaps import swap_groups
from ._topology import Topology, _role
from ._trust import bridge_gaps, matmul3, matvec3, sum_squares


class FillResult(eqx.Module):
    """What a fill stage produced.

    **Fields:** `positions` `[frames, joints, 3]` (metres; the fill on `filled` joint-frames, the
    input elsewhere); `filled` bool `[frames, joints]` (unreliable joints, and the joints of their
    chain below them); `offset` int `[frames, chains]`, the source
    offset `d` (frames) used for each chain's stretch (0 where none); `cost` `[frames, chains]`, its
    RMS matching cost (metres; `inf` where none). Diagnostics of the best admissible offset of each
    failed stretch, filled or not (`inf` / 0 elsewhere): `relative_cost` `[frames, chains]`, its
    cost over the mean cost of all offsets that fit (a real repetition is well below 1);
    `disagreement` `[frames, chains]`, the mean distance (m) between the observation and that
    fill over the stretch's joint-frames to fill; `end_mismatch` `[frames, chains]`, the RMS
    mismatch (m) of the transplanted bone vectors against the observed ones just before and after
    the stretch (what the linear blend corrects).
    """

    positions: Float[Array, "frames joints 3"]
    filled: Bool[Array, "frames joints"]
    offset: Int[Array, "frames chains"]
    cost: Float[Array, "frames chains"]
    relative_cost: Float[Array, "frames chains"] | None = None
    disagreement: Float[Array, "frames chains"] | None = None
    end_mismatch: Float[Array, "frames chains"] | None = None


class AbstractFill(eqx.Module):
    """A stage filling unreliable limb stretches before the solve (`RefineConfig.fill`; `None`
    there switches it off). `__call__(positions, reliable, frame_mask, topology)` returns a
    `FillResult`; the fill is the prediction of the filled joint-frames, with weight `weight`,
    and their observation weight is capped at `observation_weight`."""

    weight: eqx.AbstractVar[Float[Array, ""]]
    observation_weight: eqx.AbstractVar[Float[Array, ""]]

    @abc.abstractmethod
    def __call__(
        self,
        positions: Float[Array, "frames joints 3"],
        reliable: Bool[Array, "frames joints"],
        frame_mask: Bool[Array, " frames"],
        topology: Topology,
    ) -> FillResult:
        raise NotImplementedError


@functools.cache
def limb_chains(topology: Topology) -> tuple[tuple[int, ...], ...]:
    """The joints of each side of each `swap_groups` group (parents first): the left arm, the
    right arm, the left leg, …"""
    out = []
    for g in swap_groups(topology):
        for side in (0, 1):
            out.append(tuple(pair[side] for pair in g.pairs))
    return tuple(out)


def body_frames(
    positions: Float[Array, "frames joints 3"], topology: Topology
) -> tuple[Float[Array, "frames 3 3"], Float[Array, "frames 3"]]:
    """Per-frame orthonormal body frame `R` (columns: lateral left-minus-right of the groups' top
    pairs, up from the root to the arm groups' tops, forward) and origin (the root), from
    gap-free `positions` `[frames, joints, 3]` (metres). Without arm groups, camera +y is up."""
    groups = swap_groups(topology)
    root = topology.parents.index(-1)
    origin = positions[:, root]
    lateral = jnp.zeros_like(origin)
    for g in groups:
        a, b = g.pairs[0]
        lateral = lateral + positions[:, a] - positions[:, b]
    if not groups:
        lateral = lateral + jnp.asarray([[1.0, 0.0, 0.0]], positions.dtype)
    arm_tops = [j for g in groups if _role(topology.joints[g.pairs[0][0]]) == "shoulder" for j in g.pairs[0]]
    if arm_tops:
        up = jnp.mean(positions[:, jnp.asarray(arm_tops)], axis=1) - origin
    else:
        up = jnp.broadcast_to(jnp.asarray([0.0, 1.0, 0.0], positions.dtype), origin.shape)

    def unit(v):
        return v / jnp.sqrt(jnp.sum(v * v, axis=-1, keepdims=True) + 1e-12)

    lateral = unit(lateral)
    up = unit(up - jnp.sum(up * lateral, axis=-1, keepdims=True) * lateral)
    forward = jnp.cross(lateral, up)
    return jnp.stack([lateral, up, forward], axis=-1), origin


def stretch_bounds(failed: Bool[Array, "frames chains"]) -> tuple[Int[Array, "frames chains"], Int[Array, "frames chains"]]:
    """For each failed frame, the start `s` and end `e` (exclusive) of its run of failed frames
    (elsewhere `s = e =` the frame)."""
    n = failed.shape[0]
    t = jnp.broadcast_to(jnp.arange(n)[:, None], failed.shape)
    s = running_max(jnp.where(failed, -1, t)) + 1
    e = running_min(jnp.where(failed, n, t), reverse=True)
    return jnp.where(failed, s, t), jnp.where(failed, e, t)


def _diagonals(a: Float[Array, "*batch frames frames"]) -> Float[Array, "*batch frames offsets"]:
    """`out[..., τ, k] = a[..., τ, τ + d_k]` for the offsets `d_k = frames − 1 − k` (`k < 2·frames
    − 1`), 0 where `τ + d_k` is outside the clip. Built by padding and reshaping only (a skew), with
    no frames²-sized index constant for XLA to fold at compile time."""
    n, batch = a.shape[-1], a.shape[:-2]
    padded = jnp.concatenate([a[..., ::-1], jnp.zeros_like(a)], axis=-1).reshape(*batch, -1)
    return padded[..., : n * (2 * n - 1)].reshape(*batch, n, 2 * n - 1)


# Frames per block of the offset search: one block's temporaries are [block, chains, 2·frames − 1].
_SEARCH_BLOCK = 16


class RepetitionFill(AbstractFill):
    """Fill each failed limb stretch from the best-matching reliable stretch of the same clip
    (module docstring: chains, body frame, matching, transplant).

    **Fields:** `weight` (u on the filled joint-frames, 1.0); `observation_weight` (the cap on
    their w, 0.1: a misplaced limb below a flagged joint may pass the tests itself); `max_cost` (m, RMS matching cost
    above which a stretch is not filled, 0.15: picked on the `mocap` clips, 0.08 and 0.15 tried); `min_coverage` (0.6: the share of the target
    window's reliable joint-frames a source must also have reliable); `min_frames` (5: shorter
    stretches, mostly false alarms of the jump test or short outliers, are left to the
    predictions, which bridge them better); the gates (module docstring, step 5; picked on the
    `mocap` development clips, README): `max_relative_cost` (0.85), `max_end_mismatch` (m, 0.10),
    `min_disagreement` (m, 0.12; `inf`, 0 and 0 switch them off); `margin` (static, frames of
    context each side, 8); `max_frames` (static, longest stretch filled, 90); `max_clip_frames`
    (static, 1200: a longer clip, padding included, is not filled at all, since the matching's
    memory grows with frames², measured 52 MB of XLA temporaries at 1 200 frames in float32).
    """

    weight: Float[Array, ""] = eqx.field(default=1.0, converter=_scalar)
    observation_weight: Float[Array, ""] = eqx.field(default=0.1, converter=_scalar)
    max_cost: Float[Array, ""] = eqx.field(default=0.15, converter=_scalar)
    min_coverage: Float[Array, ""] = eqx.field(default=0.6, converter=_scalar)
    min_frames: Float[Array, ""] = eqx.field(default=5, converter=_scalar)
    max_relative_cost: Float[Array, ""] = eqx.field(default=0.85, converter=_scalar)
    min_disagreement: Float[Array, ""] = eqx.field(default=0.12, converter=_scalar)
    max_end_mismatch: Float[Array, ""] = eqx.field(default=0.1, converter=_scalar)
    margin: int = eqx.field(default=8, static=True)
    max_frames: int = eqx.field(default=90, static=True)
    max_clip_frames: int = eqx.field(default=1200, static=True)

    def __check_init__(self):
        if self.margin < 0 or self.max_frames < 1 or self.max_clip_frames < 1:
            raise ValueError(f"RepetitionFill: margin must be ≥ 0, max_frames and max_clip_frames ≥ 1, got "
                             f"{self.margin}, {self.max_frames}, {self.max_clip_frames}")

    def __call__(self, positions, reliable, frame_mask, topology):
        """Fill the failed stretches of every limb chain (see the class docstring)."""
        tab = _tables(topology)
        n_chains = len(tab.chains)
        n, _ = reliable.shape
        dtype = positions.dtype
        # A chain joint hanging from an unreliable joint of its chain is suspect too (a limb
        # misplaced rigidly keeps the bone lengths below its break: only the break is flagged).
        reliable = reliable & frame_mask[:, None]
        reliable = jnp.all(reliable[:, tab.ancestors], axis=-1)
        if not tab.chains or n < 2 or n > self.max_clip_frames:  # the matching is O(frames²) in memory
            return FillResult(positions, jnp.zeros_like(reliable), jnp.zeros((n, n_chains), jnp.int32),
                              jnp.full((n, n_chains), jnp.inf, dtype))
        bridged, has = bridge_gaps(positions, reliable)
        rot, origin = body_frames(bridged, topology)
        local = matvec3(rot[:, None], bridged - origin[:, None], transpose=True)  # Rᵀ (x − o), [frames, joints, 3]

        # Pairwise pose distances and joint counts over joints reliable in both frames, one
        # batched product: [2, frames, frames] (distance, count).
        m = reliable.astype(dtype)
        mf = (m[..., None] * local).reshape(n, -1)
        sq = m * sum_squares(local)
        dist = sq @ m.T + m @ sq.T - 2.0 * mf @ mf.T
        count = m @ m.T
        offsets = (n - 1) - jnp.arange(2 * n - 1)
        # Cumulative sums over τ along each offset's diagonal, [frames + 1, offsets].
        c_dist = running_sum(jnp.concatenate([jnp.zeros((1, 2 * n - 1), dtype), _diagonals(dist)], 0))
        c_count = running_sum(jnp.concatenate([jnp.zeros((1, 2 * n - 1), dtype), _diagonals(count)], 0))

        failed = jnp.any(~reliable[:, None, :] & jnp.asarray(tab.chain_of)[None], axis=-1) & frame_mask[:, None]
        s, e = stretch_bounds(failed)
        a = jnp.clip(s - self.margin, 0, n)
        b = jnp.clip(e + self.margin, 0, n)
        # Per frame: counts of reliable joints, and of failed or padded frames of each chain.
        counts = jnp.concatenate([jnp.sum(m, axis=1, keepdims=True), (failed | ~frame_mask[:, None]).astype(dtype)], 1)
        c_counts = running_sum(jnp.concatenate([jnp.zeros((1, 1 + n_chains), dtype), counts]))
        chain = jnp.arange(n_chains)

        def search(rows):
            """One frame's best offset per chain: `rows` = (s, e, a, b) `[chains]`."""
            s_t, e_t, a_t, b_t = rows
            total = c_dist[b_t] - c_dist[a_t]  # [chains, offsets]
            cnt = c_count[b_t] - c_count[a_t]
            cover = cnt / jnp.maximum(c_counts[b_t, 0] - c_counts[a_t, 0], 1.0)[:, None]
            cost = jnp.sqrt(jnp.maximum(total, 0.0) / jnp.maximum(cnt, 1.0))
            # A source stretch must be real frames with the chain reliable (no failed or padded frame).
            lo, hi = s_t[:, None] + offsets[None, :], e_t[:, None] + offsets[None, :]
            inside = (lo >= 0) & (hi <= n)
            src_bad = c_counts[jnp.clip(hi, 0, n), 1 + chain[:, None]] - c_counts[jnp.clip(lo, 0, n), 1 + chain[:, None]]
            shaped = inside & (offsets != 0)[None, :] & (cover >= self.min_coverage)
            # The clip's own motion: the mean cost over every offset that fits (a repetition is a
            # sharp minimum of it; in a clip that does not repeat the best offset is barely below it).
            typical = jnp.sum(jnp.where(shaped, cost, 0.0), -1) / jnp.maximum(jnp.sum(shaped, -1), 1)
            cost = jnp.where(shaped & (src_bad < 0.5) & (cost <= self.max_cost), cost, jnp.inf)
            return jnp.min(cost, axis=-1), jnp.argmin(cost, axis=-1).astype(jnp.int32), typical

        # Only the first frame of each stretch that may be filled needs the search (every frame
        # of a stretch has the same rows): those frames are sorted first and searched in blocks
        # of `_SEARCH_BLOCK`, and the blocks past them skipped, so a clip pays for its stretches,
        # not for frames × offsets. Under `vmap` the skip is a select (every block runs).
        length = e - s
        fits = (length <= self.max_frames) & (length >= self.min_frames)  # a stretch the fill may fill
        starts = failed & (s == jnp.arange(n)[:, None]) & fits
        needed = jnp.any(starts, axis=1)
        block = min(n, _SEARCH_BLOCK)
        n_blocks = -(-n // block)
        order = jnp.argsort(~needed, stable=True)
        order = jnp.pad(order, (0, n_blocks * block - n), constant_values=n)  # n: no frame (dropped below)
        n_needed = jnp.sum(needed)
        skipped = (jnp.full((block, n_chains), jnp.inf, dtype), jnp.zeros((block, n_chains), jnp.int32),
                   jnp.zeros((block, n_chains), dtype))

        def search_block(i):
            rows = jnp.minimum(jax.lax.dynamic_slice_in_dim(order, i * block, block), n - 1)
            return jax.lax.cond(i * block < n_needed, lambda: jax.vmap(search)((s[rows], e[rows], a[rows], b[rows])),
                                lambda: skipped)

        found = jax.lax.map(search_block, jnp.arange(n_blocks))
        # Back to frame order, then each frame reads its stretch's first frame.
        at_start = tuple(jnp.zeros((n, n_chains), v.dtype).at[order].set(v.reshape(n_blocks * block, n_chains), mode="drop")
                         for v in found)
        cost, k, typical = (jnp.take_along_axis(v, s, axis=0) for v in at_start)
        candidate = failed & jnp.isfinite(cost) & fits
        relative = jnp.where(candidate, cost / jnp.maximum(typical, 1e-9), jnp.inf)
        accept = candidate & (relative <= self.max_relative_cost)
        offset = jnp.where(candidate, offsets[k], 0).astype(jnp.int32)

        fill, end = _transplant(bridged, reliable, rot, tab, topology, offset, s, e)
        joints, member = tab.joints, tab.member[tab.joints]
        take = candidate[:, member] & ~reliable[:, joints] & has[joints][None, :]
        # Evidence of a failure: over the stretch, the observation of the joints to fill lies on
        # average at least `min_disagreement` from the fill (noise flagged by the trust tests does not).
        gap = jnp.sqrt(jnp.sum((positions[:, joints] - fill[:, joints]) ** 2, -1))
        in_chain = jnp.asarray(tab.in_chain, dtype)  # [chains, chain joints]
        per_chain = jnp.stack([jnp.where(take, gap, 0.0), take.astype(dtype)], -1)  # [frames, chain joints, 2]
        c_gap = running_sum(jnp.concatenate([jnp.zeros((1, n_chains, 2), dtype),
                                             jnp.einsum("fjk,cj->fck", per_chain, in_chain)]))
        span = c_gap[e, chain[None, :]] - c_gap[s, chain[None, :]]
        mean_gap = span[..., 0] / jnp.maximum(span[..., 1], 1.0)
        mean_gap = jnp.where(candidate, mean_gap, 0.0)
        end = jnp.where(candidate, end, 0.0)
        accept = accept & (mean_gap >= self.min_disagreement) & (end <= self.max_end_mismatch)
        offset = jnp.where(accept, offset, 0)
        cost = jnp.where(accept, cost, jnp.inf)
        take = take & accept[:, member]
        filled = jnp.zeros_like(reliable).at[:, joints].set(take)
        positions = positions.at[:, joints].set(jnp.where(take[..., None], fill[:, joints], positions[:, joints]))
        return FillResult(positions, filled, offset, cost, relative, mean_gap, end)


class _Tables(NamedTuple):
    """Static index tables of a topology's limb chains (numpy; see `_tables`)."""

    chains: tuple[tuple[int, ...], ...]
    member: np.ndarray  # [joints]: the chain of each joint, -1 for none
    joints: np.ndarray  # [chain joints]: the joints in a chain, ascending
    chain_of: np.ndarray  # [chains, joints] bool
    in_chain: np.ndarray  # [chains, chain joints] bool
    ancestors: np.ndarray  # [joints, depth]: each joint and its ancestors in its own chain (padded with itself)
    path: np.ndarray  # [chain joints, depth + 1]: see `_transplant`


@functools.cache
def _tables(topology: Topology) -> _Tables:
    """The chains' static index tables, so that per-joint Python loops do not unroll into the
    traced program (each unrolled update is a kernel XLA compiles)."""
    chains = limb_chains(topology)
    parents = topology.parents
    n_joints = len(parents)
    member = np.full(n_joints, -1)
    for c, chain in enumerate(chains):
        member[list(chain)] = c
    joints = np.nonzero(member >= 0)[0]
    chain_of = member[None, :] == np.arange(len(chains))[:, None]
    in_chain = member[joints][None, :] == np.arange(len(chains))[:, None]
    depth = max((len(c) for c in chains), default=1)
    ancestors = np.tile(np.arange(n_joints)[:, None], (1, depth))
    for chain in chains:
        for j in chain:
            walk, a = [j], parents[j]
            while a in chain and len(walk) < depth:
                walk.append(a)
                a = parents[a]
            ancestors[j, : len(walk)] = walk
    # `_transplant`'s rebuilt chain joint i is the sum, along the path from it up to the first
    # joint in no chain, of each joint's value (its observation where it is reliable, its step
    # otherwise) until the first reliable one: the path in "extended" indices (i < chain joints: a
    # chain joint; chain joints + q: joint q's bridged observation), padded with its last entry.
    where = {int(j): i for i, j in enumerate(joints)}
    path = np.zeros((len(joints), depth + 1), int)
    for i, j in enumerate(joints):
        walk, a = [i], parents[j]
        while a in where and len(walk) < depth:  # as deep as `depth` passes of `out[parents] + step` reach
            walk.append(where[a])
            a = parents[a]
        walk.append(len(joints) + a)
        path[i] = walk + [walk[-1]] * (depth + 1 - len(walk))
    return _Tables(chains, member, joints, chain_of, in_chain, ancestors, path)


def _transplant(
    bridged: Float[Array, "frames joints 3"],
    reliable: Bool[Array, "frames joints"],
    rot: Float[Array, "frames 3 3"],
    tab: _Tables,
    topology: Topology,
    offset: Int[Array, "frames chains"],
    s: Int[Array, "frames chains"],
    e: Int[Array, "frames chains"],
) -> tuple[Float[Array, "frames joints 3"], Float[Array, "frames chains"]]:
    """Every chain's positions at every frame `t` rebuilt from frame `t + offset[t, c]`: each
    unreliable joint = its parent's (rebuilt) position + the source's parent-relative vector
    rotated by `R(t) R(t + d)ᵀ`, plus a correction blended linearly over the stretch `[s, e)` from
    the mismatch of that vector against the observed one at `s − 1` to the mismatch at `e` (each
    end where both of the bone's joints are reliable there), so that the fill meets the
    observations around it. Joints in no chain keep `bridged`. Also returns, per frame and chain,
    the RMS of those end mismatches (m; over the bones seen at either end, 0 where none)."""
    n, n_joints = reliable.shape
    joints = tab.joints
    cj = tab.member[joints]  # chain of each chain joint
    all_parents = np.maximum(np.asarray(topology.parents), 0)
    parents = all_parents[joints]
    bone = bridged - bridged[:, all_parents]  # [frames, joints, 3]
    t = jnp.broadcast_to(jnp.arange(n)[:, None], s.shape)
    # The three frames each bone vector is needed at, stacked: the frame before the stretch, the
    # frame after it, and the frame itself; [3, frames, chains].
    at = jnp.stack([jnp.clip(s - 1, 0, n - 1), jnp.clip(e, 0, n - 1), t])
    src = jnp.clip(at + offset[None], 0, n - 1)
    # R(at) R(src)ᵀ once per chain (not per chain joint: the products were most of the
    # transplant's run time on short clips), then read by each chain joint.
    ra, rs = rot[at], rot[src]  # [3, frames, chains, 3, 3]
    turn = matmul3(ra, jnp.swapaxes(rs, -1, -2))[:, :, cj]  # ra rsᵀ, [3, frames, chain joints, 3, 3]
    v = bone[src[:, :, cj], joints[None, None, :]]  # [3, frames, chain joints, 3]
    vector = matvec3(turn, v)
    # Mismatches at the two ends (where the bone is seen there), [2, frames, chain joints, 3].
    ends = at[:2, :, cj]
    ok = jnp.stack([s >= 1, e <= n - 1])[:, :, cj]
    seen = ok & reliable[ends, joints[None, None, :]] & reliable[ends, parents[None, None, :]]
    miss = jnp.where(seen[..., None], bone[ends, joints[None, None, :]] - vector[:2], 0.0)
    alpha = ((t - s + 1) / jnp.maximum(e - s + 1, 1)).astype(bridged.dtype)[:, cj, None]
    step = vector[2] + (1 - alpha) * miss[0] + alpha * miss[1]
    # Each unreliable chain joint = its parent's rebuilt position + its step, settled for the
    # chain's depth (`tab.path`): the sum of the values along the path up to the first reliable
    # joint, in one gather instead of one update per level.
    keep = reliable[:, joints]
    value = jnp.concatenate([jnp.where(keep[..., None], bridged[:, joints], step), bridged], 1)
    stop = jnp.concatenate([keep, jnp.ones((n, n_joints), bool)], 1)[:, tab.path]  # [frames, chain joints, depth + 1]
    reach = jnp.cumprod(jnp.concatenate([jnp.ones_like(stop[..., :1]), ~stop[..., :-1]], -1).astype(bridged.dtype), -1)
    rebuilt = jnp.sum(reach[..., None] * value[:, tab.path], axis=-2)
    out = bridged.at[:, joints].set(rebuilt)
    # RMS bone-vector mismatch at the ends, per chain (over the bones seen there).
    in_chain = jnp.asarray(tab.in_chain, bridged.dtype)  # [chains, chain joints]
    sq = jnp.sum(miss**2, axis=(0, -1))
    seen = jnp.sum(jnp.any(miss != 0, -1).astype(bridged.dtype), 0)
    end = jnp.sqrt((sq @ in_chain.T) / jnp.maximum(seen @ in_chain.T, 1.0))
    return out, end
