"""Left/right swaps and whole-body flips: detection and repair before the energy solve.

A body tracker that confuses left and right (a person turning, the paper's Fig. 19; the
limb flips every tracker's users report) puts the left limb where the right one is, and reports
it tracked. A swap of a whole limb keeps every bone length, so the bone-deviation test of
Sec. 4.3 cannot see it, and a smooth solve spreads the jump instead of undoing it. This stage
finds and undoes swaps before trust detection.

**Groups and states.** The symmetric pairs of a topology fall into *groups*: the limbs that hang
from the torso (each arm pair from the shoulders or clavicles down, each leg pair from the hips
down, the eyes, the ears, …; `swap_groups`). A group's swap state is 0 (as observed) or a *cut*
`c`: the pairs from pair `c` down are exchanged (a whole arm, or from the elbow down, …; cuts at
the first `max_depth` levels of the group). The whole body flipped is every group cut at its top.
The clip's state is the product over groups, one per frame.

**Costs** (`ViterbiSwaps`), minimised exactly over the state sequence by a Viterbi pass:

- continuity: between consecutive frames, every group joint's displacement under the two
  frames' states, `min(|Δ|², cap²) / σ_v²` (a swap's onset is a jump to the mirror partner);
- bone geometry (off by default, `bone_cap = 0`): each bone's length under the state against its
  median over the clip, `min(((l − l_med) / σ_l)², bone_cap)` with `σ_l = max(bone_scale · l_med,
  bone_floor)` (a cut below the top of a limb breaks the bone above it). On real Kinect v1
  recordings with marker ground truth (`benchmarks/real_gt.py`, lifting: mistracked legs whose
  bones stretch for seconds) this term made the swapped reading look better frame after frame:
  with it (cap 9, the default up to 0.5.10) 5.6 % of the scored joint-frames were swapped, 27 % of
  them really swapped, adding 260 mm each on subject 3; without it 0.97 %, 68 % really swapped,
  and the synthetic swap recall unchanged (0.989). Continuity alone carries a swap's evidence: the
  jumps at its onset and end;
- chirality: the left-to-right directions of the groups' top pairs (shoulders, hips) point the
  same way in a real body; per pair of groups `κ (1 − σ_g σ_h cos)/2`, σ = −1 where a group's
  top pair is exchanged;
- a cost per frame and cut (`swap_cost`: swaps are the exception, so of two equally smooth
  readings the one with fewer swapped frames wins — this decides swaps touching a clip's first or
  last frame) and per cut that starts or ends (`switch_cost`). (Charging a switch at the clip's
  edges too was tried: it makes a flip that runs to the clip's end lose to its complement.)

**Facing** (`facing_weight`, after the Viterbi pass; not in a stream's `online_step`). A
tracker that assumes its subject faces it reads a person who has turned round mirrored, for as
long as they stay turned: the Kinect v1 of `benchmarks/real_gt.py` reports a heading of
θ − 180° for a true θ beyond about ±100°. The reading stays continuous (its heading turns back
instead of on), so continuity cannot see it; anatomy can. An elbow flexes one way only, so the
chirality `c_t = Σ_elbows (u × f)·r / (|u||f||r|)` (`u` upper arm, `f` forearm, `r` the
left-to-right shoulder line) keeps its sign under any rotation of a real body and changes it
under a mirror. The clip's dominant sign is taken as the tracker's convention (a left-handed
coordinate system has the other), and a two-state Viterbi pass (as read, or mirrored whole) with
per-frame costs `w · relu(∓c_t − facing_margin)`, `facing_cost` per mirrored frame and `facing_switch_cost` per
switch mirrors the stretches whose elbows bend the wrong way. Straight arms carry no evidence,
so a mirrored stretch must show bent elbows; nor do elbows that contradict each other (one beyond
the margin each way): a mirror flips both, while one arm's failure (a hand hidden and reported at
the hip, `synth`'s snap) bends one elbow any way (0.5.14 summed them: one motion-capture segment
with `synth.FAILURES` had its last 34 frames mirrored, 71.7 against 26.2 mm; `lab/facing_rules.py`);
nor does an elbow whose wrist lies within `facing_hip_radius` of its own hip, where a tracker puts
a hand it lost (with the other arm straight there is nothing to contradict it).

Everything is a pure function of arrays (jittable, `vmap`-able); padded frames cost nothing.
"""

