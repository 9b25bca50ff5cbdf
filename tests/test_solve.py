"""The solver's preconditioner: Thomas factors and linear recurrences against dense references."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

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
