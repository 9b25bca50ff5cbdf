"""The composable energy: each term's gradient and curvature, composition, robust wrappers, length
variants, configuration round trips, and a user's own term through every entry point."""

from __future__ import annotations

import tomllib
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from helpers import noisy_clip

import skeljax
from skeljax import RefineConfig, search, synth
from skeljax._refine import clip_arrays, prepare
from skeljax._solve import probed_curvature

GOLDEN = Path(__file__).parent / "data" / "golden_v0.1.npz"


class UserVelocity(skeljax.AbstractTerm):
    """A velocity penalty as a user writes it: residuals only (no curvature hint)."""

    weight: jax.Array = eqx.field(default=0.5, converter=jnp.asarray)
    name: str = eqx.field(default="user_velocity", static=True)

    def residuals(self, y, data):
        m = data.frame_mask[1:] * data.frame_mask[:-1]
        return jnp.sqrt(m)[:, None, None] * (y[0][1:] - y[0][:-1])


@pytest.fixture(scope="module")
def small():
    _, clip = noisy_clip(10, sigma=0.02)
    return clip


@pytest.fixture(scope="module")
def prepared(small):
    return eqx.filter_jit(prepare)(clip_arrays(small), RefineConfig(), small.topology)


BUILTIN = [
    skeljax.ObservationTerm(0.3),
    skeljax.PredictionTerm(0.3),
    skeljax.DepthAwareObservationTerm(0.3, ray_ratio=2.5, depth_exponent=1.0),
    skeljax.SymmetricBoneLengthTerm(1.5),
    skeljax.PerBoneLengthTerm(1.5),
    skeljax.AccelerationTerm(0.4),
    skeljax.VelocityTerm(0.4),
    skeljax.DampingTerm(1e-3),
    skeljax.Huber(skeljax.ObservationTerm(0.3), scale=0.01),
    skeljax.Cauchy(skeljax.PredictionTerm(0.3), scale=0.01),
    skeljax.GemanMcClure(skeljax.ObservationTerm(0.3), scale=0.01),
    UserVelocity(),
]
IDS = [type(t).__name__ + ("" if not isinstance(t, skeljax.AbstractRobust) else f"({type(t.term).__name__})") for t in BUILTIN]


def _lengths_for(term, prepared):
    if isinstance(term, skeljax.AbstractBoneLengthTerm):
        return term.initial_lengths(prepared.data) * 1.03
    return prepared.y0[1]


@pytest.mark.parametrize("term", BUILTIN, ids=IDS)
def test_term_gradient_matches_finite_differences(term, prepared):
    data = prepared.data
    y = (prepared.y0[0] + 0.01 * jnp.sin(jnp.arange(prepared.y0[0].size).reshape(prepared.y0[0].shape)),
         _lengths_for(term, prepared))
    f = jax.jit(lambda y: term.energy(y, data))
    g = jax.grad(f)(y)
    rng = np.random.default_rng(0)
    for _ in range(2):
        v = jax.tree.map(lambda a: jnp.asarray(rng.normal(size=a.shape)), y)
        h = 1e-6
        fd = (f(jax.tree.map(lambda a, b: a + h * b, y, v)) - f(jax.tree.map(lambda a, b: a - h * b, y, v))) / (2 * h)
        an = sum(jnp.vdot(a, b) for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(v)))
        np.testing.assert_allclose(float(an), float(fd), rtol=1e-6, atol=1e-12)


@pytest.mark.parametrize("term", BUILTIN[:8], ids=IDS[:8])
def test_curvature_hints_match_the_probed_hessian_diagonal(term, prepared):
    # The probe is exact for these local terms; the hints are exact (quadratic terms) or the
    # Gauss–Newton diagonal floored at a third of each bone's trace (bone terms).
    y = (prepared.y0[0], _lengths_for(term, prepared))
    hint = term.weight * term.curvature(y, prepared.data)
    probed = eqx.filter_jit(probed_curvature)(term, y, prepared.data)
    if isinstance(term, skeljax.AbstractBoneLengthTerm):
        assert float(jnp.sum(hint)) == pytest.approx(float(jnp.sum(probed)), rel=0.5)
        assert bool(jnp.all(hint >= 0))
    else:
        np.testing.assert_allclose(np.asarray(hint), np.asarray(probed), rtol=1e-8, atol=1e-12)


