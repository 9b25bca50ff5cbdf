"""Pick rules of the grid search (`search.MinimumPick`, `search.SignificancePick`): planted unit
statistics where the criterion's gain over the config's weights is noise (the pick stays) or
consistent (it moves); and the rule inside `weight_grid` / `GridResult.picked`."""

import numpy as np
import pytest

from skeljax import search, synth
from skeljax.search import MinimumPick, SignificancePick, paired_standard_errors

U = 60  # units (e.g. 3 clips × 20 joints)


def planted(means, noise, seed=0):
    """Unit values `[P, U]` = mean of point p + a large unit effect shared by all points (pairing
    removes it) + independent noise; with denominators 1."""
    rng = np.random.default_rng(seed)
    unit_effect = rng.normal(0.0, 1.0, U)
    num = np.asarray(means)[:, None] + unit_effect[None, :] + noise * rng.normal(size=(len(means), U))
    return num.mean(axis=1), num, np.ones_like(num)


def test_paired_standard_error_is_that_of_the_mean_unit_difference():
    values, num, den = planted([1.0, 0.9, 1.1], noise=0.2)
    se = paired_standard_errors(values, num, den, 0)
    d = num - num[0]
    assert se[0] == 0.0
    np.testing.assert_allclose(se[1:], d[1:].std(axis=1, ddof=1) / np.sqrt(U), rtol=1e-12)
    # Unequal denominators: the ratio estimator's linearisation, units absent at both points ignored.
    den2 = np.ones((3, U + 1))
    den2[:, -1] = 0.0
    num2 = np.concatenate([num, np.zeros((3, 1))], axis=1)
    np.testing.assert_allclose(paired_standard_errors(values, num2, den2, 0), se, rtol=1e-12)
    one = paired_standard_errors(values, num[:, :1], den[:, :1], 0)
    assert np.isnan(one[1:]).all()  # one unit: no spread to judge by


def test_t_quantile():
    assert search.t_quantile(0.95, 2.0) == pytest.approx(2.920, abs=2e-3)
    assert search.t_quantile(0.95, 8.0) == pytest.approx(1.860, abs=2e-3)
    assert search.t_quantile(0.975, 1e6) == pytest.approx(1.960, abs=2e-3)
    assert search.t_quantile(0.5, 3.0) == pytest.approx(0.0, abs=2e-3)


def test_noise_gain_keeps_the_config_point_and_consistent_gain_moves():
    steps = np.array([1.0, 0.0, 2.0])  # point 1 is the config's (the anchor)
    # Point 2 is lower on average than the anchor by less than the noise of the difference.
    values, per_clip, _ = planted([1.0, 1.0, 0.995], noise=0.2, seed=3)
    assert MinimumPick().pick(values, per_clip, None, steps) == 2
    assert SignificancePick().pick(values, per_clip, None, steps) == 1
    # The same gain, consistent over the units (little noise): the pick moves to it.
    values, per_clip, _ = planted([1.0, 1.0, 0.995], noise=0.001, seed=3)
    assert SignificancePick().pick(values, per_clip, None, steps) == 2
    # One unit: nothing to judge the noise by, the anchor stays.
    assert SignificancePick().pick(values, per_clip[:, :1], None, steps) == 1
    # A better point moves the pick to the grid's minimum, even if that one's lead is noise.
    rng = np.random.default_rng(5)
    values, per_clip, _ = planted([1.0, 1.0, 0.995], noise=0.001, seed=3)
    per_clip = np.concatenate([per_clip, [0.99 + rng.normal(0.0, 1.0, U)]])  # lowest, but noisy
    values = np.append(values, per_clip[-1].mean())
    assert SignificancePick().pick(values, per_clip, None, np.append(steps, 3.0)) == 3
    with pytest.raises(ValueError, match="significance level"):
        SignificancePick(alpha=0.0)


