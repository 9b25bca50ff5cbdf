"""The learned motion prior (skeljax/_prior.py): the network, its file format, the energy term."""

import json
import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import skeljax
from skeljax import LearnedPriorTerm, MotionPrior, RefineConfig, load_motion_prior, synth, train_motion_prior
from skeljax._errors import InputError
from skeljax._prior import (
    FORMAT_VERSION,
    failure_mask,
    infill,
    model_joint_map,
    proxy_joints,
    packaged_prior_path,
    prepare_training_data,
    prior_loss,
    sample_batch,
    stretch_lengths,
    window_starts,
)
from skeljax._refine import clip_arrays, prepare


@pytest.fixture(scope="module")
def tiny_path(tmp_path_factory):
    """A small untrained network on the 21-joint Kinect v2 skeleton, saved."""
    prior = MotionPrior("kinect_v2_21", window=32, channels=16, dilations=(1, 2), key=jax.random.PRNGKey(3))
    path = tmp_path_factory.mktemp("prior") / "tiny.npz"
    prior.save(path)
    return str(path)


@pytest.fixture(scope="module")
def clip():
    return synth.place_in_camera(synth.demo_motion(seconds=1.5, fps=30.0, seed=1))


def test_packaged_weights_load_and_match_the_topology():
    path = packaged_prior_path()
    assert os.path.getsize(path) < 10e6
    prior = load_motion_prior(path, "kinect_v2_21")
    assert prior.joints == skeljax.get_topology("kinect_v2_21").joints and prior.fps == 30.0
    meta = prior.meta()
    assert meta["version"] == FORMAT_VERSION and meta["training"]["source"]["repository"]
    assert LearnedPriorTerm().prior.window == prior.window


def test_infill_is_deterministic_and_never_reads_untrusted_positions(tiny_path, clip):
    prior = load_motion_prior(tiny_path)
    x = jnp.asarray(clip.positions)
    rng = np.random.default_rng(0)
    hidden, *_ = failure_mask(rng, clip.n_frames, prior.joints)
    trusted = jnp.asarray(~hidden)
    run = jax.jit(lambda x, m: infill(prior, x, m))
    a, sa = run(x, trusted)
    b, sb = run(x, trusted)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(np.asarray(sa), np.asarray(sb))
    garbage = jnp.where(jnp.asarray(hidden)[..., None], jnp.nan, x)  # untrusted: NaN
    d, sd = run(garbage, trusted)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(d))
    assert np.all(np.isfinite(np.asarray(a))) and np.all(np.asarray(sa) > 0)
    assert a.shape == x.shape and sa.shape == x.shape[:2]


def test_windows_cover_the_clip():
    assert window_starts(10, 32) == (0,)
    for n in (32, 33, 63, 64, 100, 257):
        s = window_starts(n, 32)
        covered = np.zeros(n, bool)
        for a in s:
            covered[a:a + 32] = True
        assert covered.all() and s[-1] == n - 32


def test_infill_is_invariant_to_moving_and_turning_the_person(tiny_path, clip):
    prior = load_motion_prior(tiny_path)
    x = np.asarray(clip.positions)
    trusted = jnp.ones(x.shape[:2], bool)
    run = jax.jit(lambda x, m: infill(prior, x, m))
    a, _ = run(jnp.asarray(x), trusted)
    th = 0.7
    r = np.array([[np.cos(th), 0, np.sin(th)], [0, 1, 0], [-np.sin(th), 0, np.cos(th)]])
    shift = np.array([0.3, -0.1, 0.5])
    b, _ = run(jnp.asarray(x @ r.T + shift), trusted)
    np.testing.assert_allclose(np.asarray(b), np.asarray(a) @ r.T + shift, atol=1e-9)


@pytest.fixture(scope="module")
def prepared_clip(clip):
    cor = synth.corrupt(clip, "severe", seed=4)
    noisy = cor.clip
    return noisy, eqx.filter_jit(prepare)(clip_arrays(noisy), RefineConfig(), noisy.topology)


