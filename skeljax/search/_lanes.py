"""From clips to scored lanes: the references checked and placed on the clips' time grid, the
criteria's targets padded, and one block of (grid point, clip) lanes solved and scored
(`block_statistics`: what one length bucket runs in-process, or one Dask task).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor

import equinox as eqx
import jax
import numpy as np

from .._batch import config_lanes, cpu_workers, solve_lanes, take_lane
from .._clip import Clip
from .._config import RefineConfig
from .._errors import InputError
from .._refine import ClipArrays, refine_arrays
from .._timegrid import to_time_grid
from .._topology import Topology
from ._criteria import AbstractCriterion, Lanes
from ._influence import _probed, _probed_lanes, influence_probes


def _each(fn: Callable, items: Sequence, threads: bool) -> list:
    """`[fn(x) for x in items]`; with `threads` (and two or more items) the first alone, so that it
    compiles the program once, then the rest on one thread per CPU core."""
    if not threads or len(items) < 2:
        return [fn(x) for x in items]
    first = fn(items[0])
    with ThreadPoolExecutor(max_workers=cpu_workers()) as pool:
        return [first, *pool.map(fn, items[1:])]


def _reference_positions(ref, clip: Clip, i: int) -> np.ndarray:
    pos = np.asarray(ref.positions if isinstance(ref, Clip) else ref, dtype=np.float64)
    if pos.shape != clip.positions.shape:
        raise ValueError(
            f"reference {i} has shape {pos.shape} but clip {i} has positions of shape {clip.positions.shape}"
        )
    return pos


def _pad_target(target: np.ndarray | None, mask: np.ndarray | None, length: int, n_joints: int):
    t = np.zeros((length, n_joints, 3))
    m = np.zeros((length, n_joints), bool)
    if target is not None:
        n = target.shape[0]
        t[:n] = np.where(mask[..., None], target, 0.0)
        m[:n] = mask
    return t, m


def _on_time_grid(clips: Sequence[Clip], refs: list, config: RefineConfig) -> tuple[list[Clip], list]:
    """With `config.time_grid`, the clips with irregular timestamps placed on their time grid
    (`to_time_grid`, as `refine` and `refine_batch` do) and their references with them: a
    reference row goes to its frame's slot (the first of repeated timestamps), absent slots are
    NaN and so never scored. Regular clips (and every clip without `time_grid`) are unchanged;
    a timestamp before its predecessor's is an `InputError` (a `ValueError`) naming the frame."""
    if not config.time_grid:
        return list(clips), list(refs)
    out_clips, out_refs = [], []
    for clip, ref in zip(clips, refs, strict=True):
        try:
            tg = to_time_grid(clip)
        except ValueError as e:  # a timestamp going back: the message names the file and frame
            raise InputError(str(e)) from None
        if tg.regular:
            out_clips.append(clip)
            out_refs.append(ref)
            continue
        out_clips.append(tg.clip)
        if ref is not None:
            first = np.ones(clip.n_frames, bool)
            first[1:] = np.diff(tg.slot) != 0
            placed = np.full((tg.clip.n_frames, *ref.shape[1:]), np.nan)
            placed[tg.slot[first]] = ref[first]
            ref = placed
        out_refs.append(ref)
    return out_clips, out_refs


def _solve_chunk(lane_arrays, configs, lane_probes, sl: slice, topology, devices, strategy, solved=None):
    """Solve lanes `sl`: `(RefinedArrays, divergence or None)`, numpy, leading lane axis. A lane
    whose influence probes fail (a linear solve of the implicit adjoint ran to its step cap)
    keeps its refinement and gets a NaN divergence: its point's influence values are then NaN.
    `solved(n)`, where given, is called (from any thread) as lanes finish."""
    solved = solved or (lambda n: None)
    if strategy == "vmap":
        def cut(x):
            return x[sl] if eqx.is_array(x) else x

        a, c = jax.tree.map(cut, lane_arrays), jax.tree.map(cut, configs)
        if lane_probes is None:
            out = solve_lanes(a, c, topology, devices), None
            solved(sl.stop - sl.start)
            return out
        try:
            out = jax.device_get(jax.block_until_ready(_probed_lanes(a, c, topology, lane_probes[sl])))
            solved(sl.stop - sl.start)
            return out
        except eqx.EquinoxRuntimeError:
            strategy = "loop"  # some lane's probes failed: lane by lane, to keep the others

    def solve(k):  # one compiled solve per lane, the program `refine` uses
        a, c = take_lane((lane_arrays, configs), k)
        if lane_probes is None:
            out = jax.device_get(refine_arrays(a, c, topology)), None
        else:
            try:
                out = jax.device_get(_probed(a, c, topology, lane_probes[k]))
            except eqx.EquinoxRuntimeError:
                out = jax.device_get(refine_arrays(a, c, topology)), np.full(a.positions.shape[:2], np.nan)
        solved(1)
        return out

    outs = _each(solve, range(sl.start, sl.stop), threads=strategy == "threads")
    out = jax.tree.map(lambda *xs: np.stack(xs), *[o for o, _ in outs])
    return out, (None if lane_probes is None else np.stack([d for _, d in outs]))


