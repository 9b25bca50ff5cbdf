"""λ search (grid, ratio grid, criteria), gradients through the solve, tuning, `skeljax search`.

Uses 48-frame clips and the static config `TIGHT` of tests/test_batch.py, so compiled programs
are shared between the two files (a 4-lane grid is the 4-lane vmapped batch of test_batch).
"""

import dataclasses
import json
import subprocess
import sys

import equinox as eqx
import numpy as np
import pytest
from helpers import float32_env

import skeljax
from skeljax import search, synth
from skeljax._batch import count_compilations
from skeljax._cli.search import parse_ratios, run_search

TIGHT = skeljax.RefineConfig(rtol=1e-9, atol=1e-9)
GRAD = TIGHT.replace(rtol=1e-10, atol=1e-10)  # gradient checks: the tightest solves
TOL = 1e-6  # metres
FRAMES = 48


def demo(seed, frames=FRAMES):
    clean, noisy = synth.kinect_like_demo(seed=seed, severity="moderate", seconds=frames / 30.0)
    return clean.frames(slice(0, frames)), noisy.clip.frames(slice(0, frames))


@pytest.fixture(scope="module")
def pair():
    return demo(0)


def mpjpe(a, b):
    return float(np.linalg.norm(a - b, axis=-1).mean())


def bone_variance(positions, topology):
    bones = np.asarray(topology.bones)
    lengths = np.linalg.norm(positions[:, bones[:, 1]] - positions[:, bones[:, 0]], axis=-1)
    return float(lengths.var(axis=0).sum())


def test_hide_observations_is_seeded_and_only_hides_tracked(pair):
    _, clip = pair
    hidden, mask = search.hide_observations(clip, 0.1, seed=3)
    tracked = (clip.states == skeljax.TRACKED) & np.isfinite(clip.positions).all(-1)
    assert mask.sum() == round(0.1 * tracked.sum()) and not (mask & ~tracked).any()
    assert np.isnan(hidden.positions[mask]).all() and (hidden.states[mask] == 0).all()
    np.testing.assert_array_equal(hidden.positions[~mask], clip.positions[~mask])
    assert (search.hide_observations(clip, 0.1, seed=3)[1] == mask).all()
    assert (search.hide_observations(clip, 0.1, seed=4)[1] != mask).any()
    with pytest.raises(ValueError, match="fraction"):
        search.hide_observations(clip, 1.5)


@pytest.mark.slow  # heavy (≥ 35 s on 2 cores): `pytest -m slow`
def test_ratio_grid_is_one_program_and_matches_single_solves(pair):
    clean, clip = pair
    ratios = [0.5, 2.0, 8.0, 41.25]
    with count_compilations() as c:
        g = search.ratio_grid([clip], ratios, "mpjpe", [clean], TIGHT)
    assert sum("_solve_lanes" in n for n in c.names) <= 1, c.names  # one program for 4 points
    assert g.values.shape == (4,) and g.solves == 5 and (g.converged == 1).all()  # + the config's point
    np.testing.assert_allclose(g.ratios, ratios)
    np.testing.assert_allclose(g.lambda1, float(TIGHT.lambda1))
    for k, r in enumerate(ratios):
        s = skeljax.refine(clip, TIGHT.replace(lambda2=r * float(TIGHT.lambda1)))
        assert g.all_values["mpjpe"][k] == pytest.approx(mpjpe(s.positions, clean.positions), abs=TOL)
        assert g.all_values["bone_variance"][k] == pytest.approx(bone_variance(s.positions, clip.topology), rel=1e-4)
        assert g.all_values["energy"][k] == pytest.approx(s.energy_final / FRAMES, rel=1e-6)
    assert g.best_index == (int(np.argmin(g.values)),) and g.best_value == g.values.min()
    assert g.best_ratio == pytest.approx(ratios[g.best_index[0]])
    # Rigid bones: the bone variance falls as the ratio grows (why it cannot select λ alone).
    assert (np.diff(g.all_values["bone_variance"]) < 0).all()
    # Other values and another criterion: same shapes, nothing compiles.
    with count_compilations() as c:
        h = search.ratio_grid([clip], [1.0, 3.0, 10.0, 30.0], "holdout", config=TIGHT)
        hr = search.ratio_grid([clip], [1.0, 3.0, 10.0, 30.0], "holdout", [clean], TIGHT)
    assert c.count == 0, c.names
    assert set(h.all_values) == {"holdout", "bone_variance", "energy"} and np.isfinite(h.values).all()
    # With references the MPJPE is reported next to the holdout criterion (same hidden subset).
    assert set(hr.all_values) == {"holdout", "mpjpe", "bone_variance", "energy"}
    np.testing.assert_array_equal(hr.values, h.values)
    assert not np.allclose(hr.all_values["mpjpe"], hr.values)
    json.dumps(h.to_json())