def test_term_gradient_matches_finite_differences(tiny_path, prepared_clip):
    _, pr = prepared_clip
    data = pr.data
    assert not bool(jnp.all(data.reliable))  # the severe corruption leaves untrusted joints
    term = LearnedPriorTerm(weight=0.7, model=tiny_path, min_frames=1)
    x0 = pr.y0[0] + 0.01 * jnp.sin(jnp.arange(pr.y0[0].size).reshape(pr.y0[0].shape))
    f = jax.jit(lambda x: term.energy((x, pr.y0[1]), data))
    g = jax.jit(jax.grad(lambda x: term.energy((x, pr.y0[1]), data)))(x0)
    rng = np.random.default_rng(1)
    eps = 1e-5
    d = jnp.asarray(rng.normal(size=(4, *x0.shape)))
    fd = jax.vmap(lambda v: (f(x0 + eps * v) - f(x0 - eps * v)) / (2 * eps))(d)
    np.testing.assert_allclose(np.sum(np.asarray(g)[None] * np.asarray(d), axis=(1, 2, 3)), np.asarray(fd), rtol=1e-6, atol=1e-10)
    assert float(jnp.sum(g**2)) > 0
    # The curvature hint is the exact Gauss–Newton diagonal (the term is quadratic): e_iᵀ H e_i
    # by central second differences on the untrusted joint-frames' coordinates and a few others.
    curv = np.asarray(term.curvature((x0, pr.y0[1]), data))
    untrusted = np.argwhere(np.asarray(~data.reliable & (data.frame_mask[:, None] > 0)))[:4]
    picks = [(int(t), int(j), c) for t, j in untrusted for c in (0, 2)] + [(0, 0, 0), (1, 3, 1)]
    basis = np.zeros((len(picks), *x0.shape))
    for k, (t, j, c) in enumerate(picks):
        basis[k, t, j, c] = 1.0
    h = 1e-3
    second = jax.vmap(lambda v: (f(x0 + h * v) - 2 * f(x0) + f(x0 - h * v)) / h**2)(jnp.asarray(basis))
    np.testing.assert_allclose(np.asarray(second) / float(term.weight), [curv[p] for p in picks], rtol=1e-5, atol=1e-8)
    assert any(curv[p] > 0 for p in picks)


def test_term_acts_only_on_untrusted_joint_frames(tiny_path, prepared_clip):
    _, pr = prepared_clip
    data = pr.data
    untrusted = np.asarray(~data.reliable & (data.frame_mask[:, None] > 0))
    r = np.asarray(LearnedPriorTerm(model=tiny_path, min_frames=1).residuals(pr.y0, data))
    assert np.all(r[~untrusted] == 0) and np.any(r[untrusted] != 0)
    # min_frames: only stretches of at least that many untrusted frames (per joint).
    lengths = synth.run_lengths(untrusted)
    k = int(np.median(lengths[untrusted])) + 1
    r = np.asarray(LearnedPriorTerm(model=tiny_path, min_frames=k).residuals(pr.y0, data))
    active = np.any(r != 0, axis=-1)
    assert np.any(active) and np.all(untrusted[active] & (lengths[active] >= k))


def test_stretch_lengths():
    trusted = np.array([[1, 0], [0, 0], [0, 1], [1, 1], [0, 0]], bool)
    np.testing.assert_array_equal(np.asarray(stretch_lengths(jnp.asarray(trusted))),
                                  [[0, 2], [2, 2], [2, 0], [0, 0], [1, 1]])


def test_training_masks_hold_every_failure_kind(clip):
    """`failure_mask` draws hidden stretches, freezes and hand-to-hip snaps (the wrist and hand put
    at the same side's hip, reported tracked); `sample_batch` builds the inputs from them and
    scores the network on every wrong joint-frame."""
    joints = skeljax.get_topology("kinect_v2_21").joints
    index = {n: i for i, n in enumerate(joints)}
    rng = np.random.default_rng(0)
    kinds = {"hidden": 0, "frozen": 0, "snapped": 0}
    for _ in range(200):
        hidden, frozen, snapped = failure_mask(rng, 64, joints)
        assert not (hidden & (frozen >= 0)).any() and not (hidden & (snapped >= 0)).any()
        assert not ((frozen >= 0) & (snapped >= 0)).any()
        for f, j in zip(*np.nonzero(snapped >= 0)):
            side = "Left" if joints[j].endswith("Left") else "Right"
            assert joints[j] in (f"Wrist{side}", f"Hand{side}") and snapped[f, j] == index[f"Hip{side}"]
        kinds["hidden"] += hidden.any()
        kinds["frozen"] += (frozen >= 0).any()
        kinds["snapped"] += (snapped >= 0).any()
    assert min(kinds.values()) >= 10, kinds
    data = prepare_training_data([clip], window=32, placements=1, seed=0)
    x, trusted, y, weight = sample_batch(np.random.default_rng(2), data, 64, joints, mirror=False)
    wrong = (trusted > 0) & (weight == 1.0)  # reported tracked but scored as a failure
    assert wrong.any()
    near_hip = np.linalg.norm(x - y[:, :, [index["HipLeft"]]], axis=-1) < 0.15
    near_hip |= np.linalg.norm(x - y[:, :, [index["HipRight"]]], axis=-1) < 0.15
    hand = np.isin(np.arange(len(joints)), [index[f"{j}{s}"] for j in ("Wrist", "Hand") for s in ("Left", "Right")])
    assert (wrong & near_hip & hand[None, None]).any()  # some snapped hands sit at a hip in the input


