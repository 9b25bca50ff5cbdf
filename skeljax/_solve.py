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

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import optimistix as optx
from jaxtyping import Array, Bool, Float, Int

from ._energy import (
    AbstractTerm,
    EnergyArgs,
    Unknowns,
    _mean_bone_lengths,
    energy,
    energy_terms,
    length_term,
)
from ._trust import matmul3, matvec3

# Dense BFGS stores an n×n inverse Hessian: refuse sizes that would take gigabytes.
MAX_DENSE_UNKNOWNS = 6000


class Solution(eqx.Module):
    """Output of `solve`.

    **Fields:** `y` (joints `[frames, joints, 3]` m, the bone-length term's lengths), `bone_lengths`
    `[bones]` m, `steps` (the minimiser's, plus the Newton finish's), `converged` (bool: optimistix
    reported success), `result` (the optimistix `RESULTS` item), `energy_initial`, `energy_final`,
    `term_values` (each term's final weighted value, by name), `linear_steps` (CG iterations, all
    steps together: the structured solvers', or the Newton finish of `ResolvedLBFGS`; 0 for the
    others).
    """

    y: Unknowns
    bone_lengths: Float[Array, " bones"]
    steps: Int[Array, ""]
    converged: Bool[Array, ""]
    result: optx.RESULTS
    energy_initial: Float[Array, ""]
    energy_final: Float[Array, ""]
    term_values: dict[str, Float[Array, ""]]
    linear_steps: Int[Array, ""] | int = 0


