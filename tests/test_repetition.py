"""Repetition within the clip (`RepetitionFill`, `RefineConfig.fill`)."""

import tomllib

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import skeljax
from skeljax import synth
from skeljax._repetition import _diagonals, limb_chains, stretch_bounds

N = 150  # every fill call below has this many frames: one compilation


@pytest.fixture(scope="module")
def periodic():
    """An exactly periodic motion: 45 frames of the demo and back again (period 90), tiled."""
    demo = synth.place_in_camera(synth.demo_motion(seconds=3.0, fps=30.0, seed=0), distance=2.5)
    half = demo.positions[:45]
    cycle = np.concatenate([half, half[::-1]])
    return demo.replace(positions=np.concatenate([cycle, cycle])[:N], states=np.full((N, 21), 2, np.int8))


# One program for every fill below: the gates' thresholds are array fields, traced.
_call = eqx.filter_jit(lambda fill, x, r, m, topo: fill(x, r, m, topo))


@pytest.fixture(scope="module")
def fill_fn():
    return lambda x, r, m, topo: _call(skeljax.RepetitionFill(), x, r, m, topo)


def _gap(clip, start, stop, joints):
    x = clip.positions.copy()
    reliable = np.ones(x.shape[:2], bool)
    reliable[start:stop, joints] = False
    x[start:stop, joints] += np.array([0.4, -0.3, 0.2])  # garbage where unreliable
    return x, reliable


def test_planted_gap_in_periodic_motion_is_filled_from_another_cycle(periodic, fill_fn):
    topo = periodic.topology
    arm = [topo.index[n] for n in ("ElbowLeft", "WristLeft", "HandLeft")]
    x, reliable = _gap(periodic, 100, 130, arm)
    out = fill_fn(jnp.asarray(x), jnp.asarray(reliable), jnp.ones(N, bool), topo)
    filled = np.asarray(out.filled)
    assert filled[100:130][:, arm].all() and filled.sum() == 30 * len(arm)
    err = np.linalg.norm(np.asarray(out.positions) - periodic.positions, axis=-1)
    assert err[100:130][:, arm].max() < 1e-6  # an exact repetition 90 frames earlier
    chain = limb_chains(topo).index(tuple(topo.index[n] for n in ("ShoulderLeft", "ElbowLeft", "WristLeft", "HandLeft")))
    assert (np.asarray(out.offset)[100:130, chain] == -90).all()
    # Linear interpolation from the true ends is far worse on this moving arm.
    t = np.arange(100, 130)
    lin = periodic.positions[99] + (t - 99)[:, None, None] / 31 * (periodic.positions[130] - periodic.positions[99])
    assert np.linalg.norm(lin - periodic.positions[100:130], axis=-1)[:, arm].mean() > 0.02
    np.testing.assert_array_equal(np.asarray(out.positions)[~filled], x[~filled])


def test_fill_moves_rigidly_with_the_clip(periodic, fill_fn):
    topo = periodic.topology
    arm = [topo.index[n] for n in ("WristRight", "HandRight")]
    x, reliable = _gap(periodic, 20, 45, arm)
    a = np.deg2rad(40.0)
    rot = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    shift = np.array([0.3, 0.1, 0.5])
    one = fill_fn(jnp.asarray(x), jnp.asarray(reliable), jnp.ones(N, bool), topo)
    two = fill_fn(jnp.asarray(x @ rot.T + shift), jnp.asarray(reliable), jnp.ones(N, bool), topo)
    np.testing.assert_allclose(np.asarray(two.positions), np.asarray(one.positions) @ rot.T + shift, atol=1e-9)
    assert np.asarray(one.filled)[20:45][:, arm].all()


def test_no_op_where_everything_is_reliable(periodic, fill_fn):
    topo = periodic.topology
    x = periodic.positions
    out = fill_fn(jnp.asarray(x), jnp.ones((N, 21), bool), jnp.ones(N, bool), topo)
    assert not np.asarray(out.filled).any()
    np.testing.assert_array_equal(np.asarray(out.positions), x)
    assert np.isinf(np.asarray(out.cost)).all() and not np.asarray(out.offset).any()


def test_sources_are_reliable_real_frames(periodic, fill_fn):
    topo = periodic.topology
    arm = [topo.index[n] for n in ("WristLeft", "HandLeft")]
    chain = limb_chains(topo).index(tuple(topo.index[n] for n in ("ShoulderLeft", "ElbowLeft", "WristLeft", "HandLeft")))
    x, reliable = _gap(periodic, 100, 130, arm)
    reliable[10:40, arm] = False  # the exact repetition is broken too
    mask = np.ones(N, bool)
    mask[140:] = False  # and the clip's end is padding
    out = fill_fn(jnp.asarray(x), jnp.asarray(reliable), jnp.asarray(mask), topo)
    filled, offset = np.asarray(out.filled), np.asarray(out.offset)[:, chain]
    assert not filled[140:].any() and (filled[:, arm] | reliable[:, arm]).all() or filled.sum() < 2 * 60
    usable = reliable[:, arm].all(1) & mask
    for t in np.nonzero(filled[:, arm[0]])[0]:
        assert offset[t] != 0 and usable[t + offset[t]]
    assert (np.asarray(out.cost)[filled[:, arm[0]], chain] <= 0.15).all()


