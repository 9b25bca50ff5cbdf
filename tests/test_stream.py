"""The online refinement (`skeljax.Stream`): causality, one compilation, bounded state, dropped
frames, several bodies, the CLI. Every test uses the same stream options, so the file compiles
the per-frame program once."""


import jax
import numpy as np
import pytest

import skeljax
from skeljax import synth
from skeljax._cli import main
from skeljax._stream import MultiStream, Stream, StreamOptions

OPTIONS = StreamOptions(delay=3)
N_FRAMES = 72


@pytest.fixture(scope="module")
def clips():
    clean = synth.demo_motion(N_FRAMES / 30, 30, seed=3)
    noisy = synth.corrupt(clean, "moderate", seed=4).clip
    return clean, noisy


def run_stream(clip, n=None, stream=None, timestamps=None):
    stream = Stream(clip.topology, options=OPTIONS, fps=clip.fps) if stream is None else stream
    times = clip.times if timestamps is None else timestamps
    out = []
    for i in range(clip.n_frames if n is None else n):
        out += stream.push(clip.positions[i], clip.states[i], times[i])
    return stream, out


def test_causality_output_depends_only_on_frames_up_to_t_plus_delay(clips):
    _, noisy = clips
    d, t = OPTIONS.delay, 30
    _, cut = run_stream(noisy, n=t + d + 1)          # the input stops at t + delay
    _, full = run_stream(noisy)                      # the input continues
    assert [f.index for f in cut] == list(range(t + 1))
    for a, b in zip(cut, full[: t + 1]):
        np.testing.assert_array_equal(a.positions, b.positions)
        np.testing.assert_array_equal(a.reliable, b.reliable)
    # ... and the frame after it does depend on the frame after t + delay (the test can fail).
    changed = noisy.positions.copy()
    changed[t + d + 1] += 0.05
    _, other = run_stream(noisy.replace(positions=changed))
    np.testing.assert_array_equal(other[t].positions, full[t].positions)
    assert np.abs(other[t + 1].positions - full[t + 1].positions).max() > 1e-4


def test_every_frame_out_once_in_order_and_better_than_raw(clips):
    clean, noisy = clips
    stream, out = run_stream(noisy)
    assert len(out) == noisy.n_frames - OPTIONS.delay
    out += stream.flush()
    assert [f.index for f in out] == list(range(noisy.n_frames))
    assert [f.lag for f in out[-4:]] == [3, 2, 1, 0]
    np.testing.assert_allclose([f.timestamp for f in out], noisy.times)
    refined = np.stack([f.positions for f in out])
    err = skeljax.mean_joint_error(refined, clean.positions)
    raw = skeljax.mean_joint_error(noisy.positions, clean.positions)
    assert err < 0.9 * raw
    # Reference lengths estimated online, close to the true lengths of the motion.
    true = np.nanmean(skeljax.bone_lengths(clean.positions, clean.topology), axis=0)
    est = stream.reference_lengths[np.asarray(clean.topology.bone_group)]
    assert np.median(np.abs(est - true) / true) < 0.05


def _compile_events():
    events = []

    def listener(name, *args, **kwargs):
        if "compile" in name and "backend" in name:
            events.append(name)

    return events, listener


def test_no_recompilation_after_the_first_frame_and_bounded_state(clips):
    _, noisy = clips
    stream = Stream(noisy.topology, options=OPTIONS, fps=noisy.fps)
    stream.push(noisy.positions[0], noisy.states[0], 0.0)
    shapes = jax.tree.map(np.shape, stream._state)
    events, listener = _compile_events()
    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        for i in range(1, noisy.n_frames):
            stream.push(noisy.positions[i], noisy.states[i], noisy.times[i])
        stream.push(np.full((noisy.n_joints, 3), np.nan), None, noisy.times[-1] + 2 / 30)  # a dropped frame, a NaN frame
        # A second body (another Stream) shares the compiled program.
        other = Stream(noisy.topology, options=OPTIONS, fps=noisy.fps)
        for i in range(5):
            other.push(noisy.positions[i], noisy.states[i], noisy.times[i])
    finally:  # its own listener only: clearing them all would silence skeljax's
        jax.monitoring.unregister_event_duration_listener(listener)
    assert events == []
    # The state is the fixed-size window, whatever the stream's length.
    assert jax.tree.map(np.shape, stream._state) == shapes
    assert len(stream._times) == OPTIONS.frames
    assert stream.frames_seen == noisy.n_frames + 2


