import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import clean_motion, noisy_clip, true_lengths

import skeljax
from skeljax import RefineConfig, refine
from skeljax._refine import clip_arrays, prepare
from skeljax._energy import energy
from skeljax._topology import KINECT_V2_21

TOPO = KINECT_V2_21
PARENTS = jnp.array([p for p, _ in TOPO.bones])
CHILDREN = jnp.array([c for _, c in TOPO.bones])
GROUP = jnp.array(TOPO.bone_group)


def err(a, b):
    return float(np.linalg.norm(a - b, axis=-1).mean())


# --- each equation on a hand-computed case -----------------------------------------------


def test_angle_weights_eq2():
    # One bone 0 -> 1 along z (weight 0), along x (weight 1), at 60° from z (1 - cos 60° = 0.5).
    pos = jnp.array(
        [[[0, 0, 2.0], [0, 0, 2.5]], [[0, 0, 2.0], [0.3, 0, 2.0]], [[0, 0, 2.0], [np.sin(np.pi / 3), 0, 2 + 0.5]]]
    )
    w = skeljax.angle_weights(pos, jnp.array([0]), jnp.array([1]))
    np.testing.assert_allclose(np.asarray(w[:, 0]), [0.0, 1.0, 0.5], atol=1e-12)


def test_bone_tracking_factor_eq5():
    tracked = jnp.array([[True, True, False, False]])
    t = skeljax.bone_tracking_factor(tracked, jnp.array([0, 1, 2]), jnp.array([1, 2, 3]), 0.8)
    np.testing.assert_allclose(np.asarray(t), [[1.0, 0.8, 0.0]])


def test_reference_bone_lengths_eq1_to_eq4():
    # A single bone observed in 3 frames: lengths 1.0 (perpendicular, w=1), 1.2 (w_angle=0.5), 3.0 (outlier).
    c60 = np.cos(np.pi / 3)
    child = np.array([[1.0, 0, 0], [1.2 * np.sin(np.pi / 3), 0, 1.2 * c60], [3.0, 0, 0]])
    pos = jnp.asarray(np.stack([np.zeros((3, 3)), child], axis=1))
    valid = jnp.ones((3, 2), bool)
    ones = jnp.ones(3, bool)
    args = (pos, valid, valid, ones, jnp.array([0]), jnp.array([1]), jnp.array([0]), 1)
    # eq. 1 (angle weights 1, 0.5, 1): (1 + 0.6 + 3) / 2.5 = 1.84.
    l_ref = 1.84
    # eq. 4 continuous: r = 1 - |l - l_ref| / (0.5 l_ref): 3.0 is beyond the cut-off (d/l_ref = 0.63).
    r = [1 - 0.84 / 0.92, 1 - 0.64 / 0.92, 0.0]
    w = [1 * r[0], 0.5 * r[1], 0.0]  # times the angle weight (angle_in_eq3)
    expected = (w[0] * 1.0 + w[1] * 1.2) / (w[0] + w[1])
    got = skeljax.reference_bone_lengths(*args)
    np.testing.assert_allclose(np.asarray(got), [expected], rtol=1e-12)
    # Literal eq. 4: 1 - d / (l_ref / 0.5), no angle weight in eq. 3.
    r_lit = [1 - 0.84 / 3.68, 1 - 0.64 / 3.68, 0.0]
    expected_lit = (r_lit[0] * 1.0 + r_lit[1] * 1.2) / (r_lit[0] + r_lit[1])
    got = skeljax.reference_bone_lengths(*args, literal_eq4=True, angle_in_eq3=False)
    np.testing.assert_allclose(np.asarray(got), [expected_lit], rtol=1e-12)