from __future__ import annotations

import abc
import dataclasses
import functools
import itertools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ._anatomy import body_layout
from ._energy import _scalar
from ._swap_groups import SwapGroup, swap_counts, swap_groups  # noqa: F401 (SwapGroup, swap_counts: re-exported)
from ._topology import Topology
from ._trust import sum_squares


@dataclasses.dataclass(frozen=True)
class _Tables:
    """Static tables of the product state space (numpy)."""

    options: tuple[tuple[tuple[int, ...], ...], ...]  # per group, per option: the pairs exchanged
    choice: np.ndarray  # [states, groups] option of each group
    perm: np.ndarray  # [states, joints] joint read for each joint
    swapped: np.ndarray  # [states, joints]
    top_flipped: np.ndarray  # [states, groups] the group's top pair is exchanged
    changed: np.ndarray  # [states, states] number of cuts that differ
    n_cuts: np.ndarray  # [states] number of cuts a state takes
    hamming: tuple[np.ndarray, ...]  # per group [options, options]: cuts that differ (sum: `changed`)
    body: int  # the state that exchanges every group from its top pair down (the whole body mirrored)


@functools.cache
def _tables(topology: Topology, max_depth: int) -> _Tables:
    groups = swap_groups(topology)
    options, bits = [], []
    for g in groups:
        cuts = [g.below[i] for i in range(len(g.pairs)) if g.depth[i] < max_depth]
        # Every combination of cuts (exchanging twice is no exchange): the closure of swaps
        # that overlap, e.g. a whole-body flip with an arm swapped back from the elbow down.
        # The cuts are independent (each is the only one holding its top pair), so each option
        # has one bit vector: its cost counts the cuts it takes.
        opts, vecs = [], []
        for vec in itertools.product((0, 1), repeat=len(cuts)):
            flipped = np.zeros(len(g.pairs), bool)
            for on, cut in zip(vec, cuts):
                if on:
                    flipped[list(cut)] ^= True
            opts.append(tuple(int(i) for i in np.nonzero(flipped)[0]))
            vecs.append(vec)
        options.append(tuple(opts))
        bits.append(np.array(vecs, dtype=np.int32).reshape(len(opts), len(cuts)))
    options = tuple(options)
    choice = np.array(list(itertools.product(*(range(len(o)) for o in options))), dtype=np.int32).reshape(-1, len(groups))
    n = topology.n_joints
    perm = np.tile(np.arange(n, dtype=np.int32), (len(choice), 1))
    top = np.zeros(choice.shape, bool)
    for s, row in enumerate(choice):
        for g, (grp, k) in enumerate(zip(groups, row)):
            for i in options[g][k]:
                a, b = grp.pairs[i]
                perm[s, a], perm[s, b] = b, a
            top[s, g] = 0 in options[g][k]
    state_bits = np.concatenate([bits[g][choice[:, g]] for g in range(len(groups))] or [np.zeros((len(choice), 0))], axis=1)
    n_cuts = state_bits.sum(-1).astype(np.int32)
    changed = (state_bits[:, None, :] != state_bits[None, :, :]).sum(-1).astype(np.int32)
    hamming = tuple((b[:, None, :] != b[None, :, :]).sum(-1).astype(np.int32) for b in bits)
    # The product states in C order of the groups' options (the group-factored Viterbi step
    # reshapes a [states] message to [options of group 1, options of group 2, …]).
    assert np.array_equal(choice, np.indices([len(o) for o in options]).reshape(len(options), -1).T)
    body = int(np.nonzero(top.all(1) & (n_cuts == len(groups)))[0][0]) if len(groups) else 0
    return _Tables(options, choice, perm, perm != np.arange(n), top, changed, n_cuts, hamming, body)


