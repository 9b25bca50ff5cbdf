"""The solvers: the temporal preconditioner (Thomas factors, linear recurrences) and the tree one against
dense references; the Gauss–Newton solver against L-BFGS, in float32, for a user's term, through
derivatives and the configuration."""

import subprocess
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from helpers import float32_env, noisy_clip
from test_terms import (
    UserVelocity,  # a user's term: residuals only (no curvature, no springs)
)

import skeljax
from skeljax import GaussNewtonCG, RefineConfig, TreePreconditioner, solve
from skeljax._refine import clip_arrays, prepare
from skeljax._solve import Preconditioner, linear_recurrence


def _bands(n_frames, n_joints=3, seed=0):
    rng = np.random.default_rng(seed)
    off = -np.abs(rng.normal(size=n_frames))
    off[0] = 0.0
    up = np.append(off[1:], 0.0)
    shape = (n_frames, n_joints, 3)
    diag = (np.abs(off) + np.abs(up))[:, None, None] + 0.05 + rng.random(shape)
    return np.broadcast_to(off[:, None, None], shape).copy(), diag, np.broadcast_to(up[:, None, None], shape).copy()


@pytest.mark.parametrize("n_frames", [1, 2, 7, 40])
def test_preconditioner_solves_the_tridiagonal_system(n_frames):
    lower, diag, upper = _bands(n_frames)
    z = np.random.default_rng(1).normal(size=diag.shape)
    dx = np.asarray(jax.jit(lambda p, z: p(z))(Preconditioner.factor(*map(jnp.asarray, (lower, diag, upper))), jnp.asarray(z)))
    for j in range(diag.shape[1]):
        for k in range(3):
            m = np.diag(diag[:, j, k]) + np.diag(lower[1:, j, k], -1) + np.diag(upper[:-1, j, k], 1)
            np.testing.assert_allclose(dx[:, j, k], np.linalg.solve(m, z[:, j, k]), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("reverse", [False, True])
def test_linear_recurrence_matches_a_loop(reverse):
    rng = np.random.default_rng(2)
    a, b = rng.uniform(-0.9, 0.9, size=(25, 4)), rng.normal(size=(25, 4))
    y = np.asarray(linear_recurrence(jnp.asarray(a), jnp.asarray(b), reverse=reverse))
    expected, prev = np.zeros_like(b), np.zeros(4)
    for t in reversed(range(25)) if reverse else range(25):
        prev = a[t] * prev + b[t]
        expected[t] = prev
    np.testing.assert_allclose(y, expected, rtol=1e-12, atol=1e-12)


# ---------------------------------------------------------------------------------------
# The structured Gauss–Newton solver


def _tree_system(n_frames, seed=0):
    parents, children = (0, 1, 1, 3, 0, 5, 5), (1, 2, 3, 4, 5, 6, 7)
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(n_frames, 8, 3, 3))
    diag = np.einsum("fjab,fjcb->fjac", a, a) + 0.1 * np.eye(3)
    n = rng.normal(size=(n_frames, len(children), 3))
    springs = 2.0 * n[..., :, None] * n[..., None, :]
    dense = np.zeros((n_frames, 24, 24))
    for j in range(8):
        dense[:, 3 * j : 3 * j + 3, 3 * j : 3 * j + 3] += diag[:, j]
    for b, (p, c) in enumerate(zip(parents, children)):
        for i, k, sign in ((c, c, 1), (p, p, 1), (c, p, -1), (p, c, -1)):
            dense[:, 3 * i : 3 * i + 3, 3 * k : 3 * k + 3] += sign * springs[:, b]
    return diag, springs, children, parents, dense


def test_block_products_by_components_match_einsum():
    from skeljax._trust import matmul3, matvec3

    rng = np.random.default_rng(4)
    a, b, v = rng.normal(size=(2, 5, 3, 3)), rng.normal(size=(2, 5, 3, 3)), rng.normal(size=(2, 5, 3))
    np.testing.assert_allclose(matvec3(jnp.asarray(a), jnp.asarray(v)), np.einsum("fbij,fbj->fbi", a, v), rtol=1e-12)
    np.testing.assert_allclose(matvec3(jnp.asarray(a), jnp.asarray(v), transpose=True), np.einsum("fbji,fbj->fbi", a, v), rtol=1e-12)
    np.testing.assert_allclose(matmul3(jnp.asarray(a), jnp.asarray(b)), a @ b, rtol=1e-12)
    np.testing.assert_allclose(matmul3(jnp.asarray(a), jnp.asarray(b), transpose=True), np.swapaxes(a, -1, -2) @ b, rtol=1e-12)


