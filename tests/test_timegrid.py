"""Frames on their time grid: dropped, repeated and decimated rows (`skeljax.to_time_grid`)."""

import re
import warnings

import numpy as np
import pytest
from helpers import clean_motion

import skeljax
from skeljax._topology import KINECT_V2_21


def _clip(pos, times, **kw):
    return skeljax.Clip(pos, topology=KINECT_V2_21, fps=30.0, timestamps=times, **kw)


def test_grid_period_finds_the_frame_rate_of_decimated_rows():
    rng = np.random.default_rng(0)
    frames = np.cumsum(rng.integers(2, 11, 200))  # UTKinect-like: a row every 2–10 frames at 30 Hz
    times = frames / 30.0 + rng.normal(0, 1e-4, frames.size)
    assert skeljax.grid_period(times) == pytest.approx(1 / 30, rel=0.01)
    assert skeljax.grid_period(np.arange(50) / 30.0) == pytest.approx(1 / 30)
    assert skeljax.grid_period(np.zeros(3)) is None


def test_regular_clip_is_unchanged():
    pos = clean_motion(20)
    clip = _clip(pos, 5.0 + np.arange(20) / 30.0 + 1e-4)
    grid = skeljax.to_time_grid(clip)
    assert grid.regular and grid.clip is clip
    assert skeljax.to_time_grid(skeljax.Clip(pos, topology=KINECT_V2_21)).regular


def test_dropped_frames_become_untracked_slots():
    pos = clean_motion(30)
    kept = np.array([i for i in range(30) if i % 4 != 2])
    clip = _clip(pos[kept], kept / 30.0)
    grid = skeljax.to_time_grid(clip)
    assert not grid.regular and grid.clip.n_frames == 30
    np.testing.assert_array_equal(grid.slot, kept)
    missing = np.setdiff1d(np.arange(30), kept)
    assert np.isnan(grid.clip.positions[missing]).all()
    assert (grid.clip.states[missing] == skeljax.NOT_TRACKED).all()
    np.testing.assert_array_equal(grid.clip.positions[kept], pos[kept])
    # The grid is the fitted clock line a + b·k: exact up to rounding (5.6e-17 s at t = 0).
    np.testing.assert_allclose(grid.clip.timestamps, np.arange(30) / 30.0, atol=1e-12)
    np.testing.assert_array_equal(grid.frames(grid.clip.positions), clip.positions)


def test_repeated_timestamps_warn_and_share_the_first_rows_slot():
    pos = clean_motion(10)
    times = np.array([0, 1, 2, 2, 3, 4, 6, 7, 8, 9]) / 30.0
    clip = _clip(pos, times, source="dup.csv")
    with pytest.warns(skeljax.TimestampWarning, match=r"dup.csv: 1 frame\(s\) repeat.*frames 3"):
        grid = skeljax.to_time_grid(clip)
    assert grid.clip.n_frames == 10
    np.testing.assert_array_equal(grid.clip.positions[2], pos[2])  # the first of the two rows
    assert grid.slot[3] == grid.slot[2] == 2


def test_decreasing_timestamps_name_the_frame():
    pos = clean_motion(5)
    clip = _clip(pos, np.array([0, 1, 2, 1.5, 4]) / 30.0, source="bad.csv")
    with pytest.raises(ValueError, match="bad.csv: frame 3: timestamp"):
        skeljax.to_time_grid(clip)