def test_tiny_training_run_lowers_its_loss(clip):
    data = prepare_training_data([clip], window=32, placements=1, seed=0)
    joints = clip.topology.joints
    batch = sample_batch(np.random.default_rng(5), data, 8, joints)
    untrained = MotionPrior("kinect_v2_21", window=32, channels=16, dilations=(1, 2), key=jax.random.PRNGKey(0))
    before = float(prior_loss(untrained, *map(jnp.asarray, batch)))
    prior, history = train_motion_prior(data, steps=40, batch=8, learning_rate=3e-3, window=32, channels=16,
                                        dilations=(1, 2), log_every=20, seed=0)
    after = float(prior_loss(prior, *map(jnp.asarray, batch)))
    assert after < 0.7 * before and len(history) == 2


def test_wrong_topology_or_version_gives_clear_errors(tmp_path, tiny_path, clip):
    v1 = MotionPrior("kinect_v1", window=16, channels=8, dilations=(1,))
    v1.save(tmp_path / "v1.npz")
    with pytest.raises(InputError, match="trained on joints .* not on topology 'kinect_v2_21'"):
        load_motion_prior(tmp_path / "v1.npz", "kinect_v2_21")
    # A valid file for a skeleton the clip cannot be mapped onto: too few joints, or no root.
    upper = clip.to_topology(clip.topology.subset(clip.topology.joints[:12], name="upper_body"))
    pr = eqx.filter_jit(prepare)(clip_arrays(upper), RefineConfig(), upper.topology)
    with pytest.raises(ValueError, match="learned prior .* was trained on joints .* this clip lacks .* only 12 of its 21"):
        LearnedPriorTerm(model=tiny_path).residuals(pr.y0, pr.data)
    with pytest.raises(ValueError, match="this clip lacks .* its root 'SpineBase' has no counterpart"):
        model_joint_map(clip.topology.joints, tuple(f"j{i}" for i in range(21)))
    with np.load(tiny_path) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays.pop("meta")))
    np.savez(tmp_path / "v99.npz", meta=np.asarray(json.dumps({**meta, "version": 99})), **arrays)
    with pytest.raises(InputError, match="format version 99; this skeljax reads version 1"):
        load_motion_prior(tmp_path / "v99.npz")
    np.savez(tmp_path / "other.npz", meta=np.asarray(json.dumps({**meta, "format": "something"})), **arrays)
    with pytest.raises(InputError, match="not a motion prior file"):
        load_motion_prior(tmp_path / "other.npz")
    np.savez(tmp_path / "pose.npz", mean=np.zeros(3))
    with pytest.raises(InputError, match="not a motion prior file"):
        LearnedPriorTerm(model=str(tmp_path / "pose.npz"))
    arrays["leaf_0"] = arrays["leaf_0"][:1]
    np.savez(tmp_path / "shape.npz", meta=np.asarray(json.dumps(meta)), **arrays)
    with pytest.raises(InputError, match="array 0 has shape"):
        load_motion_prior(tmp_path / "shape.npz")
    with pytest.raises(InputError, match="motion prior not found|cannot read motion prior"):
        LearnedPriorTerm(model=str(tmp_path / "missing.npz"))


def test_config_round_trip_and_weight_by_name(tiny_path):
    term = LearnedPriorTerm(weight=0.3, model=tiny_path)
    cfg = RefineConfig().replace(terms=(*RefineConfig().terms, term))
    d = cfg.to_dict()
    assert d["terms"][-1] == {"type": "LearnedPriorTerm", "weight": 0.3, "model": tiny_path, "sigma_ref": 0.05,
                              "sigma_floor": 0.02, "min_frames": 45.0, "name": "learned_prior"}
    back = RefineConfig.from_json(cfg.to_json())
    assert back.term("learned_prior").model == tiny_path and float(back.weight("learned_prior")) == 0.3
    added = RefineConfig(learned_prior=0.25)  # the packaged weights, added by name
    assert added.term("learned_prior").model == "packaged" and float(added.weight("learned_prior")) == 0.25
    assert "learned_prior" not in [t.name for t in RefineConfig().terms]
    assert "learned_prior" not in [t.name for t in RefineConfig.paper().terms]