def test_windows_are_the_units_when_asked_or_with_one_clip():
    # Two clips of 4 windows: point 0 is consistently better in the windows of clip 0 only.
    steps = np.array([1.0, 0.0])
    rng = np.random.default_rng(0)
    den = np.ones((2, 2, 4))
    num = 1.0 + rng.normal(0.0, 0.5, (1, 2, 4)) + 1e-4 * rng.normal(size=(2, 2, 4))
    num[0, 0] -= 0.01
    values = num.sum(axis=(1, 2)) / den.sum(axis=(1, 2))
    per_clip = num.sum(axis=-1) / den.sum(axis=-1)
    assert SignificancePick().pick(values, per_clip, (num, den), steps) == 1  # two clips that disagree
    assert SignificancePick(windows=True).pick(values, per_clip, (num, den), steps) == 0
    # One clip: its windows are the units.
    one = (num[:, :1], den[:, :1])
    v1 = per_clip[:, 0]
    assert SignificancePick().pick(v1, per_clip[:, :1], one, steps) == 0


def test_grid_steps():
    w = {"a": np.array([[1.0, 1.0], [4.0, 4.0]]), "b": np.array([[0.5, 2.0], [0.5, 2.0]])}
    np.testing.assert_allclose(search.grid_steps(w, {"a": 1.0, "b": 1.0}), [[0.5, 0.5], [1.5, 1.5]])
    np.testing.assert_allclose(search.grid_steps(w, {"a": 4.0}), [[1.0, 1.0], [0.0, 0.0]])


def test_weight_grid_picks_with_the_criterion_rule():
    clean, noisy = synth.kinect_like_demo(seed=0, severity="moderate", seconds=1.0)
    clip = noisy.clip.frames(slice(0, 24))
    ref = clean.frames(slice(0, 24))
    from skeljax import RefineConfig

    config = RefineConfig(rtol=1e-8, atol=1e-8)
    l1 = float(config.lambda1)
    axes = {"lambda2": [l1, 5 * l1, 25 * l1]}
    g = search.weight_grid([clip], axes, "block_holdout", [ref], config, strategy="loop")
    assert g.pick == SignificancePick() and g.criterion == "block_holdout"
    num, den = g.all_units["block_holdout"]
    assert num.shape == (3, 1, search.WINDOWS) and den.sum(axis=-1)[:, 0] == pytest.approx(den[0].sum())
    np.testing.assert_allclose(num.sum(axis=(-2, -1)) / den.sum(axis=(-2, -1)), g.values, rtol=1e-12)
    assert g.best_index == g.picked(SignificancePick()) in ((1,), g.minimum_index)  # the anchor or the minimum
    assert g.minimum_index == g.picked(MinimumPick()) == (int(np.argmin(g.values)),)
    assert g.steps == pytest.approx([1.0, 0.0, 1.0])
    # The ground truth's own rule is the minimum; any criterion can be re-picked without solving.
    assert g.picked(search.GroundTruthError().default_pick(), "mpjpe") == (int(np.argmin(g.all_values["mpjpe"])),)
    data = g.to_json()
    assert data["pick_rule"] == repr(SignificancePick()) and data["minimum"]["index"] == list(g.minimum_index)


def test_search_command_checks_the_pick_level(tmp_path):
    import skeljax
    from skeljax._cli.search import run_search

    _, noisy = synth.kinect_like_demo(seed=0, severity="mild", seconds=0.5)
    skeljax.write(tmp_path / "take.npz", noisy.clip)
    with pytest.raises(skeljax.InputError, match="--pick-alpha"):
        run_search([tmp_path / "take.npz"], pick_alpha=0.7, output=None)