class Preconditioner(eqx.Module):
    """`x = x0 + M⁻¹ z`: a tridiagonal temporal factor `M` per joint and coordinate, stored as its
    Thomas-algorithm factors (computed once per solve; each application is then two linear
    recurrences over the frames, `linear_recurrence`, cheaper on a CPU than
    `lax.linalg.tridiagonal_solve`, which refactors on every call: lab/preconditioner.py).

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


# The minimisers see the energy scaled to this value at the initial guess (`_normalised`).
NORMALISED_ENERGY = 1000.0


def _normalised(pargs):
    """`(k, pargs)` such that `k · _reduced_energy(w, pargs)` is `NORMALISED_ENERGY` at `w = 0`,
    `pargs`'s preconditioner scaled by `1/√k` (so the problem's curvature is unchanged); `k` and
    the preconditioner carry no derivative (the minimiser does not depend on them).

    Why: optimistix's L-BFGS and BFGS skip a curvature pair unless `sᵀy` exceeds the float's
    machine epsilon in absolute terms, and near the optimum `sᵀy ≈ 2·(the step's decrease)`. An
    energy of ≈ 0.1 (a clip in metres) then stops updating its Hessian model long before float32
    stops resolving the energy: 8.6 mm (worst joint-frame of 16 clips) from the optimum against
    1.2 mm once scaled (lab/results/line_search.md)."""
    terms, data, y0, precond = pargs
    e0 = jax.lax.stop_gradient(_reduced_energy(jnp.zeros_like(y0[0]), pargs))
    k = jnp.where(jnp.isfinite(e0) & (e0 > 0), NORMALISED_ENERGY / jnp.where(e0 > 0, e0, 1.0), 1.0)
    scaled = jax.lax.stop_gradient(eqx.tree_at(lambda p: p.scale, precond, precond.scale / jnp.sqrt(k)))
    return k, (terms, data, y0, scaled)


def _normalised_energy(w: Float[Array, "frames joints 3"], kargs) -> Float[Array, ""]:
    k, pargs = kargs
    return k * _reduced_energy(w, pargs)


def _offset_energy(dx: Float[Array, "frames joints 3"], args) -> Float[Array, ""]:
    # The energy of `x0 + dx` with the lengths eliminated (the structured solvers' objective).
    terms, data, y0 = args
    joints = y0[0] + dx
    return energy(terms, (joints, _lengths(length_term(terms), joints, data, y0[1])), data)


class _ArmijoState(eqx.Module):
    step_size: Float[Array, ""]


class ResolvedArmijo(optx.AbstractSearch):
    """optimistix's `BacktrackingArmijo`, except that it stops backtracking once the decrease it
    would test next is below the energy's floating-point rounding.

    Near the optimum a float32 energy no longer resolves the decrease that a step predicts. The
    plain search then halves the step until the step vanishes, and only then does the minimiser
    stop, where it stood: ≈ 25 evaluations at the end of every default solve, a quarter of its
    steps (lab/results/line_search.md). Here the next step is zero as soon as the next
    trial's predicted decrease, `decrease_factor · |∇f·Δ|`, is below `resolution` units in the last
    place of `f`: the minimiser then takes that zero step (accepted without a test), and its
    Cauchy test ends the solve.

    **Fields:** `decrease_factor`, `slope`, `step_init` (as `optx.BacktrackingArmijo`: the
    backtracking rate, the Armijo slope, the first trial step); `resolution` (ulps of `f`, 1.0).
    """

    decrease_factor: float = 0.5
    slope: float = 0.1
    step_init: float = 1.0
    resolution: float = 1.0

    def init(self, y, f_info_struct):
        del y, f_info_struct
        return _ArmijoState(step_size=jnp.array(self.step_init))

    def step(self, first_step, y, y_eval, f_info, f_eval_info, state):
        if not hasattr(f_info, "grad"):
            raise ValueError("ResolvedArmijo needs the gradient of the objective (a quasi-Newton or gradient solver)")
        predicted = f_info.compute_grad_dot(jax.tree.map(lambda a, b: a - b, y_eval, y))
        f, decrease = f_info.as_min(), f_eval_info.as_min() - f_info.as_min()
        # A zero step (below) re-evaluates the current point: accepted as it is, since a re-evaluation
        # need not reproduce the stored value bit for bit (measured under vmap on XLA:CPU).
        accept = first_step | (state.step_size == 0) | ((decrease <= self.slope * predicted) & (predicted <= 0))
        following = self.decrease_factor * state.step_size
        unresolved = self.decrease_factor * jnp.abs(predicted) < self.resolution * jnp.finfo(f.dtype).eps * jnp.abs(f)
        step_size = jnp.where(accept, self.step_init, jnp.where(unresolved, 0.0, following))
        return step_size, accept, optx.RESULTS.successful, _ArmijoState(step_size=step_size)


def _quiet(**kwargs) -> None:
    del kwargs


def _print_progress(**kwargs) -> None:
    for name, value in kwargs.values():
        jax.debug.print(name + ": {}", value)


class ResolvedLBFGS(optx.AbstractLBFGS):
    """`optx.LBFGS` with `ResolvedArmijo` as its line search, finished by truncated Newton steps:
    the default solver of `solve`.

    The same iteration (two-loop recursion, history `history_length`), which no longer spends
    its last ≈ 25 evaluations halving a step that the energy's rounding cannot test: 0.73× the
    steps of `optx.LBFGS` on 16 clips of 120–300 frames in float32, as close to the optimum
    (lab/results/line_search.md).

    Where the energy's rounding stops the line search, in float32 up to ≈ 1 mm from the optimum,
    the gradient still resolves the remaining step: `solve` then takes up to `newton_steps` (1)
    Newton steps (`finish`), each solving `H δ = −∇f` by conjugate gradients on exact
    Hessian–vector products to a relative residual `newton_cg_rtol` (at most
    `newton_cg_max_steps` products), each after the first only while the step before moved a
    joint by more than `newton_tol` (0.02 mm). One step takes the worst joint-frame of those 16
    clips from 1.18 to 0.028 mm of the float64 optimum, at 0.82× the warm `refine_batch`
    throughput (lab/results/newton_finish.md). `newton_steps=3` brings a clip whose untrusted
    limb ends leave the energy flat (an NTU clip: 0.17–0.32 mm apart between run modes after one
    step) to within 0.005 mm whatever program solves it (issue 36; lab/results/run_modes_newton3.md),
    but costs `search` and `tune` 1.6–1.9× (their vmapped lanes run until every lane is done).

    Arguments as `optx.LBFGS`'s, plus `resolution` (the search's, in ulps of the energy) and the
    four `newton_*` (`newton_steps=0`: plain L-BFGS, as up to 0.5.8)."""

    rtol: float
    atol: float
    norm: Callable = eqx.field(static=True)
    use_inverse: bool
    descent: optx.NewtonDescent
    search: ResolvedArmijo
    history_length: int
    verbose: Callable[..., None] = eqx.field(static=True)
    newton_steps: int = eqx.field(static=True)
    newton_cg_rtol: float
    newton_cg_max_steps: int = eqx.field(static=True)
    newton_tol: float

    def __init__(
        self,
        rtol: float,
        atol: float,
        norm: Callable = optx.max_norm,
        use_inverse: bool = True,
        history_length: int = 10,
        resolution: float = 1.0,
        verbose: bool | Callable[..., None] = False,
        newton_steps: int = 1,
        newton_cg_rtol: float = 0.03,
        newton_cg_max_steps: int = 100,
        newton_tol: float = 2e-5,
    ):
        self.rtol, self.atol, self.norm = rtol, atol, norm
        self.use_inverse, self.history_length = use_inverse, history_length
        self.descent = optx.NewtonDescent()
        self.search = ResolvedArmijo(resolution=resolution)
        self.verbose = verbose if callable(verbose) else (_print_progress if verbose else _quiet)
        if (int(newton_steps) < 0 or int(newton_cg_max_steps) < 1 or not 0.0 < float(newton_cg_rtol) < 1.0
                or not float(newton_tol) >= 0.0):
            raise ValueError(
                f"ResolvedLBFGS needs newton_steps >= 0, newton_cg_max_steps >= 1, 0 < newton_cg_rtol < 1 and "
                f"newton_tol >= 0; got newton_steps={newton_steps}, newton_cg_max_steps={newton_cg_max_steps}, "
                f"newton_cg_rtol={newton_cg_rtol}, newton_tol={newton_tol}"
            )
        self.newton_steps, self.newton_cg_rtol = int(newton_steps), float(newton_cg_rtol)
        self.newton_cg_max_steps = int(newton_cg_max_steps)
        self.newton_tol = float(newton_tol)

    @property
    def resolution(self) -> float:
        return self.search.resolution

    def finish(
        self, fn: Callable, y: Float[Array, "*shape"], args, size: Callable | None = None
    ) -> tuple[Float[Array, "*shape"], Int[Array, ""], Int[Array, ""]]:
        """Up to `newton_steps` truncated Newton steps on `fn(y, args)` from where the L-BFGS
        iteration stopped: `(y, steps taken, Hessian–vector products)`. A step is taken unless
        it raises the energy by more than 64 ulps (rounding) plus 10⁻⁴ of the decrease its
        quadratic model predicts: near the optimum the energy cannot tell steps apart, far from
        it (a solve stopped by its step cap) a Newton step can head for a saddle, and is refused.
        A refused step is halved up to three times (`NEWTON_BACKTRACK`) before it is given up:
        where an untrusted limb turns about its parent the full step overshoots (measured on an
        NTU clip: +170 ulps refused, its half taken). After the first step, another is taken
        only while the last one moved something by more than `newton_tol` (`size(step)`, metres;
        without `size` every step is taken): where the energy is flat (a limb untrusted at a
        clip's end) one step leaves up to 0.3 mm, and the next ones find the same optimum
        whatever program runs (issue 36)."""
        grad = jax.grad(fn)

        def newton_step(carry):
            i, y, f0, taken, products, _ = carry
            g, hvp = jax.linearize(lambda u: grad(u, args), y)
            delta, k = _truncated_cg(hvp, -g, self.newton_cg_rtol, self.newton_cg_max_steps)
            slack = 64.0 * jnp.finfo(f0.dtype).eps * jnp.abs(f0)
            gd = jnp.sum(g * delta)
            # The first of the step and its halvings that passes: along a bone the energy is
            # not quadratic (a joint turning about its parent), and a full step can overshoot.
            step, ok = jnp.zeros_like(delta), jnp.asarray(False)
            f_new = f0
            for t in NEWTON_BACKTRACK:
                f1 = fn(y + t * delta, args)
                passes = ~ok & jnp.isfinite(f1) & (f1 - f0 <= 1e-4 * t * gd + slack)
                step = jnp.where(passes, t * delta, step)
                f_new = jnp.where(passes, f1, f_new)
                ok = ok | passes
            y = jnp.where(ok, y + step, y)
            f0 = jnp.where(ok, f_new, f0)
            moved = ok & jnp.any(step != 0)
            again = ok & (size(step) > self.newton_tol) if size is not None else jnp.asarray(True)
            return i + 1, y, f0, taken + moved.astype(jnp.int32), products + k, again

        # One compiled step in a loop (not `newton_steps` unrolled copies: compile time), run
        # until a step moves less than `newton_tol`; under vmap, until every lane's has.
        zero = jnp.zeros((), jnp.int32)
        carry = (zero, y, fn(y, args), zero, zero, jnp.asarray(True))
        carry = jax.lax.while_loop(lambda c: (c[0] < self.newton_steps) & c[5], newton_step, carry)
        _, y, _, taken, products, _ = carry
        return y, taken, products


NEWTON_BACKTRACK = (1.0, 0.5, 0.25, 0.125)  # step fractions `ResolvedLBFGS.finish` tries


def _truncated_cg(matvec, b, rtol, max_steps):
    """Conjugate gradients for `A x = b` from `x = 0`, stopped at `|r| ≤ rtol |b|` or at a
    direction of non-positive curvature (truncated Newton: `A` need not be definite away from
    the optimum); `(x, products)`."""
    bb = jnp.sum(b * b)

    def cond(c):
        _, _, _, rr, k, ok = c
        return ok & (k < max_steps) & (rr > rtol**2 * bb)

    def body(c):
        x, r, p, rr, k, _ = c
        ap = matvec(p)
        pap = jnp.sum(p * ap)
        curved = pap > 0
        alpha = jnp.where(curved, rr / jnp.where(curved, pap, 1.0), 0.0)
        x, r = x + alpha * p, r - alpha * ap
        rr_new = jnp.sum(r * r)
        p = r + (rr_new / jnp.where(rr > 0, rr, 1.0)) * p
        return x, r, p, rr_new, k + 1, curved

    init = (jnp.zeros_like(b), b, b, bb, jnp.zeros((), jnp.int32), jnp.asarray(True))
    x, _, _, _, k, _ = jax.lax.while_loop(cond, body, init)
    return x, k


def implicit_adjoint(rtol: float = 1e-8, atol: float = 1e-8, max_steps: int = 20_000) -> optx.ImplicitAdjoint:
    """Implicit-function-theorem adjoint with matrix-free CG (the default dense solve of
    optimistix materialises the n×n Hessian: out of memory beyond a few hundred frames).

    CG stops at its tolerance; `max_steps` only bounds a solve that does not get there. Up to
    0.5.9 it was 2 000, and at λ2/λ1 = 1 000 (the edge of `skeljax search`'s default grid) the
    probes of an 82-frame NTU body ran to it in float64 and stopped the whole search; with
    10 000 they converged, at 1.3× the time of a 2 000-step failure."""
    return optx.ImplicitAdjoint(linear_solver=lx.CG(rtol=rtol, atol=atol, max_steps=max_steps))


def adjoint_tolerance(dtype) -> float:
    """`solve`'s default CG tolerance (rtol = atol) for derivatives in `dtype`: 1e-8, or 100 ulps
    of 1 where that is coarser (float32: 1.2e-5). Float32 CG does not reach 1e-8: the adjoint ran
    to its step cap and raised, so `search.tune` failed in float32 (on three 150-frame clips its
    gradients at 1e-4 … 1e-6 agree with float64's to 0.3 %)."""
    return max(1e-8, 100.0 * float(jnp.finfo(dtype).eps))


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
    - `solver`: an optimistix minimiser; default `ResolvedLBFGS(rtol=1e-6, atol=1e-6)`. Its
      tolerances apply to the preconditioned problem, whose energy is scaled to
      `NORMALISED_ENERGY` at `y0` (the structured solvers: to the joint offsets, metres). A
      `ResolvedLBFGS` that converged is finished by its Newton steps (`ResolvedLBFGS.finish`).
    - `max_steps`: step cap; never raises: `converged` is False instead (`throw=False`).
    - `adjoint`: for differentiating through the solve; default `implicit_adjoint()` at
      `adjoint_tolerance(dtype)`.

    **Returns:** a `Solution`.
    """
    solver = ResolvedLBFGS(rtol=1e-6, atol=1e-6) if solver is None else solver
    n = y0[0].size
    if isinstance(solver, optx.BFGS) and n > MAX_DENSE_UNKNOWNS:
        raise ValueError(
            f"dense BFGS needs an {n}×{n} matrix for this clip; use optx.LBFGS "
            f"(BFGS is limited to {MAX_DENSE_UNKNOWNS} unknowns, ≈ 80 frames of 25 joints)"
        )
    terms = tuple(terms)
    owner = length_term(terms)
    if adjoint is None:
        tol = adjoint_tolerance(y0[0].dtype)
        adjoint = implicit_adjoint(rtol=tol, atol=tol)
    tags = frozenset({lx.symmetric_tag, lx.positive_semidefinite_tag})
    if isinstance(solver, AbstractStructuredSolver):
        problem = jax.lax.stop_gradient(ResidualProblem.build(terms, y0, data))
        sol = optx.minimise(
            _offset_energy, solver, jnp.zeros_like(y0[0]), (terms, data, y0), options={"problem": problem},
            max_steps=max_steps, throw=False, adjoint=adjoint, tags=tags,
        )
        joints = y0[0] + sol.value
        steps, products = sol.stats["num_steps"], sol.stats.get("cg_steps", jnp.zeros((), jnp.int32))
    else:
        k, pargs = _normalised((terms, data, y0, preconditioner(terms, y0, data)))
        sol = optx.minimise(
            _normalised_energy, solver, jnp.zeros_like(y0[0]), (k, pargs),
            max_steps=max_steps, throw=False, adjoint=adjoint, tags=tags,
        )
        w, steps, products = sol.value, sol.stats["num_steps"], jnp.zeros((), jnp.int32)
        if isinstance(solver, ResolvedLBFGS) and solver.newton_steps:
            frames = data.frame_mask > 0  # the padding's moves must not decide (issue 36)

            def size(step):  # the largest joint move of a step, metres, on the clip's own frames
                return jnp.max(jnp.where(frames[:, None, None], jnp.abs(pargs[3](step)), 0.0))

            finished, taken, products = solver.finish(
                _normalised_energy, *jax.lax.stop_gradient((w, (k, pargs))), size=size)
            # Only a converged iteration is finished (one cut by its step cap may be far from a
            # minimum); derivatives stay those of the implicit adjoint at the L-BFGS point.
            converged = sol.result == optx.RESULTS.successful
            w = w + jax.lax.stop_gradient(jnp.where(converged, finished - w, 0.0))
            steps = steps + jnp.where(converged, taken, 0)
            products = jnp.where(converged, products, 0)  # a discarded finish's work is not reported
        joints = y0[0] + pargs[3](w)
    y = (joints, _lengths(owner, joints, data, y0[1]))
    bone_lengths = _mean_bone_lengths(joints, data) if owner is None else owner.bone_lengths(y[1], data)
    return Solution(
        y=y,
        bone_lengths=bone_lengths,
        steps=steps,
        converged=sol.result == optx.RESULTS.successful,
        result=sol.result,
        energy_initial=energy(terms, y0, data),
        energy_final=energy(terms, y, data),
        term_values=energy_terms(terms, y, data),
        linear_steps=products,
    )


# ---------------------------------------------------------------------------------------
# Gauss–Newton / Levenberg–Marquardt on the residuals, with a structured preconditioner


class TreePreconditioner(eqx.Module):
    """`P⁻¹ v` for the per-frame block matrix `P = D + Σ_bones S_b` (3×3 blocks): `D` the joints'
    diagonal curvatures, `S_b` a bone's spring coupling of its two joints. The bone graph is a tree,
    so eliminating leaves first factorises `P` exactly with no fill-in: cost ∝ frames·joints.

    **Fields:** `inv` `[frames, joints, 3, 3]` the inverted pivot blocks; `coupling`
    `[frames, bones, 3, 3]` `P[child, parent]`; `levels`: static `(children, parents)` bone index
    tuples per tree depth, deepest first.
    """

    inv: Float[Array, "frames joints 3 3"]
    coupling: Float[Array, "frames bones 3 3"]
    levels: tuple[tuple[tuple[int, ...], tuple[int, ...], tuple[int, ...]], ...] = eqx.field(static=True)

    @classmethod
    def factor(
        cls,
        diag: Float[Array, "frames joints 3 3"],
        springs: Float[Array, "frames bones 3 3"],
        children: tuple[int, ...],
        parents: tuple[int, ...],
    ) -> TreePreconditioner:
        """`P = diag + Σ_b springs_b ⊗ [[1, −1], [−1, 1]]` (bone `b` joins `parents[b]` to
        `children[b]`), factorised by leaves-first elimination."""
        ci, pi = jnp.asarray(children), jnp.asarray(parents)
        blocks = diag.at[:, ci].add(springs).at[:, pi].add(springs)
        coupling = -springs  # P[child, parent] (symmetric blocks: P[parent, child] = its transpose)
        levels = _tree_levels(children, parents)
        inv = jnp.zeros_like(blocks)
        for bones, kids, pars in levels:
            b, k, p = jnp.asarray(bones), jnp.asarray(kids), jnp.asarray(pars)
            ik = _inv3(blocks[:, k])
            inv = inv.at[:, k].set(ik)
            c = coupling[:, b]
            schur = matmul3(c, matmul3(ik, c), transpose=True)  # cᵀ ik c
            blocks = blocks.at[:, p].add(-schur)
        roots = sorted(set(range(diag.shape[1])) - set(children))
        r = jnp.asarray(roots)
        inv = inv.at[:, r].set(_inv3(blocks[:, r]))
        return cls(inv=inv, coupling=coupling, levels=levels + ((tuple(roots), (), ()),))

    def __call__(self, v: Float[Array, "frames joints 3"]) -> Float[Array, "frames joints 3"]:
        *tree, (roots, _, _) = self.levels
        b_vec = v
        for bones, kids, pars in tree:
            b, k, p = jnp.asarray(bones), jnp.asarray(kids), jnp.asarray(pars)
            y = matvec3(self.inv[:, k], b_vec[:, k])
            b_vec = b_vec.at[:, p].add(-matvec3(self.coupling[:, b], y, transpose=True))
        r = jnp.asarray(roots)
        x = jnp.zeros_like(v).at[:, r].set(matvec3(self.inv[:, r], b_vec[:, r]))
        for bones, kids, pars in reversed(tree):
            b, k, p = jnp.asarray(bones), jnp.asarray(kids), jnp.asarray(pars)
            rhs = b_vec[:, k] - matvec3(self.coupling[:, b], x[:, p])
            x = x.at[:, k].set(matvec3(self.inv[:, k], rhs))
        return x


def _tree_levels(children: tuple[int, ...], parents: tuple[int, ...]):
    """Bones grouped by the depth of their child joint, deepest first: `(bones, children, parents)`."""
    parent = dict(zip(children, parents))
    if len(parent) != len(children):
        raise ValueError("the bone graph must be a tree (every joint the child of at most one bone)")

    def depth(j):
        d = 0
        while j in parent:
            j, d = parent[j], d + 1
            if d > len(children):
                raise ValueError("the bone graph has a cycle")
        return d

    by_depth: dict[int, list[int]] = {}
    for b, c in enumerate(children):
        by_depth.setdefault(depth(c), []).append(b)
    return tuple(
        (tuple(bs), tuple(children[b] for b in bs), tuple(parents[b] for b in bs))
        for _, bs in sorted(by_depth.items(), reverse=True)
    )


def _inv3(a: Float[Array, "*batch 3 3"]) -> Float[Array, "*batch 3 3"]:
    """Inverse of 3×3 matrices by the adjugate (symmetric positive definite here)."""
    c00 = a[..., 1, 1] * a[..., 2, 2] - a[..., 1, 2] * a[..., 2, 1]
    c01 = a[..., 1, 2] * a[..., 2, 0] - a[..., 1, 0] * a[..., 2, 2]
    c02 = a[..., 1, 0] * a[..., 2, 1] - a[..., 1, 1] * a[..., 2, 0]
    c10 = a[..., 0, 2] * a[..., 2, 1] - a[..., 0, 1] * a[..., 2, 2]
    c11 = a[..., 0, 0] * a[..., 2, 2] - a[..., 0, 2] * a[..., 2, 0]
    c12 = a[..., 0, 1] * a[..., 2, 0] - a[..., 0, 0] * a[..., 2, 1]
    c20 = a[..., 0, 1] * a[..., 1, 2] - a[..., 0, 2] * a[..., 1, 1]
    c21 = a[..., 0, 2] * a[..., 1, 0] - a[..., 0, 0] * a[..., 1, 2]
    c22 = a[..., 0, 0] * a[..., 1, 1] - a[..., 0, 1] * a[..., 1, 0]
    det = a[..., 0, 0] * c00 + a[..., 0, 1] * c01 + a[..., 0, 2] * c02
    adj = jnp.stack([jnp.stack([c00, c10, c20], -1), jnp.stack([c01, c11, c21], -1), jnp.stack([c02, c12, c22], -1)], -2)
    return adj / det[..., None, None]


class ResidualProblem(eqx.Module):
    """What a `AbstractStructuredSolver` reads from `options["problem"]`: the energy as stacked
    residuals of the joint offsets `dx` (`x = x0 + dx`, the lengths eliminated by variable
    projection) and a structured curvature model for the preconditioner.

    **Fields:** `terms`, `data`, `y0` (as for `solve`), `fixed_diag` `[frames, joints, 3]`: the
    probed Hessian diagonal of the terms that give no `curvature` (computed once, at `y0`).
    """

    terms: tuple[AbstractTerm, ...]
    data: EnergyArgs
    y0: Unknowns
    fixed_diag: Float[Array, "frames joints 3"]

    @classmethod
    def build(cls, terms: tuple[AbstractTerm, ...], y0: Unknowns, data: EnergyArgs) -> ResidualProblem:
        fixed = jnp.zeros_like(y0[0])
        for term in terms:
            if term.curvature(y0, data) is None and term.bone_springs(y0, data) is None:
                fixed = fixed + probed_curvature(term, y0, data)
        return cls(terms=tuple(terms), data=data, y0=y0, fixed_diag=fixed)

    def unknowns(self, dx: Float[Array, "frames joints 3"]) -> Unknowns:
        joints = self.y0[0] + dx
        return joints, _lengths(length_term(self.terms), joints, self.data, self.y0[1])

    def residuals(self, dx: Float[Array, "frames joints 3"]) -> tuple[Float[Array, ...], ...]:
        """`sqrt(weight_k) r_k` for every term: `energy = Σ_k |·|²`."""
        y = self.unknowns(dx)
        return tuple(jnp.sqrt(t.weight) * t.residuals(y, self.data) for t in self.terms)

    def model(
        self, dx: Float[Array, "frames joints 3"], damping: Float[Array, ""]
    ) -> tuple[TreePreconditioner, Float[Array, "frames joints 3"]]:
        """At `x0 + dx`: the tree-factorised `P ≈ JᵀJ + Λ` (`JᵀJ`: half the Gauss–Newton Hessian
        of the energy) and the Levenberg–Marquardt damping `Λ = damping·diag(P₀)` (Marquardt's
        scaling, floored so that joints no term constrains stay invertible). Bone-length terms
        contribute spring blocks, the others their diagonal curvature (`AbstractTerm.curvature`,
        or the probed one)."""
        y = self.unknowns(dx)
        diag = self.fixed_diag
        springs = jnp.zeros((dx.shape[0], len(self.data.children), 3, 3), dx.dtype)
        for term in self.terms:
            s = term.bone_springs(y, self.data)
            if s is not None:
                springs = springs + term.weight * s
                continue
            c = term.curvature(y, self.data)
            if c is not None:
                diag = diag + term.weight * c
        diag, springs = 0.5 * diag, 0.5 * springs  # curvature() and bone_springs() are of Σ r²: 2 JᵀJ
        eye = jnp.eye(3, dtype=dx.dtype)
        ci, pi = jnp.asarray(self.data.children), jnp.asarray(self.data.parents)
        spring_diag = jnp.zeros_like(dx).at[:, ci].add(jnp.diagonal(springs, axis1=-2, axis2=-1))
        spring_diag = spring_diag.at[:, pi].add(jnp.diagonal(springs, axis1=-2, axis2=-1))
        scale = diag + spring_diag
        floor = 1e-6 * jnp.maximum(jnp.max(scale), 1e-12)
        lam = damping * jnp.maximum(scale, floor) + floor
        return TreePreconditioner.factor((diag + lam)[..., None] * eye[None, None], springs, self.data.children, self.data.parents), lam


class _GNState(eqx.Module):
    mu: Float[Array, ""]
    nu: Float[Array, ""]
    value: Float[Array, ""]
    last_step: Float[Array, ""]
    done: Bool[Array, ""]
    cg_steps: Int[Array, ""]
    rejected: Int[Array, ""]


def _dot(a, b):
    return sum(jnp.sum(x * y) for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


class AbstractStructuredSolver(optx.AbstractMinimiser):
    """A minimiser of a skeljax energy that reads the energy's residual form from
    `options["problem"]` (a `ResidualProblem`; `solve` passes it) instead of only the scalar `fn`,
    and works on the joint offsets directly (no change of variables). `fn` stays the energy, so
    optimistix's implicit adjoint differentiates the original problem."""


class GaussNewtonCG(AbstractStructuredSolver):
    """Levenberg–Marquardt on the terms' residuals with a matrix-free, tree-preconditioned CG.

    Each step linearises the stacked residuals `r(x)` (`jax.linearize`), solves
    `(JᵀJ + Λ) δ = −Jᵀr` by conjugate gradients (`JᵀJ v` by a JVP and its transpose), preconditioned
    by `TreePreconditioner` (per-frame joint blocks with the bones' spring couplings, exact on the
    bone tree), and accepts the step when the energy falls (gain ratio > 0; actual and predicted
    decreases are summed elementwise, `Σ (r₀ − r₁)(r₀ + r₁)`, so that they stay accurate in float32
    near the optimum). The damping `Λ = μ·diag` follows Nielsen's rule.

    **Fields:**

    - `rtol`, `atol`: stop when the largest accepted joint step is below `atol + rtol·max|x|`
      (metres: `atol = 1e-6` stops within ≈ 0.001 mm of a converged iteration).
    - `cg_rtol`: relative residual at which CG stops (inexact Newton); `cg_max_steps`: its cap.
    - `damping`: the initial `μ`.
    """

    rtol: float = 1e-6
    atol: float = 1e-6
    norm: Callable = eqx.field(default=optx.max_norm, static=True)
    cg_rtol: float = 1e-2
    cg_max_steps: int = 50
    damping: float = 1e-3

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        dtype = y.dtype
        return _GNState(
            mu=jnp.asarray(self.damping, dtype), nu=jnp.asarray(2.0, dtype), value=jnp.asarray(jnp.inf, dtype),
            last_step=jnp.asarray(jnp.inf, dtype), done=jnp.asarray(False), cg_steps=jnp.zeros((), jnp.int32),
            rejected=jnp.zeros((), jnp.int32),
        )

    def step(self, fn, y, args, options, state, tags):
        problem = _problem(options)
        r0, lin = jax.linearize(problem.residuals, y)
        lin_t = jax.linear_transpose(lin, y)
        g = lin_t(r0)[0]
        value = _dot(r0, r0)
        precond, lam = problem.model(y, state.mu)

        def matvec(v):
            return lin_t(lin(v))[0] + lam * v

        delta, iters = _pcg(matvec, -g, precond, self.cg_rtol, self.cg_max_steps)
        r1 = problem.residuals(y + delta)
        jd = lin(delta)
        actual = sum(jnp.sum((a - b) * (a + b)) for a, b in zip(r0, r1))  # Σ r₀² − Σ r₁²
        predicted = -sum(jnp.sum(j * (2.0 * a + j)) for j, a in zip(jd, r0))
        ratio = actual / jnp.maximum(predicted, jnp.finfo(y.dtype).tiny)
        size = jnp.max(jnp.abs(delta))
        tol = self.atol + self.rtol * jnp.max(jnp.abs(problem.y0[0] + y))
        # Near the end (a step within 10× the tolerance) the energy change is at the level of
        # float rounding: a step the model says descends is taken unless the energy rises by more
        # than it was predicted to fall, so that float32 runs on towards the step-size stop instead
        # of ending on the first unlucky rounding (on tests/test_solve.py's float32 clip: 0.081 mm
        # from the optimum instead of 0.13 mm; GN converges linearly there, ≈ 0.8 per step).
        floor = (size <= 10.0 * tol) & (predicted > 0) & (actual > -predicted)
        ok = jnp.isfinite(actual) & (((actual > 0) & (ratio > 1e-4)) | floor)
        new_y = jnp.where(ok, y + delta, y)
        shrink = jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * jnp.clip(ratio, 0.0, 1.0) - 1.0) ** 3)
        mu = jnp.where(ok, state.mu * shrink, state.mu * state.nu)
        nu = jnp.where(ok, 2.0, 2.0 * state.nu)
        small = size <= tol
        # Converged: an accepted step below tolerance, or a rejected one so small that float
        # rounding, not the model, decides the energy change.
        done = small | (~ok & (size <= 10.0 * tol)) | (predicted <= 0)
        new_state = _GNState(
            mu=mu, nu=nu, value=jnp.where(ok, value - actual, value), last_step=size, done=done,
            cg_steps=state.cg_steps + iters, rejected=state.rejected + jnp.where(ok, 0, 1),
        )
        return new_y, new_state, None

    def terminate(self, fn, y, args, options, state, tags):
        return state.done, optx.RESULTS.successful

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        return y, aux, {"cg_steps": state.cg_steps, "rejected": state.rejected}


def _problem(options) -> ResidualProblem:
    problem = options.get("problem") if options else None
    if not isinstance(problem, ResidualProblem):
        raise TypeError("a skeljax structured solver needs options={'problem': ResidualProblem}; call skeljax.solve")
    return problem


def _pcg(matvec, b, precond, rtol, max_steps):
    """Preconditioned conjugate gradients for `A x = b` from `x = 0`; stops at `|r| ≤ rtol |b|`."""
    z = precond(b)
    rz = jnp.sum(b * z)
    bnorm2 = jnp.sum(b * b)

    def cond(c):
        _, r, _, _, k = c
        return (k < max_steps) & (jnp.sum(r * r) > rtol**2 * bnorm2)

    def body(c):
        x, r, p, rz, k = c
        ap = matvec(p)
        alpha = rz / jnp.sum(p * ap)
        x = x + alpha * p
        r = r - alpha * ap
        z = precond(r)
        rz_new = jnp.sum(r * z)
        p = z + (rz_new / rz) * p
        return x, r, p, rz_new, k + 1

    x, _, _, _, k = jax.lax.while_loop(cond, body, (jnp.zeros_like(b), b, z, rz, jnp.zeros((), jnp.int32)))
    return x, k
