import sys

import numpy as np
import pytest

from skeljax import baselines
from skeljax._metrics import mean_joint_error

scipy_signal = pytest.importorskip("scipy.signal")
pytest.importorskip("filterpy")
pytest.importorskip("OneEuroFilter")

FPS = 30.0
NAMES = sorted(baselines.BASELINES)
ZERO_LAG = ["butterworth", "hampel", "hampel_butterworth", "savitzky_golay", "kalman_rts"]
CAUSAL = ["one_euro", "kinect_double_exponential"]


def sine(freq, frames=150, joints=2, amplitude=0.1, fps=FPS):
    """[frames, joints, 3] sines of one frequency, a different phase and offset per coordinate."""
    t = np.arange(frames) / fps
    phase = np.arange(joints * 3).reshape(joints, 3)
    offset = np.array([0.2, 0.9, 2.5])
    return amplitude * np.sin(2 * np.pi * freq * t[:, None, None] + phase) + offset


@pytest.mark.parametrize("name", NAMES)
def test_constant_stays_constant(name):
    x = np.broadcast_to(np.array([[0.1, -0.4, 2.0], [0.3, 0.5, 3.1]]), (40, 2, 3)).copy()
    out = baselines.BASELINES[name](x, FPS)
    assert out.shape == x.shape
    np.testing.assert_allclose(out, x, atol=1e-9)


# Zero-lag filters must pass a 0.5 Hz sine within 1 % of its amplitude (Butterworth: the gain of
# a 4th-order 6 Hz low-pass at 0.5 Hz is 1 − 2e-5). The Kalman smoother assumes 1 cm measurement
# noise, so at the clip ends, where only one side constrains it, it departs by up to ~3 % (2.8 mm
# measured at frame 0): its first and last 5 frames are left out.
@pytest.mark.parametrize("name", ZERO_LAG)
def test_zero_lag_filters_pass_slow_sine(name):
    x = sine(0.5)
    out = baselines.BASELINES[name](x, FPS)
    edge = 5 if name == "kalman_rts" else 0
    assert np.abs(out - x)[edge:len(x) - edge].max() < 0.01 * 0.1


# The causal filters lag. At 0.1 Hz the 1€ filter's 1 Hz first-order low-pass delays by about
# 1/(2π·1 Hz) s, an error of ~10 % of the amplitude. The Kinect filter's input moves 2 mm a frame,
# well inside its 5 cm jitter radius, so the jitter stage holds it back: 6 mm (6 %) measured; its
# hard bound is the 4 cm deviation radius.
@pytest.mark.parametrize("name, tol", [("one_euro", 0.12), ("kinect_double_exponential", 0.1)])
def test_causal_filters_follow_slow_sine(name, tol):
    x = sine(0.1, frames=300)
    out = baselines.BASELINES[name](x, FPS)
    assert np.abs(out - x)[30:].max() < tol * 0.1


# Hampel alone is an outlier filter, not a smoother: Gaussian noise mostly passes (tested below).
@pytest.mark.parametrize("name", sorted(set(NAMES) - {"hampel"}))
def test_reduces_white_noise(name):
    rng = np.random.default_rng(1)
    clean = sine(0.1, frames=300, amplitude=0.05)
    noisy = clean + rng.normal(scale=0.01, size=clean.shape)
    before = mean_joint_error(noisy, clean)
    after = mean_joint_error(baselines.BASELINES[name](noisy, FPS), clean)
    assert after < 0.8 * before


def test_hampel_leaves_gaussian_noise_mostly_alone_and_removes_spike():
    rng = np.random.default_rng(2)
    clean = sine(0.5, frames=90)
    x = clean + rng.normal(scale=0.002, size=clean.shape)
    spiked = x.copy()
    spiked[40, 1, 2] += 0.5
    out = baselines.hampel(spiked, FPS)
    assert abs(out[40, 1, 2] - clean[40, 1, 2]) < 0.01  # replaced by the window median
    changed = out != x
    assert changed[40, 1, 2]
    assert changed.mean() < 0.05  # few inliers are touched at 3 sigma


@pytest.mark.parametrize("name", NAMES)
def test_nan_gaps_are_filled_and_all_nan_joints_stay_nan(name):
    rng = np.random.default_rng(3)
    x = sine(0.5, frames=60, joints=3) + rng.normal(scale=0.003, size=(60, 3, 3))
    x[20:26, 0] = np.nan  # a gap
    x[:3, 1] = np.nan  # missing at the start
    x[-4:, 1] = np.nan  # and at the end
    x[:, 2] = np.nan  # never seen
    out = baselines.BASELINES[name](x, FPS)
    assert out.shape == x.shape
    assert np.isfinite(out[:, :2]).all()
    assert np.isnan(out[:, 2]).all()


