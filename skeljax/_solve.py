"""Minimising a composed energy with optimistix.

The problem is badly conditioned (Hessian eigenvalues ≈ 0.01 … 1e4: every length variable
couples all frames, and an acceleration penalty couples each joint's frames like an elastic
beam, worst across the gaps where unreliable joints have no data term). So the solvers work on
preconditioned offsets from the initial guess, with the lengths eliminated in closed form by the
bone-length term (`AbstractBoneLengthTerm.optimal_lengths`; no other term depends on them):

- joints: `x = x0 + M⁻¹ z` per joint and coordinate, with `M = diag(√a) + c K`, `a` the sum of
  the terms' Hessian diagonals (`AbstractTerm.curvature`, or `probed_curvature` for a term that
  does not give one), `K` the tridiagonal second-difference matrix over real frames and
  `c = √(2 Σ weight·s)` over the terms with a `temporal_stiffness` s. Then `M² ≈ diag(a) + c² K²
  ≈ H`, and `M⁻¹` is two linear recurrences over the frames on a Thomas factorisation
  computed once per solve (O(frames·joints)).

The minimiser does not depend on the change of variables, so derivatives through the solve
(implicit adjoint) are those of the original problem.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import optimistix as optx
from jaxtyping import Array, Bool, Float, Int

from ._energy import AbstractTerm, EnergyArgs, Unknowns, _mean_bone_lengths, energy, energy_terms, length_term

# Dense BFGS stores an n×n inverse Hessian: refuse sizes that would take gigabytes.
MAX_DENSE_UNKNOWNS = 6000


class Solution(eqx.Module):
    """Output of `solve`.

    **Fields:** `y` (joints `[frames, joints, 3]` m, the bone-length term's lengths), `bone_lengths`
    `[bones]` m, `steps`, `converged` (bool: optimistix reported success), `result` (the
    optimistix `RESULTS` item), `energy_initial`, `energy_final`, `term_values` (each term's
    final weighted value, by name).
    """

    y: Unknowns
    bone_lengths: Float[Array, " bones"]
    steps: Int[Array, ""]
    converged: Bool[Array, ""]
    result: optx.RESULTS
    energy_initial: Float[Array, ""]
    energy_final: Float[Array, ""]
    term_values: dict[str, Float[Array, ""]]


class Preconditioner(eqx.Module):
    """`x = x0 + M⁻¹ z`: a tridiagonal temporal factor `M` per joint and coordinate, stored as its
    Thomas-algorithm factors (computed once per solve; each application is then two linear
    recurrences over the frames, `linear_recurrence`, cheaper on a CPU than
    `lax.linalg.tridiagonal_solve`, which refactors on every call: benchmarks/preconditioner.py).

    **Fields** (`[frames, joints, 3]`, frames along axis 0): `forward` (`−l_t / d'_t`), `scale`
    (`1 / d'_t`) and `backward` (`−c'_t`), with `l_t = M[t, t−1]` and `c'_t`, `d'_t` the
    eliminated upper diagonal and pivots.
    """

    forward: Float[Array, "frames joints 3"]
    scale: Float[Array, "frames joints 3"]
    backward: Float[Array, "frames joints 3"]

    @classmethod
    def factor(
        cls, lower: Float[Array, "frames joints 3"], diag: Float[Array, "frames joints 3"], upper: Float[Array, "frames joints 3"]
    ) -> Preconditioner:
        """Thomas factors of the tridiagonal `M` (diagonally dominant here: no pivoting needed)."""

        def sweep(c_prev, x):
            lo, d, up = x
            pivot = d - lo * c_prev
            c = up / pivot
            return c, (c, pivot)

        _, (c, pivot) = jax.lax.scan(sweep, jnp.zeros(diag.shape[1:], diag.dtype), (lower, diag, upper))
        return cls(forward=-lower / pivot, scale=1.0 / pivot, backward=-c)

    def __call__(self, z: Float[Array, "frames joints 3"]) -> Float[Array, "frames joints 3"]:
        # Forward: v_t = (z_t − l_t v_{t−1}) / d'_t; backward: dx_t = v_t − c'_t dx_{t+1}.
        v = linear_recurrence(self.forward, z * self.scale)
        return linear_recurrence(self.backward, v, reverse=True)


def linear_recurrence(
    a: Float[Array, "frames ..."], b: Float[Array, "frames ..."], reverse: bool = False
) -> Float[Array, "frames ..."]:
    """`y_t = a_t y_{t−1} + b_t` with `y_{−1} = 0` (`reverse`: `y_t = a_t y_{t+1} + b_t`), one
    `lax.scan` over the frames (a chunked variant with ≈ 3√frames sequential steps measured
    3–8× slower on this CPU at 320–54 000 frames)."""

    def step(y, x):
        at, bt = x
        y = at * y + bt
        return y, y

    return jax.lax.scan(step, jnp.zeros(a.shape[1:], a.dtype), (a, b), reverse=reverse)[1]


def _depth_parity(data: EnergyArgs, n_joints: int) -> list[int]:
    depth = [0] * n_joints
    parent = {c: p for p, c in zip(data.parents, data.children)}
    for j in range(n_joints):
        k, d = j, 0
        while k in parent:
            k, d = parent[k], d + 1
        depth[j] = d % 2
    return depth


def probed_curvature(term: AbstractTerm, y: Unknowns, data: EnergyArgs, period: int = 3) -> Float[Array, "frames joints 3"]:
    """The Hessian diagonal of `term.energy` in the joints (weight included), by coloured probing.

    Joint-frame coordinates are coloured by (frame mod `period`, depth parity of the joint in the
    bone tree, coordinate): 6·`period` Hessian-vector products, each with the indicator of one
    colour. The result is exact for terms that couple only frames fewer than `period` apart,
    joints adjacent in the tree and a joint with itself; otherwise each entry also sums the
    couplings to same-coloured unknowns (its magnitude is used).
    """
    joints, lengths = y
    n_frames, n_joints, _ = joints.shape
    parity = jnp.asarray(_depth_parity(data, n_joints))
    t = jnp.arange(n_frames) % period

    def f(x):
        return term.energy((x, lengths), data)

    def hvp(v):
        return jax.jvp(jax.grad(f), (joints,), (v,))[1]

    diag = jnp.zeros_like(joints)
    for c in range(period):
        for p in range(2):
            for k in range(3):
                mask = ((t == c)[:, None, None] & (parity == p)[None, :, None] & (jnp.arange(3) == k)[None, None, :])
                v = mask.astype(joints.dtype)
                diag = diag + v * hvp(v)
    return jnp.abs(diag)


def preconditioner(terms: tuple[AbstractTerm, ...], y0: Unknowns, data: EnergyArgs) -> Preconditioner:
    """The change of variables described in the module docstring."""
    joints = y0[0]
    diag_x = jnp.zeros_like(joints)
    stiffness = jnp.zeros((), joints.dtype)
    for term in terms:
        s = term.temporal_stiffness(data)
        if s is not None:
            stiffness = stiffness + term.weight * s
            continue
        curv = term.curvature(y0, data)
        diag_x = diag_x + (probed_curvature(term, y0, data) if curv is None else term.weight * curv)
    m = data.frame_mask
    c = jnp.sqrt(2.0 * stiffness)
    pair = m[1:] * m[:-1]
    off = -c * pair
    neighbours = jnp.zeros_like(m).at[1:].add(pair).at[:-1].add(pair)
    d = jnp.sqrt(jnp.maximum(diag_x, 1e-12)) + (c * neighbours)[:, None, None]
    d = jnp.where(m[:, None, None] > 0, d, 1.0)
    zero = jnp.zeros((1,), d.dtype)
    lower = jnp.broadcast_to(jnp.concatenate([zero, off])[:, None, None], d.shape)
    upper = jnp.broadcast_to(jnp.concatenate([off, zero])[:, None, None], d.shape)
    return Preconditioner.factor(lower, d, upper)


def initial_unknowns(terms: tuple[AbstractTerm, ...], joints: Float[Array, "frames joints 3"], data: EnergyArgs) -> Unknowns:
    """`(joints, lengths)` with the bone-length term's starting lengths (none without one)."""
    owner = length_term(terms)
    lengths = jnp.zeros((0,), joints.dtype) if owner is None else owner.initial_lengths(data).astype(joints.dtype)
    return joints, lengths


def _lengths(owner, joints, data, like):
    return like if owner is None else owner.optimal_lengths(joints, data)


def _reduced_energy(zx: Float[Array, "frames joints 3"], pargs) -> Float[Array, ""]:
    # Variable projection: the lengths are eliminated in closed form, which removes the stiff
    # coupling between every frame and the shared lengths from the problem the solver sees.
    terms, data, y0, precond = pargs
    joints = y0[0] + precond(zx)
    return energy(terms, (joints, _lengths(length_term(terms), joints, data, y0[1])), data)


def implicit_adjoint(rtol: float = 1e-8, atol: float = 1e-8, max_steps: int = 2000) -> optx.ImplicitAdjoint:
    """Implicit-function-theorem adjoint with matrix-free CG (the default dense solve of
    optimistix materialises the n×n Hessian: out of memory beyond a few hundred frames)."""
    return optx.ImplicitAdjoint(linear_solver=lx.CG(rtol=rtol, atol=atol, max_steps=max_steps))


def solve(
    terms: tuple[AbstractTerm, ...],
    y0: Unknowns,
    data: EnergyArgs,
    *,
    solver: optx.AbstractMinimiser | None = None,
    max_steps: int = 3000,
    adjoint: optx.AbstractAdjoint | None = None,
) -> Solution:
    """Minimise `energy(terms, y, data)` from `y0` (paper eq. 9, "a quasi-Newton solver").

    **Arguments:**

    - `terms`: the energy's terms (at most one `AbstractBoneLengthTerm`).
    - `y0`: initial joints `[frames, joints, 3]` and lengths (metres; `initial_unknowns`).
    - `data`: `EnergyArgs`.
    - `solver`: an optimistix minimiser; default `optx.LBFGS(rtol=1e-6, atol=1e-6)`. Its
      tolerances apply to the preconditioned problem.
    - `max_steps`: step cap; never raises: `converged` is False instead (`throw=False`).
    - `adjoint`: for differentiating through the solve; default `implicit_adjoint()`.

    **Returns:** a `Solution`.
    """
    solver = optx.LBFGS(rtol=1e-6, atol=1e-6) if solver is None else solver
    n = y0[0].size
    if isinstance(solver, optx.BFGS) and n > MAX_DENSE_UNKNOWNS:
        raise ValueError(
            f"dense BFGS needs an {n}×{n} matrix for this clip; use optx.LBFGS "
            f"(BFGS is limited to {MAX_DENSE_UNKNOWNS} unknowns, ≈ 80 frames of 25 joints)"
        )
    terms = tuple(terms)
    owner = length_term(terms)
    precond = jax.lax.stop_gradient(preconditioner(terms, y0, data))
    sol = optx.minimise(
        _reduced_energy,
        solver,
        jnp.zeros_like(y0[0]),
        (terms, data, y0, precond),
        max_steps=max_steps,
        throw=False,
        adjoint=implicit_adjoint() if adjoint is None else adjoint,
        tags=frozenset({lx.symmetric_tag, lx.positive_semidefinite_tag}),
    )
    joints = y0[0] + precond(sol.value)
    y = (joints, _lengths(owner, joints, data, y0[1]))
    bone_lengths = _mean_bone_lengths(joints, data) if owner is None else owner.bone_lengths(y[1], data)
    return Solution(
        y=y,
        bone_lengths=bone_lengths,
        steps=sol.stats["num_steps"],
        converged=sol.result == optx.RESULTS.successful,
        result=sol.result,
        energy_initial=energy(terms, y0, data),
        energy_final=energy(terms, y, data),
        term_values=energy_terms(terms, y, data),
    )