@pytest.mark.parametrize("n_frames", [1, 5])
def test_tree_preconditioner_solves_the_block_system(n_frames):
    diag, springs, children, parents, dense = _tree_system(n_frames)
    precond = TreePreconditioner.factor(jnp.asarray(diag), jnp.asarray(springs), children, parents)
    v = np.random.default_rng(1).normal(size=(n_frames, 8, 3))
    expected = np.linalg.solve(dense, v.reshape(n_frames, 24)[..., None])[..., 0]
    np.testing.assert_allclose(np.asarray(precond(jnp.asarray(v))).reshape(n_frames, 24), expected, rtol=1e-9, atol=1e-10)


@pytest.fixture(scope="module")
def clip32():
    _, clip = noisy_clip(32, sigma=0.03)
    config = RefineConfig()
    return config.terms, eqx.filter_jit(prepare)(clip_arrays(clip), config, clip.topology)


@eqx.filter_jit
def _solve(terms, y0, data, solver):
    return solve(terms, y0, data, solver=solver, max_steps=1000)


def _cast(tree, dtype):
    return jax.tree_util.tree_map(lambda a: a.astype(dtype) if eqx.is_inexact_array(a) else a, tree)


def _max_mm(a, b):
    return 1e3 * float(np.max(np.linalg.norm(np.asarray(a, np.float64) - np.asarray(b, np.float64), axis=-1)))


def test_gauss_newton_reaches_the_lbfgs_optimum_in_few_steps(clip32):
    terms, p = clip32
    ref = _solve(terms, p.y0, p.data, optx.LBFGS(rtol=1e-11, atol=1e-11))
    gn = _solve(terms, p.y0, p.data, GaussNewtonCG())
    assert bool(ref.converged) and bool(gn.converged)
    assert _max_mm(gn.y[0], ref.y[0]) < 0.05  # default atol = 1e-6 m: measured 0.011 mm here
    assert float(gn.energy_final) <= float(ref.energy_final) * (1 + 1e-9)
    assert int(gn.steps) < int(ref.steps) and int(gn.linear_steps) > int(gn.steps)  # measured 24 here
    # float32: within 0.1 mm of the float64 optimum (L-BFGS stalls where float32 no longer
    # resolves the energy; the gain ratio here is summed elementwise).
    gn32 = _solve(_cast(terms, jnp.float32), _cast(p.y0, jnp.float32), _cast(p.data, jnp.float32), GaussNewtonCG())
    assert gn32.y[0].dtype == jnp.float32 and bool(gn32.converged)
    assert _max_mm(gn32.y[0], ref.y[0]) < 0.1


def test_gauss_newton_generic_path_for_a_users_term(clip32):
    terms, p = clip32
    builtin = (*terms[:3], skeljax.VelocityTerm(0.5), skeljax.DampingTerm())
    user = (*terms[:3], UserVelocity(0.5), skeljax.DampingTerm())
    a = _solve(builtin, p.y0, p.data, GaussNewtonCG())
    b = _solve(user, p.y0, p.data, GaussNewtonCG())
    assert bool(a.converged) and bool(b.converged)
    assert _max_mm(a.y[0], b.y[0]) < 1e-3
    assert int(b.steps) <= 2 * int(a.steps) and int(b.linear_steps) <= 2 * int(a.linear_steps)


@pytest.mark.slow  # heavy (≥ 35 s on 2 cores): `pytest -m slow`
def test_gauss_newton_derivatives_through_the_solve_match_finite_differences(clip32):
    terms, p = clip32
    v = jnp.asarray(np.random.default_rng(0).normal(size=p.y0[0].shape))
    solver = GaussNewtonCG(rtol=0.0, atol=1e-12, cg_rtol=1e-8)

    def loss(log_w):
        ts = (*terms[:3], terms[3].with_weight(jnp.exp(log_w)), *terms[4:])
        return jnp.sum(_solve(ts, p.y0, p.data, solver).y[0] * v)

    w0 = jnp.log(terms[3].weight)
    g = float(jax.grad(loss)(w0))
    h = 1e-4
    fd = (float(loss(w0 + h)) - float(loss(w0 - h))) / (2 * h)
    assert g == pytest.approx(fd, rel=1e-4, abs=1e-9)


