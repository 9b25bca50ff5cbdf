"""Solvers for the stream's fixed-lag window problem (`skeljax.Stream`).

The window problem is small (`window` frames × joints × 3 unknowns, the lengths held) and is
warm-started from the previous window's solution, so a few Newton-like steps reach what L-BFGS
needs a dozen and more for. Its Gauss–Newton Hessian, as the terms expose it
(`AbstractTerm.curvature`: a diagonal; `bone_springs`: per-bone 3×3 couplings of a bone's two
joints in one frame; `temporal_stiffness`: a second-difference penalty over the frames), is
block-structured: per joint, a dense `3·frames` block (its frames coupled in time), and between
the two joints of a bone a block-diagonal coupling (per frame, the spring `S_b`). The bones form
a tree, so eliminating the joints leaves first (`JointTreeFactor`) is an exact factorisation with
no fill-in outside the joints' own blocks: one batched `3F × 3F` inverse per tree level.

`WindowGaussNewton` takes a fixed number of Levenberg–Marquardt steps with that direct solve (no
convergence-checked loop: on a CPU the count of small operations, not their arithmetic, sets the
latency); `WindowLBFGS` is `skeljax.solve`'s preconditioned L-BFGS with a step cap (the stream's
solver before).
"""

from __future__ import annotations

import abc
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Bool, Float, Int

from ._energy import (
    AbstractBoneLengthTerm,
    AbstractTerm,
    EnergyArgs,
    Unknowns,
    bone_incidence,
    energy,
    length_term,
)
from ._solve import _lengths, _tree_levels, probed_curvature, solve


class WindowSolution(eqx.Module):
    """A window solve's outcome: `joints` `[frames, joints, 3]` m, `steps` taken, `converged`."""

    joints: Float[Array, "frames joints 3"]
    steps: Int[Array, ""]
    converged: Bool[Array, ""]


class AbstractWindowSolver(eqx.Module):
    """How a `Stream` minimises the energy of its window (`StreamOptions.solver`)."""

    default_steps: ClassVar[int] = 15

    def for_config(self, config) -> AbstractWindowSolver:
        """This solver with what it leaves to the `RefineConfig` filled in (itself by default)."""
        return self

    @abc.abstractmethod
    def __call__(self, terms: tuple[AbstractTerm, ...], y0: Unknowns, data: EnergyArgs, max_steps: int) -> WindowSolution:
        """Minimise `energy(terms, y, data)` from `y0` (joints `[frames, joints, 3]` m, lengths)
        with at most `max_steps` steps."""


class WindowLBFGS(AbstractWindowSolver):
    """`skeljax.solve` with an optimistix `solver` (`None`: the configuration's, by default the
    preconditioned L-BFGS), stopped at `max_steps`: the stream's solver before
    `WindowGaussNewton`."""

    solver: optx.AbstractMinimiser | None = None
    default_steps: ClassVar[int] = 15

    def for_config(self, config):
        return self if self.solver is not None else WindowLBFGS(solver=config.solver)

    def __call__(self, terms, y0, data, max_steps):
        sol = solve(terms, y0, data, solver=self.solver, max_steps=max_steps)
        return WindowSolution(joints=sol.y[0], steps=sol.steps, converged=sol.converged)