def test_other_topologies_are_mapped_onto_the_model(tiny_path, prepared_clip):
    """Kinect v1 clips run through the Kinect v2 model by joint mapping (HipCenter → SpineBase …,
    its missing Neck infilled and never pulled on); on Kinect v2 the mapping is the identity."""
    v2 = skeljax.get_topology("kinect_v2_21").joints
    assert np.array_equal(model_joint_map(v2, v2), np.arange(21))
    assert np.array_equal(model_joint_map(v2, skeljax.get_topology("kinect_v2").joints), np.arange(21))
    v1 = skeljax.get_topology("kinect_v1").joints
    cols = model_joint_map(v2, v1)
    named = {m: (v1[c] if c >= 0 else None) for m, c in zip(v2, cols)}
    assert named["SpineBase"] == "HipCenter" and named["SpineMid"] == "Spine"
    assert named["SpineShoulder"] == "ShoulderCenter" and named["Neck"] is None
    assert all(named[n] == n for n in v2 if n not in ("SpineBase", "SpineMid", "SpineShoulder", "Neck"))
    for other in ("azure_kinect", "nuitrack"):
        assert model_joint_map(v2, skeljax.get_topology(other).joints)[0] >= 0

    noisy, pr = prepared_clip
    term = LearnedPriorTerm(weight=0.7, model=tiny_path, min_frames=1)
    # Kinect v2: the mapped term is the unmapped one (the model's joints, in order).
    q, c, cols = term.target(pr.data)
    assert np.array_equal(cols, np.arange(21))
    prior = load_motion_prior(tiny_path)
    trusted = (pr.data.reliable & pr.data.valid) & (pr.data.frame_mask[:, None] > 0)
    q0, s0 = infill(prior, pr.data.observed, trusted)
    np.testing.assert_array_equal(np.asarray(q), np.asarray(q0))
    np.testing.assert_array_equal(np.asarray(c), np.asarray((0.05 / jnp.maximum(s0, 0.02)) ** 2))

    # Kinect v1: the same motion renamed and without the Neck.
    keep = [j for j in range(21) if v2[j] != "Neck"]
    rename = {"SpineBase": "HipCenter", "SpineMid": "Spine", "SpineShoulder": "ShoulderCenter"}
    v1_order = [v2.index(next((k for k, v in rename.items() if v == n), n)) for n in v1]
    assert sorted(v1_order) == keep
    topo = skeljax.get_topology("kinect_v1")
    take = lambda a: None if a is None else a[:, v1_order]
    noisy1 = noisy.replace(positions=noisy.positions[:, v1_order], states=noisy.states[:, v1_order], topology=topo,
                           confidence=take(noisy.confidence), reliable=take(noisy.reliable),
                           swapped=take(noisy.swapped), bone_lengths=None)
    pr1 = eqx.filter_jit(prepare)(clip_arrays(noisy1), RefineConfig(), topo)
    assert pr1.data.joint_names == v1
    f = jax.jit(lambda x: term.energy((x, pr1.y0[1]), pr1.data))
    g = jax.jit(jax.grad(lambda x: term.energy((x, pr1.y0[1]), pr1.data)))(pr1.y0[0])
    assert np.isfinite(float(f(pr1.y0[0]))) and np.all(np.isfinite(np.asarray(g)))
    r = np.asarray(term.residuals(pr1.y0, pr1.data))
    assert r.shape == (noisy.n_frames, 20, 3) and np.all(np.isfinite(r)) and np.any(r != 0)
    q1, _, cols1 = term.target(pr1.data)
    assert np.all(np.isfinite(np.asarray(q1))) and cols1[v2.index("Neck")] == -1
    # The missing Neck's input: the midpoint of ShoulderCenter and Head (both in the clip).
    assert proxy_joints(prior.parents, tuple(int(c) for c in cols1)) == (
        (v2.index("Neck"), v1.index("ShoulderCenter"), v1.index("Head")),)
    assert proxy_joints(prior.parents, tuple(range(21))) == ()
    curv = np.asarray(term.curvature(pr1.y0, pr1.data))
    assert curv.shape == pr1.y0[0].shape and np.all(np.isfinite(curv))


def test_refine_batch_runs_the_term_as_refine_does(tiny_path):
    """A configuration with the learned prior goes through `refine_batch` like any other: the same
    program as `refine` (each clip at `refine_length`), the same bits; the term acts (untrusted
    stretches: a hidden forearm)."""
    clean, noisy = synth.kinect_like_demo(seed=4, severity="failures", seconds=1.6)
    clip = noisy.clip.frames(slice(0, 48))
    config = RefineConfig(fill=False).replace(
        terms=(*RefineConfig().terms, LearnedPriorTerm(weight=0.5, model=tiny_path, min_frames=1)))
    alone = skeljax.refine(clip, config)
    assert alone.converged and alone.term_values["learned_prior"] > 0
    (batched,) = skeljax.refine_batch([clip], config, strategy="loop")
    np.testing.assert_array_equal(batched.positions, alone.positions)