def test_gauss_newton_is_a_config_solver():
    config = RefineConfig(solver="gauss_newton")
    assert isinstance(config.solver, GaussNewtonCG)
    back = RefineConfig.from_dict(config.to_dict())
    assert isinstance(back.solver, GaussNewtonCG) and back.solver.cg_rtol == config.solver.cg_rtol
    assert config.replace(atol=1e-7).solver.atol == 1e-7
    custom = RefineConfig(solver=GaussNewtonCG(cg_rtol=0.3, cg_max_steps=20))
    assert RefineConfig.from_json(custom.to_json()).solver.cg_max_steps == 20


def test_the_default_lbfgs_stops_where_the_energys_rounding_no_longer_resolves_a_step(clip32):
    # Tolerances below float64's resolution: optimistix's search halves the last step until it
    # vanishes (≈ 50 evaluations in float64); `ResolvedArmijo` stops once the decrease it would
    # test next is below one ulp of the energy, at the same point.
    terms, p = clip32
    tight = {"rtol": 1e-15, "atol": 1e-15}
    plain = _solve(terms, p.y0, p.data, optx.LBFGS(**tight))
    resolved = _solve(terms, p.y0, p.data, skeljax.ResolvedLBFGS(**tight))
    assert bool(plain.converged) and bool(resolved.converged)
    assert int(resolved.steps) <= int(plain.steps) - 20
    assert float(resolved.energy_final) <= float(plain.energy_final) * (1 + 1e-12)
    assert _max_mm(resolved.y[0], plain.y[0]) < 1e-4
    assert isinstance(RefineConfig().solver, skeljax.ResolvedLBFGS)
    assert isinstance(RefineConfig(solver="lbfgs").solver, skeljax.ResolvedLBFGS)
    back = RefineConfig.from_dict(RefineConfig(solver=skeljax.ResolvedLBFGS(1e-7, 1e-7, history_length=5)).to_dict()).solver
    assert isinstance(back, skeljax.ResolvedLBFGS) and back.history_length == 5 and back.rtol == 1e-7
    assert isinstance(RefineConfig.from_dict(RefineConfig(solver=optx.LBFGS(1e-6, 1e-6)).to_dict()).solver, optx.LBFGS)


@pytest.mark.parametrize("solver", [skeljax.ResolvedLBFGS(rtol=1e-6, atol=1e-6), optx.LBFGS(rtol=1e-6, atol=1e-6)])
def test_the_quasi_newton_solve_does_not_depend_on_the_energys_unit(clip32, solver):
    # optimistix skips a curvature pair unless sᵀy > machine epsilon, in absolute terms: an
    # energy in small units would turn L-BFGS into preconditioned gradient descent. `solve`
    # scales the energy to `NORMALISED_ENERGY` at the start, so its unit does not matter.
    terms, p = clip32
    small = tuple(t.with_weight(t.weight * 1e-9) for t in terms)
    a = _solve(terms, p.y0, p.data, solver)
    b = _solve(small, p.y0, p.data, solver)
    assert bool(a.converged) and bool(b.converged)
    assert abs(int(a.steps) - int(b.steps)) <= 2
    assert _max_mm(a.y[0], b.y[0]) < 1e-3