def test_fill_gaps_is_linear_and_holds_ends():
    x = np.zeros((6, 1, 3))
    x[:, 0, 0] = [np.nan, 1.0, np.nan, np.nan, 4.0, np.nan]
    out = baselines.interpolate_missing(x)
    np.testing.assert_allclose(out[:, 0, 0], [1.0, 1.0, 2.0, 3.0, 4.0, 4.0])


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("frames", [1, 2, 5])
def test_short_clips(name, frames):
    x = sine(0.5, frames=frames)
    out = baselines.BASELINES[name](x, FPS)
    assert out.shape == x.shape and np.isfinite(out).all()


def test_butterworth_matches_pose2sim_design():
    # Pose2Sim: butter(order / 2, cutoff / (fps / 2)) run by filtfilt.
    rng = np.random.default_rng(4)
    x = rng.normal(size=(80, 1, 3))
    b, a = scipy_signal.butter(2, 6.0 / 15.0)
    expected = scipy_signal.filtfilt(b, a, x, axis=0)
    np.testing.assert_allclose(baselines.butterworth(x, 30.0), expected, rtol=1e-12, atol=1e-12)


def test_butterworth_gain_at_cutoff_is_one_half():
    # The double pass squares the gain: 1/sqrt(2) of the designed filter becomes 0.5.
    fps, cutoff = 120.0, 6.0
    t = np.arange(1200) / fps
    x = np.zeros((1200, 1, 3))
    x[:, 0, 0] = np.sin(2 * np.pi * cutoff * t)
    out = baselines.butterworth(x, fps, cutoff=cutoff)
    assert np.abs(out[300:900, 0, 0]).max() == pytest.approx(0.5, abs=0.005)


def test_butterworth_rejects_bad_parameters():
    x = sine(0.5, frames=20)
    with pytest.raises(ValueError, match="cutoff"):
        baselines.butterworth(x, 10.0, cutoff=6.0)
    with pytest.raises(ValueError, match="even"):
        baselines.butterworth(x, 30.0, order=3)


def test_kalman_rts_equals_filterpy_per_coordinate():
    from filterpy.common import Q_discrete_white_noise
    from filterpy.kalman import KalmanFilter

    rng = np.random.default_rng(5)
    x = sine(0.7, frames=40) + rng.normal(scale=0.01, size=(40, 2, 3))
    q, r = 0.003, 0.01
    out = baselines.kalman_rts(x, FPS, process_noise=q, measurement_noise=r)
    dt = 1 / FPS
    for j in range(2):
        for c in range(3):
            kf = KalmanFilter(dim_x=3, dim_z=1)
            kf.F = np.array([[1, dt, dt**2 / 2], [0, 1, dt], [0, 0, 1]])
            kf.H = np.array([[1.0, 0, 0]])
            kf.R = np.array([[r**2]])
            kf.Q = Q_discrete_white_noise(3, dt=dt, var=(q / (0.5 * dt**2)) ** 2)
            kf.P = np.diag([r**2, 2.0**2, 20.0**2])
            kf.x = np.array([x[0, j, c], 0.0, 0.0])
            mu, cov, _, _ = kf.batch_filter(x[:, j, c])
            smoothed, _, _, _ = kf.rts_smoother(mu, cov)
            np.testing.assert_allclose(out[:, j, c], smoothed[:, 0], rtol=0, atol=1e-10)


def test_one_euro_equals_package_per_coordinate():
    from OneEuroFilter import OneEuroFilter

    rng = np.random.default_rng(6)
    x = sine(1.0, frames=30) + rng.normal(scale=0.01, size=(30, 2, 3))
    out = baselines.one_euro(x, FPS, min_cutoff=0.5, beta=2.0)
    f = OneEuroFilter(FPS, 0.5, 2.0, 1.0)
    np.testing.assert_allclose(out[:, 1, 2], [f(v) for v in x[:, 1, 2]], rtol=0, atol=1e-15)


@pytest.mark.parametrize("name", CAUSAL)
def test_causal_filters_do_not_look_ahead(name):
    rng = np.random.default_rng(7)
    x = sine(1.0, frames=50) + rng.normal(scale=0.01, size=(50, 2, 3))
    y = x.copy()
    y[30:] += rng.normal(scale=0.2, size=y[30:].shape)
    fn = baselines.BASELINES[name]
    np.testing.assert_array_equal(fn(x, FPS)[:30], fn(y, FPS)[:30])


