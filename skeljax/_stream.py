"""The paper's live mode: refine frames as they arrive, each output a fixed number of frames late.

The paper predicts every joint from three frames on each side (eq. 6–8) and so outputs frame
`t − 3` when frame `t` arrives. `Stream` does this with a fixed-lag smoother: it keeps the last
`window` frames, and on every new frame runs Algorithm 1 on that window — the offline trust
detection, prediction and weights (`skeljax.prepare`) and the energy of `RefineConfig.terms`,
minimised by `skeljax.solve` — warm-started from the previous window's solution shifted by one
frame, and emits the refined frame `t − delay`. Shapes are fixed (frames not yet seen are padding,
`frame_mask` 0), so one program is compiled per (configuration, topology, window) and reused for
every frame and every body.

Reference bone lengths (eq. 1–5) are estimated online: by default eq. 1–5 over every frame so
far, from a running histogram of the observed lengths per length group (`StreamOptions.length_bins`),
forgetting (after the first `init_frames`, the paper's "first N frames") with a time constant of
`length_memory` frames (bounded state for endless streams); with `length_bins=0`, until N frames
have arrived eq. 1–5 over the frames in the window, then a running robust mean of every frame,
each weighted by eq. 3 against the estimate when it arrived.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Hashable, Mapping
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ._config import RefineConfig
from ._energy import (
    AbstractTerm,
    KnownBoneLengthTerm,
    PerBoneLengthTerm,
    PredictionTerm,
    SymmetricBoneLengthTerm,
)
from ._refine import ClipArrays, prepare
from ._solve import initial_unknowns
from ._swaps import AbstractSwapRepair, OnlineSwaps
from ._topology import Topology, get_topology
from ._trust import (
    angle_weights,
    bone_tracking_factor,
    bone_vectors,
    joint_tracked,
    reference_bone_lengths,
)
from ._window import AbstractWindowSolver, WindowGaussNewtonCG


class StreamOptions(eqx.Module):
    """How the online refinement trades latency, cost and accuracy.

    **Fields:**

    - `delay`: frames between an input frame and its output (paper: 3, the frames its backward
      prediction needs); 0 outputs each frame as it arrives (forward prediction only).
    - `window`: frames in each fixed-lag solve (history + `delay`); `None`: `delay + 13`.
    - `init_frames`: N, the frames after which the reference lengths switch from eq. 1–5 over the
      window to the running estimate (paper: the first N frames; 30 = 1 s at 30 Hz). The offline
      `RefineConfig.reference.init_frames` is not used by a stream.
    - `length_memory`: time constant of the running length estimate, frames (its forgetting
      factor is `1 − 1/length_memory`).
    - `solver`: the window solver, an `AbstractWindowSolver`: `WindowGaussNewtonCG()` (the
      default: a fixed number of Levenberg–Marquardt steps on an explicit Gauss–Newton model,
      each solved by a fixed number of preconditioned CG iterations), `WindowGaussNewton()` (the
      same steps solved exactly along the bone tree; slower on a CPU) or `WindowLBFGS()` (the
      configuration's optimistix solver, as offline; the stream's solver before 2026-12-16).
    - `max_steps`: solver steps per frame (bounds the latency; a warm start needs few); `None`:
      the solver's `default_steps` (the Gauss–Newton solvers: 3, `WindowLBFGS`: 15).
    - `max_gap`: dropped frames (a timestamp gap) up to this many are filled with empty frames and
      refined from their neighbours; a longer gap restarts the window (lengths are kept).
    - `hold_lengths`: the bone-length term (`SymmetricBoneLengthTerm`, `PerBoneLengthTerm`) pulls
      towards the online reference lengths, as a `KnownBoneLengthTerm` of the same weight, instead
      of re-estimating the lengths from each short window (which lets them drift window to window).
    - `length_bins`: `> 0` (default 160): the reference lengths are eq. 1–5 over every frame so
      far, as offline over a clip, from a running histogram of the observed bone lengths with this
      many log-spaced bins per length group (5 mm–1.5 m): eq. 1's weighted mean, then eq. 3
      re-weighting every bin against it on every frame (`length_histogram_update`,
      `histogram_reference_lengths`), so a bad start is outvoted by later frames (online/offline
      error 1.103 / 1.107× at moderate / severe against 1.113 / 1.126×;
      lab/results/stream_diagnosis.txt). 0: eq. 1–5 over the window during the first
      `init_frames`, then the eq. 3 weighted running mean of every frame, each weighted against
      the estimate when it arrived (before 2026-12-16).
    - `prediction_scale`: the weight of the configuration's `PredictionTerm` in the window solve,
      relative to its offline weight (0: the term is left out). In a window the frames after the
      emitted one have forward predictions only, extrapolations from a few noisy frames; leaning
      on them made the online error 1.13× the offline one at delay 3, without them 1.03×
      (benchmarks/results/stream.md). The predictions still drive trust detection and the
      initial guess.
    """

    delay: int = eqx.field(default=3, static=True)
    window: int | None = eqx.field(default=None, static=True)
    init_frames: int = eqx.field(default=30, static=True)
    length_memory: float = eqx.field(default=3000.0, static=True)
    max_steps: int | None = eqx.field(default=None, static=True)
    max_gap: int = eqx.field(default=10, static=True)
    hold_lengths: bool = eqx.field(default=True, static=True)
    prediction_scale: float = eqx.field(default=0.0, static=True)
    solver: AbstractWindowSolver = eqx.field(default_factory=WindowGaussNewtonCG, static=True)
    length_bins: int = eqx.field(default=160, static=True)

    def __check_init__(self):
        if self.delay < 0:
            raise ValueError(f"delay must be ≥ 0, got {self.delay}")
        if self.window is not None and self.window < self.delay + 4:
            raise ValueError(f"window must be ≥ delay + 4 = {self.delay + 4} frames, got {self.window}")
        if not self.prediction_scale >= 0:
            raise ValueError(f"prediction_scale must be ≥ 0, got {self.prediction_scale}")
        if self.length_bins < 0:
            raise ValueError(f"length_bins must be ≥ 0 (0: no histogram), got {self.length_bins}")
        if not isinstance(self.solver, AbstractWindowSolver):
            raise TypeError(f"solver must be an AbstractWindowSolver, got {type(self.solver).__name__}")
        if self.init_frames < 1 or self.steps < 1 or self.max_gap < 0 or not self.length_memory >= 1:
            raise ValueError("init_frames and max_steps must be ≥ 1, max_gap ≥ 0, length_memory ≥ 1")

    @property
    def frames(self) -> int:
        """The window length in frames."""
        return self.delay + 13 if self.window is None else self.window

    @property
    def steps(self) -> int:
        """The solver steps per frame (`max_steps`, or the solver's default)."""
        return self.solver.default_steps if self.max_steps is None else self.max_steps


class StreamState(eqx.Module):
    """Everything a `Stream` carries from one frame to the next (fixed shapes, bounded).

    **Fields:** the window's `positions` `[window, joints, 3]` m (0 where missing), `valid`,
    `states` `[window, joints]`, `frame_mask` `[window]` (False: not yet seen); the previous
    `solution` `[window, joints, 3]` and the frames it covers, `solved` `[window]`; the running
    length sums `length_num`, `length_den` `[groups]` and the current `reference` `[groups]` m;
    `seen` (frames received since the start); `swaps`, the swap repair's online state
    (`AbstractSwapRepair.online_init`; None without one).
    """

    positions: Float[Array, "window joints 3"]
    valid: Bool[Array, "window joints"]
    states: Int[Array, "window joints"]
    frame_mask: Bool[Array, " window"]
    solution: Float[Array, "window joints 3"]
    solved: Bool[Array, " window"]
    reliable: Bool[Array, "window joints"]
    length_num: Float[Array, " groups"]
    length_den: Float[Array, " groups"]
    reference: Float[Array, " groups"]
    seen: Int[Array, ""]
    length_hist: Float[Array, "4 groups bins"] | None = None
    swaps: OnlineSwaps | None = None


def initial_state(
    topology: Topology, window: int, dtype=None, swaps: AbstractSwapRepair | None = None, length_bins: int = 0
) -> StreamState:
    """An empty window (nothing seen) of `window` frames; `swaps`: the configuration's swap
    repair, whose online state (`AbstractSwapRepair.online_init`) the stream carries;
    `length_bins`: `StreamOptions.length_bins`."""
    dtype = dtype or jnp.result_type(float)
    j, g = topology.n_joints, topology.n_groups
    return StreamState(
        length_hist=jnp.zeros((4, g, length_bins), dtype) if length_bins else None,
        swaps=None if swaps is None else swaps.online_init(topology, window, dtype),
        positions=jnp.zeros((window, j, 3), dtype), valid=jnp.zeros((window, j), bool),
        states=jnp.zeros((window, j), jnp.int8), frame_mask=jnp.zeros((window,), bool),
        solution=jnp.zeros((window, j, 3), dtype), solved=jnp.zeros((window,), bool),
        reliable=jnp.zeros((window, j), bool),
        length_num=jnp.zeros((g,), dtype), length_den=jnp.zeros((g,), dtype), reference=jnp.zeros((g,), dtype),
        seen=jnp.zeros((), jnp.int32),
    )


def _shift(a: Array, new: Array) -> Array:
    """Drop the oldest frame of `a` and append `new` (one frame)."""
    return jnp.concatenate([a[1:], new[None].astype(a.dtype)])


def running_length_update(
    num: Float[Array, " groups"],
    den: Float[Array, " groups"],
    reference: Float[Array, " groups"],
    positions: Float[Array, "joints 3"],
    valid: Bool[Array, " joints"],
    tracked: Bool[Array, " joints"],
    topology: Topology,
    half_tracked: Float[Array, ""],
    max_deviation: Float[Array, ""],
    decay: Float[Array, ""] | float,
) -> tuple[Float[Array, " groups"], Float[Array, " groups"]]:
    """One frame's contribution to the running reference lengths (eq. 3 online).

    Each observed bone adds its length with the eq. 3 weight `w = angle (eq. 2) · T (eq. 5) ·
    max(0, 1 − |l − l_ref| / (max_deviation · l_ref))` to its group's sums, which first decay by
    `decay`. Returns the new `(num, den)`; the estimate is `num / den`.
    """
    parents = jnp.asarray([p for p, _ in topology.bones], jnp.int32)
    children = jnp.asarray([c for _, c in topology.bones], jnp.int32)
    group = jnp.asarray(topology.bone_group, jnp.int32)
    x, v, tr = positions[None], valid[None], tracked[None]
    lengths = jnp.sqrt(jnp.sum(bone_vectors(x, parents, children) ** 2, axis=-1))[0]
    seen = (v[:, parents] & v[:, children])[0]
    ref = reference[group]
    dev = jnp.abs(lengths - ref) / jnp.where(ref > 0, ref, 1.0)
    ramp = jnp.where(ref > 0, jnp.clip(1.0 - dev / max_deviation, 0.0, 1.0), 1.0)
    w = angle_weights(x, parents, children)[0] * bone_tracking_factor(tr, parents, children, half_tracked)[0] * ramp
    w = jnp.where(seen, w, 0.0).astype(num.dtype)
    add_num = jax.ops.segment_sum(w * jnp.where(seen, lengths, 0.0), group, num_segments=topology.n_groups)
    add_den = jax.ops.segment_sum(w, group, num_segments=topology.n_groups)
    return decay * num + add_num, decay * den + add_den


LENGTH_RANGE = (0.005, 1.5)  # m: the histogram's outer bin edges (lengths beyond go to the end bins)


def length_histogram_update(
    hist: Float[Array, "4 groups bins"],
    positions: Float[Array, "joints 3"],
    valid: Bool[Array, " joints"],
    tracked: Bool[Array, " joints"],
    topology: Topology,
    options,
    decay: Float[Array, ""] | float,
) -> Float[Array, "4 groups bins"]:
    """One frame's bones added to the running length histogram (`StreamOptions.length_bins`).

    Per length group and log-spaced length bin: the eq. 1 weight (`angle (eq. 2) · T (eq. 5)`,
    T where `options.tracking_in_eq1`) and that weight times the length, then the eq. 3 base
    weight (`T`, · angle where `options.angle_in_eq3`) and that times the length; all first decay
    by `decay`. `options`: the configuration's `ReferenceLengthOptions`.
    """
    parents = jnp.asarray([p for p, _ in topology.bones], jnp.int32)
    children = jnp.asarray([c for _, c in topology.bones], jnp.int32)
    group = jnp.asarray(topology.bone_group, jnp.int32)
    n_groups, n_bins = hist.shape[1:]
    x, v, tr = positions[None], valid[None], tracked[None]
    lengths = jnp.sqrt(jnp.sum(bone_vectors(x, parents, children) ** 2, axis=-1))[0]
    seen = (v[:, parents] & v[:, children])[0]
    lengths = jnp.where(seen, lengths, 0.0)
    t_factor = bone_tracking_factor(tr, parents, children, options.half_tracked)[0]
    w_angle = angle_weights(x, parents, children)[0]
    w1 = jnp.where(seen, w_angle * (t_factor if options.tracking_in_eq1 else 1.0), 0.0)
    w3 = jnp.where(seen, t_factor * (w_angle if options.angle_in_eq3 else 1.0), 0.0)
    lo, hi = LENGTH_RANGE
    pos = jnp.log(jnp.maximum(lengths, lo) / lo) / math.log(hi / lo) * n_bins
    index = group * n_bins + jnp.clip(jnp.floor(pos).astype(jnp.int32), 0, n_bins - 1)
    add = jnp.stack([w1, w1 * lengths, w3, w3 * lengths]).astype(hist.dtype)  # [4, bones]
    add = jax.vmap(lambda a: jax.ops.segment_sum(a, index, num_segments=n_groups * n_bins))(add)
    return decay * hist + add.reshape(hist.shape)


def histogram_reference_lengths(hist: Float[Array, "4 groups bins"], options) -> Float[Array, " groups"]:
    """Eq. 1–5 over the frames in the running histogram (m, `[groups]`): eq. 1's weighted mean
    `l₁`, then eq. 3's mean with every bin re-weighted by the deviation ramp (eq. 4; literal
    where `options.literal_eq4`) of its mean length against `l₁`; eq. 1's where eq. 3 has no
    weight, 0 where the group was never observed."""
    c1, s1, c3, s3 = hist
    den1 = jnp.sum(c1, axis=-1)
    l1 = jnp.where(den1 > 0, jnp.sum(s1, axis=-1) / jnp.where(den1 > 0, den1, 1.0), 0.0)
    mean = s3 / jnp.where(c3 > 0, c3, 1.0)
    dev = jnp.abs(mean - l1[:, None]) / jnp.where(l1 > 0, l1, 1.0)[:, None]
    if options.literal_eq4:
        ramp = jnp.where(dev > options.max_deviation, 0.0, 1.0 - dev / (1.0 / options.max_deviation))
    else:
        ramp = jnp.clip(1.0 - dev / options.max_deviation, 0.0, 1.0)
    den3 = jnp.sum(ramp * c3, axis=-1)
    l3 = jnp.sum(ramp * s3, axis=-1) / jnp.where(den3 > 0, den3, 1.0)
    return jnp.where((den3 > 0) & (l1 > 0), l3, l1)


class StepOutput(eqx.Module):
    """What one compiled step returns besides the new state: the emitted frame (`delay` before
    the newest) and the solve's outcome."""

    positions: Float[Array, "joints 3"]
    reliable: Bool[Array, " joints"]
    steps: Int[Array, ""]
    converged: Bool[Array, ""]


def _window_terms(
    terms: tuple[AbstractTerm, ...], reference: Float[Array, " groups"], topology: Topology, options: StreamOptions
) -> tuple[AbstractTerm, ...]:
    """`terms` as the window solve uses them: an estimating bone-length term replaced by a
    `KnownBoneLengthTerm` at the online reference lengths (`StreamOptions.hold_lengths`), the
    `PredictionTerm` scaled by `StreamOptions.prediction_scale` (left out at 0)."""
    group = jnp.asarray(topology.bone_group, jnp.int32)
    out = []
    for t in terms:
        if options.hold_lengths and isinstance(t, (SymmetricBoneLengthTerm, PerBoneLengthTerm)):
            t = KnownBoneLengthTerm(lengths=reference[group], weight=t.weight, name=t.name)
        elif isinstance(t, PredictionTerm) and options.prediction_scale != 1.0:
            if options.prediction_scale == 0.0:
                continue
            t = eqx.tree_at(lambda term: term.weight, t, t.weight * options.prediction_scale)
        out.append(t)
    return tuple(out)


def stream_step(
    state: StreamState,
    positions: Float[Array | np.ndarray, "joints 3"],
    valid: Bool[Array | np.ndarray, " joints"],
    states: Int[Array | np.ndarray, " joints"],
    fps: Float[Array | np.ndarray, ""],
    config: RefineConfig,
    topology: Topology,
    options: StreamOptions,
) -> tuple[StreamState, StepOutput]:
    """Append one frame to the window and refine the window (one compiled program).

    **Arguments:** the `state`; the new frame's `positions` `[joints, 3]` (m; anything where not
    `valid`), `valid`, `states` `[joints]`; `fps`; the `config`, `topology`, `options`.

    **Returns:** `(new state, StepOutput)`; the window's last frame is the new one.
    """
    dtype = state.positions.dtype
    x_new = jnp.where(valid[:, None], jnp.asarray(positions, dtype), 0.0)
    pos = _shift(state.positions, x_new)
    val = _shift(state.valid, valid)
    sts = _shift(state.states, jnp.where(valid, states, 0))
    mask = _shift(state.frame_mask, jnp.ones((), bool))
    seen = state.seen + 1

    # Reference lengths: over the frames seen so far during the first N, then running.
    ref_opts = config.reference
    tracked_w = joint_tracked(sts, config.trust.inferred_is_tracked) & val
    parents = jnp.asarray([p for p, _ in topology.bones], jnp.int32)
    children = jnp.asarray([c for _, c in topology.bones], jnp.int32)
    group = jnp.asarray(topology.bone_group, jnp.int32)

    # Swap repair with an online form advances by the new frame only (judged against the
    # lengths so far); the window's observations are read through its path, and `prepare`
    # then runs without the stage.
    # The fill from repetition (`config.fill`) searches the whole clip for a matching cycle: a
    # window is too short for one, so the stream leaves it out.
    swap_carry, observed = state.swaps, (pos, val, sts)
    window_config = dataclasses.replace(config, fill=None) if config.fill is not None else config
    if config.swaps is not None and swap_carry is not None:
        swap_carry, repair = config.swaps.online_step(swap_carry, pos, val, mask, topology, state.reference[group])
        observed = tuple(repair.apply(a) for a in observed)
        window_config = dataclasses.replace(window_config, swaps=None)
    n_init = options.init_frames

    def estimate_in_window(_):
        ref = reference_bone_lengths(
            pos, val, tracked_w, mask, parents, children, group, topology.n_groups,
            half_tracked=ref_opts.half_tracked, max_deviation=ref_opts.max_deviation,
            literal_eq4=ref_opts.literal_eq4, tracking_in_eq1=ref_opts.tracking_in_eq1,
            angle_in_eq3=ref_opts.angle_in_eq3,
        )
        return jnp.where(jnp.isfinite(ref), ref, 0.0).astype(dtype)

    # Only the first N frames need the window estimate (a cond: later frames skip its cost).
    in_init = seen <= n_init
    weigh_against = (
        state.reference if options.length_bins else jax.lax.cond(in_init, estimate_in_window, lambda _: state.reference, None)
    )
    # Every frame adds to the running sums (eq. 3 weights against the estimate at its arrival);
    # forgetting starts after the first N frames.
    decay = jnp.where(in_init, 1.0, 1.0 - 1.0 / options.length_memory).astype(dtype)
    num, den = running_length_update(
        state.length_num, state.length_den, weigh_against, x_new, valid, tracked_w[-1], topology,
        ref_opts.half_tracked, ref_opts.max_deviation, decay,
    )
    running = jnp.where(den > 0, num / jnp.where(den > 0, den, 1.0), weigh_against)
    reference = jnp.where(seen < n_init, weigh_against, running)
    hist = state.length_hist
    if options.length_bins:  # eq. 1–5 over every frame so far, from the running histogram
        hist = length_histogram_update(hist, x_new, valid, tracked_w[-1], topology, ref_opts, decay)
        reference = histogram_reference_lengths(hist, ref_opts).astype(dtype)

    arrays = ClipArrays(
        positions=observed[0], valid=observed[1], states=observed[2], frame_mask=mask, fps=jnp.asarray(fps, dtype),
        speed_limits=jnp.asarray(topology.speed_limits, dtype),
    )
    prepared = prepare(arrays, window_config, topology, reference_lengths=reference)
    # Warm start: the previous window's solution, one frame older; new frames from prepare.
    prev = _shift(state.solution, jnp.zeros_like(x_new))
    solved = _shift(state.solved, jnp.zeros((), bool))
    joints0 = jnp.where(solved[:, None, None], prev, prepared.y0[0])
    terms = _window_terms(config.terms, reference, topology, options)
    # In the window's dtype: terms made here (the held lengths) take the default float dtype,
    # float64 where 64-bit is enabled, which would promote a float32 window.
    terms = jax.tree.map(lambda a: a.astype(dtype) if eqx.is_inexact_array(a) else a, terms)
    y0 = initial_unknowns(terms, joints0, prepared.data)
    sol = options.solver.for_config(config)(terms, y0, prepared.data, options.steps)
    joints = jnp.where(mask[:, None, None], sol.joints, 0.0)
    new_state = StreamState(
        positions=pos, valid=val, states=sts, frame_mask=mask, solution=joints, solved=mask,
        reliable=prepared.reliable, length_num=num, length_den=den, reference=reference, seen=seen, swaps=swap_carry,
        length_hist=hist,
    )
    row = options.frames - 1 - options.delay
    out = StepOutput(positions=joints[row], reliable=prepared.reliable[row], steps=sol.steps, converged=sol.converged)
    return new_state, out


@functools.lru_cache(maxsize=32)
def _program(static, topology: Topology, options: StreamOptions, state_def, dynamic_def):
    """The jitted per-frame step for one (static configuration part, topology, options, treedefs
    of the state and of the configuration's array part): a `jax.jit` over the leaves of the state
    and of the configuration's arrays, and the frame. Made once per key and shared by every
    `Stream` with it, so a call hashes no static argument (the configuration's static part took
    ≈ 0.2 ms to hash on every frame) and flattens no module (rebuilding the equinox modules on
    every call took ≈ 0.5 ms of Python per frame; `Stream` keeps the leaves).

    Returns the new state's leaves and the `StepOutput` packed into one vector
    (`_unpack_output`): fetching its four arrays took ≈ 0.4 ms a frame. The state's buffers are
    donated (the new state is written over the old; ≈ 10 % off a frame's latency here), so a
    caller keeps only the leaves the call returns."""

    def step(state, positions, valid, states, fps, dynamic):
        return stream_step(state, positions, valid, states, fps, eqx.combine(dynamic, static), topology, options)

    def flat_step(state_leaves, positions, valid, states, fps, dynamic_leaves):
        state = jax.tree_util.tree_unflatten(state_def, state_leaves)
        dynamic = jax.tree_util.tree_unflatten(dynamic_def, dynamic_leaves)
        new, out = step(state, positions, valid, states, fps, dynamic)
        dtype = out.positions.dtype
        packed = jnp.concatenate([
            out.positions.reshape(-1), out.reliable.astype(dtype), out.steps.astype(dtype)[None],
            out.converged.astype(dtype)[None],
        ])
        return jax.tree_util.tree_leaves(new), packed

    return jax.jit(flat_step, compiler_options=_compiler_options(), donate_argnums=0)


def _unpack_output(packed: np.ndarray, n_joints: int) -> tuple[np.ndarray, np.ndarray, int, bool]:
    """`(positions [joints, 3], reliable [joints], steps, converged)` from the vector that the
    flat program returns (`_program`)."""
    j = n_joints
    return packed[: 3 * j].reshape(j, 3), packed[3 * j : 4 * j] > 0.5, int(packed[4 * j]), bool(packed[4 * j + 1])


def _compiler_options() -> dict | None:
    """XLA options for the per-frame program: on a CPU, XLA's older kernels instead of its
    "fusion emitters" (`xla_cpu_use_fusion_emitters=False`, as the program store compiles), which
    ran the step ≈ 15 % faster here (benchmarks/results/stream_latency.md)."""
    return {"xla_cpu_use_fusion_emitters": False} if jax.default_backend() == "cpu" else None


@dataclasses.dataclass(frozen=True, eq=False)
class StreamFrame:
    """One refined frame out of a `Stream`.

    **Fields:** `index` (frame number since the stream's first frame, on the `fps` grid; dropped
    frames count), `timestamp` (s: the input's, or the grid time of a dropped frame), `positions`
    `[joints, 3]` m, `reliable` `[joints]` (trust flags of the window that emitted it), `received`
    (False for a dropped frame filled in), `steps`, `converged` (the emitting solve's), `lag`
    (frames between this frame and the newest one when it was emitted: `delay`, less at a flush).
    """

    index: int
    timestamp: float
    positions: np.ndarray
    reliable: np.ndarray
    received: bool
    steps: int
    converged: bool
    lag: int


class Stream:
    """Online refinement of one body: push frames as they arrive, get refined frames `delay` late.

    ```python
    stream = skeljax.Stream("kinect_v2", fps=30)           # RefineConfig(), StreamOptions(delay=3)
    for positions, states, t in sensor:                    # [joints, 3] m, [joints] 0/1/2, seconds
        for frame in stream.push(positions, states, t):    # zero frames while filling, else one
            use(frame.positions)                           # (several after dropped frames)
    rest = stream.flush()                                  # the last `delay` frames at the end
    ```

    **Arguments:** `topology` (a `Topology` or preset name), `config` (a `RefineConfig`; the
    offline default), `options` (`StreamOptions`; keywords such as `delay=1` change it), `fps`
    (nominal frame rate: timestamps are placed on its grid; gaps are dropped frames), `dtype`.

    One compiled program serves every `Stream` with the same configuration, topology, window and
    dtype; after the first frame nothing recompiles. The state is a fixed-size window.
    """

    def __init__(
        self,
        topology: Topology | str,
        config: RefineConfig | None = None,
        options: StreamOptions | None = None,
        *,
        fps: float = 30.0,
        dtype=None,
        **option_changes,
    ):
        self.topology = get_topology(topology)
        self.config = RefineConfig() if config is None else config
        options = StreamOptions() if options is None else options
        if option_changes:
            options = dataclasses.replace(options, **option_changes)
        self.options = options
        if not (math.isfinite(fps) and fps > 0):
            raise ValueError(f"fps must be positive, got {fps}")
        self.fps = float(fps)
        self._dtype = np.dtype(dtype or jnp.result_type(float))
        self._dynamic, self._static = eqx.partition(self.config, eqx.is_array)
        self._fps = np.asarray(self.fps, self._dtype)
        leaves, dynamic_def = jax.tree_util.tree_flatten(self._dynamic)
        # The configuration's floating arrays in the stream's dtype: with 64-bit enabled they
        # are float64, and a float32 stream would otherwise promote its window to float64.
        self._dynamic_leaves = [
            jnp.asarray(a, self._dtype) if jnp.issubdtype(jnp.result_type(a), jnp.floating) else a for a in leaves
        ]
        self.reset(keep_lengths=False)
        self._step = _program(self._static, self.topology, self.options, self._state_def, dynamic_def)

    # -- state -------------------------------------------------------------------------
    def reset(self, keep_lengths: bool = True) -> None:
        """Empty the window (the next frame starts a new track); `keep_lengths` keeps the running
        reference lengths (the same person)."""
        old = getattr(self, "_state", None)
        state = initial_state(self.topology, self.options.frames, self._dtype, self.config.swaps, self.options.length_bins)
        if keep_lengths and old is not None:
            state = dataclasses.replace(
                state, length_num=old.length_num, length_den=old.length_den, reference=old.reference, seen=old.seen,
                length_hist=old.length_hist,
            )
        self._state = state
        self._result = None
        self._times: list[tuple[int, float, bool]] = []  # (index, timestamp, received) per window frame
        self._last: tuple[int, float] | None = None if not keep_lengths else getattr(self, "_last", None)
        self._pending = 0  # frames in the window not yet emitted

    @property
    def _state(self) -> StreamState:
        """The `StreamState` (the stream keeps its leaves, `_state_leaves`)."""
        return jax.tree_util.tree_unflatten(self._state_def, self._state_leaves)

    @_state.setter
    def _state(self, state: StreamState) -> None:
        self._state_leaves, self._state_def = jax.tree_util.tree_flatten(state)

    @property
    def reference_lengths(self) -> np.ndarray:
        """The current reference length of every length group `[groups]` (m)."""
        return np.asarray(self._state.reference, dtype=np.float64)

    @property
    def frames_seen(self) -> int:
        return int(self._state.seen)

    # -- pushing -----------------------------------------------------------------------
    def push(self, positions, states=None, timestamp: float | None = None) -> list[StreamFrame]:
        """Add one frame; return the refined frames that became final (usually one).

        **Arguments:** `positions` `[joints, 3]` m (NaN where missing), `states` `[joints]`
        (0/1/2; default tracked), `timestamp` s (default: one frame after the previous). A
        timestamp gap of k > 1 frames inserts k − 1 empty frames (up to `max_gap`; beyond, the
        window restarts); a timestamp not after the previous frame's is ignored (returns []).
        """
        pos = np.asarray(positions, dtype=self._dtype)
        j = self.topology.n_joints
        if pos.shape != (j, 3):
            raise ValueError(f"positions must be [{j}, 3] for topology {self.topology.name!r}, got {pos.shape}")
        st = np.full(j, 2, np.int8) if states is None else np.asarray(states, dtype=np.int8)
        if st.shape != (j,):
            raise ValueError(f"states must be [{j}], got {st.shape}")
        out: list[StreamFrame] = []
        if self._last is None:
            index, t = 0, 0.0 if timestamp is None else float(timestamp)
        else:
            last_index, last_t = self._last
            t = last_t + 1.0 / self.fps if timestamp is None else float(timestamp)
            step = round((t - last_t) * self.fps)
            if not t > last_t:
                return out
            step = max(step, 1)
            if step - 1 > self.options.max_gap:
                out += self.flush()
                self.reset(keep_lengths=True)
            else:
                for k in range(1, step):
                    out += self._advance(np.zeros((j, 3), self._dtype), np.zeros(j, bool), np.zeros(j, np.int8),
                                         last_index + k, last_t + k / self.fps, received=False)
            index = last_index + step
        ok = np.isfinite(pos).all(axis=-1)
        out += self._advance(np.where(ok[:, None], pos, 0.0), ok, st, index, t, received=True)
        self._last = (index, t)
        return out

    def _advance(self, pos, valid, states, index, t, received) -> list[StreamFrame]:
        self._state_leaves, result = self._step(self._state_leaves, pos, valid, states, self._fps, self._dynamic_leaves)
        w = self.options.frames
        self._times = (self._times + [(index, t, received)])[-w:]
        self._pending = min(self._pending + 1, w)
        self._result = result
        d = self.options.delay
        if self._pending <= d:
            return []
        self._pending -= 1
        positions, reliable, steps, converged = _unpack_output(np.asarray(result), self.topology.n_joints)
        return [self._frame(w - 1 - d, d, positions, reliable, steps, converged)]

    def _frame(self, row, lag, positions, reliable, steps, converged) -> StreamFrame:
        index, t, received = self._times[row - (self.options.frames - len(self._times))]
        return StreamFrame(
            index=index, timestamp=t, positions=np.asarray(positions, dtype=np.float64),
            reliable=np.asarray(reliable), received=received, steps=int(steps), converged=bool(converged), lag=lag,
        )

    def flush(self) -> list[StreamFrame]:
        """The frames not yet emitted (the last `delay`), from the latest window; the stream can
        go on afterwards (those frames are not emitted again)."""
        if self._pending == 0:
            return []
        w = self.options.frames
        state = self._state
        solution, reliable = jax.device_get((state.solution, state.reliable))
        _, _, steps, converged = _unpack_output(np.asarray(self._result), self.topology.n_joints)
        frames = [self._frame(w - k, k - 1, solution[w - k], reliable[w - k], steps, converged)
                  for k in range(self._pending, 0, -1)]
        self._pending = 0
        return frames


class MultiStream:
    """One `Stream` per body: bodies appear (a new stream) and leave (flushed and dropped after
    `forget_after` seconds unseen). All streams share one compiled program.

    `push({body_id: (positions, states), ...}, timestamp)` returns `[(body_id, StreamFrame), ...]`.
    """

    def __init__(
        self,
        topology: Topology | str,
        config: RefineConfig | None = None,
        options: StreamOptions | None = None,
        *,
        fps: float = 30.0,
        forget_after: float = 1.0,
        dtype=None,
        **option_changes,
    ):
        self.topology = get_topology(topology)
        self.config = RefineConfig() if config is None else config
        options = StreamOptions() if options is None else options
        self.options = dataclasses.replace(options, **option_changes) if option_changes else options
        self.fps, self.forget_after, self._dtype = float(fps), float(forget_after), dtype
        self.streams: dict[Hashable, Stream] = {}
        self._last_seen: dict[Hashable, float] = {}

    def push(self, bodies: Mapping[Hashable, Any], timestamp: float) -> list[tuple[Hashable, StreamFrame]]:
        """Add one frame of every body seen in it (`{body_id: positions or (positions, states)}`)."""
        out: list[tuple[Hashable, StreamFrame]] = []
        for body, value in bodies.items():
            positions, states = value if isinstance(value, tuple) else (value, None)
            stream = self.streams.get(body)
            if stream is None:
                stream = self.streams[body] = Stream(self.topology, self.config, self.options, fps=self.fps, dtype=self._dtype)
            out += [(body, f) for f in stream.push(positions, states, timestamp)]
            self._last_seen[body] = float(timestamp)
        for body in [b for b, t in self._last_seen.items() if timestamp - t > self.forget_after]:
            out += [(body, f) for f in self.streams.pop(body).flush()]
            del self._last_seen[body]
        return out

    def flush(self) -> list[tuple[Hashable, StreamFrame]]:
        """Every body's frames not yet emitted (the streams stay open)."""
        return [(b, f) for b, s in self.streams.items() for f in s.flush()]