def test_a_float32_stream_runs_in_float32_with_64_bit_enabled(clips):
    # The suite enables 64-bit: the configuration's arrays are float64, and a float32 stream
    # (the CLI's dtype) once promoted its window to float64 and failed in the solver's loop.
    clean, noisy = clips
    n = 40
    single = Stream(noisy.topology, options=OPTIONS, fps=noisy.fps, dtype="float32")
    _, out32 = run_stream(noisy, n=n, stream=single)
    _, out64 = run_stream(noisy, n=n)
    assert single._state.positions.dtype == np.float32
    a, b = np.stack([f.positions for f in out32]), np.stack([f.positions for f in out64])
    assert a.shape == b.shape == (n - OPTIONS.delay, noisy.n_joints, 3)
    assert np.all(np.isfinite(a))
    # float32 rounding only: far below the refinement's own error (≈ 10 mm here).
    assert np.linalg.norm(a - b, axis=-1).mean() < 5e-4


def test_dropped_frames_are_filled_and_long_gaps_restart(clips):
    clean, noisy = clips
    keep = np.ones(noisy.n_frames, bool)
    keep[[20, 21, 40]] = False          # three dropped frames
    keep[50:50 + OPTIONS.max_gap + 2] = False   # a gap longer than max_gap
    stream = Stream(noisy.topology, options=OPTIONS, fps=noisy.fps)
    out = []
    for i in np.flatnonzero(keep):
        jitter = 0.004 * np.sin(i)      # irregular timing (±4 ms) on the 30 Hz grid
        out += stream.push(noisy.positions[i], noisy.states[i], noisy.times[i] + jitter)
    out += stream.flush()
    idx = [f.index for f in out]
    assert idx == sorted(set(idx))
    missing = set(range(noisy.n_frames)) - set(idx)
    assert missing == set(range(50, 50 + OPTIONS.max_gap + 2))   # only the long gap is not output
    by_index = {f.index: f for f in out}
    for i in (20, 21, 40):
        f = by_index[i]
        assert not f.received and not f.reliable.any()
        # Filled from the neighbours: near the truth (raw noise is a centimetre or so).
        assert np.linalg.norm(f.positions - clean.positions[i], axis=-1).mean() < 0.05
    assert all(by_index[i].received for i in np.flatnonzero(keep))
    assert stream.frames_seen > OPTIONS.init_frames  # lengths kept across the restart


def test_several_bodies_match_one_stream_each(clips):
    _, noisy = clips
    second = noisy.replace(positions=noisy.positions + np.array([0.8, 0.0, 0.3]))
    multi = MultiStream(noisy.topology, options=OPTIONS, fps=noisy.fps, forget_after=0.2)
    got: dict = {"a": [], "b": []}
    for i in range(noisy.n_frames):
        bodies = {"a": (noisy.positions[i], noisy.states[i])}
        if 10 <= i < 40:                 # body b appears at frame 10 and leaves after frame 39
            bodies["b"] = (second.positions[i], second.states[i])
        for body, frame in multi.push(bodies, noisy.times[i]):
            got[body].append(frame)
        if i == 50:
            assert set(multi.streams) == {"a"}   # b forgotten (and flushed) 0.2 s after it left
    got["a"] += [f for b, f in multi.flush() if b == "a"]
    assert len(got["b"]) == 30
    stream_a, alone_a = run_stream(noisy)
    alone_a += stream_a.flush()
    _, alone_b = run_stream(second.frames(slice(10, 40)), timestamps=noisy.times[10:40])
    for a, b in zip(got["a"], alone_a, strict=True):
        np.testing.assert_array_equal(a.positions, b.positions)
    for a, b in zip(got["b"][:-OPTIONS.delay], alone_b, strict=True):
        np.testing.assert_array_equal(a.positions, b.positions)