def test_bracket_level_rules():
    mid, straddle, over = search.MidpointLevel(), search.StraddleLevel(), search.OverLevel()
    guarded = search.OverUnlessStraddledLevel()
    # (under's minimum, over's, the default) → each rule's level
    cases = {
        (0, 4, 2): (2, 2, 4, 2),  # straddled
        (0, 3, 2): (2, 2, 3, 2),  # straddled, mean 1.5 rounded towards the default
        (4, 1, 2): (2, 2, 1, 2),  # straddled the other way
        (0, 3, 0): (1, 0, 3, 3),  # one at the default
        (2, 0, 2): (1, 2, 0, 0),  # under at the default: over decides
        (1, 0, 2): (1, 1, 1, 1),  # both below, under nearer: mean 0.5 rounded up; under's end
        (0, 1, 2): (1, 1, 1, 1),  # both below, over nearer
        (0, 0, 2): (0, 0, 0, 0),
        (4, 3, 0): (3, 3, 3, 3),  # both above: mean 3.5 rounded down; the nearer end
    }
    for (lo, hi, d), want in cases.items():
        got = (mid.level(lo, hi, d), straddle.level(lo, hi, d), over.level(lo, hi, d), guarded.level(lo, hi, d))
        assert got == want, (lo, hi, d)
    under = np.array([[1.0, 2.0, 3.0, 4.0, 5.0]] * 3)  # minimum at λ_accel index 0
    high = np.array([[5.0, 4.0, 3.0, 1.0, 2.0]] * 3)  # at index 3
    assert search.bracket_level(under, high, axis=1, default=0, rule=mid) == 1
    assert search.bracket_level(under, high, axis=1, default=0) == search.DEFAULT_BRACKET_LEVEL.level(0, 3, 0)
    assert search.bracket_level(under.T, high.T, axis=0, default=4, rule=over) == 3
    high[:, 0] = np.nan  # undefined values are never minima
    assert search.bracket_level(high, high, axis=1, default=0, rule=mid) == 3
    assert search.Bracket().level == search.DEFAULT_BRACKET_LEVEL


def test_bracket_combines_its_parts_values_at_the_level():
    shape = (3, 5)
    l2, la = np.meshgrid([1.0, 5.0, 31.25], [0.25, 0.5, 1.0, 2.0, 4.0], indexing="ij")
    points = {"lambda2": np.append(l2.ravel(), 5.0), "lambda_accel": np.append(la.ravel(), 1.0)}
    under = np.tile([1.0, 2.0, 3.0, 4.0, 5.0], (3, 1))  # minimum at λ_accel 0.25
    over = np.tile([5.0, 4.0, 2.0, 1.0, 3.0], (3, 1)) + np.array([[0.0], [-0.5], [0.1]])  # at 2, λ2 index 1
    ev = {
        "values": {"gcv": np.append(under.ravel(), 3.0), "block_holdout": np.append(over.ravel(), 1.5)},
        "per_clip": {"gcv": np.append(under.ravel(), 3.0)[:, None], "block_holdout": np.append(over.ravel(), 1.5)[:, None]},
        "units": {"gcv": None, "block_holdout": None},
        "baseline": {"gcv": None, "block_holdout": None},
    }
    out = search.Bracket(level=search.StraddleLevel()).combine(ev, ["lambda2", "lambda_accel"], shape, points)
    v = out["values"]["bracket"][:15].reshape(shape)
    # minima at indices 0 and 3 straddle the default's index 2: λ_accel/λ1 = 1 stays
    assert np.isfinite(v[:, 2]).all() and np.isnan(np.delete(v, 2, axis=1)).all()
    np.testing.assert_array_equal(v[:, 2], over[:, 2])
    v3 = search.Bracket(level=search.OverLevel()).combine(ev, ["lambda2", "lambda_accel"], shape, points)
    v3 = v3["values"]["bracket"][:15].reshape(shape)  # over's level: λ_accel/λ1 = 2
    assert np.isfinite(v3[:, 3]).all() and np.isnan(np.delete(v3, 3, axis=1)).all()
    assert out["values"]["bracket"][15] == 1.5  # the config's own point keeps its value
    assert search.as_criterion("bracket", 0.2).over.fraction == 0.2
    assert search.Bracket().default_pick() == search.SignificancePick()
    # both minima below the default (under at 0, over moved to 1): level 1 by every rule
    ev["values"]["block_holdout"] = np.append(np.tile([3.0, 1.0, 2.0, 4.0, 5.0], (3, 1)).ravel(), 2.0)
    v = search.Bracket().combine(ev, ["lambda2", "lambda_accel"], shape, points)["values"]["bracket"][:15]
    assert np.isfinite(v.reshape(shape)[:, 1]).all() and np.isnan(v).sum() == 12