def test_energy_is_the_sum_of_its_terms(small):
    config = RefineConfig()
    r = skeljax.refine(small, config.replace(rtol=1e-9, atol=1e-9))
    assert set(r.term_values) == {"observation", "prediction", "bone_lengths", "acceleration", "damping"}
    assert sum(r.term_values.values()) == pytest.approx(r.energy_final, rel=1e-10)
    pr = eqx.filter_jit(prepare)(clip_arrays(small), config, small.topology)
    total = skeljax.energy(config.terms, pr.y0, pr.data)
    parts = skeljax.energy_terms(config.terms, pr.y0, pr.data)
    assert float(total) == pytest.approx(sum(float(v) for v in parts.values()), rel=1e-12)


@pytest.mark.parametrize("preset", ["default", "paper"])
def test_presets_reproduce_the_closed_energy(preset):
    # Golden outputs of skeljax 0.1.0 (the energy before it was split into terms).
    golden = np.load(GOLDEN)
    _, noisy = synth.kinect_like_demo(seed=3, severity="moderate", seconds=2)
    # The default of 0.1 is today's default without the Huber loss on the observations and with
    # eq. 12's prediction weight on the unreliable joints.
    closed = RefineConfig(terms=skeljax.default_terms(observation_scale=None),
                          weighting=skeljax.TrustedWeighting(prediction_scale=1.0))
    config = RefineConfig.paper() if preset == "paper" else closed
    r = skeljax.refine(noisy.clip, config.replace(rtol=1e-10, atol=1e-10))
    assert np.abs(r.positions - golden[preset]).max() < 1e-5  # 0.01 mm
    np.testing.assert_allclose(r.bone_lengths, golden[preset + "_lengths"], atol=1e-5)


def test_robust_losses_are_quadratic_near_zero_and_grow_slower_far_away():
    s = jnp.asarray([1e-8, 0.5, 4.0, 100.0])
    inner = skeljax.ObservationTerm()
    for cls in (skeljax.Huber, skeljax.Cauchy, skeljax.GemanMcClure):
        loss = cls(inner, scale=1.0)
        rho = s * loss.ratio(s)
        assert float(rho[0]) == pytest.approx(1e-8, rel=1e-6)
        assert bool(jnp.all(rho <= s + 1e-12))
        assert bool(jnp.all(jnp.diff(rho) > 0))
    huber = skeljax.Huber(inner, scale=1.0)
    assert float(4.0 * huber.ratio(jnp.asarray(4.0))) == pytest.approx(2 * 1 * 2 - 1)
    assert float(100.0 * skeljax.GemanMcClure(inner, scale=1.0).ratio(jnp.asarray(100.0))) < 1.0
    assert huber.name == "observation" and float(huber.weight) == pytest.approx(0.2)


@pytest.mark.parametrize("cls", [skeljax.Huber, skeljax.Cauchy, skeljax.GemanMcClure])
def test_robust_energy_in_closed_form_equals_its_residual_form(cls, prepared):
    # The energy sums ρ(|r_b|²) directly; the structured solvers square-root it into residuals.
    # Both must be one function, its gradient included, on either side of the loss's scale.
    data = prepared.data
    term = cls(skeljax.ObservationTerm(0.3), scale=0.01)
    y = (prepared.y0[0] + 0.02 * jnp.cos(jnp.arange(prepared.y0[0].size).reshape(prepared.y0[0].shape)),
         prepared.y0[1])
    s = jnp.asarray([0.0, 1e-6, 1e-4, 1e-2, 4.0])
    np.testing.assert_allclose(np.asarray(term.loss(s)), np.asarray(s * term.ratio(s)), rtol=1e-12, atol=1e-18)
    by_residuals = lambda x: term.weight * jnp.sum(term.residuals((x, y[1]), data) ** 2)
    closed = lambda x: term.energy((x, y[1]), data)
    assert float(closed(y[0])) == pytest.approx(float(by_residuals(y[0])), rel=1e-12)
    np.testing.assert_allclose(np.asarray(jax.grad(closed)(y[0])), np.asarray(jax.grad(by_residuals)(y[0])),
                               rtol=1e-9, atol=1e-14)