class SwapResult(eqx.Module):
    """What a swap repair found (all `[frames, joints]`): `source`, the joint whose observation
    each joint takes (the identity where nothing is swapped); `swapped`, the joint-frames taking
    their mirror partner's observation; `state` `[frames]`, the index of the product state."""

    source: Int[Array, "frames joints"]
    swapped: Bool[Array, "frames joints"]
    state: Int[Array, " frames"]

    def apply(self, a: Array) -> Array:
        """`a` `[frames, joints, ...]` with each joint-frame read from its `source`."""
        idx = self.source.reshape(self.source.shape + (1,) * (a.ndim - 2))
        return jnp.take_along_axis(a, idx, axis=1)


class AbstractSwapRepair(eqx.Module):
    """A left/right swap detector: `__call__(positions, valid, frame_mask, topology)` returns a
    `SwapResult` (`RefineConfig.swaps`; `None` there switches the stage off)."""

    @abc.abstractmethod
    def __call__(
        self,
        positions: Float[Array, "frames joints 3"],
        valid: Bool[Array, "frames joints"],
        frame_mask: Bool[Array, " frames"],
        topology: Topology,
    ) -> SwapResult:
        raise NotImplementedError

    def online_init(self, topology: Topology, window: int, dtype) -> OnlineSwaps | None:
        """What `skeljax.Stream` carries from frame to frame for this repair (`online_step`);
        `None` (the default): no online form, so the stream reruns the repair over its whole
        window on every frame."""
        return None

    def online_step(
        self,
        carry: OnlineSwaps,
        positions: Float[Array, "window joints 3"],
        valid: Bool[Array, "window joints"],
        frame_mask: Bool[Array, " window"],
        topology: Topology,
        bone_lengths: Float[Array, " bones"],
    ) -> tuple[OnlineSwaps, SwapResult]:
        """The repair of a stream's window (newest frame last) after one frame arrived, from the
        `carry` of the previous frame; bones judged against `bone_lengths` (m, per bone)."""
        raise NotImplementedError


class OnlineSwaps(eqx.Module):
    """A stream's Viterbi state: the forward `message` `[states]` at the newest frame and, for
    each state there, the states of its best path over the window's frames, `paths` `[states,
    window]` (newest frame last): the backtrack carried forward, so a frame costs one gather
    instead of a pass over the window."""

    message: Float[Array, " states"]
    paths: Int[Array, "states window"]


