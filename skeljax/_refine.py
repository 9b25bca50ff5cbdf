"""Algorithm 1 of the paper end to end: reference lengths → trust → prediction → energy → solve."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ._cache import enable_compilation_cache
from ._clip import Clip
from ._config import RefineConfig
from ._energy import EnergyArgs
from ._host import Refined, padded_fields, refine_length, unpack
from ._programs import program_key, program_store
from ._solve import Solution, initial_unknowns, solve
from ._timegrid import TimeGrid, to_time_grid
from ._topology import Topology
from ._trust import (
    bone_deviation_flags,
    combined_prediction,
    joint_tracked,
    jump_flags,
    mark_bone_joints,
    reference_bone_lengths,
    second_order_predictions,
)
from ._weighting import Evidence


class ClipArrays(eqx.Module):
    """One clip (or, with a leading batch axis on every field, a stack of clips) as arrays.

    **Fields:** `positions` `[frames, joints, 3]` metres (0 where missing), `valid` (finite
    observation on a real frame), `states` (0/1/2), `frame_mask` `[frames]` (False on padding),
    `fps` (scalar), `speed_limits` `[joints]` m/s.
    """

    positions: Float[Array | np.ndarray, "*batch frames joints 3"]
    valid: Bool[Array | np.ndarray, "*batch frames joints"]
    states: Int[Array | np.ndarray, "*batch frames joints"]
    frame_mask: Bool[Array | np.ndarray, "*batch frames"]
    fps: Float[Array | np.ndarray, "*batch"]
    speed_limits: Float[Array | np.ndarray, "*batch joints"]

    @classmethod
    def from_clip(cls, clip: Clip, length: int | None = None, dtype=None) -> ClipArrays:
        """The arrays of one clip, padded to `length` frames (default: its own)."""
        # np.asarray keeps 0-d items arrays (numpy scalars would be static under filter_jit).
        return jax.tree.map(lambda a: np.asarray(a[0]), pad_clips([clip], clip.n_frames if length is None else length, dtype))


def _float_dtype(dtype=None) -> np.dtype:
    return np.dtype(dtype or jnp.result_type(float))


def pad_clips(clips: Sequence[Clip], length: int, dtype=None) -> ClipArrays:
    """`ClipArrays` stacked over `clips` (one topology) and padded to `length` frames: padded
    frames have `frame_mask` False, `valid` False, position 0 and state 0 (numpy-backed;
    `skeljax._host.padded_fields`)."""
    return ClipArrays(**padded_fields(clips, length, _float_dtype(dtype)))


class Prepared(eqx.Module):
    """What trust detection and prediction produce, before the solve (all `[frames, joints]`-shaped
    unless stated): the initial guess `y0`, the energy's `data`, `reliable`, `reference_lengths`
    `[groups]`, `prediction` `[frames, joints, 3]`, `adequate`, `k`, `swapped` (joint-frames
    whose observation the swap repair took from the mirror partner; `None` without the stage),
    `filled` (joint-frames whose prediction the fill stage, `config.fill`, supplied; `None` without)."""

    y0: tuple[Float[Array, "frames joints 3"], Float[Array, " lengths"]]
    data: EnergyArgs
    reliable: Bool[Array, "frames joints"]
    reference_lengths: Float[Array, " groups"]
    prediction: Float[Array, "frames joints 3"]
    adequate: Bool[Array, "frames joints"]
    k: Int[Array, "frames joints"]
    swapped: Bool[Array, "frames joints"] | None = None
    filled: Bool[Array, "frames joints"] | None = None


def prepare(
    arrays: ClipArrays,
    config: RefineConfig,
    topology: Topology,
    reference_lengths: Float[Array, " groups"] | None = None,
) -> Prepared:
    """Steps 1–3 of Algorithm 1 on one clip's arrays: left/right swap repair (`config.swaps`, not
    in the paper), reference lengths (eq. 1–5), trust detection (Sec. 4.3), predictions (eq. 6–8),
    the weights (eq. 12–13, by `config.weighting`) and the initial guess. `reference_lengths`
    (`[groups]`, metres), when given, replace the eq. 1–5 estimate (the online `Stream` keeps
    running estimates)."""
    parents = jnp.asarray([p for p, _ in topology.bones], dtype=jnp.int32)
    children = jnp.asarray([c for _, c in topology.bones], dtype=jnp.int32)
    group = jnp.asarray(topology.bone_group, dtype=jnp.int32)
    ref_opts, trust = config.reference, config.trust
    frame_mask = jnp.asarray(arrays.frame_mask)
    positions = jnp.asarray(arrays.positions)
    n_frames, n_joints = positions.shape[:2]
    valid = jnp.asarray(arrays.valid) & frame_mask[:, None]
    states = jnp.asarray(arrays.states)
    x = jnp.where(valid[..., None], positions, 0.0)
    tracked = joint_tracked(states, trust.inferred_is_tracked) & valid
    swapped = None
    if config.swaps is not None:  # undo left/right swaps before anything reads the observations
        repair = config.swaps(x, tracked, frame_mask, topology)
        x, valid, states, tracked = (repair.apply(a) for a in (x, valid, states, tracked))
        swapped = repair.swapped
    t = jnp.arange(n_frames)
    init_mask = frame_mask if ref_opts.init_frames is None else frame_mask & (t < ref_opts.init_frames)
    if reference_lengths is None:
        ref = reference_bone_lengths(
            x, valid, tracked, init_mask, parents, children, group, topology.n_groups,
            half_tracked=ref_opts.half_tracked, max_deviation=ref_opts.max_deviation,
            literal_eq4=ref_opts.literal_eq4, tracking_in_eq1=ref_opts.tracking_in_eq1,
            angle_in_eq3=ref_opts.angle_in_eq3,
        )
    else:
        ref = jnp.asarray(reference_lengths)
    ref = jnp.where(jnp.isfinite(ref), ref, 0.0).astype(x.dtype)

    # Trust detection on the raw observations (Sec. 4.3).
    fwd, fwd_ok, bwd, bwd_ok = second_order_predictions(x, valid)
    pred_raw, avail_raw, adequate_raw = combined_prediction(fwd, fwd_ok, bwd, bwd_ok, trust.prediction_tolerance)
    bone_bad = mark_bone_joints(
        bone_deviation_flags(x, valid, ref, parents, children, group, trust.bone_tolerance, trust.bone_tolerance_min),
        parents, children, n_joints,
    )
    max_step = trust.speed_scale * arrays.speed_limits / arrays.fps
    jump = jump_flags(x, pred_raw, avail_raw & adequate_raw, max_step)
    plausible = valid & ~bone_bad & ~jump
    reliable = tracked & plausible

    evidence = Evidence(
        positions=x, valid=valid, tracked=tracked, plausible=plausible, reliable=reliable, states=states,
        frame_mask=frame_mask, raw_prediction=pred_raw, raw_available=avail_raw, raw_adequate=adequate_raw,
        reference_lengths=ref, prediction_tolerance=trust.prediction_tolerance, topology=topology,
    )
    weights = config.weighting(evidence)
    m = frame_mask.astype(x.dtype)
    w = weights.obs_weight.astype(x.dtype) * m[:, None]
    u = weights.pred_weight.astype(x.dtype) * m[:, None]
    prediction, filled = weights.prediction, None
    if config.fill is not None:  # failed limb stretches filled from elsewhere in the clip (not in the paper)
        fill = config.fill(x, reliable, frame_mask, topology)
        filled = fill.filled
        prediction = jnp.where(filled[..., None], fill.positions.astype(x.dtype), prediction)
        u = jnp.where(filled, config.fill.weight.astype(x.dtype), u)
        w = jnp.where(filled, jnp.minimum(w, config.fill.observation_weight.astype(x.dtype)), w)
    # Unreliable joints start at their prediction (Algorithm 1, step 3).
    x0 = jnp.where(reliable[..., None], x, prediction)
    data = EnergyArgs(
        observed=x, obs_weight=w, predicted=prediction, pred_weight=u, anchor=x0, frame_mask=m,
        valid=valid, reliable=reliable, reference_lengths=ref, fps=jnp.asarray(arrays.fps, x.dtype),
        parents=tuple(p for p, _ in topology.bones), children=tuple(c for _, c in topology.bones),
        group=topology.bone_group, joint_names=topology.joints,
        symmetric_joints=tuple((topology.index[a], topology.index[b]) for a, b in topology.symmetric),
    )
    return Prepared(
        y0=initial_unknowns(config.terms, x0, data), data=data, reliable=reliable, reference_lengths=ref,
        prediction=prediction, adequate=weights.adequate, k=weights.k, swapped=swapped, filled=filled,
    )


class RefinedArrays(eqx.Module):
    """Array outputs of `refine_arrays` (a pytree, so it batches under `vmap`)."""

    prepared: Prepared
    solution: Solution


@eqx.filter_jit
def refine_arrays(arrays: ClipArrays, config: RefineConfig, topology: Topology) -> RefinedArrays:
    """The whole refinement of one (padded) clip as one compiled pure function of arrays.

    `arrays` from `ClipArrays.from_clip` or one row of `pad_clips`; `config`'s array leaves are
    traced (grids of weights reuse the program) and the rest, with `topology`, is static. It
    can be `vmap`-ed over stacked arrays and configs (`refine_batch`, `search.grid` do).
    """
    prepared = prepare(arrays, config, topology)
    solution = solve(config.terms, prepared.y0, prepared.data, solver=config.solver, max_steps=config.max_steps)
    return RefinedArrays(prepared=prepared, solution=solution)


def run_refine_arrays(arrays: ClipArrays, config: RefineConfig, topology: Topology) -> RefinedArrays:
    """`refine_arrays(arrays, config, topology)`, its executable taken from the program store
    (`_programs`: kept on disk, so a new process neither traces nor compiles it again) where
    the store is on and the configuration can be keyed; else through `jax.jit` (and JAX's
    compilation cache). The same computation; the store compiles with `_programs.CPU_COMPILER_OPTIONS`
    (XLA:CPU's older fusion emitters, twice as fast to compile), so the two paths agree to the
    solver's rounding spread (float32: ≤ 0.73 mm on a 100-frame clip, README "Compiled once")."""
    store, key = refine_program_key(arrays, config, topology)
    if key is None:
        return refine_arrays(arrays, config, topology)
    return store.get(key, refine_arrays, arrays, config, topology)(arrays, config, topology)


def refine_program_key(arrays: ClipArrays, config: RefineConfig, topology: Topology):
    """The process's program store and the key of `refine_arrays(arrays, config, topology)` in
    it; the key is `None` where the store is off (then the store is too) or the configuration
    cannot be keyed."""
    store = program_store()
    return store, None if store is None else program_key("refine_arrays", arrays, config, topology)


def _grid_work(clip: Clip, config: RefineConfig, warn: bool = True) -> tuple[TimeGrid | None, Clip]:
    """The clip's time grid (`None` where `config.time_grid` is off) and the clip `refine`
    solves: the gridded one where the frames are irregular, else `clip` itself."""
    grid = to_time_grid(clip, warn=warn) if config.time_grid else None
    return grid, clip if grid is None or grid.regular else grid.clip


def program_cached(clip: Clip, config: RefineConfig | None = None) -> bool | None:
    """Whether `refine(clip, config)` will load its compiled program (`True`: from this process
    or the program store) or compile it (`False`: not stored yet, the store is off, or the
    configuration cannot be keyed); `None` where the clip cannot be refined (`refine` will
    say why). Cheap: nothing is traced or compiled."""
    config = RefineConfig() if config is None else config
    if clip.n_frames < 1:
        return None
    try:
        _, work = _grid_work(clip, config, warn=False)
    except ValueError:
        return None
    store, key = refine_program_key(solved_arrays(work), config, clip.topology)
    return key is not None and store.has(key)


def clip_arrays(clip: Clip, dtype=None) -> ClipArrays:
    """`ClipArrays` of a clip, unpadded (NaN → invalid)."""
    return ClipArrays.from_clip(clip, dtype=dtype)


def solved_arrays(clip: Clip, dtype=None) -> ClipArrays:
    """`ClipArrays` of a clip as `refine` solves it: padded to `refine_length` (its default
    bucket up to 8 192 frames), so that clips of many lengths share a few compiled programs."""
    return ClipArrays.from_clip(clip, refine_length(clip.n_frames), dtype=dtype)


def refine(clip: Clip, config: RefineConfig | None = None) -> Refined:
    """Refine one body track (Algorithm 1 of the paper).

    **Arguments:**

    - `clip`: the input `Clip` (metres, camera coordinates, +z the optical axis).
    - `config`: a `RefineConfig`; default `RefineConfig()` (measured best against ground truth;
      `RefineConfig.paper()` for the paper's literal choices).

    **Returns:** a `Refined`. Never raises for a non-converged solve: check `converged`.

    The clip is solved padded to its default bucket (`_host.refine_length`: 16, 24, 32, 48, 64,
    96, … frames, up to 8 192; the padded frames are inert), so that clips of many lengths share
    a few compiled programs, and those are kept on disk (`skeljax._cache`: `SKELJAX_CACHE_DIR`,
    `off` to disable): a new process refining a clip of a length in the same bucket does not
    compile again.
    """
    config = RefineConfig() if config is None else config
    if clip.n_frames < 1:
        raise ValueError("cannot refine an empty clip")
    enable_compilation_cache()
    start = time.perf_counter()
    grid, work = _grid_work(clip, config)
    out = jax.block_until_ready(run_refine_arrays(solved_arrays(work), config, clip.topology))
    refined = unpack(work, out, seconds=time.perf_counter() - start)
    return refined if work is clip else at_input_frames(refined, clip, grid)


def at_input_frames(refined: Refined, clip: Clip, grid: TimeGrid) -> Refined:
    """A `Refined` of `grid.clip` (the time-gridded `clip`) taken back to `clip`'s own frames."""
    take = grid.frames
    positions = take(refined.positions)
    reliable = take(refined.reliable)
    swapped = None if refined.swapped is None else take(refined.swapped)
    return dataclasses.replace(
        refined,
        clip=clip.replace(positions=positions, bone_lengths=refined.bone_lengths, reliable=reliable, swapped=swapped),
        positions=positions,
        reliable=reliable,
        swapped=swapped,
        obs_weight=take(refined.obs_weight),
        pred_weight=take(refined.pred_weight),
        prediction=take(refined.prediction),
    )