def test_huber_data_term_resists_gross_outliers():
    clean, clip = noisy_clip(60, sigma=0.005)
    pos = clip.positions.copy()
    pos[20:23, 4] += np.array([0.25, 0.0, 0.0])  # a tracked outlier burst
    clip = clip.replace(positions=pos)
    plain = skeljax.refine(clip, RefineConfig(terms=skeljax.default_terms(observation_scale=None), rtol=1e-9, atol=1e-9))
    robust = skeljax.refine(clip, RefineConfig(rtol=1e-9, atol=1e-9))  # the default: Huber, δ = 3 cm
    assert isinstance(RefineConfig().terms[0], skeljax.Huber)
    e_plain = np.linalg.norm(plain.positions[20:23, 4] - clean[20:23, 4], axis=-1).mean()
    e_robust = np.linalg.norm(robust.positions[20:23, 4] - clean[20:23, 4], axis=-1).mean()
    assert e_robust <= e_plain + 1e-6


@pytest.mark.slow  # heavy (≥ 35 s on 2 cores): `pytest -m slow`
def test_length_variants():
    clean, clip = noisy_clip(24, sigma=0.01)
    topo = clip.topology
    known = np.linalg.norm(clean[0, [c for _, c in topo.bones]] - clean[0, [p for p, _ in topo.bones]], axis=-1)
    base = RefineConfig(rtol=1e-9, atol=1e-9)
    swap = lambda term: tuple(term if t.name == "bone_lengths" else t for t in base.terms)  # noqa: E731
    r = skeljax.refine(clip, base.replace(terms=swap(skeljax.KnownBoneLengthTerm(lengths=known, weight=5.0))))
    np.testing.assert_allclose(r.bone_lengths, known)
    free = skeljax.refine(clip, base.replace(terms=swap(skeljax.PerBoneLengthTerm(1.0))))
    shared = skeljax.refine(clip, base)
    pairs = topo.symmetric_bone_pairs
    assert all(shared.bone_lengths[a] == shared.bone_lengths[b] for a, b in pairs)
    assert any(abs(free.bone_lengths[a] - free.bone_lengths[b]) > 1e-6 for a, b in pairs)
    assert free.energy_final <= shared.energy_final + 1e-9  # more freedom, lower optimum


def test_invalid_compositions_are_rejected():
    with pytest.raises(ValueError, match="at most one bone-length term"):
        RefineConfig(terms=(skeljax.SymmetricBoneLengthTerm(), skeljax.PerBoneLengthTerm(name="b2")))
    with pytest.raises(ValueError, match="unique"):
        RefineConfig(terms=(skeljax.ObservationTerm(), skeljax.ObservationTerm()))
    with pytest.raises(ValueError, match="robust loss on the bone-length"):
        RefineConfig(terms=(skeljax.Huber(skeljax.SymmetricBoneLengthTerm()),))


def test_weights_by_name():
    c = RefineConfig()
    assert float(c.lambda1) == pytest.approx(0.2) and float(c.weight("prediction")) == pytest.approx(0.2)
    c2 = c.replace(lambda1=0.5, lambda2=3.0)
    assert float(c2.weight("observation")) == float(c2.weight("prediction")) == pytest.approx(0.5)
    assert float(c2.lambda2) == pytest.approx(3.0)
    p = RefineConfig.paper()
    assert "acceleration" not in [t.name for t in p.terms] and float(p.lambda_accel) == 0.0
    assert float(p.replace(lambda_accel=0.3).lambda_accel) == pytest.approx(0.3)
    with pytest.raises(ValueError, match="no weight named"):
        c.with_weight("nope", 1.0)


CONFIGS = [
    RefineConfig(),
    RefineConfig.paper(),
    RefineConfig(terms=(skeljax.Huber(skeljax.DepthAwareObservationTerm(0.2, ray_ratio=3.0), scale=0.04),
                        skeljax.PredictionTerm(0.2), skeljax.KnownBoneLengthTerm(lengths=np.full(20, 0.3)),
                        skeljax.VelocityTerm(0.1)),
                 solver=optx.NonlinearCG(rtol=1e-5, atol=1e-7), max_steps=500, sigma=2.0, bone_tolerance=0.15),
    RefineConfig(terms=(skeljax.ObservationTerm(), UserVelocity(0.7))),
]