class SwapCosts(eqx.Module):
    """The costs of a Viterbi pass over product states, the transitions factored by group.

    **Fields:** `emission` `[frames, states]`; `continuity`: per group `[frames, options,
    options]` (into frame t from t − 1; frame 0 zero); `selectors`: per group, the option of
    each product state (static numpy `[states]`); `switch` `[states, states]` and `switch_mask`
    `[frames]`: the cost of changing state, on the frames where it counts; `group_switch`: per
    group `[options, options]`, its part of `switch` (the cuts that differ within the group).
    """

    emission: Float[Array, "frames states"]
    continuity: tuple[Float[Array, "frames _ _"], ...]
    selectors: tuple[tuple[int, ...], ...] = eqx.field(static=True)
    switch: Float[Array, "states states"]
    switch_mask: Float[Array, " frames"]
    group_switch: tuple[Float[Array, "_ _"], ...]

    def push(
        self, message: Float[Array, " states"], t: Int[Array, ""] | int
    ) -> tuple[Float[Array, " states"], Int[Array, " states"]]:
        """`viterbi_push` into frame `t` with the transitions factored by group: the minimum over
        the previous state is taken one group at a time (the last group's option first), which
        is exact because the transition is a sum of per-group costs. Per frame that is `Σ_g
        states·options_g` sums instead of `states²` (and no `[states, states]` matrix: on a CPU
        forming it cost several times the rest). Ties go to the lowest previous state, as in
        `viterbi_push`."""
        sizes = tuple(c.shape[-1] for c in self.continuity)
        n = len(sizes)
        m = message.reshape(sizes)  # axes: previous options of every group
        args = [None] * n
        for g in reversed(range(n)):  # axes < g: previous options; axis g: the one eliminated; > g: next
            step = self.continuity[g][t] + self.switch_mask[t] * self.group_switch[g]  # [previous, next]
            cand = jnp.expand_dims(m, g + 1) + step.reshape((1,) * g + step.shape + (1,) * (n - g - 1))
            m, args[g] = jnp.min(cand, axis=g), jnp.argmin(cand, axis=g).astype(jnp.int32)
        # Each next state's best previous state: the first group's option, then the next group's
        # given it, …
        nxt = [jnp.asarray(a.reshape(-1)) for a in np.indices(sizes)]
        prev = []
        for g in range(n):
            prev.append(args[g][tuple(prev) + tuple(nxt[g:])])
        back = jnp.asarray(0, jnp.int32)
        for g in range(n):
            back = back * sizes[g] + prev[g]
        new = m.reshape(-1) + self.emission[t]
        return new - jnp.min(new), back

    def transition(self, t: Int[Array, ""] | int) -> Float[Array, "states states"]:
        """The `[previous, next]` transition costs into frame `t` (the whole matrix, which `push`
        never forms)."""
        out = self.switch * self.switch_mask[t]
        for c, sel in zip(self.continuity, self.selectors):
            idx = np.asarray(sel)
            out = out + c[t][idx[:, None], idx[None, :]]
        return out


def viterbi(costs: SwapCosts) -> Int[Array, " frames"]:
    """The state sequence minimising `Σ_t emission[t, s_t] + Σ_{t≥1} transition(t)[s_{t−1}, s_t]`
    (exact dynamic programming, one group-factored step per frame: `SwapCosts.push`)."""
    emission = costs.emission

    def forward(message, t):
        return costs.push(message, t)

    last, back = jax.lax.scan(forward, emission[0], jnp.arange(1, emission.shape[0]))
    return viterbi_backtrack(last, jnp.concatenate([jnp.zeros_like(back[:1]), back]))


def viterbi_push(
    message: Float[Array, " states"], transition: Float[Array, "states states"], emission: Float[Array, " states"]
) -> tuple[Float[Array, " states"], Int[Array, " states"]]:
    """One forward step of `viterbi` for a newly arrived frame: the new message (shifted to a
    minimum of 0, so that an endless stream keeps its precision) and each state's best
    predecessor."""
    cand = message[:, None] + transition
    new = jnp.min(cand, axis=0) + emission
    return new - jnp.min(new), jnp.argmin(cand, axis=0).astype(jnp.int32)


def viterbi_backtrack(message: Float[Array, " states"], back: Int[Array, "frames states"]) -> Int[Array, " frames"]:
    """The states of the last `frames` frames on the best path ending at the newest (the exact
    Viterbi path of everything seen so far, restricted to those frames); `back[t]` holds frame
    `t`'s best predecessors."""
    end = jnp.argmin(message).astype(jnp.int32)

    def backward(s, b):
        return b[s], s

    _, states = jax.lax.scan(backward, end, back, reverse=True)
    return states