def test_grid_2d_and_loop_strategy_agree(pair):
    clean, clip = pair
    g = search.grid([clip], [0.1, 0.4], [2.0, 8.25], "mpjpe", [clean], TIGHT)  # 4 lanes again
    assert g.values.shape == (2, 2)
    np.testing.assert_allclose(g.lambda1, [[0.1, 0.1], [0.4, 0.4]])
    np.testing.assert_allclose(g.lambda2, [[2.0, 8.25], [2.0, 8.25]])
    assert g.values[g.best_index] == g.values.min()
    _check_progress(clip, clean, "vmap")
    with pytest.raises(ValueError, match="needs references"):
        search.grid([clip], [0.2], [8.25], "mpjpe")
    with pytest.raises(ValueError, match="positive"):
        search.grid([clip], [0.0], [8.25], "holdout")


def _check_progress(clip, clean, strategy):
    """Progress events: the solves to run, then the count as they finish."""
    events = []
    search.weight_grid([clip], {"lambda1": [0.1, 0.4], "lambda2": [2.0, 8.25]}, "mpjpe", [clean], TIGHT,
                       strategy=strategy, progress=events.append)
    assert events[0] == {"event": "start", "total": 5}  # 4 points and the config's own, 1 clip
    done = [e["done"] for e in events[1:]]
    assert all(e["event"] == "solved" and e["total"] == 5 for e in events[1:])
    assert done == sorted(done) and done[-1] == 5 and len(done) == (1 if strategy == "vmap" else 5)


@pytest.mark.slow  # the loop strategy compiles its own solve (≥ 35 s on 2 cores): `pytest -m slow`
def test_grid_loop_strategy_agrees_with_vmap(pair):
    clean, clip = pair
    g = search.grid([clip], [0.1, 0.4], [2.0, 8.25], "mpjpe", [clean], TIGHT)
    loop = search.grid([clip], [0.1, 0.4], [2.0, 8.25], "mpjpe", [clean], TIGHT, strategy="loop")
    np.testing.assert_allclose(loop.values, g.values, rtol=0, atol=TOL)
    _check_progress(clip, clean, "loop")


def test_only_the_ratio_moves_the_minimiser(pair):
    _, clip = pair
    # Without the acceleration term the energy is a sum of squared lengths: scaling λ1, λ2 and the
    # damping by c leaves the refined positions unchanged.
    base = TIGHT.replace(lambda_accel=0.0)
    a = skeljax.refine(clip, base.replace(lambda1=0.2, lambda2=8.25, damping=1e-6))
    b = skeljax.refine(clip, base.replace(lambda1=2.0, lambda2=82.5, damping=1e-5))
    np.testing.assert_allclose(b.positions, a.positions, rtol=0, atol=TOL)
    # With it, the weights relative to λ1 matter: scaling all of them is again invariant ...
    c = skeljax.refine(clip, TIGHT.replace(lambda1=0.2, lambda2=8.25, lambda_accel=2.0, damping=1e-6))
    d = skeljax.refine(clip, TIGHT.replace(lambda1=2.0, lambda2=82.5, lambda_accel=20.0, damping=1e-5))
    np.testing.assert_allclose(d.positions, c.positions, rtol=0, atol=TOL)
    # ... while scaling λ1, λ2 alone changes the result (so the checks above can fail).
    e = skeljax.refine(clip, TIGHT.replace(lambda1=2.0, lambda2=82.5, lambda_accel=2.0, damping=1e-6))
    assert np.abs(e.positions - c.positions).max() > 1e-4


def test_gradient_through_the_solve_matches_finite_differences(pair):
    clean, clip = pair
    config = GRAD.replace(lambda2=0.5, lambda_accel=2.0)
    value, grads, ok = search.criterion_and_grad([clip], config, [clean])
    single = skeljax.refine(clip, TIGHT.replace(lambda2=0.5, lambda_accel=2.0))
    assert ok and value == pytest.approx(mpjpe(single.positions, clean.positions), abs=TOL)
    for name in ("lambda1", "lambda2", "lambda_accel"):
        x = float(getattr(config, name))
        h = 2e-3 * x  # central differences: truncation error ∝ h²
        up = search.criterion_and_grad([clip], config.replace(**{name: x + h}), [clean])[0]
        down = search.criterion_and_grad([clip], config.replace(**{name: x - h}), [clean])[0]
        fd = (up - down) / (2 * h)
        g = search.weight_gradient(grads, name)
        assert abs(fd) > 1e-5  # a real slope, not noise
        assert abs(g - fd) / abs(fd) < 1e-3, (name, g, fd)