def test_options_are_checked_and_serialise():
    from skeljax._config import from_dict, to_dict

    assert StreamOptions(delay=0).frames == StreamOptions(delay=3).frames - 3
    with pytest.raises(ValueError, match="window"):
        StreamOptions(delay=3, window=5)
    with pytest.raises(ValueError, match="delay"):
        StreamOptions(delay=-1)
    with pytest.raises(ValueError, match="prediction_scale"):
        StreamOptions(prediction_scale=-1.0)
    opts = StreamOptions(delay=1, window=12, max_steps=3, prediction_scale=0.5)
    assert from_dict(to_dict(opts)) == opts
    for solver in (skeljax.WindowLBFGS(), skeljax.WindowGaussNewton(), skeljax.WindowGaussNewtonCG(cg_steps=4)):
        assert from_dict(to_dict(StreamOptions(solver=solver))) == StreamOptions(solver=solver)
    assert StreamOptions().steps == 3 and StreamOptions(solver=skeljax.WindowLBFGS()).steps == 15
    with pytest.raises((TypeError, ValueError), match="solver"):   # beartype in tests, the check otherwise
        StreamOptions(solver="lbfgs")
    assert skeljax.Stream is Stream and skeljax.StreamOptions is StreamOptions


def test_window_terms_hold_lengths_and_scale_the_prediction_term():
    from skeljax._stream import _window_terms

    topo = skeljax.get_topology("kinect_v2")
    terms = skeljax.RefineConfig().terms
    reference = jax.numpy.linspace(0.1, 0.4, topo.n_groups)
    by_type = lambda ts: {type(t).__name__: t for t in ts}
    default = by_type(_window_terms(terms, reference, topo, StreamOptions()))
    assert "PredictionTerm" not in default and "SymmetricBoneLengthTerm" not in default
    np.testing.assert_allclose(default["KnownBoneLengthTerm"].lengths, reference[np.asarray(topo.bone_group)])
    half = by_type(_window_terms(terms, reference, topo, StreamOptions(prediction_scale=0.5, hold_lengths=False)))
    assert float(half["PredictionTerm"].weight) == pytest.approx(0.5 * float(by_type(terms)["PredictionTerm"].weight))
    assert "SymmetricBoneLengthTerm" in half


def test_cli_stream_replays_a_recording(clips, tmp_path, capsys):
    _, noisy = clips
    src, dst = tmp_path / "in.npz", tmp_path / "out.npz"
    skeljax.write(src, noisy)
    assert main(["stream", str(src), "-o", str(dst), "--delay", "3"]) == 0
    captured = capsys.readouterr()
    assert captured.err.startswith("stream: preparing the per-frame program before the first frame")
    lines = captured.out.strip().splitlines()
    assert lines[-1].startswith(f"latency per frame after a {OPTIONS.frames}-frame warm-up: p50 ")
    assert lines[-1].endswith(f"{noisy.n_frames} frames processed (1 bodies)")
    out, = skeljax.read(dst)
    assert out.n_frames == noisy.n_frames and np.isfinite(out.positions).all()
    _, direct = run_stream(noisy)
    np.testing.assert_allclose(out.positions[: len(direct)], np.stack([f.positions for f in direct]))
    # Its provenance (config, version, stream options) in the NPZ keys and the CSV comment lines alike.
    from skeljax._provenance import read_metadata

    assert main(["stream", str(src), "-o", str(tmp_path / "out.csv"), "--delay", "3"]) == 0
    meta = read_metadata(dst)
    assert set(meta) == {"config", "skeljax_version", "stream"} and meta["skeljax_version"] == skeljax.__version__
    assert read_metadata(tmp_path / "out.csv").keys() == meta.keys()
    assert skeljax.read(tmp_path / "out.csv")[0].n_frames == noisy.n_frames
    assert main(["stream", str(src), "-o", str(tmp_path / "x.parquet")]) == 2
    assert "x.parquet" in capsys.readouterr().err


def test_cli_stream_rejects_bad_options(clips, tmp_path, capsys):
    _, noisy = clips
    src = tmp_path / "in.npz"
    skeljax.write(src, noisy)
    assert main(["stream", str(src), "-o", str(tmp_path / "o.npz"), "--delay", "3", "--window", "4"]) == 2
    assert "window" in capsys.readouterr().err
    assert main(["stream", str(src), "-o", str(tmp_path / "o.npz"), "--length-bins", "-1"]) == 2
    assert "length_bins" in capsys.readouterr().err