class ViterbiSwaps(AbstractSwapRepair):
    """Swap repair by an exact Viterbi pass over the product of the groups' swap states (module
    docstring: continuity, bone geometry, chirality, per-frame and per-switch costs).

    **Fields:** `continuity_scale` σ_v (m, 0.05) and `continuity_cap` (m, 0.3) of the continuity
    cost; `bone_scale` (0.1, of the median length) and `bone_floor` (m, 0.02) and `bone_cap` (in σ²; 0, the geometry
    cost off: module docstring; 9 up to 0.5.10) of the geometry cost;
    `chirality_weight` κ (1); `swap_cost` (per cut and frame, 0.5); `switch_cost` (per cut
    starting or ending, 10); `max_depth` (static, 3): cuts at the top three levels of a group
    (shoulder, elbow, wrist; hip, knee, ankle); `online_return_cost` (× `switch_cost` per cut, 1):
    a stream (`online_step`) decides from a prefix, whose best path may end swapped without yet
    having paid to switch back; its decision charges a path ending in a swap state that return,
    so a swap is adopted once its advantage pays for both of its switches, as offline (0: the
    prefix's plain best path; the carried Viterbi message is the same either way).
    `facing_weight` w (per frame and unit of elbow chirality; 0 switches the facing pass off),
    `facing_cost` (per mirrored frame) and `facing_switch_cost` (per switch) of the facing pass
    (module docstring), which runs offline only: a stream's `online_step` does not apply it;
    `facing_hip_radius` (m, 0.15): an elbow whose wrist lies this close to its own hip gives no
    facing evidence (0: every elbow does).
    """

    continuity_scale: Float[Array, ""] = eqx.field(default=0.05, converter=_scalar)
    continuity_cap: Float[Array, ""] = eqx.field(default=0.3, converter=_scalar)
    bone_scale: Float[Array, ""] = eqx.field(default=0.1, converter=_scalar)
    bone_floor: Float[Array, ""] = eqx.field(default=0.02, converter=_scalar)
    bone_cap: Float[Array, ""] = eqx.field(default=0.0, converter=_scalar)
    chirality_weight: Float[Array, ""] = eqx.field(default=1.0, converter=_scalar)
    swap_cost: Float[Array, ""] = eqx.field(default=0.5, converter=_scalar)
    switch_cost: Float[Array, ""] = eqx.field(default=10.0, converter=_scalar)
    max_depth: int = eqx.field(default=3, static=True)
    online_return_cost: Float[Array, ""] = eqx.field(default=1.0, converter=_scalar)
    facing_weight: Float[Array, ""] = eqx.field(default=3.0, converter=_scalar)
    facing_cost: Float[Array, ""] = eqx.field(default=0.2, converter=_scalar)
    facing_switch_cost: Float[Array, ""] = eqx.field(default=10.0, converter=_scalar)
    facing_margin: Float[Array, ""] = eqx.field(default=0.25, converter=_scalar)
    facing_hip_radius: Float[Array, ""] = eqx.field(default=0.15, converter=_scalar)

    def __check_init__(self):
        if self.max_depth < 1:
            raise ValueError(f"ViterbiSwaps.max_depth must be ≥ 1, got {self.max_depth}")

    def costs(
        self,
        positions: Float[Array, "frames joints 3"],
        valid: Bool[Array, "frames joints"],
        frame_mask: Bool[Array, " frames"],
        topology: Topology,
        bone_lengths: Float[Array, " bones"] | None = None,
    ) -> SwapCosts:
        """The costs of the Viterbi pass (dimensionless; see the module docstring). Bones are
        judged against their median observed length over the frames, or against `bone_lengths`
        (m, per bone; 0: unknown) where given."""
        tab = _tables(topology, self.max_depth)
        groups = swap_groups(topology)
        dtype = positions.dtype
        m = frame_mask.astype(dtype)
        valid = valid & frame_mask[:, None]
        x = jnp.where(valid[..., None], positions, 0.0)
        n_states = tab.choice.shape[0]

        # Continuity, per group: [frames, options, options] (into frame t from t − 1).
        pair_m = m[1:] * m[:-1]
        continuity, selectors = [], []
        cap2 = self.continuity_cap**2
        for g, grp in enumerate(groups):
            joints = np.array([j for pair in grp.pairs for j in pair], dtype=np.int32)
            local = {int(j): i for i, j in enumerate(joints)}
            perms = np.tile(np.arange(len(joints)), (len(tab.options[g]), 1))
            for k, opt in enumerate(tab.options[g]):
                for i in opt:
                    a, b = grp.pairs[i]
                    perms[k, local[a]], perms[k, local[b]] = local[b], local[a]
            y = x[:, joints][:, perms]  # [frames, options, n, 3]
            d2 = sum_squares(y[1:, None, :, :] - y[:-1, :, None, :])  # [t, prev, next, n]
            # A pair counts only where both its joints are usable in both frames: the same terms
            # for every state, so that no state gets cheaper by reading fewer observations.
            pv = valid[:, joints[0::2]] & valid[:, joints[1::2]]
            both = jnp.repeat(pv[1:] & pv[:-1], 2, axis=-1)[:, None, None, :]
            c = jnp.sum(jnp.where(both, jnp.minimum(d2, cap2), 0.0), axis=-1) / self.continuity_scale**2
            c = jnp.concatenate([jnp.zeros_like(c[:1]), c * pair_m[:, None, None]])
            continuity.append(c)
            selectors.append(tuple(int(k) for k in tab.choice[:, g]))

        # Bone geometry under each state: [frames, states, bones].
        parents = np.array([p for p, _ in topology.bones], dtype=np.int32)
        children = np.array([c for _, c in topology.bones], dtype=np.int32)
        moved = np.nonzero((tab.perm[:, parents] != parents).any(0) | (tab.perm[:, children] != children).any(0))[0]
        emission = jnp.zeros((positions.shape[0], n_states), dtype)
        if moved.size:
            mirror = np.arange(topology.n_joints)
            for a, b in topology.symmetric:
                mirror[topology.index[a]], mirror[topology.index[b]] = topology.index[b], topology.index[a]
            pm, cm = parents[moved], children[moved]
            # A bone reads each end from its own joint or its mirror: four readings per bone,
            # spread to the product states by a static one-hot product (a gather per state
            # costs far more on a CPU).
            ends = np.stack([np.stack([pm, cm]), np.stack([pm, mirror[cm]]),
                             np.stack([mirror[pm], cm]), np.stack([mirror[pm], mirror[cm]])])  # [4, 2, bones]
            length = jnp.sqrt(sum_squares(x[:, ends[:, 0]] - x[:, ends[:, 1]]) + 1e-12)  # [frames, 4, bones]
            reading = 2 * (tab.perm[:, pm] != pm) + (tab.perm[:, cm] != cm)  # [states, bones] index into the 4
            spread = np.zeros((len(tab.perm), 4, moved.size))
            spread[np.arange(len(tab.perm))[:, None], reading, np.arange(moved.size)[None, :]] = 1.0
            ok = (valid[:, pm] & valid[:, cm] & valid[:, mirror[pm]] & valid[:, mirror[cm]])[:, None, :]
            if bone_lengths is None:
                observed = jnp.where(valid[:, pm] & valid[:, cm], length[:, 0], jnp.nan)
                med = jnp.nanmedian(observed, axis=0)
                med = jnp.where(jnp.isfinite(med), med, 0.0)
            else:
                med = jnp.asarray(bone_lengths, dtype)[moved]
            scale = jnp.maximum(self.bone_scale * med, self.bone_floor)
            z2 = jnp.minimum(((length - med[None, None, :]) / scale[None, None, :]) ** 2, self.bone_cap)
            z2 = jnp.where(ok & (med > 0)[None, None, :], z2, 0.0)
            emission = emission + z2.reshape(z2.shape[0], -1) @ jnp.asarray(spread.reshape(len(spread), -1).T, dtype)

        # Chirality between the groups' top pairs.
        tops = [grp.pairs[0] for grp in groups]
        for g, h in itertools.combinations(range(len(groups)), 2):
            (a, b), (c, d) = tops[g], tops[h]
            dg, dh = x[:, a] - x[:, b], x[:, c] - x[:, d]
            ok = valid[:, a] & valid[:, b] & valid[:, c] & valid[:, d]
            cos = jnp.sum(dg * dh, -1) / jnp.sqrt(jnp.sum(dg**2, -1) * jnp.sum(dh**2, -1) + 1e-12)
            sign = jnp.asarray(np.where(tab.top_flipped[:, g] ^ tab.top_flipped[:, h], -1.0, 1.0), dtype)
            emission = emission + jnp.where(ok, 1.0, 0.0)[:, None] * self.chirality_weight * (1 - sign[None, :] * cos[:, None]) / 2

        n_swapped = jnp.asarray(tab.n_cuts, dtype)
        emission = (emission + self.swap_cost * n_swapped[None, :]) * m[:, None]
        return SwapCosts(
            emission=emission, continuity=tuple(continuity), selectors=tuple(selectors),
            switch=self.switch_cost * jnp.asarray(tab.changed, dtype),
            switch_mask=jnp.concatenate([jnp.zeros_like(m[:1]), pair_m]),
            group_switch=tuple(self.switch_cost * jnp.asarray(h, dtype) for h in tab.hamming),
        )

    def online_init(self, topology, window, dtype):
        n_states, n_groups = _tables(topology, self.max_depth).choice.shape
        if n_groups == 0:
            return None
        return OnlineSwaps(jnp.zeros((n_states,), dtype), jnp.zeros((n_states, window), jnp.int32))

    def online_step(self, carry, positions, valid, frame_mask, topology, bone_lengths):
        # The fixed-lag Viterbi: the forward pass advances by the newest frame only, and each
        # state's best path over the window (the backtrack, carried forward: the path into state
        # s is its best predecessor's, shifted, then s) gives the window the exact best path of
        # everything seen so far. Bones are judged against the stream's running lengths instead
        # of a median over the short window. The decision charges a path that ends swapped the
        # switch back it has not paid yet (`online_return_cost`): with a 3-frame lookahead, noise
        # that favours a mirror reading for a few frames otherwise swaps those frames.
        tab = _tables(topology, self.max_depth)
        c = self.costs(positions[-2:], valid[-2:], frame_mask[-2:], topology, bone_lengths)
        message, back = c.push(carry.message, 1)
        n_states = message.shape[0]
        paths = jnp.concatenate([carry.paths[back, 1:], jnp.arange(n_states, dtype=jnp.int32)[:, None]], axis=1)
        back_home = self.online_return_cost * self.switch_cost * jnp.asarray(tab.changed[:, 0], message.dtype)
        state = paths[jnp.argmin(message + back_home)]
        result = SwapResult(jnp.asarray(tab.perm)[state], jnp.asarray(tab.swapped)[state] & frame_mask[:, None], state)
        return OnlineSwaps(message, paths), result

    def __call__(
        self,
        positions: Float[Array, "frames joints 3"],
        valid: Bool[Array, "frames joints"],
        frame_mask: Bool[Array, " frames"],
        topology: Topology,
    ) -> SwapResult:
        """Detect swaps: the minimum-cost state sequence and the joint each joint-frame reads."""
        tab = _tables(topology, self.max_depth)
        if tab.choice.shape[1] == 0:  # no symmetric pairs: nothing can be swapped
            f, j = valid.shape
            return SwapResult(jnp.broadcast_to(jnp.arange(j, dtype=jnp.int32), (f, j)), jnp.zeros((f, j), bool),
                              jnp.zeros((f,), jnp.int32))
        state = viterbi(self.costs(positions, valid, frame_mask, topology))
        # A frame found mirrored reads the whole body mirrored, whatever the pass above chose
        # there: inside a turned-away stretch its partial swaps follow the reading's noise
        # (mirroring them instead measured 0.873 against 0.854× raw on the real pairs).
        mirror = self.facing(jnp.asarray(tab.perm)[state], positions, valid, frame_mask, topology)
        state = jnp.where(mirror, tab.body, state)
        return SwapResult(jnp.asarray(tab.perm)[state], jnp.asarray(tab.swapped)[state] & frame_mask[:, None], state)

    def facing(
        self,
        source: Int[Array, "frames joints"],
        positions: Float[Array, "frames joints 3"],
        valid: Bool[Array, "frames joints"],
        frame_mask: Bool[Array, " frames"],
        topology: Topology,
    ) -> Bool[Array, " frames"]:
        """The frames to mirror whole (module docstring, "Facing"): a two-state Viterbi pass on the
        elbow chirality of the positions read through `source` (the swap repair's), signed by the
        clip's dominant chirality. All False where `facing_weight` is 0."""
        x = jnp.take_along_axis(positions, source[..., None], axis=1)
        ok = jnp.take_along_axis(valid, source, axis=1) & frame_mask[:, None]
        x = jnp.where(ok[..., None], x, 0.0)
        per_elbow = elbow_chirality(x, ok, topology, self.facing_hip_radius)
        per_elbow = per_elbow * frame_mask.astype(positions.dtype)[:, None]
        per_elbow = per_elbow * jnp.where(jnp.sum(per_elbow) < 0, -1.0, 1.0)  # the clip's convention; padding adds nothing
        # A mirror flips both elbows; one arm's failure (a hand reported at the hip) bends one elbow
        # any way. Elbows that contradict each other beyond `margin` are no evidence.
        margin, weight = self.facing_margin, self.facing_weight
        contradict = jnp.any(per_elbow > margin, axis=1) & jnp.any(per_elbow < -margin, axis=1)
        c = jnp.where(contradict, 0.0, jnp.sum(per_elbow, axis=1))
        # Only chirality beyond `margin` is evidence: a straight arm's noise and a few degrees of
        # hyperextension give either sign.
        emission = jnp.stack([weight * jax.nn.relu(-c - margin),
                              weight * jax.nn.relu(c - margin) + self.facing_cost], axis=1)
        emission = emission * frame_mask[:, None]
        transition = self.facing_switch_cost * jnp.array([[0.0, 1.0], [1.0, 0.0]], positions.dtype)

        last, back = jax.lax.scan(lambda m, e: viterbi_push(m, transition, e), emission[0], emission[1:])
        states = viterbi_backtrack(last, jnp.concatenate([jnp.zeros_like(back[:1]), back]))
        return (states == 1) & (weight > 0)