def test_tune_reaches_the_grid_optimum_in_fewer_solves(pair):
    clean, clip = pair
    g = search.grid([clip], [0.05, 0.2, 0.8], [1.0, 8.25, 30.0], "mpjpe", [clean], TIGHT, strategy="loop")
    t = search.tune([clip], [clean], init=(0.2, 8.25), steps=5, config=GRAD)
    assert t.solves == 5 < g.solves == 10  # 9 grid points + the config's own
    assert t.value <= 1.02 * g.best_value, (t.value, g.best_value)
    assert t.value < t.history[0]["value"]  # it moved downhill from the paper's λ
    assert len(t.history) == 5 and t.params["lambda1"] == pytest.approx(t.lambda1)
    s = skeljax.refine(clip, t.config.replace(rtol=1e-9, atol=1e-9))
    assert mpjpe(s.positions, clean.positions) == pytest.approx(t.value, abs=TOL)


def test_search_command(tmp_path, pair, capsys):
    clean, clip = pair
    skeljax.write(tmp_path / "take.npz", clip)
    skeljax.write(tmp_path / "truth.npz", clean)
    log = tmp_path / "log.txt"
    with open(log, "w") as fh:
        rc = run_search([tmp_path / "take.npz"], references=[tmp_path / "truth.npz"], ratios=[0.5, 2.0, 8.0, 41.25],
                        accel_ratios=[1.0], widen=0, pair_by_position=True, output=tmp_path / "res" / "search.json",
                        config=TIGHT, out=fh)
    assert rc == 0
    err = capsys.readouterr().err  # progress on stderr: 4 points and the config's own
    assert "round 1: 5 solves" in err and "round 1: 5/5 solved" in err
    text = log.read_text().splitlines()
    rows = [line for line in text if line[:1] in ("*", "~", " ") and line.endswith("%")]
    assert len(rows) == 4 and sum(r.startswith("*") for r in rows) == 1
    data = json.loads((tmp_path / "res" / "search.json").read_text())
    assert data["criterion"] == "mpjpe" and data["ratio"] == pytest.approx([0.5, 2.0, 8.0, 41.25])
    best = int(np.argmin(data["values"]))
    assert data["best"]["ratio"] == pytest.approx(data["ratio"][best]) and data["clips"] == 1
    assert data["pairing"] == "position" and data["baseline_raw"]["mpjpe"] > max(data["values"])
    assert (tmp_path / "res" / "search.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert any(line.startswith("raw input: mpjpe") for line in text)
    assert any(line.startswith("flags: --lambda2 ") for line in text)
    with pytest.raises(skeljax.InputError, match="needs --reference"):
        run_search([tmp_path / "take.npz"], criterion="mpjpe", output=None)
    with pytest.raises(skeljax.InputError, match="one per input"):
        run_search([tmp_path / "take.npz"], references=[tmp_path / "truth.npz"] * 2, pair_by_position=True,
                   output=None)
    with pytest.raises(skeljax.InputError, match="no --reference file with the stem 'take'"):
        run_search([tmp_path / "take.npz"], references=[tmp_path / "truth.npz"], output=None)
    assert parse_ratios(["1:100:3", "7"]) == pytest.approx([1.0, 10.0, 100.0, 7.0])
    with pytest.raises(skeljax.InputError, match="bad --ratios"):
        parse_ratios(["a:b"])


def test_hide_blocks_hides_runs_of_one_joint(pair):
    _, clip = pair
    hidden, mask = search.hide_blocks(clip, 0.1, block=6, seed=3)
    tracked = (clip.states == skeljax.TRACKED) & np.isfinite(clip.positions).all(-1)
    assert not (mask & ~tracked).any() and abs(mask.sum() - 0.1 * tracked.sum()) <= 6
    assert np.isnan(hidden.positions[mask]).all() and (hidden.states[mask] == 0).all()
    np.testing.assert_array_equal(hidden.positions[~mask], clip.positions[~mask])
    # Hidden runs: in time, most hidden joint-frames have a hidden neighbour (single frames would not).
    runs = mask[1:] & mask[:-1]
    assert runs.sum() >= 0.7 * mask.sum()
    assert (search.hide_blocks(clip, 0.1, 6, seed=3)[1] == mask).all()
    assert (search.hide_blocks(clip, 0.1, 6, seed=4)[1] != mask).any()
    with pytest.raises(ValueError, match="block"):
        search.BlockHoldout(block=0)


def _lanes(positions, observed, divergence, reliable):
    f, j = positions.shape[1:3]
    return search.Lanes(
        positions=positions, observed=observed, valid=np.ones((1, f, j), bool), reliable=reliable,
        frame_mask=np.ones((1, f), bool), energy=np.zeros(1), divergence=divergence,
        target=np.zeros((1, f, j, 3)), mask=np.zeros((1, f, j), bool), topology=skeljax.get_topology("kinect_v2_21"),
    )


def test_gcv_and_sure_formulas_on_known_statistics():
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(1, 40, 21, 3)) * 0.01
    fit = 0.5 * obs  # a linear smoother x = A y with A = I/2: tr A = n/2
    div = np.full((1, 40, 21), 3 * 0.5)
    reliable = np.ones((1, 40, 21), bool)
    reliable[0, :5] = False  # unscored joint-frames
    lanes = _lanes(fit, obs, div, reliable)
    n = 3 * reliable.sum()
    rss = ((fit - obs) ** 2).sum(-1)[reliable].sum()
    gcv = search.GCV().value(search.GCV().statistics(lanes))
    assert gcv[0] == pytest.approx(np.sqrt(3 * (rss / n) / (1 - 0.5) ** 2))
    sure = search.SURE(sigma=0.01)
    s2 = 1e-4
    assert sure.value(sure.statistics(lanes))[0] == pytest.approx(np.sqrt(3 * (rss / n - s2 + 2 * s2 * 0.5)))
    # Pooling sums the statistics: two identical clips give the same value as one.
    st = search.GCV().statistics(lanes)
    assert search.GCV().value(np.concatenate([st, st]).sum(0)) == pytest.approx(gcv[0])
    # The noise estimate recovers white noise on a smooth motion.
    t = np.linspace(0, 1, 200)[None, :, None, None]
    motion = np.sin(2 * np.pi * t) * np.ones((1, 200, 21, 3))
    noisy = motion + 0.004 * rng.normal(size=motion.shape)
    est = search.noise_variance(noisy, np.ones((1, 200, 21), bool))
    assert np.sqrt(est[0]) == pytest.approx(0.004, rel=0.1)
    # AR(1) noise of lag-one correlation 0.6: the white-noise rule underestimates it, `rho` recovers it.
    white = rng.normal(size=motion.shape)
    ar = np.empty_like(white)
    ar[:, 0] = white[:, 0]
    for k in range(1, 200):
        ar[:, k] = 0.6 * ar[:, k - 1] + np.sqrt(1 - 0.6**2) * white[:, k]
    noisy = motion + 0.004 * ar
    white_rule = search.noise_variance(noisy, np.ones((1, 200, 21), bool))
    assert np.sqrt(white_rule[0]) < 0.8 * 0.004
    est = search.noise_variance(noisy, np.ones((1, 200, 21), bool), rho=0.6)
    assert np.sqrt(est[0]) == pytest.approx(0.004, rel=0.1)
    for rho in (1.0, 2.0, -1.0):  # not a correlation: the AR(1) divisor would be zero or negative
        with pytest.raises(ValueError, match="lag-one correlation"):
            search.noise_variance(noisy, np.ones((1, 200, 21), bool), rho=rho)