def test_live_view_publishes_raw_and_refined(clips, capsys):
    pytest.importorskip("foxglove")
    from skeljax._foxglove import LiveView

    _, noisy = clips
    view = LiveView(noisy.topology, "127.0.0.1:0")
    try:
        assert view.port > 0 and f"ws://127.0.0.1:{view.port}" in capsys.readouterr().out
        view.raw(0, 0.0, noisy.positions[0])
        frame = skeljax.StreamFrame(index=0, timestamp=0.0, positions=noisy.positions[0], reliable=np.ones(noisy.n_joints, bool),
                                    received=True, steps=1, converged=True, lag=3)
        view.refined(0, frame)
    finally:
        view.close()


@pytest.fixture(scope="module")
def window_problem():
    """One window's energy (the stream's terms: lengths held, no prediction term) on a corrupted
    16-frame clip, from its prepared initial guess."""
    import dataclasses

    from skeljax._refine import ClipArrays, prepare
    from skeljax._solve import initial_unknowns
    from skeljax._stream import _window_terms

    clean = synth.demo_motion(16 / 30, 30, seed=5)
    noisy = synth.corrupt(clean, "moderate", seed=6).clip
    config = skeljax.RefineConfig()
    prepared = prepare(ClipArrays.from_clip(noisy), dataclasses.replace(config, fill=None, swaps=None), noisy.topology)
    terms = _window_terms(config.terms, prepared.reference_lengths, noisy.topology, OPTIONS)
    return terms, initial_unknowns(terms, prepared.y0[0], prepared.data), prepared.data


def test_gauss_newton_window_solvers_agree_with_a_converged_lbfgs(window_problem):
    import optimistix as optx

    from skeljax._energy import energy
    from skeljax._solve import solve
    from skeljax._window import WindowGaussNewton, WindowGaussNewtonCG, WindowLBFGS

    terms, y0, data = window_problem
    assert y0[0].dtype == np.float64
    ref = solve(terms, y0, data, solver=optx.LBFGS(rtol=1e-13, atol=1e-13), max_steps=5000)
    value = lambda x: float(energy(terms, (x, y0[1]), data))
    exact = WindowGaussNewton()(terms, y0, data, 25)
    inexact = WindowGaussNewtonCG(cg_steps=4)(terms, y0, data, 40)
    for sol in (exact, inexact):
        assert bool(sol.converged)
        np.testing.assert_allclose(sol.joints, ref.y[0], atol=1e-5)   # 0.01 mm
        assert value(sol.joints) <= value(ref.y[0]) * (1 + 1e-9)
    # The default's two steps already get most of the way (the window's initial guess is poor:
    # in a stream the warm start is the previous window's solution).
    e0, e_ref = value(y0[0]), value(ref.y[0])
    two = value(WindowGaussNewtonCG()(terms, y0, data, 2).joints)
    assert e_ref < two < e0 and (two - e_ref) < 0.5 * (e0 - e_ref)
    assert isinstance(WindowLBFGS().for_config(skeljax.RefineConfig()).solver, skeljax.ResolvedLBFGS)


def test_temporal_eigen_matches_the_decomposition_of_the_temporal_model(window_problem):
    # `temporal_eigen` takes a traced-once constant when every frame is real and `eigh` otherwise;
    # both must give the temporal matrix's own eigendecomposition (as a matrix function).
    import equinox as eqx

    from skeljax._window import temporal_eigen, temporal_model

    terms, _, data = window_problem
    f = data.frame_mask.shape[0]
    for mask in (data.frame_mask, data.frame_mask.at[5].set(0.0), data.frame_mask.at[:4].set(0.0)):
        d = eqx.tree_at(lambda a: a.frame_mask, data, mask)
        matrix, values, vectors = jax.jit(temporal_eigen, static_argnums=(2, 3))(terms, d, f, np.float64)
        reference = temporal_model(terms, d, f, np.float64)
        np.testing.assert_allclose(matrix, reference, atol=1e-12)
        ref_values, ref_vectors = np.linalg.eigh(np.asarray(reference))
        for c in (1e-3, 1.0):  # the preconditioner's (c + K)⁻¹
            ours = (np.asarray(vectors) / (c + np.asarray(values))[None, :]) @ np.asarray(vectors).T
            theirs = (ref_vectors / (c + np.maximum(ref_values, 0.0))[None, :]) @ ref_vectors.T
            np.testing.assert_allclose(ours, theirs, rtol=1e-9, atol=1e-9)