def test_reference_lengths_fall_back_to_the_median_only_where_a_group_has_no_usable_frame():
    # Two bones: bone 0 seen in 5 frames; bone 1 is only seen outside `init_mask`, so eq. 1–3 have
    # nothing for it and it takes the median of its observed lengths over the whole clip.
    n = 6
    lengths = np.array([[1.0, 2.0], [1.0, 2.4], [1.0, 3.0], [1.0, 2.2], [1.0, 9.0], [1.0, 2.1]])
    pos = np.zeros((n, 3, 3))
    pos[:, 1, 0] = lengths[:, 0]
    pos[:, 2, 1] = lengths[:, 1]  # perpendicular to the camera axis: angle weight 1
    valid = np.ones((n, 3), bool)
    valid[:3, 2] = False  # bone 1 unseen in the frames eq. 1–3 read
    init_mask = np.arange(n) < 3
    args = (jnp.asarray(pos), jnp.asarray(valid), jnp.asarray(valid), jnp.asarray(init_mask),
            jnp.array([0, 0]), jnp.array([1, 2]), jnp.array([0, 1]), 2)
    got = np.asarray(skeljax.reference_bone_lengths(*args))
    np.testing.assert_allclose(got, [1.0, np.median([2.2, 9.0, 2.1])], rtol=1e-12)
    # Where every group has usable frames the fallback is not needed (and not computed).
    all_frames = jnp.ones(n, bool)
    got = np.asarray(skeljax.reference_bone_lengths(*args[:3], all_frames, *args[4:]))
    assert abs(got[0] - 1.0) < 1e-12 and np.isfinite(got[1]) and got[1] != np.median([2.2, 9.0, 2.1])
    # Never observed at all: NaN (the caller places such bones itself).
    never = np.array(valid)
    never[:, 2] = False
    got = np.asarray(skeljax.reference_bone_lengths(args[0], jnp.asarray(never), jnp.asarray(never), *args[3:]))
    assert got[0] == 1.0 and np.isnan(got[1])


def test_running_extrema_and_sums_along_frames_match_jax():
    from skeljax._cumulative import running_max, running_min, running_sum

    rng = np.random.default_rng(3)
    for shape in [(1,), (9,), (17, 4), (6, 3, 2)]:
        ints = jnp.asarray(rng.integers(-40, 40, size=shape), jnp.int32)
        floats = jnp.asarray(rng.normal(size=shape))
        for reverse in (False, True):
            np.testing.assert_array_equal(running_max(ints, reverse), jax.lax.cummax(ints, 0, reverse=reverse))
            np.testing.assert_array_equal(running_min(ints, reverse), jax.lax.cummin(ints, 0, reverse=reverse))
            np.testing.assert_array_equal(running_sum(ints, reverse), jax.lax.cumsum(ints, 0, reverse=reverse))
            expected = np.cumsum(np.asarray(floats)[::-1], 0)[::-1] if reverse else np.cumsum(np.asarray(floats), 0)
            np.testing.assert_allclose(np.asarray(running_sum(floats, reverse)), expected, rtol=1e-12, atol=1e-12)
    assert running_sum(jnp.zeros((0, 3))).shape == (0, 3)


def test_reference_lengths_pool_symmetric_bones():
    clean = clean_motion(40)
    valid = jnp.ones(clean.shape[:2], bool)
    ref = skeljax.reference_bone_lengths(
        jnp.asarray(clean), valid, valid, jnp.ones(40, bool), PARENTS, CHILDREN, GROUP, TOPO.n_groups
    )
    np.testing.assert_allclose(np.asarray(ref)[np.array(TOPO.bone_group)], true_lengths(clean), rtol=1e-9)


def test_second_order_predictions_eq6_eq7():
    t = jnp.arange(8.0)
    x = jnp.stack([t, t**2, jnp.zeros(8)], -1)[:, None, :]
    fwd, fwd_ok, bwd, bwd_ok = skeljax.second_order_predictions(x, jnp.ones((8, 1), bool))
    np.testing.assert_array_equal(np.asarray(fwd_ok[:, 0]), [False] * 3 + [True] * 5)
    np.testing.assert_array_equal(np.asarray(bwd_ok[:, 0]), [True] * 5 + [False] * 3)
    # Linear motion is predicted exactly; t² is predicted as t² − 1 (f'' taken at t−2).
    np.testing.assert_allclose(np.asarray(fwd[3:, 0, 0]), np.arange(3, 8.0))
    np.testing.assert_allclose(np.asarray(fwd[3:, 0, 1]), np.arange(3, 8.0) ** 2 - 1)
    np.testing.assert_allclose(np.asarray(bwd[:5, 0, 1]), np.arange(5.0) ** 2 - 1)


