"""Baseline joint filters: the smoothers users would otherwise pick, for comparison.

Every filter has the form `fn(positions, fps, **params) -> filtered`, with `positions` float
`[frames, joints, 3]` in metres and `fps` in frames per second, and returns a new array of the
same shape. Missing values (NaN) are first filled by linear interpolation over frames, per joint
coordinate (held constant before the first and after the last finite frame), so the output has
no NaN except for joint coordinates that are NaN in every frame, which stay NaN. Gap filling
looks at the frame after the gap, so inside gaps even the causal filters (`one_euro`,
`kinect_double_exponential`) use one future frame.

The filters need the optional dependencies scipy, filterpy and OneEuroFilter
(`pip install skeljax[baselines]`); they are imported when a filter is called.

`BASELINES` maps a name to each filter; `DEFAULT_GRIDS` holds a small parameter grid per filter
for `tune_filter`, which picks the grid point with the lowest mean joint error on a noisy/clean pair.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Mapping, Sequence

import numpy as np
from jaxtyping import Float, Int

from ._metrics import mean_joint_error

__all__ = [
    "BASELINES",
    "DEFAULT_GRIDS",
    "butterworth",
    "hampel",
    "hampel_butterworth",
    "savitzky_golay",
    "one_euro",
    "kalman_rts",
    "kinect_double_exponential",
    "interpolate_missing",
    "tune_filter",
]

_INSTALL_HINT = "pip install skeljax[baselines]"


def _require(module: str):
    """Import an optional dependency, or raise ImportError naming the extra to install."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as e:
        raise ImportError(
            f"this baseline filter needs the optional package {module.split('.')[0]!r}: "
            f"{_INSTALL_HINT}"
        ) from e


def _check(positions: np.ndarray, fps) -> np.ndarray:
    if positions.ndim != 3 or positions.shape[2] != 3:
        raise ValueError(f"positions must be [frames, joints, 3], got shape {positions.shape}")
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be positive, got {fps}")
    return np.asarray(positions, dtype=np.float64)


def interpolate_missing(
    positions: Float[np.ndarray, "frames joints 3"],
) -> Float[np.ndarray, "frames joints 3"]:
    """Fill NaN values by linear interpolation over frames, per joint coordinate.

    Values before the first (after the last) finite frame repeat that frame. A coordinate
    that is NaN in every frame stays NaN.

    **Returns:** float64 `[frames, joints, 3]` metres.
    """
    x = np.array(positions, dtype=np.float64)
    flat = x.reshape(x.shape[0], -1)
    frames = np.arange(x.shape[0])
    finite = np.isfinite(flat)
    for s in np.flatnonzero(~finite.all(axis=0) & finite.any(axis=0)):
        ok = finite[:, s]
        flat[~ok, s] = np.interp(frames[~ok], frames[ok], flat[ok, s])
    flat[:, ~finite.any(axis=0)] = np.nan
    return x