def test_refine_on_the_grid_returns_the_input_frames_and_beats_ignoring_time():
    # Rows every 1–4 frames of a fast motion: treating them as consecutive distorts the
    # second-order predictions and the acceleration penalty.
    rng = np.random.default_rng(1)
    truth = clean_motion(240, seed=3)
    kept = np.unique(np.concatenate([[0], np.cumsum(rng.integers(1, 5, 100))]))
    kept = kept[kept < 240]
    noisy = truth[kept] + rng.normal(0, 0.01, (kept.size, *truth.shape[1:]))
    clip = _clip(noisy, kept / 30.0 + 2.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        gridded = skeljax.refine(clip)
    ignored = skeljax.refine(clip, skeljax.RefineConfig(time_grid=False))
    assert gridded.positions.shape == clip.positions.shape
    assert gridded.clip.n_frames == clip.n_frames and gridded.clip.timestamps is clip.timestamps
    assert np.isfinite(gridded.positions).all()
    err_grid = np.linalg.norm(gridded.positions - truth[kept], axis=-1).mean()
    err_flat = np.linalg.norm(ignored.positions - truth[kept], axis=-1).mean()
    err_raw = np.linalg.norm(noisy - truth[kept], axis=-1).mean()
    assert err_grid < err_flat and err_grid < err_raw


def test_batch_equals_refine_on_gridded_clips():
    truth = clean_motion(40, seed=2)
    kept = np.array([i for i in range(40) if i % 3 != 2])
    rng = np.random.default_rng(0)
    clips = [_clip(truth[kept] + rng.normal(0, 0.01, (kept.size, 21, 3)), kept / 30.0) for _ in range(2)]
    clips.append(_clip(truth[:5], np.array([0, 1, 2, 1, 4]) / 30.0, source="bad.csv"))
    out = skeljax.refine_batch(clips, strategy="loop")
    for clip, r in zip(clips[:2], out[:2]):
        assert isinstance(r, skeljax.Refined) and r.positions.shape == clip.positions.shape
        np.testing.assert_allclose(r.positions, skeljax.refine(clip).positions, atol=1e-5)
    assert isinstance(out[2], skeljax.BatchFailure) and "frame 3" in out[2].reason


def test_time_grid_switch_round_trips_through_the_config():
    config = skeljax.RefineConfig(time_grid=False)
    assert skeljax.RefineConfig.from_dict(config.to_dict()).time_grid is False
    assert skeljax.RefineConfig.from_dict({"time_grid": False}).time_grid is False
    assert skeljax.RefineConfig().time_grid is True


# Kinect v1 recorders log a ~33.35 ms camera clock in whole milliseconds: steps of 32, 34, 32 …
KINECT_V1_MS = 33.35


def _quantised_ticks(n, drops=(), seed=0, jitter_ms=1.0):
    """Seconds: a 33.35 ms clock at a random phase, ±`jitter_ms` uniform latency, rounded to whole
    ms; the frames `drops` absent. Also returns the kept frame indices."""
    rng = np.random.default_rng(seed)
    frames = np.setdiff1d(np.arange(n), drops)
    ms = rng.uniform(0, KINECT_V1_MS) + frames * KINECT_V1_MS + rng.uniform(-jitter_ms, jitter_ms, frames.size)
    return np.round(ms) / 1e3, frames


def _n_clip(times, source="kin.csv"):
    return _clip(np.zeros((times.size, 21, 3)), times, source=source)


@pytest.mark.parametrize("seed", range(12))
def test_quantised_ticks_give_the_true_rate_one_slot_per_frame_and_no_warning(seed):
    times, _ = _quantised_ticks(600 + 97 * seed, seed=seed)
    assert set(np.unique(np.round(np.diff(times) * 1e3))) <= set(range(31, 37))  # no step is the period
    assert 1 / skeljax.grid_period(times) == pytest.approx(1e3 / KINECT_V1_MS, rel=5e-4)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # jitter is not an anomaly
        grid = skeljax.to_time_grid(_n_clip(times))
    assert grid.regular and grid.clip.n_frames == times.size  # no empty slot
    assert grid.period == pytest.approx(KINECT_V1_MS / 1e3, rel=5e-4)


@pytest.mark.parametrize("seed", range(6))
def test_quantised_ticks_with_drops_leave_exactly_the_dropped_slots_empty_and_warn_once(seed):
    drops = [40, 41, 300, 517]  # a burst of two and two single drops
    times, frames = _quantised_ticks(700, drops, seed=seed)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        grid = skeljax.to_time_grid(_n_clip(times))
    assert len(caught) == 1 and re.fullmatch(
        r"kin.csv: 4 dropped frame\(s\) in 3 gap\(s\) of the fitted 29.9\d Hz clock \(the first: slot 40, after "
        rf"frame 39 at {times[39] - times[0]:.3f} s\); their slots are refined as not tracked", str(caught[0].message))
    assert issubclass(caught[0].category, skeljax.TimestampWarning)
    np.testing.assert_array_equal(grid.slot, frames)
    assert grid.clip.n_frames == 700
    np.testing.assert_array_equal(np.flatnonzero(np.isnan(grid.clip.positions[:, 0, 0])), drops)
    assert grid.clip.fps == pytest.approx(1e3 / KINECT_V1_MS, rel=5e-4)
    # The grid's timestamps are the fitted line a + b·k: within the quantisation and jitter of the input.
    np.testing.assert_allclose(np.diff(grid.clip.timestamps), grid.period, rtol=1e-9)
    assert np.abs(grid.clip.timestamps[frames] - times).max() < 1.6e-3


def test_quantised_subsampled_rows_are_not_dropped_frames():
    # UTKinect-style: a row every 2–10 frames by design, here on the quantised clock: no warning.
    rng = np.random.default_rng(5)
    keep = np.cumsum(rng.integers(2, 11, 150))
    times, frames = _quantised_ticks(int(keep[-1]) + 1, np.setdiff1d(np.arange(keep[-1] + 1), keep), seed=5)
    assert 1 / skeljax.grid_period(times) == pytest.approx(1e3 / KINECT_V1_MS, rel=5e-4)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        grid = skeljax.to_time_grid(_n_clip(times))
    np.testing.assert_array_equal(grid.slot, frames - frames[0])


def test_a_repeated_tick_warns_of_the_repeat_alone():
    times, _ = _quantised_ticks(300, seed=3)
    times = np.insert(times, 101, times[100])  # the recorder wrote row 100 twice
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        grid = skeljax.to_time_grid(_n_clip(times))
    assert len(caught) == 1 and "1 frame(s) repeat an earlier frame's time slot (frames 101)" in str(caught[0].message)
    assert grid.clip.n_frames == 300 and grid.slot[101] == grid.slot[100] == 100


def test_a_timestamp_a_third_of_a_period_late_warns_even_in_its_own_slot():
    times, _ = _quantised_ticks(300, seed=4, jitter_ms=0.0)
    times[150] += 0.35 * KINECT_V1_MS / 1e3
    with pytest.warns(skeljax.TimestampWarning, match=r"1 timestamp\(s\) lie more than ¼ frame off .*frames 150\)"):
        grid = skeljax.to_time_grid(_n_clip(times))
    assert grid.regular  # still one frame per slot; the outlier does not tilt the fit
    assert grid.period == pytest.approx(KINECT_V1_MS / 1e3, rel=5e-4)


def test_real_kinect_v1_ticks_fill_every_slot_but_the_real_drops(shared_data):
    folder = shared_data / "real_gt" / "lifting_kinect_v1" / "kinect"
    files = sorted(folder.glob("*.csv"))
    if not files:
        pytest.skip(f"no Kinect v1 recordings at {folder}")
    path = files[0]
    header = path.open().readline().strip().split(",")
    assert header[-1] == "Ticks"  # milliseconds
    ms = np.loadtxt(path, delimiter=",", skiprows=1, usecols=[len(header) - 1])
    times = (ms - ms[0]) / 1e3
    mean_step = float(np.mean(np.diff(ms)))
    real_drops = int(np.sum(np.round(np.diff(ms) / mean_step) - 1))  # steps of two or more periods
    assert 1 / skeljax.grid_period(times) == pytest.approx(1e3 / mean_step, rel=5e-4)  # ≈ 29.99 Hz
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        grid = skeljax.to_time_grid(_n_clip(times, source=path.name))
    assert grid.clip.n_frames - np.unique(grid.slot).size == real_drops
    assert all("dropped frame" in str(w.message) for w in caught) and len(caught) == (real_drops > 0)