def test_combined_prediction_eq8_and_counter():
    f = jnp.array([[[0.0, 0, 0]], [[0.0, 0, 0]]])
    b = jnp.array([[[0.1, 0, 0]], [[0.3, 0, 0]]])
    ok = jnp.ones((2, 1), bool)
    p, avail, adequate = skeljax.combined_prediction(f, ok, b, ok, 0.08)
    np.testing.assert_allclose(np.asarray(p[:, 0, 0]), [0.05, 0.15])
    np.testing.assert_array_equal(np.asarray(adequate[:, 0]), [False, False])
    p, avail, adequate = skeljax.combined_prediction(f, ok, b, ok, 0.2)
    np.testing.assert_array_equal(np.asarray(adequate[:, 0]), [True, False])
    flags = jnp.array([[1, 1, 0, 1, 1, 1, 0]], bool).T
    np.testing.assert_array_equal(np.asarray(skeljax.consecutive_count(flags)[:, 0]), [1, 2, 0, 1, 2, 3, 0])
    u, w = skeljax.prediction_weights(jnp.array([0, 3]), 3.0)
    np.testing.assert_allclose(np.asarray(u), [1.0, np.exp(-0.5)])
    np.testing.assert_allclose(np.asarray(w), [0.0, 1 - np.exp(-0.5)])


# --- the energy -------------------------------------------------------------------------------


def _prepared(clip, config=None):
    return eqx.filter_jit(prepare)(clip_arrays(clip), config or RefineConfig(), clip.topology)


TERMS = RefineConfig().terms


def test_energy_gradient_matches_finite_differences():
    _, clip = noisy_clip(12, sigma=0.02)
    pr = _prepared(clip)
    y0 = pr.y0
    f = jax.jit(lambda y: energy(TERMS, y, pr.data))
    g = jax.grad(f)(y0)
    rng = np.random.default_rng(3)
    for _ in range(3):
        v = (jnp.asarray(rng.normal(size=y0[0].shape)), jnp.asarray(rng.normal(size=y0[1].shape)))
        h = 1e-6
        plus = f(jax.tree.map(lambda a, b: a + h * b, y0, v))
        minus = f(jax.tree.map(lambda a, b: a - h * b, y0, v))
        fd = (plus - minus) / (2 * h)
        an = jnp.vdot(g[0], v[0]) + jnp.vdot(g[1], v[1])
        np.testing.assert_allclose(float(an), float(fd), rtol=1e-6)


def test_energy_gradient_finite_at_coincident_joints():
    pos = np.zeros((5, TOPO.n_joints, 3)) + np.array([0, 0, 2.0])  # every joint on top of each other
    pr = _prepared(skeljax.Clip(pos, topology=TOPO))
    g = jax.jit(jax.grad(lambda y: energy(TERMS, y, pr.data)))(pr.y0)
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(g))


# --- the refinement -------------------------------------------------------------------------------


@pytest.mark.parametrize("config", [RefineConfig(), RefineConfig.paper()], ids=["default", "paper"])
def test_energy_decreases_and_solver_succeeds(config):
    _, clip = noisy_clip(60, sigma=0.015)
    r = refine(clip, config)
    assert r.converged
    assert r.energy_final < r.energy_initial
    assert np.isfinite(r.positions).all()


