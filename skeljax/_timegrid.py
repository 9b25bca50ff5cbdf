"""Frames on their time grid: dropped and irregular frames made explicit before refining.

The energy's second-order predictions (eq. 6–8), the speed limit of the trust test and the
acceleration penalty all assume evenly spaced frames. Trackers drop frames (a busy USB bus, a
skipped depth frame), and some datasets keep only every few frames (UTKinect-Action3D's skeleton
rows come every 2–10 video frames at 30 Hz). Treating such rows as consecutive distorts every
finite difference, so the rows are placed on a regular grid `t0 + k / fps` first, the absent
slots marked not tracked (NaN, state 0): the energy then bridges them like any gap.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np

from ._clip import NOT_TRACKED, Clip


class TimestampWarning(UserWarning):
    """Timestamps that are repeated or off the frame grid (the message names the file and frames)."""


def grid_period(times: np.ndarray, *, tolerance: float = 0.2) -> float | None:
    """The frame period (s) of timestamps with gaps: an approximate greatest common divisor.

    The smallest regular step (5th percentile of the positive steps, so one jittered short step
    does not decide) or an integer fraction of it (½, ⅓, ¼), the largest such that ≥ 95 % of the
    steps lie within `tolerance` periods of a whole number of periods. Rows every 2–10 frames at
    30 Hz give 1/30 s, not their median step. `None` for fewer than two distinct times.
    """
    t = np.asarray(times, dtype=np.float64)
    steps = np.diff(t[np.isfinite(t)])
    steps = steps[steps > 0]
    if steps.size == 0:
        return None
    shortest = float(np.percentile(steps, 5))
    for m in (1, 2, 3, 4):
        period = shortest / m
        frac = steps / period
        if np.mean(np.abs(frac - np.round(frac)) <= tolerance) >= 0.95:
            return period
    return shortest


@dataclasses.dataclass(frozen=True, eq=False)
class TimeGrid:
    """A clip placed on its time grid.

    **Fields:**

    - `clip`: the gridded `Clip` (`[slots, joints, 3]`; absent slots NaN, state 0; `timestamps`
      `t0 + k / fps`; `fps` the grid's rate).
    - `slot`: int `[frames]`, the grid slot of each input frame (a repeated timestamp shares the
      slot of its first occurrence).
    - `regular`: `True` when the input was already evenly spaced (then `clip` is the input).
    """

    clip: Clip
    slot: np.ndarray
    regular: bool

    def frames(self, array: np.ndarray) -> np.ndarray:
        """`array[slots, ...]` → `[frames, ...]`: values at the input's frames."""
        return np.asarray(array)[self.slot]


def to_time_grid(clip: Clip, fps: float | None = None, *, warn: bool = True) -> TimeGrid:
    """Place `clip`'s frames on a regular time grid (missing slots not tracked).

    **Arguments:**

    - `clip`: a `Clip`; without `timestamps` it is regular by definition.
    - `fps`: the grid's rate; default `1 / grid_period(timestamps)` (the frame rate the gaps are
      whole multiples of), which may be higher than `clip.fps` when a reader estimated that from
      the median step.
    - `warn`: emit a `TimestampWarning` for repeated timestamps (the first row is kept) and for
      timestamps more than ¼ period off the grid.

    **Returns:** a `TimeGrid`. Timestamps must increase or repeat; a decreasing one is a
    `ValueError` naming the frame.
    """
    if clip.timestamps is None or clip.n_frames < 2:
        return TimeGrid(clip, np.arange(clip.n_frames), True)
    t = np.asarray(clip.timestamps, dtype=np.float64)
    where = clip.source or "clip"
    if not np.isfinite(t).all():
        bad = int(np.flatnonzero(~np.isfinite(t))[0])
        raise ValueError(f"{where}: frame {bad}: timestamp is not finite")
    back = np.flatnonzero(np.diff(t) < 0)
    if back.size:
        f = int(back[0]) + 1
        raise ValueError(f"{where}: frame {f}: timestamp {t[f]:.6g} s is before frame {f - 1}'s ({t[f - 1]:.6g} s)")
    period = (1.0 / float(fps)) if fps is not None else grid_period(t)
    if period is None:  # every timestamp equal
        period = 1.0 / clip.fps
    offset = (t - t[0]) / period
    slot = np.round(offset).astype(np.intp)
    n_slots = int(slot[-1]) + 1
    if n_slots == clip.n_frames and np.array_equal(slot, np.arange(n_slots)):
        return TimeGrid(clip, slot, True)
    repeated = np.flatnonzero(np.diff(slot) == 0) + 1
    if warn and repeated.size:
        shown = ", ".join(str(int(f)) for f in repeated[:5]) + (", …" if repeated.size > 5 else "")
        warnings.warn(
            f"{where}: {repeated.size} frame(s) repeat an earlier frame's time slot (frames {shown}); "
            "the first of each is refined, the repeats get its result",
            TimestampWarning, stacklevel=2,
        )
    off = np.abs(offset - slot) > 0.25
    if warn and off.any():
        warnings.warn(
            f"{where}: {int(off.sum())} timestamp(s) lie more than ¼ frame off the {1 / period:.4g} Hz grid "
            f"(first: frame {int(np.flatnonzero(off)[0])}); placed on the nearest slot",
            TimestampWarning, stacklevel=2,
        )
    first = np.ones(clip.n_frames, dtype=bool)
    first[repeated] = False
    keep = np.flatnonzero(first)

    def place(a, fill):
        if a is None:
            return None
        out = np.full((n_slots, *a.shape[1:]), fill, dtype=a.dtype)
        out[slot[keep]] = a[keep]
        return out

    gridded = clip.replace(
        positions=place(clip.positions, np.nan),
        states=place(clip.states, NOT_TRACKED),
        timestamps=t[0] + np.arange(n_slots) * period,
        fps=1.0 / period,
        confidence=place(clip.confidence, 0) if clip.confidence is not None and np.issubdtype(
            clip.confidence.dtype, np.integer) else place(clip.confidence, np.nan),
        reliable=place(clip.reliable, False),
    )
    return TimeGrid(gridded, slot, False)