def test_per_joint_sure_and_discrepancy_on_known_statistics():
    rng = np.random.default_rng(1)
    t = np.linspace(0, 1, 300)[None, :, None, None]
    motion = np.sin(2 * np.pi * t) * np.ones((1, 300, 21, 3))
    sigma = np.where(np.arange(21) < 10, 0.002, 0.008)[None, None, :, None]  # two noise levels
    obs = motion + sigma * rng.normal(size=motion.shape)
    fit = 0.5 * obs + 0.5 * motion  # residual (y − x̂) = noise / 2; tr A: 1/2 per coordinate
    lanes = _lanes(fit, obs, np.full((1, 300, 21), 1.5), np.ones((1, 300, 21), bool))
    st = search.SURE(per_joint=True).statistics(lanes)
    rss_j, n_j, _, ns2_j = search.SURE.joint_sums(st)
    assert st.shape == (1, 4 + 4 * 21) and rss_j.sum() == pytest.approx(st[0, 0])
    # Each joint's own noise level is recovered (the lane's single one lies between the two).
    np.testing.assert_allclose(np.sqrt(ns2_j / n_j)[0], sigma.ravel(), rtol=0.15)
    # The true risk of x̂ = (y + x) / 2 is σ²/4 per coordinate: per-joint SURE finds it.
    true = np.sqrt(3 * np.mean(sigma.ravel() ** 2) / 4)
    assert search.SURE(per_joint=True).value(st)[0] == pytest.approx(true, rel=0.15)
    # Discrepancy: the residual σ²/4 is within τ σ² for τ ≥ 1/4 (value tr A / n = 1/2), beyond it below.
    assert search.Discrepancy(per_joint=True).value(st)[0] == pytest.approx(0.5)
    assert search.Discrepancy(per_joint=True, tau=0.2).value(st)[0] == pytest.approx(1 + 0.25 / 0.2, rel=0.15)
    assert search.Discrepancy.default_pick(search.Discrepancy()) == search.MinimumPick()
    with pytest.raises(ValueError, match="tau"):
        search.Discrepancy(tau=0.0)


