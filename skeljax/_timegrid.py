"""Frames on their time grid: dropped and irregular frames made explicit before refining.

The energy's second-order predictions (eq. 6–8), the speed limit of the trust test and the
acceleration penalty all assume evenly spaced frames. Trackers drop frames (a busy USB bus, a
skipped depth frame), and some datasets keep only every few frames (UTKinect-Action3D's skeleton
rows come every 2–10 video frames at 30 Hz). Treating such rows as consecutive distorts every
finite difference, so the rows are placed on a regular grid first, the absent slots marked not
tracked (NaN, state 0): the energy then bridges them like any gap.

The grid is a fitted clock, not a divisor of the rounded steps: recorders often quantise a
camera clock to whole milliseconds (Kinect v1: a ~33.35 ms period logged as steps of 32, 34, 32,
34 … ms), so no step is the period. Each frame gets an integer slot `k` and the timestamps are
fitted by a line `t ≈ a + b·k` (least squares, gross outliers left out); `b` is the period and the
grid's timestamps are the line, `a + b·k`.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np

from ._clip import NOT_TRACKED, Clip


class TimestampWarning(UserWarning):
    """Timestamps that repeat a slot, lie off the fitted clock or skip frames (the message names the
    file and frames)."""


# A timestamp farther than this many periods from the fitted line is an anomaly: left out of the
# fit and reported. Millisecond quantisation of a 30 Hz clock is ≤ 0.03 periods, USB latency a few
# ms more; a frame ¼ period late is no longer jitter.
_OFF_LINE = 0.25


def _ratio_period(steps: np.ndarray, period: float, tolerance: float, longest: int = 4) -> float:
    """`period` (s) refined on the steps (s) within `tolerance` of 1 … `longest` whole periods:
    Σ steps / Σ periods, re-rounded until it settles. Short steps only, as a period a few % off
    miscounts long ones (a 32 ms guess takes 25 frames of 33.35 ms for 26)."""
    for _ in range(20):
        n = np.round(steps / period)
        ok = (n >= 1) & (n <= longest) & (np.abs(steps / period - n) <= tolerance)
        if not ok.any():
            return period
        new = float(steps[ok].sum() / n[ok].sum())
        if abs(new - period) <= 1e-12 * period:
            return new
        period = new
    return period


def _approximate_period(steps: np.ndarray, tolerance: float) -> float:
    """A first period (s) from positive steps (s): the smallest regular step or ½, ⅓, ¼ of it.

    The 5th percentile of the steps (one jittered short step does not decide), divided by the
    smallest m ∈ {1, 2, 3, 4} for which ≥ 95 % of the steps lie within `tolerance` periods of a
    whole number of periods, each candidate first refined on the steps of 1–4 periods
    (`_ratio_period`: a quantised clock makes the shortest step a few % off). A starting point.
    """
    shortest = float(np.percentile(steps, 5))
    for m in (1, 2, 3, 4):
        period = _ratio_period(steps, shortest / m, tolerance)
        frac = steps / period
        if np.mean(np.abs(frac - np.round(frac)) <= tolerance) >= 0.95:
            return period
    return shortest


@dataclasses.dataclass(frozen=True)
class _Clock:
    """A line `t ≈ start + period·slot` fitted to timestamps (seconds; slots from 0)."""

    start: float  # s, the line at slot 0 (absolute, as the timestamps)
    period: float  # s
    slot: np.ndarray  # int [frames], nondecreasing, slot[0] == 0
    residual: np.ndarray  # s [frames], t - line(slot)


def _step_period(u: np.ndarray, period: float, tolerance: float) -> float:
    """The period (s) of nondecreasing times `u` (s), each step rounded to whole periods on its own.

    Rounding each step separately keeps an error in one step from shifting every later slot, so a
    start a few % off (32 ms for a 33.35 ms clock) still counts the short steps right. A step more
    than `tolerance` from a whole number (≥ 1) of periods, or longer than the current limit, is
    not trusted: it cuts the clip into runs whose slots are sure relative to each other, and the
    period is the least-squares slope of time on slot within the runs (each run its own offset,
    so a miscounted step cannot tilt it). Re-rounded with the new period, the limit doubling from
    4 periods (a better period counts longer gaps right), until it covers every step and settles.
    """
    steps = np.diff(u)
    longest = 4.0
    for _ in range(60):
        n = np.round(steps / period)
        sure = (n >= 1) & (n <= longest) & (np.abs(steps / period - n) <= tolerance)
        run = np.concatenate([[0], np.cumsum(~sure)])  # run index of each frame
        k = np.concatenate([[0.0], np.cumsum(np.where(sure, n, 0.0))])  # slots, up to a run's offset
        count = np.bincount(run)
        dk = k - (np.bincount(run, k) / count)[run]
        du = u - (np.bincount(run, u) / count)[run]
        den = float(dk @ dk)
        if den == 0:  # no run of two frames: keep the start
            return period
        new = float(dk @ du) / den
        settled = longest >= n.max() and abs(new - period) <= 1e-12 * period
        period, longest = new, 2 * longest
        if settled:
            break
    return period


def _fit_clock(t: np.ndarray, period: float, *, fit_period: bool, tolerance: float) -> _Clock:
    """Fit `t ≈ a + b·k` (seconds) to nondecreasing timestamps, starting from `period` (s).

    With `fit_period` false the period is kept and only the phase `a` is fitted. Steps: the period
    from the per-step rounding (`_step_period`); the phase as the circular mean of the timestamps
    modulo the period; then, until nothing changes, slots `k = round((t - a) / b)` from the line and
    a least-squares line through the timestamps within ¼ period of it (outliers do not tilt it).
    """
    t0 = float(t[0])
    u = t - t0  # relative times keep the fit exact for absolute (epoch) timestamps
    b = _step_period(u, period, tolerance) if fit_period and np.any(np.diff(u) > 0) else period
    # The phase: timestamps modulo the period, averaged on the circle (a gross outlier moves it
    # little, and the line fit below leaves it out).
    angle = 2 * np.pi * (u / b)
    a = float(np.angle(np.mean(np.exp(1j * angle)))) / (2 * np.pi) * b
    slot = inlier = None
    for _ in range(20):
        k = np.round((u - a) / b)
        a, k = a + k[0] * b, k - k[0]  # slot 0 is the first frame's
        r = u - (a + b * k)
        keep = np.abs(r) <= _OFF_LINE * b
        if np.unique(k[keep]).size < 2:  # too few on the line to fit it: use every frame
            keep = np.ones_like(keep)
        if slot is not None and np.array_equal(k, slot) and np.array_equal(keep, inlier):
            break
        slot, inlier = k, keep
        kk, uu = k[keep], u[keep]
        if fit_period and np.unique(kk).size >= 2:
            km, um = kk.mean(), uu.mean()
            b = float(np.sum((kk - km) * (uu - um)) / np.sum((kk - km) ** 2))
            a = float(um - b * km)
        else:
            a = float(np.mean(uu - b * kk))
    slot = slot.astype(np.intp)
    return _Clock(start=t0 + a, period=b, slot=slot, residual=u - (a + b * slot))


def _check_order(t: np.ndarray, where: str) -> None:
    if not np.isfinite(t).all():
        bad = int(np.flatnonzero(~np.isfinite(t))[0])
        raise ValueError(f"{where}: frame {bad}: timestamp is not finite")
    back = np.flatnonzero(np.diff(t) < 0)
    if back.size:
        f = int(back[0]) + 1
        raise ValueError(f"{where}: frame {f}: timestamp {t[f]:.6g} s is before frame {f - 1}'s ({t[f - 1]:.6g} s)")


def _clock(t: np.ndarray, tolerance: float) -> _Clock | None:
    """The fitted clock of sorted finite timestamps (s); `None` for fewer than two distinct ones."""
    steps = np.diff(t)
    steps = steps[steps > 0]
    if steps.size == 0:
        return None
    return _fit_clock(t, _approximate_period(steps, tolerance), fit_period=True, tolerance=tolerance)


def grid_period(times: np.ndarray, *, tolerance: float = 0.2) -> float | None:
    """The frame period (s) of timestamps (s) with gaps and jitter: the slope of a fitted clock.

    A first period is the smallest regular step or an integer fraction of it (½, ⅓, ¼; rows every
    2–10 frames at 30 Hz give 1/30 s, not their median step); each step is then rounded to whole
    periods on its own, and the timestamps fitted by `t ≈ a + b·k` on their slots `k` (least
    squares, timestamps more than ¼ period off the line left out): the period is `b`. Timestamps
    quantised to whole ms (a 33.35 ms clock logged as 32, 34, 32 … ms) give 33.35 ms. Non-finite
    times are ignored, the rest taken in order. `None` for fewer than two distinct times.
    """
    t = np.asarray(times, dtype=np.float64)
    clock = _clock(np.sort(t[np.isfinite(t)]), tolerance)
    return None if clock is None else clock.period


@dataclasses.dataclass(frozen=True, eq=False)
class TimeGrid:
    """A clip placed on its time grid.

    **Fields:**

    - `clip`: the gridded `Clip` (`[slots, joints, 3]`; absent slots NaN, state 0; `timestamps`
      the fitted clock `a + b·k` in s, `k` the slot; `fps` the grid's rate, `1 / b`).
    - `slot`: int `[frames]`, the grid slot of each input frame (a repeated timestamp shares the
      slot of its first occurrence).
    - `regular`: `True` when the input was already evenly spaced, one frame per slot (then `clip`
      is the input, its own timestamps and `fps` unchanged).
    - `period`: the fitted clock period `b` (s), also for a regular clip (whose `fps` may be a
      reader's estimate); `None` for a clip without timestamps or with fewer than two frames.
    """

    clip: Clip
    slot: np.ndarray
    regular: bool
    period: float | None = None

    def frames(self, array: np.ndarray) -> np.ndarray:
        """`array[slots, ...]` → `[frames, ...]`: values at the input's frames."""
        return np.asarray(array)[self.slot]


def _frames(idx: np.ndarray) -> str:
    return ", ".join(str(int(f)) for f in idx[:5]) + (", …" if idx.size > 5 else "")


def to_time_grid(clip: Clip, fps: float | None = None, *, warn: bool = True) -> TimeGrid:
    """Place `clip`'s frames on a regular time grid (missing slots not tracked).

    **Arguments:**

    - `clip`: a `Clip`; without `timestamps` it is regular by definition.
    - `fps`: the grid's rate (Hz); default `1 / grid_period(timestamps)` (the fitted clock, which
      may differ from `clip.fps` when a reader estimated that from the median step). Given, only
      the grid's phase is fitted.
    - `warn`: emit a `TimestampWarning` for real anomalies only (quantisation jitter is not one):
      repeated slots (the first row is kept); timestamps more than ¼ period off the fitted line;
      dropped frames, one warning per clip with the count of empty slots and the first, where the
      clip is recorded frame by frame, i.e. at least half of the steps between rows are one period.
      A clip whose typical step is several periods (rows every 2–10 frames, UTKinect-style) is
      subsampled by design: its empty slots are expected and not reported.

    **Returns:** a `TimeGrid`. Timestamps must increase or repeat; a decreasing one is a
    `ValueError` naming the frame.
    """
    if clip.timestamps is None or clip.n_frames < 2:
        return TimeGrid(clip, np.arange(clip.n_frames), True)
    t = np.asarray(clip.timestamps, dtype=np.float64)
    where = clip.source or "clip"
    _check_order(t, where)
    clock = _fit_clock(t, 1.0 / float(fps), fit_period=False, tolerance=0.2) if fps is not None else _clock(t, 0.2)
    if clock is None:  # every timestamp equal: one slot, at the clip's own rate
        clock = _fit_clock(t, 1.0 / clip.fps, fit_period=False, tolerance=0.2)
    slot, period = clock.slot, clock.period
    n_slots = int(slot[-1]) + 1
    # Checked before the early return: a frame ¼ period late is an anomaly even in its own slot.
    off = np.abs(clock.residual) > _OFF_LINE * period
    if warn and off.any():
        warnings.warn(
            f"{where}: {int(off.sum())} timestamp(s) lie more than ¼ frame off the fitted {1 / period:.4g} Hz clock "
            f"(frames {_frames(np.flatnonzero(off))}); placed on the nearest slot",
            TimestampWarning, stacklevel=2,
        )
    if n_slots == clip.n_frames and np.array_equal(slot, np.arange(n_slots)):
        return TimeGrid(clip, slot, True, period)
    step = np.diff(slot)
    repeated = np.flatnonzero(step == 0) + 1
    if warn and repeated.size:
        warnings.warn(
            f"{where}: {repeated.size} frame(s) repeat an earlier frame's time slot (frames {_frames(repeated)}); "
            "the first of each is refined, the repeats get its result",
            TimestampWarning, stacklevel=2,
        )
    moves = step[step > 0]
    gaps = np.flatnonzero(step > 1)
    # Frame by frame (most steps one period): empty slots are dropped frames. Otherwise the rows
    # are a subsample by design and the empty slots are what the grid is for.
    if warn and gaps.size and np.mean(moves == 1) >= 0.5:
        f = int(gaps[0])
        warnings.warn(
            f"{where}: {int(np.sum(step[gaps] - 1))} dropped frame(s) in {gaps.size} gap(s) of the fitted "
            f"{1 / period:.4g} Hz clock (the first: slot {int(slot[f]) + 1}, after frame {f} at {t[f] - t[0]:.3f} s); "
            "their slots are refined as not tracked",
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
        timestamps=clock.start + np.arange(n_slots) * period,
        fps=1.0 / period,
        confidence=place(clip.confidence, 0) if clip.confidence is not None and np.issubdtype(
            clip.confidence.dtype, np.integer) else place(clip.confidence, np.nan),
        reliable=place(clip.reliable, False),
    )
    return TimeGrid(gridded, slot, False, period)