@pytest.fixture(scope="module")
def sweep(periodic):
    """The periodic clip with its left arm sweeping once, 100° about the shoulder: that arm never
    repeats, the rest of the body does."""
    topo = periodic.topology
    x = periodic.positions.copy()
    sh = topo.index["ShoulderLeft"]
    below = [topo.index[n] for n in ("ElbowLeft", "WristLeft", "HandLeft")]
    for t in range(N):
        a = np.deg2rad(100.0 * t / N)
        rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        x[t, below] = (x[t, below] - x[t, sh]) @ rot.T + x[t, sh]
    return periodic.replace(positions=x)


def test_gate_keeps_a_non_repeating_limb_unchanged(sweep):
    """A trust-test false alarm (the arm flagged for 30 frames while its observation is only
    noisy) on a limb that does not repeat: the gated default leaves it to the solve; without the
    gates a poor match is transplanted there."""
    topo = sweep.topology
    arm = [topo.index[n] for n in ("ElbowLeft", "WristLeft", "HandLeft")]
    x = sweep.positions.copy()
    x[100:130, arm] += np.random.default_rng(0).normal(0.0, 0.02, (30, 3, 3))
    reliable = np.ones((N, 21), bool)
    reliable[100:130, arm] = False
    args = (jnp.asarray(x), jnp.asarray(reliable), jnp.ones(N, bool), topo)
    gated = _call(skeljax.RepetitionFill(), *args)
    assert not np.asarray(gated.filled).any()
    np.testing.assert_array_equal(np.asarray(gated.positions), x)
    ungated = skeljax.RepetitionFill(max_relative_cost=np.inf, min_disagreement=0.0, max_end_mismatch=np.inf)
    loose = _call(ungated, *args)
    filled = np.asarray(loose.filled)
    assert filled[100:130][:, arm].all()
    err = np.linalg.norm(np.asarray(loose.positions) - sweep.positions, axis=-1)[100:130][:, arm].mean()
    assert err > np.linalg.norm(x - sweep.positions, axis=-1)[100:130][:, arm].mean()  # the fill was worse


def test_gated_fill_still_fills_a_noisy_periodic_gap(periodic):
    """A limb misplaced for 30 frames (0.5 m off, reported) in a noisy periodic clip: accepted by
    every gate and filled close to the truth."""
    topo = periodic.topology
    arm = [topo.index[n] for n in ("ElbowLeft", "WristLeft", "HandLeft")]
    rng = np.random.default_rng(1)
    noisy = periodic.positions + rng.normal(0.0, 0.01, periodic.positions.shape)
    x, reliable = _gap(periodic.replace(positions=noisy), 100, 130, arm)
    out = _call(skeljax.RepetitionFill(), jnp.asarray(x), jnp.asarray(reliable), jnp.ones(N, bool), topo)
    assert np.asarray(out.filled)[100:130][:, arm].all()
    err = np.linalg.norm(np.asarray(out.positions) - periodic.positions, axis=-1)[100:130][:, arm]
    raw = np.linalg.norm(x - periodic.positions, axis=-1)[100:130][:, arm]
    assert err.mean() < 0.06 and err.mean() < 0.12 * raw.mean()  # noise accumulates down the chain
    chain = limb_chains(topo).index(tuple(topo.index[n] for n in ("ShoulderLeft", "ElbowLeft", "WristLeft", "HandLeft")))
    fill = skeljax.RepetitionFill()
    assert float(out.relative_cost[110, chain]) <= float(fill.max_relative_cost)
    assert float(out.disagreement[110, chain]) >= float(fill.min_disagreement)
    assert float(out.end_mismatch[110, chain]) <= float(fill.max_end_mismatch)


def test_stretch_bounds_and_diagonals():
    failed = jnp.asarray(np.array([[0, 1], [1, 1], [1, 0], [0, 0], [1, 1]], bool))
    s, e = stretch_bounds(failed)
    np.testing.assert_array_equal(np.asarray(s), [[0, 0], [1, 0], [1, 2], [3, 3], [4, 4]])
    np.testing.assert_array_equal(np.asarray(e), [[0, 2], [3, 2], [3, 2], [3, 3], [5, 5]])
    a = np.arange(16.0).reshape(4, 4)
    d = np.asarray(_diagonals(jnp.asarray(a)))
    for k in range(7):
        off = 3 - k
        want = [a[t, t + off] if 0 <= t + off < 4 else 0.0 for t in range(4)]
        np.testing.assert_array_equal(d[:, k], want)