@pytest.mark.parametrize("config", CONFIGS, ids=["default", "paper", "variant", "user"])
def test_config_round_trips_through_dicts_and_json(config):
    back = RefineConfig.from_dict(config.to_dict())
    assert back.to_dict() == config.to_dict()
    assert RefineConfig.from_json(config.to_json()).to_dict() == config.to_dict()
    assert type(back.solver) is type(config.solver)


def test_toml_config_with_terms(tmp_path):
    text = """
preset = "default"
lambda_accel = 0.3
sigma = 2.5
[solver]
type = "LBFGS"
rtol = 1e-7
atol = 1e-7
[[terms]]
type = "Huber"
scale = 0.03
term = { type = "ObservationTerm", weight = 0.2 }
[[terms]]
type = "PredictionTerm"
weight = 0.2
[[terms]]
type = "SymmetricBoneLengthTerm"
weight = 2.0
[[terms]]
type = "test_terms:UserVelocity"
weight = 0.25
"""
    path = tmp_path / "variant.toml"
    path.write_text(text)
    c = RefineConfig.load(path)
    assert [t.name for t in c.terms] == ["observation", "prediction", "bone_lengths", "user_velocity", "acceleration"]
    assert isinstance(c.terms[0], skeljax.Huber) and float(c.terms[0].scale) == pytest.approx(0.03)
    assert float(c.lambda_accel) == pytest.approx(0.3) and float(c.weighting.sigma) == pytest.approx(2.5)
    assert c.solver.rtol == 1e-7
    assert tomllib.loads(text)["terms"][3]["type"] == "test_terms:UserVelocity"
    with pytest.raises(ValueError, match="lamda2.*valid"):
        RefineConfig.from_dict({"lamda2": 4})
    with pytest.raises(ValueError, match="ObservationTerm has no field"):
        RefineConfig.from_dict({"terms": [{"type": "ObservationTerm", "wieght": 1.0}]})


@pytest.mark.slow  # heavy (≥ 35 s on 2 cores): `pytest -m slow`
def test_user_term_runs_through_refine_batch_grid_and_tune():
    # 24 frames = a bucket length: refine and the batch loop share one compiled program, and the
    # 2-lane vmapped batch and the 2-point grid share another.
    clean, clip = noisy_clip(24, sigma=0.02)
    clean2, clip2 = noisy_clip(24, sigma=0.02, seed=1)
    base = RefineConfig(terms=(*RefineConfig().terms[:3], UserVelocity(0.5), skeljax.DampingTerm()), rtol=1e-9, atol=1e-9)
    single = skeljax.refine(clip, base)
    assert single.converged and "user_velocity" in single.term_values
    # The same energy with the built-in velocity term (which gives its curvature): same optimum.
    builtin = base.replace(terms=(*base.terms[:3], skeljax.VelocityTerm(0.5), skeljax.DampingTerm()))
    ref = skeljax.refine(clip, builtin)
    np.testing.assert_allclose(single.positions, ref.positions, atol=1e-6)
    assert single.steps <= 2 * ref.steps + 5  # the probed preconditioner is as good as the hint
    [looped] = skeljax.refine_batch([clip], base, strategy="loop")
    np.testing.assert_allclose(looped.positions, single.positions, atol=1e-6)
    vmapped = skeljax.refine_batch([clip, clip2], base, strategy="vmap")
    np.testing.assert_allclose(vmapped[0].positions, single.positions, atol=1e-6)
    g = search.weight_grid([clip], {"user_velocity": [0.1, 1.0]}, references=[clean], config=base)
    assert g.values.shape == (2,) and np.isfinite(g.values).all()
    np.testing.assert_allclose(g.weights["user_velocity"], [0.1, 1.0])
    t = search.tune([clip], [clean], init=(0.5,), steps=2, params=("user_velocity",), config=base)
    assert np.isfinite(t.value) and "user_velocity" in t.params