def test_default_reduces_error_and_bone_variance():
    clean, clip = noisy_clip(90, sigma=0.02)
    r = refine(clip)
    assert err(r.positions, clean) < 0.7 * err(clip.positions, clean)
    cv_raw = np.nanstd(clip.bone_length_series(), 0) / np.nanmean(clip.bone_length_series(), 0)
    cv_ref = np.std(r.clip.bone_length_series(), 0) / np.mean(r.clip.bone_length_series(), 0)
    assert cv_ref.mean() < 0.2 * cv_raw.mean()


def test_noiseless_clip_is_left_unchanged():
    clean = clean_motion(60)
    clip = skeljax.Clip(clean, topology=TOPO)
    r = refine(clip, RefineConfig(lambda_accel=0.0, rtol=1e-9, atol=1e-9))
    assert np.abs(r.positions - clean).max() < 1e-5
    np.testing.assert_allclose(r.bone_lengths, true_lengths(clean), rtol=1e-6)
    # The default's acceleration penalty smooths, but clean smooth motion moves by well under 1 cm.
    assert np.abs(refine(clip).positions - clean).max() < 0.01


def test_rigid_motion_about_the_optical_axis_moves_the_output_rigidly():
    _, clip = noisy_clip(60, sigma=0.015)
    a = 0.7
    rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])
    shift = np.array([0.4, -0.2, 0.5])
    moved = clip.replace(positions=clip.positions @ rot.T + shift)
    cfg = RefineConfig(rtol=1e-9, atol=1e-9)
    r1, r2 = refine(clip, cfg), refine(moved, cfg)
    np.testing.assert_allclose(r1.positions @ rot.T + shift, r2.positions, atol=2e-6)
    np.testing.assert_allclose(r1.bone_lengths, r2.bone_lengths, atol=2e-6)


def test_symmetric_bones_end_with_equal_lengths():
    _, clip = noisy_clip(60, sigma=0.02)
    r = refine(clip)
    for left, right in TOPO.symmetric_bone_pairs:
        assert r.bone_lengths[left] == r.bone_lengths[right]
        lengths = r.clip.bone_length_series()
        np.testing.assert_allclose(lengths[:, left].mean(), lengths[:, right].mean(), rtol=0.01)


def test_planted_outliers_are_removed_and_clean_joints_barely_move():
    clean = clean_motion(90)
    noisy = clean.copy()
    rng = np.random.default_rng(5)
    planted = np.zeros(clean.shape[:2], bool)
    for f, j in zip(rng.integers(10, 80, 8), rng.integers(1, TOPO.n_joints, 8)):
        planted[f, j] = True
        noisy[f, j] += rng.normal(size=3) / np.sqrt(3) * 0.3  # 30 cm, still reported as tracked
    r = refine(skeljax.Clip(noisy, topology=TOPO))
    before = np.linalg.norm(noisy - clean, axis=-1)
    after = np.linalg.norm(r.positions - clean, axis=-1)
    assert after[planted].mean() < 0.1 * before[planted].mean()
    assert not r.reliable[planted].any()
    assert np.median(after[~planted]) < 0.005


def test_not_tracked_and_nan_joints_never_produce_nan():
    clean, clip = noisy_clip(60, sigma=0.01)
    pos = clip.positions.copy()
    states = clip.states.copy()
    pos[10:20, 5] = np.nan  # a gap
    pos[:, 7] = np.nan  # a joint never observed
    states[30:35, 3] = 0  # not tracked but reported
    states[40:45, 9] = 1  # inferred
    for config in (RefineConfig(), RefineConfig.paper()):
        r = refine(skeljax.Clip(pos, states, topology=TOPO), config)
        assert np.isfinite(r.positions).all()
        assert np.isfinite(r.bone_lengths).all()
        assert not r.reliable[10:20, 5].any() and not r.reliable[:, 7].any()
    # The 10-frame gap of a fast-rotating elbow whose hand is never seen is bridged within 8 cm.
    r = refine(skeljax.Clip(pos, states, topology=TOPO))
    assert err(r.positions[10:20, 5], clean[10:20, 5]) < 0.08