class JointTreeFactor(eqx.Module):
    """`H⁻¹ v` for a symmetric positive definite `H` with one dense `3F × 3F` block per joint
    (`F` frames; entry `(f, a), (g, b)`: frame f coordinate a against frame g coordinate b) and,
    between the child and the parent joint of every bone, `−S_b` on the frame diagonal. The bone
    graph is a tree: leaves-first elimination is exact (no fill-in), one batched inverse per level.

    **Fields:** `inv` `[joints, 3F, 3F]` the inverted pivot blocks; `springs` `[bones, frames, 3, 3]`;
    `levels`: static `(bones, children, parents)` per tree depth, deepest first, then the roots.
    """

    inv: Float[Array, "joints n n"]
    springs: Float[Array, "bones frames 3 3"]
    levels: tuple[tuple[tuple[int, ...], tuple[int, ...], tuple[int, ...]], ...] = eqx.field(static=True)

    @classmethod
    def factor(
        cls,
        blocks: Float[Array, "joints frames 3 frames 3"],
        springs: Float[Array, "bones frames 3 3"],
        children: tuple[int, ...],
        parents: tuple[int, ...],
    ) -> JointTreeFactor:
        """Factorise `H` given its joint `blocks` (the springs already added to both ends) and
        the bones' `springs`."""
        j, f = blocks.shape[:2]
        n = 3 * f
        levels = _tree_levels(children, parents)
        a = blocks.reshape(j, n, n)
        inv = jnp.zeros_like(a)
        for bones, kids, pars in levels:
            b, k, p = jnp.asarray(bones), jnp.asarray(kids), jnp.asarray(pars)
            ik = jnp.linalg.inv(a[k])
            inv = inv.at[k].set(ik)
            s = springs[b]
            schur = jnp.einsum("ifac,ifcge,iged->ifagd", s, ik.reshape(-1, f, 3, f, 3), s)
            a = a.at[p].add(-schur.reshape(-1, n, n))
        roots = tuple(sorted(set(range(j)) - set(children)))
        r = jnp.asarray(roots)
        inv = inv.at[r].set(jnp.linalg.inv(a[r]))
        return cls(inv=inv, springs=springs, levels=levels + ((roots, (), ()),))

    def __call__(self, v: Float[Array, "frames joints 3"]) -> Float[Array, "frames joints 3"]:
        *tree, (roots, _, _) = self.levels
        f = v.shape[0]
        b_vec = jnp.transpose(v, (1, 0, 2))  # [joints, frames, 3]
        ys = []
        for bones, kids, pars in tree:
            b, k, p = jnp.asarray(bones), jnp.asarray(kids), jnp.asarray(pars)
            y = jnp.einsum("imn,in->im", self.inv[k], b_vec[k].reshape(len(kids), -1)).reshape(-1, f, 3)
            ys.append(y)
            b_vec = b_vec.at[p].add(jnp.einsum("ifab,ifb->ifa", self.springs[b], y))
        r = jnp.asarray(roots)
        xr = jnp.einsum("imn,in->im", self.inv[r], b_vec[r].reshape(len(roots), -1)).reshape(-1, f, 3)
        x = jnp.zeros_like(b_vec).at[r].set(xr)
        for bones, kids, pars in reversed(tree):
            b, k, p = jnp.asarray(bones), jnp.asarray(kids), jnp.asarray(pars)
            rhs = b_vec[k] + jnp.einsum("ifab,ifb->ifa", self.springs[b], x[p])
            x = x.at[k].set(jnp.einsum("imn,in->im", self.inv[k], rhs.reshape(len(kids), -1)).reshape(-1, f, 3))
        return jnp.transpose(x, (1, 0, 2))


def _second_difference_hessian(data: EnergyArgs, n_frames: int, dtype) -> Float[Array, "frames frames"]:
    """`Dᵀ diag(m₃) D` for the second differences `D` over the frame triples that are all real
    (`EnergyArgs.triple_mask`): the Hessian of `½ Σ_t m₃ |x(t+1) − 2x(t) + x(t−1)|²` in one
    coordinate of one joint."""
    if n_frames < 3:
        return jnp.zeros((n_frames, n_frames), dtype)
    d = jnp.asarray(_second_difference_matrix(n_frames), dtype)
    return jnp.einsum("tf,t,tg->fg", d, data.triple_mask().astype(dtype), d)


def _second_difference_matrix(n_frames: int) -> np.ndarray:
    """`D` `[frames − 2, frames]`: `(Dx)_t = x_{t+2} − 2x_{t+1} + x_t`."""
    eye = np.eye(n_frames)
    return eye[2:] - 2.0 * eye[1:-1] + eye[:-2]


def newton_springs(term: AbstractBoneLengthTerm, y: Unknowns, data: EnergyArgs) -> Float[Array, "frames bones 3 3"]:
    """The 3×3 spring blocks of a bone-length term's Hessian (`weight` excluded) with the
    tangential part that Gauss–Newton drops where it is positive: residual `r = |d| − l` gives
    `2 (n nᵀ + max(r, 0)/|d| (I − n nᵀ))` per real frame (a stretched bone resists turning; a
    compressed one would make it indefinite and keeps the Gauss–Newton block)."""
    d = data.bone_vectors(y[0])
    norm = jnp.sqrt(jnp.sum(d * d, axis=-1) + 1e-12)
    n = d / norm[..., None]
    r = norm - term.bone_lengths(y[1], data)[None, :]
    nn = n[..., :, None] * n[..., None, :]
    tangential = (jnp.maximum(r, 0.0) / norm)[..., None, None] * (jnp.eye(3, dtype=d.dtype)[None, None] - nn)
    return 2.0 * data.frame_mask[:, None, None, None] * (nn + tangential)