def elbow_chirality(
    positions: Float[Array, "frames joints 3"],
    valid: Bool[Array, "frames joints"],
    topology: Topology,
    hip_radius: Float[Array, ""] | float = 0.0,
) -> Float[Array, "frames elbows"]:
    """Per elbow `(u × f)·r / (|u||f||r|)` (dimensionless, per frame; module docstring, "Facing"):
    `u` the upper arm, `f` the forearm, `r` the left-to-right shoulder line; 0 where a joint is
    missing or the wrist lies within `hip_radius` (m) of its own side's hip; no column where the
    topology has no shoulders or elbows. Its sign is the same for every pose of a real body and
    changes under a mirror."""
    lay = body_layout(topology)
    columns = []
    if lay.shoulders is not None:
        left, right = lay.shoulders
        r = positions[:, right] - positions[:, left]
        for (p, j, d, _), side in zip(lay.hinges, lay.hinge_side):
            if side < 0:  # knees: straight for most of a standing clip, and measured weaker (docs/swaps.md)
                continue
            u, f = positions[:, j] - positions[:, p], positions[:, d] - positions[:, j]
            norm = jnp.sqrt(sum_squares(u) * sum_squares(f) * sum_squares(r) + 1e-18)
            ok = valid[:, p] & valid[:, j] & valid[:, d] & valid[:, left] & valid[:, right]
            if lay.hips is not None:  # a wrist at its own hip is where a tracker puts a hand it lost
                hip = lay.hips[0] if p == left else lay.hips[1]
                at_hip = valid[:, hip] & (sum_squares(positions[:, d] - positions[:, hip]) < hip_radius**2)
                ok = ok & ~at_hip
            columns.append(jnp.where(ok, jnp.sum(jnp.cross(u, f) * r, -1) / norm, 0.0))
    return jnp.stack(columns, axis=1) if columns else jnp.zeros((positions.shape[0], 0), positions.dtype)