def test_the_newton_finish_is_taken_only_after_a_converged_lbfgs_and_is_configurable(clip32):
    terms, p = clip32
    plain = skeljax.ResolvedLBFGS(rtol=1e-6, atol=1e-6, newton_steps=0)
    finished = _solve(terms, p.y0, p.data, skeljax.ResolvedLBFGS(rtol=1e-6, atol=1e-6))
    unfinished = _solve(terms, p.y0, p.data, plain)
    assert bool(finished.converged) and bool(unfinished.converged)
    assert int(finished.steps) == int(unfinished.steps) + 1 and int(finished.linear_steps) > 0
    assert int(unfinished.linear_steps) == 0
    assert float(finished.energy_final) <= float(unfinished.energy_final) * (1 + 1e-12)
    # Cut by its step cap, a solve is left where L-BFGS stopped: a Newton step from there can head
    # for a saddle (measured: 266 mm off after 30 L-BFGS steps on a 300-frame clip).
    capped = eqx.filter_jit(solve)(terms, p.y0, p.data, solver=skeljax.ResolvedLBFGS(rtol=1e-6, atol=1e-6), max_steps=5)
    capped_plain = eqx.filter_jit(solve)(terms, p.y0, p.data, solver=plain, max_steps=5)
    assert not bool(capped.converged) and int(capped.steps) == 5 and int(capped.linear_steps) == 0
    np.testing.assert_array_equal(np.asarray(capped.y[0]), np.asarray(capped_plain.y[0]))
    solver = RefineConfig.from_dict(RefineConfig(
        solver=skeljax.ResolvedLBFGS(1e-6, 1e-6, newton_steps=2, newton_cg_rtol=0.01, newton_cg_max_steps=40)).to_dict()).solver
    assert (solver.newton_steps, solver.newton_cg_rtol, solver.newton_cg_max_steps) == (2, 0.01, 40)
    with pytest.raises(ValueError, match="newton_cg_rtol"):
        skeljax.ResolvedLBFGS(1e-6, 1e-6, newton_cg_rtol=1.5)
    with pytest.raises(ValueError, match="newton_tol"):
        skeljax.ResolvedLBFGS(1e-6, 1e-6, newton_tol=-1.0)
    # More steps are taken only while the last one moved a joint by more than `newton_tol`: with a
    # tolerance of 1 m the second is never taken (the same result as one step, bit for bit); with
    # 0 every step that passes its test is.
    loose = _solve(terms, p.y0, p.data, skeljax.ResolvedLBFGS(1e-6, 1e-6, newton_steps=3, newton_tol=1.0))
    np.testing.assert_array_equal(np.asarray(loose.y[0]), np.asarray(finished.y[0]))
    assert int(loose.steps) == int(finished.steps) and int(loose.linear_steps) == int(finished.linear_steps)
    eager = _solve(terms, p.y0, p.data, skeljax.ResolvedLBFGS(1e-6, 1e-6, newton_steps=3, newton_tol=0.0))
    assert int(eager.linear_steps) > int(finished.linear_steps) and int(eager.steps) >= int(finished.steps)
    assert float(eager.energy_final) <= float(finished.energy_final) * (1 + 1e-12)


@pytest.mark.slow  # heavy (≥ 35 s on 2 cores): `pytest -m slow`
def test_the_newton_finish_takes_float32_lbfgs_to_the_float64_optimum(tmp_path):
    # In float32 L-BFGS stops where the energy's rounding no longer resolves its line search,
    # here 0.24 mm from the optimum; the gradient still resolves the rest, and one truncated
    # Newton step (CG on Hessian–vector products) takes it to ≈ 0.005 mm. The suite runs in
    # float64, so the float32 solves run in a subprocess.
    clip_code = "synth.corrupt(synth.demo_motion(4.0, 30, seed=3), 'moderate', seed=4).clip"
    script = f"""
import jax, numpy as np, skeljax
from skeljax import synth
assert not jax.config.jax_enable_x64
clip = {clip_code}
plain = skeljax.RefineConfig(solver=skeljax.ResolvedLBFGS(1e-6, 1e-6, newton_steps=0))
np.savez({str(tmp_path / "f32.npz")!r}, finished=skeljax.refine(clip).positions, plain=skeljax.refine(clip, plain).positions)
"""
    env = float32_env(SKELJAX_CACHE_DIR="off", SKELJAX_PROGRAM_CACHE="off")
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    from skeljax import synth

    clip = eval(clip_code)
    optimum = skeljax.refine(clip, RefineConfig(solver=GaussNewtonCG(rtol=1e-10, atol=1e-10))).positions
    out = np.load(tmp_path / "f32.npz")
    finished, plain = _max_mm(out["finished"], optimum), _max_mm(out["plain"], optimum)
    assert finished < 0.05 and plain > 0.1, (finished, plain)  # measured 0.005 and 0.24 mm