def test_cli_criterion_names_are_the_library_s():
    from skeljax._cli.search import CRITERION_NAMES

    assert CRITERION_NAMES == search.CRITERIA  # spelled out so that the parser does not import skeljax.search


def test_criteria_by_name_and_report_only():
    assert set(search.CRITERIA) >= {"mpjpe", "holdout", "block_holdout", "gcv", "sure", "discrepancy",
                                    "bone_variance", "energy"}
    assert isinstance(search.as_criterion("block_holdout", 0.2), search.BlockHoldout)
    assert search.as_criterion("block_holdout", 0.2).fraction == 0.2
    assert not search.BoneVariance.selects and not search.EnergyPerFrame.selects and search.GCV.selects
    with pytest.raises(ValueError, match="criterion must be one of"):
        search.as_criterion("bogus")


@pytest.mark.slow  # heavy (≥ 35 s on 2 cores): `pytest -m slow`
def test_influence_trace_through_the_solve_matches_finite_differences(pair):
    _, clip = pair
    arrays = skeljax.ClipArrays.from_clip(clip)
    z = search._rademacher((1, *arrays.positions.shape), np.asarray(arrays.valid), 0)
    out, div = search._probed(arrays, GRAD, clip.topology, z)
    eps = 1e-5
    def at(p):
        return skeljax.refine_arrays(eqx.tree_at(lambda a: a.positions, arrays, p), GRAD, clip.topology)

    up, down = at(arrays.positions + eps * z[0]), at(arrays.positions - eps * z[0])
    fd = (z[0] * (np.asarray(up.solution.y[0]) - np.asarray(down.solution.y[0])) / (2 * eps)).sum(-1)
    reliable = np.asarray(out.prepared.reliable)
    d = np.asarray(div)[reliable].sum()
    assert 0 < d < 3 * reliable.sum()  # a smoother: 0 < tr A < n
    assert d == pytest.approx(fd[reliable].sum(), rel=1e-3)
    # Along a direction u apart from the dotted probe z: Σ z ⊙ (∂x̂/∂y) u (coloured noise's u = Σz).
    u = np.roll(z, 1, axis=1) * np.asarray(arrays.valid)[None, :, :, None]
    _, div_u = search._probed(arrays, GRAD, clip.topology, z, u)
    up, down = at(arrays.positions + eps * u[0]), at(arrays.positions - eps * u[0])
    fd_u = (z[0] * (np.asarray(up.solution.y[0]) - np.asarray(down.solution.y[0])) / (2 * eps)).sum(-1)
    assert np.asarray(div_u)[reliable].sum() == pytest.approx(fd_u[reliable].sum(), rel=1e-3, abs=1e-6)