def _temporal_coefficient(terms: tuple[AbstractTerm, ...], data: EnergyArgs, dtype) -> Float[Array, ""]:
    """`Σ 2·weight·s` over the terms with a `temporal_stiffness` `s`."""
    coefficient = jnp.zeros((), dtype)
    for term in terms:
        s = term.temporal_stiffness(data)
        if s is not None:
            coefficient = coefficient + 2.0 * term.weight * s
    return coefficient


def temporal_model(terms: tuple[AbstractTerm, ...], data: EnergyArgs, n_frames: int, dtype) -> Float[Array, "frames frames"]:
    """The temporal part of `gauss_newton_model` (`temporal_stiffness`: `2·weight·s·Dᵀ diag(m₃) D`,
    `[frames, frames]`, shared by every joint and coordinate); it does not depend on the joints."""
    return _temporal_coefficient(terms, data, dtype) * _second_difference_hessian(data, n_frames, dtype)


def temporal_eigen(
    terms: tuple[AbstractTerm, ...], data: EnergyArgs, n_frames: int, dtype
) -> tuple[Float[Array, "frames frames"], Float[Array, " frames"], Float[Array, "frames frames"]]:
    """`temporal_model` and its eigendecomposition (eigenvalues clipped at 0, eigenvectors as
    columns). Every term shares `Dᵀ diag(m₃) D`, so the eigenvectors are that matrix's; once every
    frame of the window is real it is a constant, decomposed when the program is traced, and
    `eigh` runs only while the window fills or spans a gap (≈ 0.13 ms of a stream frame)."""
    coefficient = _temporal_coefficient(terms, data, dtype)
    if n_frames < 3:
        zero = jnp.zeros((n_frames, n_frames), dtype)
        return zero, jnp.zeros((n_frames,), dtype), jnp.eye(n_frames, dtype=dtype)
    d = _second_difference_matrix(n_frames)
    full_matrix = d.T @ d
    full_values, full_vectors = np.linalg.eigh(full_matrix)

    def full():
        return (jnp.asarray(full_matrix, dtype), jnp.asarray(full_values, dtype), jnp.asarray(full_vectors, dtype))

    def general():
        matrix = _second_difference_hessian(data, n_frames, dtype)
        values, vectors = jnp.linalg.eigh(matrix)
        return matrix, values, vectors

    matrix, values, vectors = jax.lax.cond(jnp.all(data.frame_mask > 0), full, general)
    return coefficient * matrix, jnp.maximum(coefficient * values, 0.0), vectors


def local_model(
    terms: tuple[AbstractTerm, ...], y: Unknowns, data: EnergyArgs
) -> tuple[Float[Array, "frames joints 3"], Float[Array, "frames bones 3 3"]]:
    """The joint-dependent parts of `gauss_newton_model`: the diagonal `[frames, joints, 3]`
    (terms' `curvature`, or the probed one) and the bone springs `[frames, bones, 3, 3]`
    (`bone_springs`); the terms with a `temporal_stiffness` are left to `temporal_model`."""
    joints = y[0]
    f, dtype = joints.shape[0], joints.dtype
    diag = jnp.zeros_like(joints)
    springs = jnp.zeros((f, len(data.children), 3, 3), dtype)
    for term in terms:
        if term.temporal_stiffness(data) is not None:
            continue
        sp = newton_springs(term, y, data) if isinstance(term, AbstractBoneLengthTerm) else term.bone_springs(y, data)
        if sp is not None:
            springs = springs + term.weight * sp
            continue
        c = term.curvature(y, data)
        diag = diag + (probed_curvature(term, y, data) if c is None else term.weight * c)
    return diag, springs