@dataclasses.dataclass(frozen=True, eq=False)
class _Bucket:
    """The work of one (set of inputs, topology, length bucket): clips `columns` (indices into the
    clips) padded to `length` frames, the criteria scored on them with their padded targets
    (name → `([b, length, joints, 3], [b, length, joints])`) and the Hutchinson probes
    (`[b, probes, length, joints, 3]` or None)."""

    group: int
    criteria: tuple[AbstractCriterion, ...]
    topology: Topology
    length: int
    columns: np.ndarray
    arrays: ClipArrays
    targets: dict[str, tuple[np.ndarray, np.ndarray]]
    probes: np.ndarray | None

    def part(self, members: slice) -> tuple:
        """`(arrays, targets, probes)` of `block_statistics` for clips `members` of this bucket."""
        def cut(x):
            return x[members] if eqx.is_array(x) else x

        return (jax.tree.map(cut, self.arrays), {k: (t[members], m[members]) for k, (t, m) in self.targets.items()},
                None if self.probes is None else self.probes[members])


def block_statistics(
    arrays: ClipArrays,
    targets: dict[str, tuple[np.ndarray, np.ndarray]],
    probes: np.ndarray | None,
    weights: dict[str, np.ndarray],
    criteria: Sequence[AbstractCriterion],
    config: RefineConfig,
    topology: Topology,
    *,
    chunk: int | None = None,
    devices=None,
    strategy: str = "vmap",
    solved: Callable[[int], None] | None = None,
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Solve and score one block of a grid search: every (grid point, clip) pair of `b` padded
    clips of one length bucket at `p` points (what one Dask task runs, or one bucket in-process).

    **Arguments:** `arrays` (`[b, length, …]` padded clips), `targets` (criterion name →
    `([b, length, joints, 3]` m, `[b, length, joints]` bool)), `probes` (`[b, probes, length,
    joints, 3]` or None), `weights` (name → `[p]`, as `RefineConfig.with_weight` takes them),
    `criteria` (scored on these solves), `config`, `topology`, `chunk` / `devices` / `strategy` as
    in `grid`; `solved(n)`: called (from any thread) as `n` more lanes are solved.

    **Returns:** `(statistics, converged)`: name → `[p, b, k]` each criterion's per-lane
    statistics (`AbstractCriterion.statistics`), and bool `[p, b]`.
    """
    if probes is not None and not jax.config.jax_enable_x64:
        names = ", ".join(c.name for c in criteria if influence_probes(c))
        raise ValueError(
            f"criterion {names} probes the influence matrix through the solve, and those linear solves do not "
            "converge in float32: enable 64-bit JAX first (jax.config.update('jax_enable_x64', True), or "
            "JAX_ENABLE_X64=1; `skeljax search` does it for these criteria), or choose block_holdout"
        )
    b = arrays.positions.shape[0]
    n_points = next(iter(weights.values())).size
    # Lane k is grid point k // b, clip k % b.
    lanes = n_points * b
    lane_arrays = jax.tree.map(lambda x: np.concatenate([x] * n_points), arrays)
    lane_probes = None if probes is None else np.concatenate([probes] * n_points)
    configs = config_lanes(config, lanes)
    for name, values in weights.items():
        configs = configs.with_weight(name, np.repeat(np.asarray(values), b).astype(arrays.fps.dtype))
    stats: dict[str, np.ndarray] = {}
    ok = np.zeros((n_points, b), bool)
    step = lanes if chunk is None else max(int(chunk), 1)
    for lo in range(0, lanes, step):
        sl = slice(lo, min(lo + step, lanes))
        out, div = _solve_chunk(lane_arrays, configs, lane_probes, sl, topology, devices, strategy, solved)
        idx = np.arange(lanes)[sl]
        point, member = idx // b, idx % b
        base = Lanes(
            positions=np.asarray(out.solution.y[0], dtype=np.float64),
            observed=np.asarray(out.prepared.data.observed, dtype=np.float64),
            valid=np.asarray(out.prepared.data.valid),
            reliable=np.asarray(out.prepared.reliable),
            frame_mask=np.asarray(lane_arrays.frame_mask[sl]),
            energy=np.asarray(out.solution.energy_final, dtype=np.float64),
            divergence=None if div is None else np.asarray(div, dtype=np.float64),
            target=np.zeros(()), mask=np.zeros((), bool), topology=topology,
        )
        for c in criteria:
            t, m = targets[c.name]
            st = c.statistics(dataclasses.replace(base, target=t[member], mask=m[member]))
            if c.name not in stats:
                stats[c.name] = np.zeros((n_points, b, st.shape[-1]))
            stats[c.name][point, member] = st
        ok[point, member] = np.asarray(out.solution.converged)
    return stats, ok