def test_search_command_picks_writes_a_config_and_reports_only(tmp_path, pair):
    clean, clip = pair
    skeljax.write(tmp_path / "take_raw.npz", clip)
    skeljax.write(tmp_path / "take_clean.npz", clean)
    log = tmp_path / "log.txt"
    # References are paired by stem (a role word like _raw / _clean is ignored).
    with open(log, "w") as fh:
        rc = run_search([tmp_path / "take_raw.npz"], references=[tmp_path / "take_clean.npz"], ratios=[2.0, 8.0],
                        accel_ratios=[1.0], widen=0, output=tmp_path / "s.json", config=TIGHT,
                        write_config_to=tmp_path / "picked.toml", out=fh, strategy="loop")
    assert rc == 0
    text = log.read_text()
    assert "criterion mpjpe" in text
    data = json.loads((tmp_path / "s.json").read_text())
    picked = skeljax.RefineConfig.load(tmp_path / "picked.toml")
    assert float(picked.lambda2) == pytest.approx(data["best"]["weights"]["lambda2"])
    assert picked.solver.rtol == pytest.approx(1e-9)  # the rest of the configuration is kept
    assert f"flags: --lambda2 {data['best']['weights']['lambda2']:.6g}" in text
    # A report-only criterion prints no best and writes no configuration.
    with open(log, "w") as fh:
        run_search([tmp_path / "take_raw.npz"], criterion="bone_variance", ratios=[2.0, 8.0], accel_ratios=[1.0],
                   output=tmp_path / "bv.json", config=TIGHT, out=fh, strategy="loop")
    text = log.read_text()
    assert "best:" not in text and "flags:" not in text and "report only" in text
    assert json.loads((tmp_path / "bv.json").read_text())["best"] is None
    with pytest.raises(skeljax.InputError, match="report-only"):
        run_search([tmp_path / "take_raw.npz"], criterion="energy", write_config_to=tmp_path / "x.toml", output=None)


@pytest.mark.slow  # heavy (≥ 35 s on 2 cores): `pytest -m slow`
def test_search_without_reference_picks_and_writes_a_config(tmp_path, pair):
    clean, clip = pair
    skeljax.write(tmp_path / "take_raw.npz", clip)
    log = tmp_path / "log.txt"
    with open(log, "w") as fh:
        rc = run_search([tmp_path / "take_raw.npz"], criterion="block_holdout", ratios=[2.0, 8.0],
                        accel_ratios=[0.5, 2.0], widen=1,
                        output=tmp_path / "s.json", config=TIGHT, write_config_to=tmp_path / "picked.toml", out=fh,
                        strategy="loop")
    assert rc == 0
    text = log.read_text()
    data = json.loads((tmp_path / "s.json").read_text())
    assert data["criterion"] == "block_holdout" and data["selects"]
    assert data["per_clip_best"][0]["weights"] and "lambda_accel" in data["weights"]
    assert set(data["within_1pct"]) == {"lambda2", "lambda_accel"}
    picked = skeljax.RefineConfig.load(tmp_path / "picked.toml")
    assert float(picked.lambda2) == pytest.approx(data["best"]["weights"]["lambda2"])
    assert float(picked.lambda_accel) == pytest.approx(data["best"]["weights"]["lambda_accel"])
    assert picked.solver.rtol == pytest.approx(1e-9)  # the rest of the configuration is kept
    assert f"flags: --lambda2 {data['best']['weights']['lambda2']:.6g}" in text
    # The edge warning / widening: a grid whose best is on an edge was widened (rounds), or says so.
    if data["rounds"][0]["edges"]:
        assert len(data["rounds"]) == 2


@pytest.mark.slow  # GCV's probes compile a linearised solve (≈ 1 min on 2 cores): `pytest -m slow`
def test_search_with_the_bracket_criterion(tmp_path, pair):
    _, clip = pair
    skeljax.write(tmp_path / "take.npz", clip)
    log = tmp_path / "log.txt"
    with open(log, "w") as fh:
        rc = run_search([tmp_path / "take.npz"], ratios=[2.0, 8.0], accel_ratios=[0.5, 1.0, 2.0],  # the default
                        widen=0, probes=1, output=tmp_path / "b.json", config=TIGHT,
                        write_config_to=tmp_path / "picked.toml", out=fh, strategy="loop")
    assert rc == 0
    data = json.loads((tmp_path / "b.json").read_text())
    assert data["criterion"] == search.DEFAULT_CRITERION == "bracket"
    values = np.array([np.nan if v is None else v for v in data["values"]]).reshape(data["shape"])
    level = np.isfinite(values).all(axis=0)
    assert level.sum() == 1 and np.isnan(values[:, ~level]).all()  # one λ_accel level, chosen by the bracket
    gcv = np.array(data["all_values"]["gcv"]).reshape(data["shape"])
    bh = np.array(data["all_values"]["block_holdout"]).reshape(data["shape"])
    j = search.bracket_level(gcv, bh, axis=1, default=1)
    assert level[j]
    np.testing.assert_allclose(values[:, j], bh[:, j])
    assert data["best"]["index"][1] == j
    assert data["criterion_options"]["over"]["criterion"] == "block_holdout"
    assert data["criterion_options"]["level"] == {"rule": type(search.DEFAULT_BRACKET_LEVEL).__name__}
    picked = skeljax.RefineConfig.load(tmp_path / "picked.toml")
    assert float(picked.lambda_accel) == pytest.approx(data["best"]["weights"]["lambda_accel"])