def gauss_newton_model(
    terms: tuple[AbstractTerm, ...], y: Unknowns, data: EnergyArgs
) -> tuple[Float[Array, "frames joints 3"], Float[Array, "frames bones 3 3"], Float[Array, "frames frames"]]:
    """The Gauss–Newton Hessian of `energy(terms, ·, data)` in the joints at `y`, in parts: the
    diagonal `[frames, joints, 3]` (terms' `curvature`, or the probed one), the bone springs
    `[frames, bones, 3, 3]` (`bone_springs`) and the temporal matrix `[frames, frames]` shared by
    every joint and coordinate (`temporal_stiffness`: `2·weight·s·Dᵀ diag(m₃) D`)."""
    diag, springs = local_model(terms, y, data)
    return diag, springs, temporal_model(terms, data, y[0].shape[0], y[0].dtype)


class WindowGaussNewton(AbstractWindowSolver):
    """A fixed number (`max_steps`) of Levenberg–Marquardt steps on the window, each a direct
    solve `(H + Λ) δ = −∇E` with `H` the Gauss–Newton Hessian of `gauss_newton_model` (exact for
    the quadratic terms; the robust losses by their IRLS reweighting; the bone-length terms by
    their springs) factorised along the bone tree (`JointTreeFactor`). A step is taken when the
    energy falls; otherwise the damping grows and the next step retries (Nielsen's rule).

    **Fields:** `damping`: the initial `μ` of `Λ = μ·diag(H) + floor`; `atol`: `converged` when
    the last proposed step moves no joint by more than this (metres).
    """

    damping: float = 1e-4
    atol: float = 1e-4
    default_steps: ClassVar[int] = 3

    def __call__(self, terms, y0, data, max_steps):
        owner = length_term(terms)
        x0 = y0[0]
        dtype = x0.dtype
        f = x0.shape[0]
        real = data.frame_mask[:, None, None] > 0

        def value(x):
            return energy(terms, (x, _lengths(owner, x, data, y0[1])), data)

        value_and_grad = jax.value_and_grad(value)
        eye3 = jnp.eye(3, dtype=dtype)
        eye_f = jnp.eye(f, dtype=dtype)
        ci, pi = jnp.asarray(data.children), jnp.asarray(data.parents)

        def step(carry, _):
            x, e, mu, _moved = carry
            e, g = value_and_grad(x)
            diag, springs, temporal = gauss_newton_model(terms, (x, _lengths(owner, x, data, y0[1])), data)
            spring_diag = jnp.diagonal(springs, axis1=-2, axis2=-1)
            scale = diag + jnp.diagonal(temporal)[:, None, None] + jnp.zeros_like(x).at[:, ci].add(spring_diag).at[:, pi].add(spring_diag)
            floor = 1e-6 * jnp.maximum(jnp.max(scale), jnp.finfo(dtype).tiny)
            # Padding frames carry no term: an identity there keeps every block invertible.
            lam = jnp.where(real, mu * scale + floor, 1.0)
            per_frame = (diag + lam)[..., None] * eye3[None, None]  # [frames, joints, 3, 3]
            per_frame = per_frame.at[:, ci].add(springs).at[:, pi].add(springs)
            blocks = jnp.einsum("fjab,fg->jfagb", per_frame, eye_f) + jnp.einsum("fg,ab->fagb", temporal, eye3)[None]
            factor = JointTreeFactor.factor(blocks, jnp.transpose(springs, (1, 0, 2, 3)), data.children, data.parents)
            delta = jnp.where(real, factor(-g), 0.0)
            e_new = value(x + delta)
            ok = jnp.isfinite(e_new) & (e_new < e)
            x = jnp.where(ok, x + delta, x)
            mu = jnp.where(ok, mu / 3.0, mu * 4.0)
            moved = jnp.max(jnp.abs(delta))  # the proposed step: small once converged
            return (x, jnp.where(ok, e_new, e), mu, moved), None

        init = (x0, jnp.asarray(jnp.inf, dtype), jnp.asarray(self.damping, dtype), jnp.asarray(jnp.inf, dtype))
        (x, _, _, moved), _ = jax.lax.scan(step, init, None, length=max_steps)
        return WindowSolution(joints=x, steps=jnp.asarray(max_steps, jnp.int32), converged=moved <= self.atol)