def test_joint_tree_factor_solves_its_system():
    from skeljax._window import JointTreeFactor

    topo = skeljax.get_topology("kinect_v2")
    children = tuple(c for _, c in topo.bones)
    parents = tuple(p for p, _ in topo.bones)
    f, j = 4, topo.n_joints
    rng = np.random.default_rng(0)
    a = rng.normal(size=(j, 3 * f, 3 * f))
    blocks = np.einsum("jab,jcb->jac", a, a) + 3 * f * np.eye(3 * f)
    s = rng.normal(size=(len(children), f, 3, 3))
    springs = np.einsum("bfij,bfkj->bfik", s, s)
    # The dense matrix: joint blocks plus the springs on both ends, -S between a bone's joints.
    full = np.zeros((j, f, 3, j, f, 3))
    for k in range(j):
        full[k, :, :, k] = blocks[k].reshape(f, 3, f, 3)
    for b, (c, p) in enumerate(zip(children, parents)):
        for t in range(f):
            full[c, t, :, c, t] += springs[b, t]
            full[p, t, :, p, t] += springs[b, t]
            full[c, t, :, p, t] -= springs[b, t]
            full[p, t, :, c, t] -= springs[b, t]
    with_springs = np.stack([full[k, :, :, k].reshape(3 * f, 3 * f) for k in range(j)]).reshape(j, f, 3, f, 3)
    factor = JointTreeFactor.factor(jax.numpy.asarray(with_springs), jax.numpy.asarray(springs), children, parents)
    v = rng.normal(size=(f, j, 3))
    x = np.asarray(factor(jax.numpy.asarray(v)))
    h = full.transpose(1, 0, 2, 4, 3, 5).reshape(f * j * 3, f * j * 3)
    np.testing.assert_allclose(h @ x.reshape(-1), v.reshape(-1), atol=1e-9)


def test_length_histogram_gives_the_offline_eq1_to_5_over_the_frames_so_far(clips):
    # StreamOptions.length_bins: eq. 1–5 over every frame so far from a running histogram of the
    # observed lengths, as `reference_bone_lengths` over those frames (the offline estimate).
    import jax.numpy as jnp

    from skeljax._stream import histogram_reference_lengths, length_histogram_update
    from skeljax._trust import joint_tracked, reference_bone_lengths

    _, noisy = clips
    topo, opts = noisy.topology, skeljax.RefineConfig().reference
    x = jnp.asarray(np.nan_to_num(noisy.positions))
    valid = jnp.asarray(np.isfinite(noisy.positions).all(-1))
    tracked = joint_tracked(jnp.asarray(noisy.states), True) & valid
    update = jax.jit(lambda h, p, v, t: length_histogram_update(h, p, v, t, topo, opts, 1.0))
    hist = jnp.zeros((4, topo.n_groups, 400), x.dtype)
    parents = jnp.asarray([p for p, _ in topo.bones])
    children = jnp.asarray([c for _, c in topo.bones])
    group = jnp.asarray(topo.bone_group)
    for t in range(noisy.n_frames):
        hist = update(hist, x[t], valid[t], tracked[t])
        if t in (9, noisy.n_frames - 1):
            offline = reference_bone_lengths(
                x[: t + 1], valid[: t + 1], tracked[: t + 1], jnp.ones(t + 1, bool), parents, children, group,
                topo.n_groups, half_tracked=opts.half_tracked, max_deviation=opts.max_deviation,
            )
            online = histogram_reference_lengths(hist, opts)
            # Equal but for the ramp read at each bin's mean length (bins 1.4 % wide here).
            np.testing.assert_allclose(online, offline, rtol=2e-3)
    # The default stream carries the histogram, and its estimate is the stream's.
    assert OPTIONS.length_bins > 0
    stream, _ = run_stream(noisy)
    np.testing.assert_allclose(stream.reference_lengths, histogram_reference_lengths(stream._state.length_hist, opts))