# The loop compiles a program per lane (≥ 35 s on 2 cores): `pytest -m slow`; vmap runs by default.
@pytest.mark.parametrize("strategy", [pytest.param("loop", marks=pytest.mark.slow), "vmap"])
def test_a_lane_whose_probes_fail_is_left_out_with_a_warning(pair, monkeypatch, strategy):
    # Up to 0.5.9 one lane whose implicit-adjoint CG ran to its cap (λ2/λ1 = 1000 on a real NTU
    # body) raised out of the whole search. Here the probes fail, as optimistix raises, for the
    # first of two clips solved at the stiffer of two points: that point's pooled value is
    # undefined, the other clip's own value there stands, the warning names the one pair.
    _, clip = pair
    clips = [clip.replace(source="take.npz", body_id=3), clip.replace(source="other.npz")]
    probed = search._probed
    failures = []  # only the first probe at the stiff point fails

    def failing(arrays, config, topology, probes, directions=None):
        if float(config.lambda2) > 10.0 * float(TIGHT.lambda1) and not failures:
            failures.append(1)
            raise eqx.EquinoxRuntimeError("The maximum number of solver steps was reached.")
        return probed(arrays, config, topology, probes, directions)

    def failing_lanes(*args):
        raise eqx.EquinoxRuntimeError("The maximum number of solver steps was reached.")

    monkeypatch.setattr(search._lanes, "_probed", failing)  # where the lanes are solved
    monkeypatch.setattr(search._lanes, "_probed_lanes", failing_lanes)  # vmap: some lane failed, so go lane by lane
    l1 = float(TIGHT.lambda1)
    with pytest.warns(RuntimeWarning, match=r"did not converge for 1 \(point, clip\) pair\(s\).*not selectable\): "
                      + f"lambda2={100.0 * l1:.4g}: clips [01] " + r"\(") as caught:
        g = search.weight_grid(clips, {"lambda2": [2.0 * l1, 100.0 * l1]}, search.GCV(probes_=1), config=TIGHT,
                               strategy=strategy)
    warned = next(w for w in caught if "did not converge" in str(w.message))
    message = str(warned.message)
    assert warned.filename == __file__  # points at this call, not into skeljax
    assert np.isfinite(g.values[0]) and np.isnan(g.values[1])  # the failed point is undefined, not fatal
    assert g.best_index == (0,)
    assert np.isfinite(g.per_clip[0]).all() and np.isnan(g.per_clip[1]).sum() == 1
    failed = int(np.flatnonzero(np.isnan(g.per_clip[1]))[0])
    assert message.endswith(["clips 0 (take.npz, body 3)", "clips 1 (other.npz)"][failed])
    assert np.all(np.asarray(g.converged) == 1.0)  # the refinements stand
    plain = search.weight_grid(clips, {"lambda2": [100.0 * l1]}, "energy", config=TIGHT, strategy="loop")
    assert g.all_values["energy"][1] == pytest.approx(plain.values[0], rel=1e-9)


def test_pairing_by_stem(tmp_path):
    from skeljax._cli.search import pair_key, pair_references

    assert pair_key("a/S001_raw.npz") == pair_key("b/S001_clean.npz") == pair_key("S001.npz") == "S001"
    got = pair_references(["in/b.npz", "in/a.npz"], ["gt/a.npz", "gt/b_gt.npz"])
    assert [p.name for p in got] == ["b_gt.npz", "a.npz"]
    with pytest.raises(skeljax.InputError, match="no --reference file with the stem 'c'"):
        pair_references(["c.npz"], ["a.npz"])
    with pytest.raises(skeljax.InputError, match="without an input"):
        pair_references(["a.npz"], ["a_gt.npz", "b.npz"])
    assert [p.name for p in pair_references(["c.npz"], ["a.npz"], by_position=True)] == ["a.npz"]


def test_tune_without_ground_truth(pair):
    _, clip = pair
    t = search.tune([clip], None, init=(0.2, 1.0), steps=2, criterion="block_holdout", config=GRAD)
    assert len(t.history) == 2 and np.isfinite(t.value)
    value, _, _ = search.criterion_and_grad([clip], t.config, None, "block_holdout")
    assert value == pytest.approx(t.value, rel=1e-6)
    with pytest.raises(ValueError, match="distance criteria"):
        search.criterion_and_grad([clip], GRAD, None, "gcv")