def test_acceleration_energy_and_its_derivatives_equal_the_residual_form(prepared):
    # `AccelerationTerm.energy` forms its gradient by hand (`masked_acceleration_energy`, a
    # custom_jvp); it must stay `weight · Σ residuals²` to every order, also in the frame mask.
    from skeljax._energy import AbstractTerm

    term = skeljax.AccelerationTerm(0.7)
    data = prepared.data
    # A fractional mask entry: the residual form's sqrt(m) has no derivative at m = 0.
    mask = data.frame_mask.at[4].set(0.5)
    x = prepared.y0[0] + 0.01 * jnp.cos(jnp.arange(prepared.y0[0].size).reshape(prepared.y0[0].shape))
    v = jnp.asarray(np.random.default_rng(1).normal(size=x.shape))

    lengths = prepared.y0[1]

    def fast(x, mask):
        return term.energy((x, lengths), eqx.tree_at(lambda d: d.frame_mask, data, mask))

    def plain(x, mask):
        return AbstractTerm.energy(term, (x, lengths), eqx.tree_at(lambda d: d.frame_mask, data, mask))

    np.testing.assert_allclose(float(fast(x, mask)), float(plain(x, mask)), rtol=1e-13)
    for argnum in (0, 1):
        np.testing.assert_allclose(np.asarray(jax.grad(fast, argnum)(x, mask)),
                                   np.asarray(jax.grad(plain, argnum)(x, mask)), rtol=1e-10, atol=1e-14)
    hvp = [jax.jvp(lambda x: jax.grad(f)(x, mask), (x,), (v,))[1] for f in (fast, plain)]
    np.testing.assert_allclose(np.asarray(hvp[0]), np.asarray(hvp[1]), rtol=1e-10, atol=1e-12)
    rev = [jax.grad(lambda x: jnp.vdot(jax.grad(f)(x, mask), v))(x) for f in (fast, plain)]
    np.testing.assert_allclose(np.asarray(rev[0]), np.asarray(rev[1]), rtol=1e-10, atol=1e-12)
    short = eqx.tree_at(lambda d: d.frame_mask, data, mask[:2])
    assert float(term.energy((x[:2], lengths), short)) == 0.0  # fewer than 3 frames: no triple


@pytest.mark.parametrize("name", ["kinect_v2", "azure_kinect", "nuitrack"])
def test_bone_vectors_by_incidence_equal_indexing(name, prepared):
    from skeljax._energy import bone_incidence
    from skeljax._topology import get_topology

    topology = get_topology(name)
    parents = tuple(p for p, _ in topology.bones)
    children = tuple(c for _, c in topology.bones)
    x = jnp.asarray(np.random.default_rng(2).normal(size=(7, topology.n_joints, 3)), jnp.float32)
    incidence = jnp.asarray(bone_incidence(children, parents, topology.n_joints), jnp.float32)
    indexed = x[:, jnp.asarray(children)] - x[:, jnp.asarray(parents)]
    np.testing.assert_array_equal(np.asarray(jnp.einsum("bj,fjc->fbc", incidence, x)), np.asarray(indexed))  # exact
    data = prepared.data  # EnergyArgs.bone_vectors uses it, on its own topology
    y = prepared.y0[0]
    direct = y[:, jnp.asarray(data.children)] - y[:, jnp.asarray(data.parents)]
    np.testing.assert_array_equal(np.asarray(data.bone_vectors(y)), np.asarray(direct))


def test_short_axis_sums_and_scales_equal_the_plain_forms():
    from skeljax._trust import scale_last, sum_squares

    rng = np.random.default_rng(3)
    for k in (1, 3, 6):
        d = jnp.asarray(rng.normal(size=(5, 4, k)))
        f = jnp.asarray(rng.normal(size=(5, 4, 1)))
        np.testing.assert_allclose(np.asarray(sum_squares(d)), np.asarray(jnp.sum(d * d, axis=-1)), rtol=1e-14)
        assert sum_squares(d, keepdims=True).shape == (5, 4, 1)
        np.testing.assert_allclose(np.asarray(scale_last(d, f)), np.asarray(d * f), rtol=1e-14)
        g = jax.grad(lambda f: jnp.sum(jnp.sin(scale_last(d, f))))(f)
        np.testing.assert_allclose(np.asarray(g), np.asarray(jax.grad(lambda f: jnp.sum(jnp.sin(d * f)))(f)), rtol=1e-12)