def test_config_round_trip():
    assert skeljax.RefineConfig().fill == skeljax.RepetitionFill()  # on by default, gated (measured: README)
    assert skeljax.RefineConfig.paper().fill is None
    config = skeljax.RefineConfig(fill=skeljax.RepetitionFill(max_cost=0.12, margin=5, weight=2.0))
    d = config.to_dict()
    assert d["fill"] == {"type": "RepetitionFill", "weight": 2.0, "observation_weight": 0.1, "max_cost": 0.12,
                         "min_coverage": 0.6, "min_frames": 5.0, "max_relative_cost": 0.85,
                         "min_disagreement": 0.12, "max_end_mismatch": 0.1, "margin": 5, "max_frames": 90,
                         "max_clip_frames": 1200}
    back = skeljax.RefineConfig.from_dict(d)
    assert isinstance(back.fill, skeljax.RepetitionFill) and back.to_dict() == d
    assert skeljax.RefineConfig.from_json(config.to_json()).to_dict() == d
    assert skeljax.RefineConfig.from_dict({"fill": True}).fill == skeljax.RepetitionFill()
    assert skeljax.RefineConfig.from_dict({"fill": False}).fill is None
    assert skeljax.RefineConfig().replace(fill=True).fill is not None
    toml = tomllib.loads('preset = "paper"\n[fill]\nmax_cost = 0.1\nmax_frames = 60\n')
    c = skeljax.RefineConfig.from_dict(toml)
    assert c.fill.max_frames == 60 and float(c.fill.max_cost) == pytest.approx(0.1)
    assert c.swaps is None  # the paper base, with the fill added
    with pytest.raises(ValueError, match="fill"):
        skeljax.RefineConfig.from_dict({"fill": 3})
    with pytest.raises(ValueError, match="no field"):
        skeljax.RefineConfig.from_dict({"fill": {"max_kost": 1}})
    with pytest.raises(ValueError, match="margin"):
        skeljax.RepetitionFill(margin=-1)
    with pytest.raises(ValueError, match="max_clip_frames"):
        skeljax.RepetitionFill(max_clip_frames=0)


def test_clips_longer_than_max_clip_frames_are_not_filled(periodic):
    topo = periodic.topology
    arm = [topo.index[n] for n in ("ElbowLeft", "WristLeft", "HandLeft")]
    x, reliable = _gap(periodic, 100, 130, arm)
    args = (jnp.asarray(x), jnp.asarray(reliable), jnp.ones(N, bool), topo)
    out = _call(skeljax.RepetitionFill(max_clip_frames=N - 1), *args)
    assert not np.asarray(out.filled).any()
    np.testing.assert_array_equal(np.asarray(out.positions), x)


def test_long_clip_offset_search_in_blocks(periodic):
    """A 450-frame clip (the offset search runs in two blocks of frames, padded): a gap planted
    near the end is filled exactly from a repetition, the padded block rows change nothing."""
    topo = periodic.topology
    n = 450
    clip = periodic.replace(positions=np.concatenate([periodic.positions[:90]] * 5),
                            states=np.full((n, 21), 2, np.int8))
    arm = [topo.index[n] for n in ("ElbowLeft", "WristLeft", "HandLeft")]
    x, reliable = _gap(clip, 400, 430, arm)
    out = _call(skeljax.RepetitionFill(), jnp.asarray(x), jnp.asarray(reliable), jnp.ones(n, bool), topo)
    filled = np.asarray(out.filled)
    assert filled[400:430][:, arm].all() and filled.sum() == 30 * len(arm)
    err = np.linalg.norm(np.asarray(out.positions) - clip.positions, axis=-1)
    assert err[400:430][:, arm].max() < 1e-6
    chain = limb_chains(topo).index(tuple(topo.index[n] for n in ("ShoulderLeft", "ElbowLeft", "WristLeft", "HandLeft")))
    assert (np.asarray(out.offset)[400:430, chain] % 90 == 0).all()


def test_offset_search_over_many_stretches_runs_in_blocks_like_one_block(periodic, monkeypatch):
    """28 fillable stretches starting on 28 different frames (more than one search block of
    `_SEARCH_BLOCK` frames): the fill equals the one searched in a single block of every frame."""
    import jax

    import skeljax._repetition as repetition

    topo = periodic.topology
    x = periodic.positions.copy()
    reliable = np.ones(x.shape[:2], bool)
    for c, chain in enumerate(limb_chains(topo)):
        for k in range(7):
            start = 20 * k + 5 * c
            reliable[start:start + 5, list(chain[1:])] = False
            x[start:start + 5, list(chain[1:])] += np.array([0.4, -0.3, 0.2])
    args = (jnp.asarray(x), jnp.asarray(reliable), jnp.ones(N, bool))
    blocked = jax.jit(lambda x, r, m: skeljax.RepetitionFill()(x, r, m, topo))(*args)
    assert repetition._SEARCH_BLOCK < 28
    monkeypatch.setattr(repetition, "_SEARCH_BLOCK", N)
    whole = jax.jit(lambda x, r, m: skeljax.RepetitionFill()(x, r, m, topo))(*args)
    assert np.asarray(blocked.filled).sum() > 0
    for name in ("positions", "filled", "offset", "cost", "relative_cost", "disagreement", "end_mismatch"):
        np.testing.assert_array_equal(np.asarray(getattr(blocked, name)), np.asarray(getattr(whole, name)), err_msg=name)