def test_dense_bfgs_agrees_with_lbfgs_on_a_small_clip():
    _, clip = noisy_clip(8, sigma=0.01)
    a = refine(clip, RefineConfig(solver="lbfgs", rtol=1e-10, atol=1e-10))
    b = refine(clip, RefineConfig(solver="bfgs", rtol=1e-10, atol=1e-10))
    np.testing.assert_allclose(a.positions, b.positions, atol=1e-6)
    with pytest.raises(ValueError, match="dense BFGS"):
        refine(noisy_clip(200)[1], RefineConfig(solver="bfgs"))


def test_config_rejects_unknown_choices():
    with pytest.raises(ValueError, match="weighting"):
        RefineConfig.from_dict({"weighting": "nope"})
    with pytest.raises(ValueError, match="solver"):
        RefineConfig(solver="nope")
    with pytest.raises(ValueError, match="lamda2.*valid"):
        RefineConfig(lamda2=3.0)


def test_fill_gaps_interpolates_and_extrapolates_edges():
    from skeljax._trust import bridge_gaps

    x = jnp.arange(10.0)[:, None, None] * jnp.ones((1, 1, 3))
    keep = jnp.array([0, 0, 1, 1, 0, 1, 1, 0, 0, 0], bool)[:, None]
    held, has = bridge_gaps(x, keep)
    np.testing.assert_allclose(np.asarray(held[:, 0, 0]), [2, 2, 2, 3, 4, 5, 6, 6, 6, 6])
    line, _ = bridge_gaps(x, keep, extrapolate=True, max_extrapolation=2)
    # Continued along x(t) = t for at most 2 frames past the last kept frame, then held.
    np.testing.assert_allclose(np.asarray(line[:, 0, 0]), [0, 1, 2, 3, 4, 5, 6, 7, 8, 8])
    assert bool(has[0])


@pytest.mark.parametrize("name", sorted(skeljax.PRESETS))
def test_never_observed_joints_hang_below_their_nearest_observed_ancestor(name):
    # Evidence.initial_fill against the walk down the tree it replaced: each joint never observed
    # hangs at the reference length below its parent's fill, the parent's first.
    from skeljax._weighting import Evidence

    topo = skeljax.get_topology(name)
    rng = np.random.default_rng(2)
    f, j = 5, topo.n_joints
    x = rng.normal(size=(f, j, 3))
    valid = np.broadcast_to(rng.random(j) > 0.5, (f, j)).copy()
    valid[:, topo.parents.index(-1)] = False  # the root unseen too: everything below it hangs from it
    valid[2:, :] &= rng.random((f - 2, j)) > 0.3
    ref = rng.uniform(0.1, 0.4, topo.n_groups)
    z = jnp.zeros((f, j), bool)
    ev = Evidence(
        positions=jnp.asarray(np.where(valid[..., None], x, 0.0)), valid=jnp.asarray(valid), tracked=z, plausible=z,
        reliable=jnp.asarray(valid), states=jnp.zeros((f, j), jnp.int8), frame_mask=jnp.ones(f, bool),
        raw_prediction=jnp.zeros((f, j, 3)), raw_available=z, raw_adequate=z, reference_lengths=jnp.asarray(ref),
        prediction_tolerance=jnp.asarray(0.1), topology=topo,
    )
    got = np.asarray(ev.initial_fill(extrapolate=False))
    from skeljax._trust import bridge_gaps

    expected, has_valid = (np.array(a) for a in bridge_gaps(ev.positions, ev.valid))
    bone_of = {c: b for b, (_, c) in enumerate(topo.bones)}
    for k in topo.tree_order():
        p = topo.parents[k]
        if p >= 0 and not has_valid[k]:
            expected[:, k] = expected[:, p] - np.array([0.0, 1.0, 0.0]) * ref[topo.bone_group[bone_of[k]]]
    assert not has_valid.all() and has_valid.any()
    np.testing.assert_allclose(got, expected, atol=1e-12)