def test_tune_with_the_bracket_follows_the_grid_rule(pair):
    # A Bracket whose under is point holdout (no GCV probes to compile; the default's under is GCV):
    # λ_accel by the bracket on a coarse grid, λ2 by gradient steps on block holdout, then guarded.
    _, clip = pair
    crit = search.Bracket(under=search.PointHoldout(), over=search.BlockHoldout())
    t = search.tune([clip], None, init=(), steps=1, params=("lambda2", "lambda_accel"), criterion=crit,
                    config=GRAD, strategy="loop", bracket_factors=(0.5, 1.0, 2.0))
    lg = t.level_grid
    j = search.bracket_level(lg.all_values["holdout"], lg.all_values["block_holdout"], axis=0, default=1)
    assert lg.best_index == (j,) and t.params["lambda_accel"] == pytest.approx(lg.weights["lambda_accel"][j])
    assert float(t.config.lambda_accel) == pytest.approx(t.params["lambda_accel"])
    assert len(t.history) == 1 and t.history[0]["params"]["lambda_accel"] == t.params["lambda_accel"]
    # the guard: the start λ2 against the tuned one, by block holdout's significance pick (anchored at the start)
    g = t.guard
    start, tuned = float(GRAD.lambda2), min(t.history, key=lambda h: h["value"])["params"]["lambda2"]
    assert sorted(g.weights["lambda2"]) == pytest.approx(sorted({start, tuned}))
    assert g.pick == search.SignificancePick() and g.best_index == g.picked(search.SignificancePick())
    assert t.params["lambda2"] == pytest.approx(float(g.weights["lambda2"][g.best_index]))
    assert t.value == pytest.approx(float(g.values[g.best_index]))
    assert t.solves == lg.solves + 1 + g.solves
    with pytest.raises(ValueError, match="bracket factors"):
        search.tune([clip], None, init=(), steps=1, params=("lambda_accel",), criterion=crit, bracket_factors=())


def test_widened_extends_the_edge(pair):
    clean, clip = pair
    g = search.ratio_grid([clip], [0.5, 2.0, 8.0, 41.25], "mpjpe", [clean], TIGHT)
    axes = {"lambda2": list(np.ravel(g.lambda2))}
    edge = dataclasses.replace(g, best_index=(0,))
    assert edge.edges() == {"lambda2": "low"}
    w = search.widened(edge, axes)
    assert len(w["lambda2"]) == 6 and w["lambda2"][0] < axes["lambda2"][0] and w["lambda2"][2:] == axes["lambda2"]
    inner = dataclasses.replace(g, best_index=(1,))
    assert inner.edges() == {} and search.widened(inner, axes) is None


@pytest.mark.slow  # heavy (≥ 35 s on 2 cores): `pytest -m slow`
def test_tune_and_a_ground_truth_free_search_work_in_a_float32_process(tmp_path):
    # The suite runs in float64. In float32 (the CLI's default) the adjoint's CG never reached
    # its 1e-8 tolerance (tune raised), and the influence probes of gcv / sure / the default
    # bracket do not converge at all: `skeljax search` switches to float64 for them, and the
    # library says so instead of raising from inside the solve.
    script = f"""
import math, sys
import jax
assert not jax.config.jax_enable_x64
import skeljax
from skeljax import search, synth
motion = synth.demo_motion(1.6, 30, seed=0)
clip = synth.corrupt(motion, "moderate", seed=1).clip
r = search.tune([clip], [motion], steps=1)
assert math.isfinite(r.value) and all(math.isfinite(g) for g in r.history[-1]["grad_log"].values()), r.history
try:
    search.ratio_grid([clip], [1.0], criterion="gcv")
except ValueError as e:
    assert "float32" in str(e) and "gcv" in str(e), e
else:
    raise AssertionError("a float32 gcv grid did not refuse")
skeljax.write({str(tmp_path / 'raw.npz')!r}, clip)
"""
    env = float32_env()
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    proc = subprocess.run([sys.executable, "-m", "skeljax", "search", str(tmp_path / "raw.npz"), "--ratios", "1", "10",
                           "--accel-ratios", "1", "-o", str(tmp_path / "picked.json")],
                          capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "criterion bracket: solving in float64" in proc.stderr
    assert "best:" in proc.stdout or "picked" in proc.stdout, proc.stdout