@pytest.fixture(scope="module")
def hidden_forearm_clip():
    """A corrupted (`failures`) clip with untrusted stretches, and its clean motion."""
    clean, noisy = synth.kinect_like_demo(seed=4, severity="failures", seconds=1.6)
    return clean.frames(slice(0, 48)), noisy.clip.frames(slice(0, 48))


def test_stream_runs_the_term_causally_on_its_window(tiny_path, hidden_forearm_clip):
    """`Stream` takes a configuration with the learned prior: the term acts on the window
    (results differ from the same stream without it), and an output frame still depends only on
    the input up to `delay` frames after it (the network sees the window, never the future)."""
    from skeljax._stream import Stream, StreamOptions

    _, clip = hidden_forearm_clip
    term = LearnedPriorTerm(weight=2.0, model=tiny_path, min_frames=1)
    with_prior = RefineConfig(fill=False).replace(terms=(*RefineConfig().terms, term))
    options = StreamOptions(delay=3, window=32)

    def run(config, n=None, positions=None):
        stream = Stream(clip.topology, config, options, fps=clip.fps)
        pos = clip.positions if positions is None else positions
        out = []
        for i in range(clip.n_frames if n is None else n):
            out += stream.push(pos[i], clip.states[i], clip.times[i])
        return np.stack([f.positions for f in out])

    full = run(with_prior)
    plain = run(RefineConfig(fill=False))
    assert np.isfinite(full).all()
    assert np.abs(full - plain).max() > 1e-3  # the term acts inside the stream
    t, d = 30, options.delay
    cut = run(with_prior, n=t + d + 1)  # the input stops at t + delay
    np.testing.assert_array_equal(cut, full[: t + 1])
    changed = clip.positions.copy()
    changed[t + d + 1] += 0.05  # a later frame changes: frames up to t do not
    np.testing.assert_array_equal(run(with_prior, positions=changed)[: t + 1], full[: t + 1])


def test_search_takes_the_terms_weight_as_an_axis(tiny_path, hidden_forearm_clip):
    """`search.weight_grid` over the learned prior's weight (its name, an array leaf: one
    program for the axis): each point is the refinement `refine` gives at that weight."""
    from skeljax import search

    clean, clip = hidden_forearm_clip
    term = LearnedPriorTerm(weight=0.05, model=tiny_path, min_frames=1)
    config = RefineConfig(fill=False, rtol=1e-9, atol=1e-9).replace(terms=(*RefineConfig().terms, term))
    weights = [0.01, 2.0]
    g = search.weight_grid([clip], {"learned_prior": weights}, "mpjpe", [clean], config, strategy="loop")
    assert np.isfinite(g.values).all() and g.values[0] != g.values[1]
    for w, value in zip(weights, g.values):
        one = config.replace(terms=(*RefineConfig().terms, LearnedPriorTerm(weight=w, model=tiny_path, min_frames=1)))
        refined = skeljax.refine(clip, one)
        err = np.linalg.norm(refined.positions - clean.positions, axis=-1)
        assert value == pytest.approx(float(np.nanmean(err)), rel=1e-4)


def test_a_model_retrained_in_place_gets_a_new_program(tmp_path, tiny_path):
    """The weights are constants of the compiled program: the program store's key follows the
    model file's contents (not only its path), and the term reads the new file."""
    from skeljax._programs import program_key

    path = tmp_path / "mine.npz"
    path.write_bytes(open(tiny_path, "rb").read())
    config = RefineConfig().replace(terms=(*RefineConfig().terms, LearnedPriorTerm(model=str(path))))
    before = program_key("refine_arrays", config)
    assert before is not None and program_key("refine_arrays", config) == before
    first = config.terms[-1].prior
    other = MotionPrior("kinect_v2_21", window=32, channels=16, dilations=(1, 2), key=jax.random.PRNGKey(9))
    other.save(path)
    os.utime(path, ns=(os.stat(path).st_atime_ns, os.stat(path).st_mtime_ns + 10**9))  # a coarse clock
    assert program_key("refine_arrays", config) != before
    leaves = [np.asarray(x) for x in jax.tree.leaves(eqx.filter(config.terms[-1].prior, eqx.is_array))]
    assert not all(np.array_equal(a, np.asarray(b)) for a, b in
                   zip(leaves, jax.tree.leaves(eqx.filter(first, eqx.is_array))))