def test_double_exponential_step_response():
    """A 1 m step: hand-computed first frames, bounded overshoot, convergence.

    With the defaults (smoothing = correction = prediction = 0.5) the first step frame has
    f = 0.5, trend 0.25, prediction 0.625, which is 0.375 m from the input, so it is clamped to
    the 4 cm deviation sphere: 0.96. The next frame predicts 1.03125: the algorithm overshoots,
    but by construction never by more than `max_deviation_radius` (the output always lies
    within that radius of the raw input), and the trend decays so it converges to the step.
    The last part of the approach is slow: inside the jitter radius the input pulls the state
    only by the fraction |r − f| / jitter_radius, so the error shrinks far slower than
    geometrically (3.7e-5 m after 70 frames, 3.0e-5 m after 390).
    """
    x = np.zeros((200, 1, 3))
    x[10:, 0, 0] = 1.0
    out = baselines.kinect_double_exponential(x, FPS)
    assert (out[:10] == 0).all() and (out[:, :, 1:] == 0).all()
    assert out[10, 0, 0] == pytest.approx(0.96, abs=1e-12)
    assert out[11, 0, 0] == pytest.approx(1.03125, abs=1e-12)
    assert np.abs(out[10:, 0, 0] - 1.0).max() <= 0.04 + 1e-12
    assert out[10:, 0, 0].max() > 1.0  # it does overshoot (within the bound)
    err = np.abs(out[:, 0, 0] - 1.0)
    assert err[80] < 1e-4 and err[-1] < err[80]
    assert (np.diff(err[70:]) <= 0).all()  # settles monotonically (frame 65 on, measured)


def test_double_exponential_inferred_joints_get_doubled_radii():
    x = np.zeros((12, 2, 3))
    x[10:, :, 0] = 1.0
    states = np.full((12, 2), 2, dtype=np.int8)
    states[:, 1] = 1
    out = baselines.kinect_double_exponential(x, FPS, states=states)
    assert out[10, 0, 0] == pytest.approx(1 - 0.04, abs=1e-12)
    assert out[10, 1, 0] == pytest.approx(1 - 0.08, abs=1e-12)


@pytest.mark.parametrize(
    "name", ["butterworth", "savitzky_golay", "kalman_rts", "kinect_double_exponential"]
)
def test_tune_beats_or_ties_defaults(name):
    rng = np.random.default_rng(8)
    clean = sine(0.8, frames=90, amplitude=0.2)
    noisy = clean + rng.normal(scale=0.01, size=clean.shape)
    params, error = baselines.tune_filter(name, noisy, clean, FPS)
    grid = baselines.DEFAULT_GRIDS[name]
    assert set(params) == set(grid) and all(params[k] in grid[k] for k in grid)
    fn = baselines.BASELINES[name]
    assert error == pytest.approx(mean_joint_error(fn(noisy, FPS, **params), clean), rel=1e-12)
    assert error <= mean_joint_error(fn(noisy, FPS), clean) + 1e-15


def test_tune_custom_grid_skips_invalid_points_and_rejects_unknown_names():
    rng = np.random.default_rng(9)
    clean = sine(0.5, frames=60)
    noisy = clean + rng.normal(scale=0.01, size=clean.shape)
    params, error = baselines.tune_filter("butterworth", noisy, clean, 20.0, grid={"cutoff": [4.0, 12.0]})
    assert params == {"cutoff": 4.0}  # 12 Hz is above the 10 Hz Nyquist frequency
    with pytest.raises(ValueError, match="no grid point"):
        baselines.tune_filter("butterworth", noisy, clean, 20.0, grid={"cutoff": [12.0]})
    with pytest.raises(ValueError, match="unknown baseline"):
        baselines.tune_filter("wiener", noisy, clean, FPS)


def test_missing_optional_dependency_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "OneEuroFilter", None)
    with pytest.raises(ImportError, match=r"pip install skeljax\[baselines\]"):
        baselines.one_euro(sine(0.5, frames=10), FPS)


@pytest.mark.parametrize("name", NAMES)
def test_default_grids_contain_the_defaults(name):
    import inspect

    defaults = {
        k: p.default for k, p in inspect.signature(baselines.BASELINES[name]).parameters.items()
        if p.default is not inspect.Parameter.empty
    }
    grid = baselines.DEFAULT_GRIDS[name]
    assert set(grid) <= set(defaults)
    assert all(defaults[k] in values for k, values in grid.items())
