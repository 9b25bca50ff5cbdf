"""λ search (grid, ratio grid, criteria), gradients through the solve, tuning, `skeljax search`.

Uses 48-frame clips and the static config `TIGHT` of tests/test_batch.py, so compiled programs
are shared between the two files (a 4-lane grid is the 4-lane vmapped batch of test_batch).
"""

import json

import numpy as np
import pytest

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


def test_ratio_grid_is_one_program_and_matches_single_solves(pair):
    clean, clip = pair
    ratios = [0.5, 2.0, 8.0, 41.25]
    with count_compilations() as c:
        g = search.ratio_grid([clip], ratios, "mpjpe", [clean], TIGHT)
    assert sum("_solve_lanes" in n for n in c.names) <= 1, c.names  # one program for 4 points
    assert g.values.shape == (4,) and g.solves == 4 and (g.converged == 1).all()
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
    loop = search.grid([clip], [0.1, 0.4], [2.0, 8.25], "mpjpe", [clean], TIGHT, strategy="loop")
    np.testing.assert_allclose(loop.values, g.values, rtol=0, atol=TOL)
    with pytest.raises(ValueError, match="needs references"):
        search.grid([clip], [0.2], [8.25], "mpjpe")
    with pytest.raises(ValueError, match="positive"):
        search.grid([clip], [0.0], [8.25], "holdout")


def test_only_the_ratio_moves_the_minimiser(pair):
    _, clip = pair
    # Without the acceleration term both energy terms are squared lengths: λ1, λ2 → cλ1, cλ2 leaves
    # the refined positions unchanged (the damping, 1e-6, is the only term not scaled).
    base = TIGHT.replace(lambda_accel=0.0)
    a = skeljax.refine(clip, base.replace(lambda1=0.2, lambda2=8.25))
    b = skeljax.refine(clip, base.replace(lambda1=2.0, lambda2=82.5))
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
        h = 1e-2 * x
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
    assert t.solves == 5 < g.solves == 9
    assert t.value <= 1.02 * g.best_value, (t.value, g.best_value)
    assert t.value < t.history[0]["value"]  # it moved downhill from the paper's λ
    assert len(t.history) == 5 and t.params["lambda1"] == pytest.approx(t.lambda1)
    s = skeljax.refine(clip, t.config.replace(rtol=1e-9, atol=1e-9))
    assert mpjpe(s.positions, clean.positions) == pytest.approx(t.value, abs=TOL)


def test_search_command(tmp_path, pair):
    clean, clip = pair
    skeljax.write(tmp_path / "take.npz", clip)
    skeljax.write(tmp_path / "truth.npz", clean)
    log = tmp_path / "log.txt"
    with open(log, "w") as fh:
        rc = run_search([tmp_path / "take.npz"], references=[tmp_path / "truth.npz"], ratios=[0.5, 2.0, 8.0, 41.25],
                        output=tmp_path / "res" / "search.json", config=TIGHT, out=fh)
    assert rc == 0
    text = log.read_text().splitlines()
    rows = [line for line in text if line[:1] in ("*", " ") and "%" in line]
    assert len(rows) == 4 and sum(r.startswith("*") for r in rows) == 1
    data = json.loads((tmp_path / "res" / "search.json").read_text())
    assert data["criterion"] == "mpjpe" and data["ratio"] == pytest.approx([0.5, 2.0, 8.0, 41.25])
    best = int(np.argmin(data["values"]))
    assert data["best"]["ratio"] == pytest.approx(data["ratio"][best]) and data["clips"] == 1
    assert (tmp_path / "res" / "search.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(skeljax.InputError, match="needs --reference"):
        run_search([tmp_path / "take.npz"], criterion="mpjpe", output=None)
    with pytest.raises(skeljax.InputError, match="one per input"):
        run_search([tmp_path / "take.npz"], references=[tmp_path / "truth.npz"] * 2, output=None)
    assert parse_ratios(["1:100:3", "7"]) == pytest.approx([1.0, 10.0, 100.0, 7.0])
    with pytest.raises(skeljax.InputError, match="bad --ratios"):
        parse_ratios(["a:b"])