class WindowGaussNewtonCG(AbstractWindowSolver):
    """`WindowGaussNewton` with the linear system solved inexactly: `cg_steps` conjugate-gradient
    iterations on the explicit model `H + Λ` (a diagonal, the bone springs and the temporal
    matrix: a handful of array operations per product, no differentiation), preconditioned per
    joint and coordinate by `(c + K)⁻¹` (`K` the temporal matrix, shared by all joints, by its
    eigendecomposition; `c` the joint-coordinate's mean diagonal over the real frames).

    The temporal matrix and its eigendecomposition do not depend on the joints: they are formed
    once per solve (`temporal_eigen`: a constant once every frame is real). Each trial point's
    energy and gradient are evaluated together, so that an accepted step's gradient is the next
    step's.

    **Fields:** `damping`, `atol` as `WindowGaussNewton`; `cg_steps` (static).
    """

    damping: float = 1e-4
    atol: float = 1e-4
    cg_steps: int = eqx.field(default=8, static=True)
    default_steps: ClassVar[int] = 3

    def __call__(self, terms, y0, data, max_steps):
        owner = length_term(terms)
        x0 = y0[0]
        dtype = x0.dtype
        tiny = jnp.finfo(dtype).tiny
        real = data.frame_mask[:, None, None] > 0
        n_real = jnp.maximum(jnp.sum(data.frame_mask), 1.0)

        def value(x):
            return energy(terms, (x, _lengths(owner, x, data, y0[1])), data)

        value_and_grad = jax.value_and_grad(value)
        # The bones' incidence [bones, joints] (+1 at the child, −1 at the parent): the springs'
        # gathers and scatters as matrix products, which XLA:CPU runs faster than indexing.
        incidence = bone_incidence(data.children, data.parents, x0.shape[1])
        incidence, ends = jnp.asarray(incidence, dtype), jnp.asarray(incidence**2, dtype)
        temporal, mu_k, vecs = temporal_eigen(terms, data, x0.shape[0], dtype)
        temporal_diag = jnp.diagonal(temporal)[:, None, None]
        mu_k = mu_k[:, None, None]

        def step(carry, _):
            x, e, g, mu, _moved = carry
            diag, springs = local_model(terms, (x, _lengths(owner, x, data, y0[1])), data)
            spring_diag = jnp.einsum("bj,fba->fja", ends, jnp.diagonal(springs, axis1=-2, axis2=-1))
            scale = diag + temporal_diag + spring_diag
            floor = 1e-6 * jnp.maximum(jnp.max(scale), tiny)
            d = diag + jnp.where(real, mu * scale + floor, 1.0)

            def matvec(v):
                sd = jnp.einsum("fbij,fbj->fbi", springs, jnp.einsum("bj,fjc->fbc", incidence, v))
                return d * v + jnp.einsum("fg,gjc->fjc", temporal, v) + jnp.einsum("bj,fbc->fjc", incidence, sd)

            c = jnp.sum(jnp.where(real, d + spring_diag, 0.0), axis=0) / n_real  # [joints, 3]
            inv_eig = 1.0 / (c[None] + mu_k)  # [modes, joints, 3]

            def precond(r):
                return jnp.einsum("fm,mjc->fjc", vecs, inv_eig * jnp.einsum("fm,fjc->mjc", vecs, r))

            b = jnp.where(real, -g, 0.0)
            delta = jnp.zeros_like(b)
            r = b
            z = precond(r)
            p = z
            rz = jnp.sum(r * z)
            for _ in range(self.cg_steps):
                ap = matvec(p)
                alpha = rz / jnp.maximum(jnp.sum(p * ap), tiny)
                delta = delta + alpha * p
                r = r - alpha * ap
                z = precond(r)
                rz_new = jnp.sum(r * z)
                p = z + (rz_new / jnp.maximum(rz, tiny)) * p
                rz = rz_new
            delta = jnp.where(real, delta, 0.0)
            e_new, g_new = value_and_grad(x + delta)
            ok = jnp.isfinite(e_new) & (e_new < e)
            x = jnp.where(ok, x + delta, x)
            e = jnp.where(ok, e_new, e)
            g = jnp.where(ok, g_new, g)
            mu = jnp.where(ok, mu / 3.0, mu * 4.0)
            return (x, e, g, mu, jnp.max(jnp.abs(delta))), None  # the proposed step: small once converged

        e0, g0 = value_and_grad(x0)
        init = (x0, e0, g0, jnp.asarray(self.damping, dtype), jnp.asarray(jnp.inf, dtype))
        (x, _, _, _, moved), _ = jax.lax.scan(step, init, None, length=max_steps)
        return WindowSolution(joints=x, steps=jnp.asarray(max_steps, jnp.int32), converged=moved <= self.atol)