def _series(positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gap-filled `[frames, series]` view of the finite joint coordinates, and their columns."""
    flat = interpolate_missing(positions).reshape(positions.shape[0], -1)
    cols = np.flatnonzero(np.isfinite(flat).all(axis=0))
    return flat, cols


def _per_series(positions: np.ndarray, fn) -> np.ndarray:
    """Apply `fn([frames, n]) -> [frames, n]` to every finite gap-filled joint coordinate."""
    flat, cols = _series(positions)
    out = flat.copy()
    if cols.size and flat.shape[0] > 0:
        out[:, cols] = fn(flat[:, cols])
    return out.reshape(positions.shape)


# ---------------------------------------------------------------------------------------
# Zero-lag offline filters
# ---------------------------------------------------------------------------------------

def butterworth(
    positions: Float[np.ndarray, "frames joints 3"],
    fps: float | int,
    cutoff: float | int = 6.0,
    order: int = 4,
) -> Float[np.ndarray, "frames joints 3"]:
    """Zero-lag low-pass Butterworth filter, as Pose2Sim applies it.

    Follows `Pose2Sim/filtering.py` (perfanalytics/pose2sim, `butterworth_filter_1d`): a digital
    Butterworth low-pass of order `order / 2` with cut-off `cutoff / (fps / 2)` designed by
    `scipy.signal.butter`, run forwards and backwards by `scipy.signal.filtfilt` (default
    padding), so the total order is `order` and the phase lag is zero. As in Pose2Sim the
    cut-off is not corrected for the double pass: the gain at `cutoff` is 0.5 (−6 dB), not
    1/√2. Unlike Pose2Sim, gaps are interpolated and filtered instead of left unfiltered.

    **Arguments:**

    - `positions`: `[frames, joints, 3]` metres.
    - `fps`: frames per second.
    - `cutoff`: cut-off frequency in Hz (default 6 Hz, Pose2Sim's default); below `fps / 2`.
    - `order`: total (forward–backward) order, even (default 4, Pose2Sim's default).

    **Returns:** `[frames, joints, 3]` metres.
    """
    x = _check(positions, fps)
    if order < 2 or order % 2:
        raise ValueError(f"butterworth order must be an even integer >= 2, got {order}")
    if not 0 < cutoff < fps / 2:
        raise ValueError(f"butterworth cutoff must be in (0, fps/2 = {fps / 2:g}) Hz, got {cutoff}")
    signal = _require("scipy.signal")
    b, a = signal.butter(order // 2, cutoff / (fps / 2), "low", analog=False)

    def run(series):
        n = series.shape[0]
        if n < 2:
            return series
        padlen = min(3 * max(len(a), len(b)), n - 1)
        return signal.filtfilt(b, a, series, axis=0, padlen=padlen)

    return _per_series(x, run)


def _hampel_series(series: np.ndarray, window: int, n_sigma: float) -> np.ndarray:
    half = window // 2
    padded = np.pad(series, ((half, half), (0, 0)), constant_values=np.nan)
    win = np.lib.stride_tricks.sliding_window_view(padded, window, axis=0)  # [n, s, window]
    med = np.nanmedian(win, axis=-1)
    mad = np.nanmedian(np.abs(win - med[..., None]), axis=-1)
    outlier = np.abs(series - med) > n_sigma * 1.4826 * mad
    return np.where(outlier, med, series)


def hampel(
    positions: Float[np.ndarray, "frames joints 3"],
    fps: float | int,
    window: int = 7,
    n_sigma: float | int = 3.0,
) -> Float[np.ndarray, "frames joints 3"]:
    """Hampel outlier filter: replace a value far from its window median by that median.

    Per joint coordinate, a value `x_t` is an outlier when `|x_t − m_t| > n_sigma · 1.4826 ·
    MAD_t`, where `m_t` and `MAD_t` are the median and the median absolute deviation of the
    centred window of `window` frames (truncated at the clip ends). Other values pass
    unchanged. `fps` is unused (kept for the common signature).

    **Arguments:**

    - `positions`: `[frames, joints, 3]` metres.
    - `window`: window length in frames, odd (default 7: ±3 frames).
    - `n_sigma`: threshold in robust standard deviations (default 3).

    **Returns:** `[frames, joints, 3]` metres.
    """
    x = _check(positions, fps)
    if window < 3 or window % 2 == 0:
        raise ValueError(f"hampel window must be an odd integer >= 3, got {window}")
    if n_sigma < 0:
        raise ValueError(f"hampel n_sigma must be >= 0, got {n_sigma}")
    return _per_series(x, lambda s: _hampel_series(s, int(window), float(n_sigma)))


def hampel_butterworth(
    positions: Float[np.ndarray, "frames joints 3"],
    fps: float | int,
    window: int = 7,
    n_sigma: float | int = 3.0,
    cutoff: float | int = 6.0,
    order: int = 4,
) -> Float[np.ndarray, "frames joints 3"]:
    """`hampel` outlier replacement followed by the zero-lag `butterworth` low-pass.

    Parameters as in `hampel` (`window`, `n_sigma`) and `butterworth` (`cutoff` Hz, `order`).
    **Returns:** `[frames, joints, 3]` metres.
    """
    return butterworth(hampel(positions, fps, window, n_sigma), fps, cutoff, order)


def savitzky_golay(
    positions: Float[np.ndarray, "frames joints 3"],
    fps: float | int,
    window: int = 9,
    polyorder: int = 2,
) -> Float[np.ndarray, "frames joints 3"]:
    """Savitzky–Golay smoothing (`scipy.signal.savgol_filter`, `mode="interp"`).

    Fits a polynomial of degree `polyorder` to each centred window of `window` frames (the end
    windows are fitted once and evaluated at the edge frames). A clip shorter than `window`
    uses the longest odd window that fits, and is returned unchanged when that is not longer
    than `polyorder`. `fps` is unused (the window is in frames).

    **Arguments:**

    - `window`: window length in frames, odd (default 9 = 0.3 s at 30 Hz).
    - `polyorder`: polynomial degree, below `window` (default 2).

    **Returns:** `[frames, joints, 3]` metres.
    """
    x = _check(positions, fps)
    if window < 1 or window % 2 == 0:
        raise ValueError(f"savitzky_golay window must be an odd positive integer, got {window}")
    if not 0 <= polyorder < window:
        raise ValueError(f"savitzky_golay polyorder must be in [0, window), got {polyorder}")
    signal = _require("scipy.signal")

    def run(series):
        n = series.shape[0]
        w = min(int(window), n if n % 2 else n - 1)
        if w <= polyorder:
            return series
        return signal.savgol_filter(series, w, int(polyorder), axis=0, mode="interp")

    return _per_series(x, run)


# ---------------------------------------------------------------------------------------
# Causal filters
# ---------------------------------------------------------------------------------------

def one_euro(
    positions: Float[np.ndarray, "frames joints 3"],
    fps: float | int,
    min_cutoff: float | int = 1.0,
    beta: float | int = 0.007,
    d_cutoff: float | int = 1.0,
) -> Float[np.ndarray, "frames joints 3"]:
    """The 1€ filter (Casiez, Roussel, Vogel, CHI 2012), causal, per joint coordinate.

    Uses the reference implementation of the `OneEuroFilter` package (one filter per joint
    coordinate, fed at the constant rate `fps`): an exponential low-pass whose cut-off rises
    with the filtered speed, `min_cutoff + beta · |dx/dt|`.

    **Arguments:**

    - `min_cutoff`: cut-off in Hz at rest (default 1 Hz); lower removes more jitter.
    - `beta`: cut-off increase per m/s of speed, in Hz·s/m (default 0.007); higher lags less.
    - `d_cutoff`: cut-off in Hz of the speed estimate (default 1 Hz).

    **Returns:** `[frames, joints, 3]` metres.
    """
    x = _check(positions, fps)
    OneEuroFilter = _require("OneEuroFilter").OneEuroFilter

    def run(series):
        out = np.empty_like(series)
        for s in range(series.shape[1]):
            f = OneEuroFilter(float(fps), float(min_cutoff), float(beta), float(d_cutoff))
            col = series[:, s].tolist()
            out[:, s] = [f(v) for v in col]
        return out

    return _per_series(x, run)


# Initial state uncertainty of the Kalman filter: the first frame's position is known to the
# measurement noise; velocity and acceleration are unknown at these scales.
_KALMAN_VELOCITY_STD = 2.0  # m/s
_KALMAN_ACCEL_STD = 20.0  # m/s^2


def _kalman_model(fps: float, process_noise: float, measurement_noise: float):
    kalman = _require("filterpy.kalman")
    common = _require("filterpy.common")
    dt = 1.0 / fps
    kf = kalman.KalmanFilter(dim_x=3, dim_z=1)
    kf.F = np.array([[1.0, dt, 0.5 * dt**2], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    kf.H = np.array([[1.0, 0.0, 0.0]])
    kf.R = np.array([[measurement_noise**2]])
    # Piecewise-constant white jerk: the acceleration takes a random step of std sigma_a each
    # frame, which moves the position by 0.5 dt^2 sigma_a = process_noise (metres).
    sigma_a = process_noise / (0.5 * dt**2)
    kf.Q = common.Q_discrete_white_noise(dim=3, dt=dt, var=sigma_a**2)
    kf.P = np.diag([measurement_noise**2, _KALMAN_VELOCITY_STD**2, _KALMAN_ACCEL_STD**2])
    return kf


def kalman_rts(
    positions: Float[np.ndarray, "frames joints 3"],
    fps: float | int,
    process_noise: float | int = 0.005,
    measurement_noise: float | int = 0.01,
) -> Float[np.ndarray, "frames joints 3"]:
    """Constant-acceleration Kalman filter with Rauch–Tung–Striebel smoothing (zero lag).

    Per joint coordinate, state `(position, velocity, acceleration)`, position measured, built
    with `filterpy.kalman.KalmanFilter` (as Pose2Sim's `kalman_filter` does) and run by its
    `batch_filter` and `rts_smoother`. Process noise: `filterpy.common.Q_discrete_white_noise`
    (the acceleration takes an independent random step every frame). Initial state: the first
    frame's position, zero velocity and acceleration with standard deviations
    `measurement_noise`, 2 m/s and 20 m/s².

    All joint coordinates share the model and the measurement times, so the filter and
    smoother gains do not depend on the data: filterpy computes them once (on the first
    coordinate) and the same linear recursions are applied to every coordinate at once, which
    gives exactly filterpy's per-coordinate result.

    **Arguments:**

    - `process_noise`: standard deviation in metres of the position change per frame that the
      constant-acceleration model does not predict (`0.5 · dt² · σ_a`, σ_a the per-frame
      acceleration step); default 0.005 m. Note that it is per frame, so it depends on `fps`.
    - `measurement_noise`: standard deviation in metres of the position noise (default 0.01 m).

    **Returns:** `[frames, joints, 3]` metres.
    """
    x = _check(positions, fps)
    if not (process_noise > 0 and measurement_noise > 0):
        raise ValueError(
            f"kalman noises must be positive, got process_noise={process_noise}, "
            f"measurement_noise={measurement_noise}"
        )

    def run(series):
        n = series.shape[0]
        if n < 2:
            return series
        kf = _kalman_model(float(fps), float(process_noise), float(measurement_noise))
        kf.x = np.array([series[0, 0], 0.0, 0.0])
        means, covs, _, covs_prior = kf.batch_filter(series[:, :1])
        _, _, smoother_gain, _ = kf.rts_smoother(means, covs)
        H, F, R = kf.H, kf.F, kf.R
        gains = covs_prior @ H.T / (H @ covs_prior @ H.T + R)  # [n, 3, 1]
        state = np.zeros((3, series.shape[1]))
        state[0] = series[0]
        filtered = np.empty((n, 3, series.shape[1]))
        for t in range(n):
            state = F @ state
            state = state + gains[t] @ (series[t][None, :] - state[:1])
            filtered[t] = state
        smoothed = filtered.copy()
        for t in range(n - 2, -1, -1):
            smoothed[t] = filtered[t] + smoother_gain[t] @ (smoothed[t + 1] - F @ filtered[t])
        return smoothed[:, 0, :]

    return _per_series(x, run)


def kinect_double_exponential(
    positions: Float[np.ndarray, "frames joints 3"],
    fps: float | int,
    smoothing: float | int = 0.5,
    correction: float | int = 0.5,
    prediction: float | int = 0.5,
    jitter_radius: float | int = 0.05,
    max_deviation_radius: float | int = 0.04,
    states: Int[np.ndarray, "frames joints"] | None = None,
) -> Float[np.ndarray, "frames joints 3"]:
    """The Kinect SDK joint filter: Holt double exponential smoothing with jitter removal.

    Re-implemented from Microsoft's description ("Joint Filtering", Kinect for Windows SDK 1.8
    documentation, learn.microsoft.com jj131024; the "Skeletal Joint Smoothing White Paper")
    and the SDK sample's `FilterDoubleExponential::Update` (KinectJointFilter.cpp, read in the
    copy of UnaNancyOwen/Kinect2Sample, sample/JointSmooth). Causal, per joint, on 3-D
    positions. For each joint, with raw position `r_t`, filtered `f_t`, trend `b_t`:

    - frame 0: `f = r`, `b = 0`; frame 1: `f = (r_1 + r_0) / 2`,
      `b = correction · (f_1 − f_0) + (1 − correction) · b_0`;
    - later frames: jitter removal `j = r` when `|r − f_{t−1}| > jitter_radius`, else
      `j = lerp(f_{t−1}, r, |r − f_{t−1}| / jitter_radius)`; then
      `f = (1 − smoothing) · j + smoothing · (f_{t−1} + b_{t−1})` and
      `b = correction · (f − f_{t−1}) + (1 − correction) · b_{t−1}`;
    - output `p = f + prediction · b`, pulled back onto the sphere of radius
      `max_deviation_radius` around `r` when it lies farther than that from `r`.

    So the output never lies farther than `max_deviation_radius` from the raw input of the same
    frame. With `states`, inferred joints (state 1) use doubled jitter and deviation radii, as
    the SDK sample does. The SDK resets a joint's filter when it is not tracked; here gaps are
    interpolated first (module docstring), so no reset happens. `fps` is unused (the filter
    works per frame).

    **Arguments:**

    - `smoothing`: [0, 1), higher is smoother and lags more (default 0.5).
    - `correction`: [0, 1], lower corrects the trend towards the data more slowly (default 0.5).
    - `prediction`: frames to predict ahead (default 0.5).
    - `jitter_radius`: metres (default 0.05); at least 0.1 mm is used.
    - `max_deviation_radius`: metres (default 0.04).
    - `states`: optional int `[frames, joints]` tracking states (0, 1, 2).

    Defaults are the Kinect SDK 1.x defaults (0.5, 0.5, 0.5, 0.05 m, 0.04 m).

    **Returns:** `[frames, joints, 3]` metres.
    """
    x = _check(positions, fps)
    if not 0 <= smoothing < 1:
        raise ValueError(f"smoothing must be in [0, 1), got {smoothing}")
    if not 0 <= correction <= 1:
        raise ValueError(f"correction must be in [0, 1], got {correction}")
    if prediction < 0 or max_deviation_radius < 0:
        raise ValueError("prediction and max_deviation_radius must be >= 0")
    n, J, _ = x.shape
    raw = interpolate_missing(x)
    valid = np.isfinite(raw).all(axis=-1).all(axis=0)  # joints with data (all-NaN stay NaN)
    jitter = np.full((n, J), max(float(jitter_radius), 1e-4))
    max_dev = np.full((n, J), float(max_deviation_radius))
    if states is not None:
        if states.shape != (n, J):
            raise ValueError(f"states must be [frames, joints] = {(n, J)}, got {states.shape}")
        inferred = states == 1
        jitter[inferred] *= 2.0
        max_dev[inferred] *= 2.0
    out = np.full_like(raw, np.nan)
    if n == 0 or not valid.any():
        return out
    r = raw[:, valid]
    jitter, max_dev = jitter[:, valid, None], max_dev[:, valid, None]
    res = np.empty_like(r)
    filt, trend = r[0].copy(), np.zeros_like(r[0])
    res[0] = filt
    for t in range(1, n):
        if t == 1:
            new = 0.5 * (r[1] + r[0])
        else:
            dist = np.linalg.norm(r[t] - filt, axis=-1, keepdims=True)
            w = np.where(dist <= jitter[t], dist / jitter[t], 1.0)
            j = w * r[t] + (1.0 - w) * filt
            new = (1.0 - smoothing) * j + smoothing * (filt + trend)
        trend = correction * (new - filt) + (1.0 - correction) * trend
        filt = new
        pred = filt + prediction * trend
        dev = np.linalg.norm(pred - r[t], axis=-1, keepdims=True)
        with np.errstate(invalid="ignore", divide="ignore"):
            scale = np.where(dev > max_dev[t], max_dev[t] / dev, 1.0)
        res[t] = r[t] + scale * (pred - r[t])
    out[:, valid] = res
    return out


# ---------------------------------------------------------------------------------------
# Registry and tuning
# ---------------------------------------------------------------------------------------

BASELINES: dict[str, Callable[..., np.ndarray]] = {
    "butterworth": butterworth,
    "hampel": hampel,
    "hampel_butterworth": hampel_butterworth,
    "savitzky_golay": savitzky_golay,
    "one_euro": one_euro,
    "kalman_rts": kalman_rts,
    "kinect_double_exponential": kinect_double_exponential,
}
"""Name → filter; each called as `fn(positions, fps, **params)` (defaults in its signature)."""

DEFAULT_GRIDS: dict[str, dict[str, tuple]] = {
    "butterworth": {"cutoff": (2.0, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0, 12.0)},
    "hampel": {"window": (5, 7, 9, 11), "n_sigma": (2.0, 3.0, 4.0)},
    "hampel_butterworth": {"window": (7,), "n_sigma": (3.0,),
                           "cutoff": (2.0, 3.0, 4.0, 6.0, 8.0, 12.0)},
    "savitzky_golay": {"window": (5, 7, 9, 11, 15, 21, 31), "polyorder": (2, 3)},
    "one_euro": {"min_cutoff": (0.25, 0.5, 1.0, 2.0, 4.0, 8.0),
                 "beta": (0.0, 0.007, 0.1, 1.0, 5.0, 20.0)},
    "kalman_rts": {"process_noise": (0.0002, 0.0005, 0.001, 0.002, 0.005, 0.01, 0.02),
                   "measurement_noise": (0.01,)},
    "kinect_double_exponential": {"smoothing": (0.1, 0.25, 0.5, 0.75),
                                  "correction": (0.1, 0.25, 0.5),
                                  "prediction": (0.0, 0.5),
                                  "jitter_radius": (0.01, 0.03, 0.05)},
}
"""Small default parameter grid per baseline for `tune_filter`; every grid contains the defaults."""


def tune_filter(
    name: str,
    noisy: Float[np.ndarray, "frames joints 3"],
    clean: Float[np.ndarray, "frames joints 3"],
    fps: float | int,
    grid: Mapping[str, Sequence] | None = None,
    mask=None,
) -> tuple[dict, float]:
    """Pick a baseline's parameters by grid search against ground truth.

    Every combination of `grid` values (the Cartesian product; parameters not in `grid` keep
    their defaults) filters `noisy`, and the one with the lowest `mean_joint_error` against
    `clean` wins (the first one on ties, in grid order).

    **Arguments:**

    - `name`: a key of `BASELINES`.
    - `noisy`, `clean`: `[frames, joints, 3]` metres, a corrupted clip and its ground truth.
    - `fps`: frames per second.
    - `grid`: mapping parameter → candidate values; default `DEFAULT_GRIDS[name]`.
    - `mask`: optional bool `[frames, joints]` of joint-frames the error is measured on.

    **Returns:** `(best_params, best_error)`: the grid point as a dict, and its mean joint error
    in metres.
    """
    if name not in BASELINES:
        raise ValueError(f"unknown baseline {name!r}: expected one of {', '.join(BASELINES)}")
    fn = BASELINES[name]
    grid = DEFAULT_GRIDS[name] if grid is None else grid
    keys = list(grid)
    best_params: dict = {}
    best_error = math.inf
    last_error: ValueError | None = None
    for values in itertools.product(*(tuple(grid[k]) for k in keys)):
        params = dict(zip(keys, values, strict=True))
        try:
            filtered = fn(noisy, fps, **params)
        except ValueError as e:  # e.g. a Butterworth cut-off above fps / 2: skip that point
            last_error = e
            continue
        error = mean_joint_error(filtered, clean, mask)
        if error < best_error:
            best_params, best_error = params, error
    if not math.isfinite(best_error):
        raise ValueError(
            f"tune_filter({name!r}): no grid point gave a finite error"
            + (f" (last failure: {last_error})" if last_error else "")
        )
    return best_params, float(best_error)
