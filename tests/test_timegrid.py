"""Frames on their time grid: dropped, repeated and decimated rows (`skeljax.to_time_grid`)."""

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
    np.testing.assert_allclose(grid.clip.timestamps, np.arange(30) / 30.0)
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
