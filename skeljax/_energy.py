"""The refinement energy as a composition of terms (paper eq. 9–11, and variants).

Every term is a weighted sum of squares, `E_k = weight_k · Σ r_k²`, of residuals `r_k(y, data)`
(`AbstractTerm.residuals`), with `y = (joints, lengths)` the unknowns and `data` an `EnergyArgs`
holding what trust detection and prediction produced. The energy is `Σ_k E_k`: the paper's
`λ1·E1 + λ2·E2` is `ObservationTerm(λ1) + PredictionTerm(λ1) + SymmetricBoneLengthTerm(λ2)`.

Residuals carry a trailing *block* axis (3 for a joint's position error, 1 for a length error), so
that robust losses (`Huber`, `Cauchy`, `GemanMcClure`) wrap any term by the square-rooted robust
residual `r · sqrt(ρ(|r|²) / |r|²)`, per block.

A term may say how it is cheaply preconditioned (`curvature`: the diagonal of its Gauss–Newton
Hessian in the joints; `temporal_stiffness`: for a second-difference penalty); the solver
estimates what a term does not say (`skeljax._solve`). Lengths are owned by at most one
`AbstractBoneLengthTerm`, which minimises itself over them in closed form (variable projection):
no other term may depend on `y[1]`.
"""

from __future__ import annotations

import abc
import dataclasses
import functools
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from ._trust import safe_norm, scale_last, sum_squares

Unknowns = tuple[Float[Array, "frames joints 3"], Float[Array, " lengths"]]


@functools.cache
def bone_incidence(children: tuple[int, ...], parents: tuple[int, ...], n_joints: int) -> np.ndarray:
    """`[bones, joints]`: +1 at each bone's child joint, −1 at its parent (float64; exact in any
    float dtype, so a product with it is exactly `v_child − v_parent`)."""
    incidence = np.zeros((len(children), n_joints))
    incidence[np.arange(len(children)), np.asarray(children, int)] += 1.0
    incidence[np.arange(len(children)), np.asarray(parents, int)] -= 1.0
    incidence.flags.writeable = False
    return incidence


def _scalar(x) -> Array:
    return jnp.asarray(x, dtype=jnp.result_type(float))


class EnergyArgs(eqx.Module):
    """Everything a term may read besides the unknowns (the `args` of `optimistix.minimise`).

    **Fields** (`[frames, joints]`-shaped unless stated; metres):

    - `observed`: `[frames, joints, 3]` observations `v` (0 where missing).
    - `obs_weight`: weight `w` of the observation term (eq. 10, 13).
    - `predicted`: `[frames, joints, 3]` predictions `p` (eq. 8).
    - `pred_weight`: weight `u` of the prediction term (eq. 10, 12).
    - `anchor`: `[frames, joints, 3]` the initial guess (the damping term pulls towards it).
    - `frame_mask`: `[frames]` 1 for real frames, 0 for padding.
    - `valid`: bool, the joint-frame holds a finite observation; `reliable`: bool, trusted (Sec. 4.3).
    - `reference_lengths`: `[groups]` eq. 1–5 estimates.
    - `fps`: frames per second (scalar).
    - `parents`, `children`, `group`: bone index tuples (static); `n_groups`.
    - `joint_names`, `symmetric_joints`: the topology's joint names and its symmetric pairs as
      `(left, right)` joint indices (static; empty when unknown): what anatomical terms
      (`skeljax._anatomy`) read to find hinges and the torso.
    """

    observed: Float[Array, "frames joints 3"]
    obs_weight: Float[Array, "frames joints"]
    predicted: Float[Array, "frames joints 3"]
    pred_weight: Float[Array, "frames joints"]
    anchor: Float[Array, "frames joints 3"]
    frame_mask: Float[Array, " frames"]
    valid: Bool[Array, "frames joints"]
    reliable: Bool[Array, "frames joints"]
    reference_lengths: Float[Array, " groups"]
    fps: Float[Array, ""]
    parents: tuple[int, ...] = eqx.field(static=True)
    children: tuple[int, ...] = eqx.field(static=True)
    group: tuple[int, ...] = eqx.field(static=True)
    joint_names: tuple[str, ...] = eqx.field(static=True, default=())
    symmetric_joints: tuple[tuple[int, int], ...] = eqx.field(static=True, default=())

    @property
    def n_groups(self) -> int:
        return max(self.group) + 1

    def bone_vectors(self, joints: Float[Array, "frames joints 3"]) -> Float[Array, "frames bones 3"]:
        """`v_child − v_parent` for every bone, as a product with the bones' incidence matrix: on
        XLA:CPU that and its transpose (the gradient) run 2–3× faster than indexing and the
        scatter-add that indexing's gradient is (`lab/energy_speed.py`)."""
        incidence = bone_incidence(self.children, self.parents, joints.shape[-2])
        return jnp.einsum("bj,...jc->...bc", jnp.asarray(incidence, joints.dtype), joints)

    def triple_mask(self) -> Float[Array, " triples"]:
        """1 where frames t−1, t, t+1 are all real (for second differences)."""
        m = self.frame_mask
        return m[2:] * m[1:-1] * m[:-2]


class AbstractTerm(eqx.Module):
    """One term of the energy: `weight · Σ residuals(y, data)²`.

    Subclasses hold their own parameters as fields; `weight` is an array leaf (grids `vmap` it,
    `search.tune` differentiates it) and `name` (static) addresses it: in `RefineConfig.weight`,
    `replace`, search parameters, TOML files and `Refined.term_values`.
    """

    # Subclasses define `weight` (an array field) and `name` (a static field with a default), or,
    # as wrappers do, properties forwarding them. Not declared here as fields so that wrappers can.
    # Whether the term reads the lengths `y[1]`: only an `AbstractBoneLengthTerm` may.
    uses_lengths: ClassVar[bool] = False

    def __check_init__(self):
        for attr in ("weight", "name"):
            if attr not in dir(type(self)) and attr not in {f.name for f in dataclasses.fields(self)}:
                raise TypeError(f"{type(self).__name__} must define `{attr}` (see AbstractTerm)")

    @abc.abstractmethod
    def residuals(self, y: Unknowns, data: EnergyArgs) -> Float[Array, "*points block"]:
        """Residuals `r` (unweighted by `weight`), last axis one block (a robust loss acts per block)."""

    def energy(self, y: Unknowns, data: EnergyArgs) -> Float[Array, ""]:
        """`weight · Σ r²` (m², or the term's own unit)."""
        return self.weight * jnp.sum(self.residuals(y, data) ** 2)

    def curvature(self, y: Unknowns, data: EnergyArgs) -> Float[Array, "frames joints 3"] | None:
        """Diagonal of the Gauss–Newton Hessian of `Σ r²` (without `weight`) in the joints at `y`,
        for the solver's preconditioner; `None` (the default): the solver estimates it."""
        return None

    def bone_springs(self, y: Unknowns, data: EnergyArgs) -> Float[Array, "frames bones 3 3"] | None:
        """Where the term's Gauss–Newton Hessian of `Σ r²` (without `weight`) in the joints is a sum
        of per-bone springs `Σ_b S_b ⊗ [[1, −1], [−1, 1]]` coupling each bone's two joints: the 3×3
        blocks `S_b` per frame (the structured solvers' tree preconditioner takes them instead of
        `curvature`). `None` (the default) otherwise."""
        return None

    def temporal_stiffness(self, data: EnergyArgs) -> Float[Array, ""] | None:
        """`s` where the term is `s · Σ_t |x(t+1) − 2x(t) + x(t−1)|²` (without `weight`): the solver
        then preconditions it by a tridiagonal factor instead of its diagonal. `None` otherwise."""
        return None

    def with_weight(self, weight) -> AbstractTerm:
        """A copy with another weight (an array of any batch shape, for vmapped grids)."""
        return eqx.tree_at(lambda t: t.weight, self, weight)


class AbstractBoneLengthTerm(AbstractTerm):
    """A term that owns the length unknowns `y[1]` and is minimised over them in closed form."""

    uses_lengths: ClassVar[bool] = True

    @abc.abstractmethod
    def initial_lengths(self, data: EnergyArgs) -> Float[Array, " lengths"]:
        """The starting lengths (metres) in this term's parametrisation."""

    @abc.abstractmethod
    def optimal_lengths(self, joints: Float[Array, "frames joints 3"], data: EnergyArgs) -> Float[Array, " lengths"]:
        """`argmin_l` of this term at fixed joints."""

    @abc.abstractmethod
    def bone_lengths(self, lengths: Float[Array, " lengths"], data: EnergyArgs) -> Float[Array, " bones"]:
        """The length of every bone (metres) from this term's length unknowns."""


# ---------------------------------------------------------------------------------------
# Eq. 10: the data term E1, as its observation and prediction parts


def _broadcast3(w: Float[Array, "frames joints"], like: Float[Array, "frames joints 3"]) -> Float[Array, "frames joints 3"]:
    return jnp.broadcast_to(w[..., None], like.shape)


class ObservationTerm(AbstractTerm):
    """Eq. 10, first part: `λ1 Σ_t Σ_i w |v̂ − v|²`, residual `sqrt(w)(v̂ − v)` per joint-frame."""

    weight: Float[Array, ""] = eqx.field(default=0.2, converter=_scalar)
    name: str = eqx.field(default="observation", static=True)

    def residuals(self, y, data):
        w = data.frame_mask[:, None] * data.obs_weight
        return jnp.sqrt(w)[..., None] * (y[0] - data.observed)

    def curvature(self, y, data):
        return 2.0 * _broadcast3(data.frame_mask[:, None] * data.obs_weight, y[0])


class PredictionTerm(AbstractTerm):
    """Eq. 10, second part: `λ1 Σ_t Σ_i u |v̂ − p|²`, residual `sqrt(u)(v̂ − p)` per joint-frame."""

    weight: Float[Array, ""] = eqx.field(default=0.2, converter=_scalar)
    name: str = eqx.field(default="prediction", static=True)

    def residuals(self, y, data):
        u = data.frame_mask[:, None] * data.pred_weight
        return jnp.sqrt(u)[..., None] * (y[0] - data.predicted)

    def curvature(self, y, data):
        return 2.0 * _broadcast3(data.frame_mask[:, None] * data.pred_weight, y[0])


class DepthAwareObservationTerm(AbstractTerm):
    """An anisotropic observation term: depth cameras measure worst along the camera ray.

    Residual `sqrt(w) (P⊥ e + n nᵀ e / ρ)` with `e = v̂ − v`, `n` the unit ray through the
    observation (camera at the origin), `P⊥ = I − n nᵀ` and `ρ = ray_ratio · (z / 1 m)^depth_exponent`
    the noise along the ray relative to across it (`z` the observation's depth, metres). With
    `ray_ratio = 1`, `depth_exponent = 0` it is `ObservationTerm`.
    """

    weight: Float[Array, ""] = eqx.field(default=0.2, converter=_scalar)
    ray_ratio: Float[Array, ""] = eqx.field(default=2.0, converter=_scalar)
    depth_exponent: Float[Array, ""] = eqx.field(default=1.0, converter=_scalar)
    name: str = eqx.field(default="observation", static=True)

    def _ray(self, data):
        v = data.observed
        n = v / safe_norm(v, 1e-6)[..., None]
        z = jnp.maximum(jnp.abs(v[..., 2]), 0.1)
        rho = jnp.maximum(self.ray_ratio * z**self.depth_exponent, 1e-3)
        return n, rho

    def residuals(self, y, data):
        e = y[0] - data.observed
        n, rho = self._ray(data)
        along = jnp.sum(n * e, axis=-1, keepdims=True)
        w = data.frame_mask[:, None] * data.obs_weight
        return jnp.sqrt(w)[..., None] * (e - n * along + n * along / rho[..., None])

    def curvature(self, y, data):
        n, rho = self._ray(data)
        a = 1.0 / rho[..., None]
        # Diagonal of (P⊥ + a n nᵀ)² = P⊥ + a² n nᵀ.
        diag = 1.0 - n * n + (a * a) * n * n
        return 2.0 * (data.frame_mask[:, None] * data.obs_weight)[..., None] * diag


# ---------------------------------------------------------------------------------------
# Eq. 11: the bone-length term E2, and its variants


def _bone_curvature(joints, data) -> Float[Array, "frames joints 3"]:
    # Gauss–Newton diagonal of Σ (|d| − l)² at each bone end: n nᵀ per bone (n the bone direction),
    # floored at a third of its trace so that a bone along an axis still scales the others.
    d = data.bone_vectors(joints)
    n2 = d * d / (sum_squares(d, keepdims=True) + 1e-12)
    gn = 2.0 * data.frame_mask[:, None, None] * jnp.maximum(n2, 1.0 / 3.0)
    ends = np.abs(bone_incidence(data.children, data.parents, joints.shape[-2]))  # both ends of each bone
    return jnp.einsum("bj,fbc->fjc", jnp.asarray(ends, joints.dtype), gn)


def _bone_springs(joints, data) -> Float[Array, "frames bones 3 3"]:
    # Residual |v_child − v_parent| − l: its Gauss–Newton block couples the bone's joints along
    # the bone direction n, `2 n nᵀ` (of Σ r²).
    d = data.bone_vectors(joints)
    n = d / jnp.sqrt(sum_squares(d, keepdims=True) + 1e-12)
    return 2.0 * data.frame_mask[:, None, None, None] * n[..., :, None] * n[..., None, :]


def _mean_bone_lengths(joints, data) -> Float[Array, " bones"]:
    """Each bone's mean length over the real frames."""
    lengths = jnp.sum(data.frame_mask[:, None] * safe_norm(data.bone_vectors(joints)), axis=0)
    return lengths / jnp.maximum(jnp.sum(data.frame_mask), 1.0)


class SymmetricBoneLengthTerm(AbstractBoneLengthTerm):
    """Eq. 11: `λ2 Σ_t Σ_bones (|v̂_j − v̂_i| − l̂_g)²`, one length `l̂_g` per group (left and right
    bones of a symmetric pair share one; `Topology.bone_group`). Unknowns: `[groups]`."""

    weight: Float[Array, ""] = eqx.field(default=1.0, converter=_scalar)
    name: str = eqx.field(default="bone_lengths", static=True)

    def residuals(self, y, data):
        joints, lengths = y
        residual = safe_norm(data.bone_vectors(joints)) - lengths[jnp.asarray(data.group)][None, :]
        return (jnp.sqrt(data.frame_mask)[:, None] * residual)[..., None]

    def curvature(self, y, data):
        return _bone_curvature(y[0], data)

    def bone_springs(self, y, data):
        return _bone_springs(y[0], data)

    def initial_lengths(self, data):
        return data.reference_lengths

    def optimal_lengths(self, joints, data):
        # The group's mean over its bones and real frames (E2 is quadratic in the lengths).
        group = jnp.asarray(data.group)
        per_bone = _mean_bone_lengths(joints, data)
        num = jax.ops.segment_sum(per_bone, group, num_segments=data.n_groups)
        den = jax.ops.segment_sum(jnp.ones_like(per_bone), group, num_segments=data.n_groups)
        return num / den

    def bone_lengths(self, lengths, data):
        return lengths[jnp.asarray(data.group)]


class PerBoneLengthTerm(AbstractBoneLengthTerm):
    """Eq. 11 with one free length per bone (left and right not tied). Unknowns: `[bones]`."""

    weight: Float[Array, ""] = eqx.field(default=1.0, converter=_scalar)
    name: str = eqx.field(default="bone_lengths", static=True)

    def residuals(self, y, data):
        joints, lengths = y
        residual = safe_norm(data.bone_vectors(joints)) - lengths[None, :]
        return (jnp.sqrt(data.frame_mask)[:, None] * residual)[..., None]

    def curvature(self, y, data):
        return _bone_curvature(y[0], data)

    def bone_springs(self, y, data):
        return _bone_springs(y[0], data)

    def initial_lengths(self, data):
        return data.reference_lengths[jnp.asarray(data.group)]

    def optimal_lengths(self, joints, data):
        return _mean_bone_lengths(joints, data)

    def bone_lengths(self, lengths, data):
        return lengths


class KnownBoneLengthTerm(AbstractBoneLengthTerm):
    """Eq. 11 with the lengths fixed, e.g. measured on the subject: `lengths` `[bones]` (metres).
    Nothing is estimated (no length unknowns are free)."""

    lengths: Float[Array, " bones"] = eqx.field(converter=lambda x: jnp.asarray(x, dtype=jnp.result_type(float)), kw_only=True)
    weight: Float[Array, ""] = eqx.field(default=1.0, converter=_scalar)
    name: str = eqx.field(default="bone_lengths", static=True)

    def residuals(self, y, data):
        residual = safe_norm(data.bone_vectors(y[0])) - self.lengths[None, :]
        return (jnp.sqrt(data.frame_mask)[:, None] * residual)[..., None]

    def curvature(self, y, data):
        return _bone_curvature(y[0], data)

    def bone_springs(self, y, data):
        return _bone_springs(y[0], data)

    def initial_lengths(self, data):
        return self.lengths

    def optimal_lengths(self, joints, data):
        return jnp.broadcast_to(self.lengths, self.lengths.shape).astype(joints.dtype)

    def bone_lengths(self, lengths, data):
        return lengths


# ---------------------------------------------------------------------------------------
# Temporal terms and damping (not in the paper)


def _second_difference(x: Float[Array, "frames ..."]) -> Float[Array, "triples ..."]:
    """`(Dx)_t = x_{t+2} − 2x_{t+1} + x_t` (frames ≥ 3)."""
    return x[2:] - 2.0 * x[1:-1] + x[:-2]


def _second_difference_transpose(r: Float[Array, "triples ..."]) -> Float[Array, "frames ..."]:
    """`Dᵀ r` for the second differences `D` (`(Dx)_t = x_{t+2} − 2x_{t+1} + x_t`), by concatenation."""
    z1, z2 = jnp.zeros_like(r[:1]), jnp.zeros_like(r[:2])
    return jnp.concatenate([r, z2]) - 2.0 * jnp.concatenate([z1, r, z1]) + jnp.concatenate([z2, r])


@jax.custom_jvp
def masked_acceleration_energy(x: Float[Array, "frames joints 3"], m3: Float[Array, " triples"]) -> Float[Array, ""]:
    """`Σ_t m3_t |x_{t+2} − 2x_{t+1} + x_t|²` (m², per frame²; `frames ≥ 3`).

    Its derivative is given as `⟨2·Dᵀ(m3·Dx), ẋ⟩ + Σ ṁ3·|Dx|²`, with `Dᵀ` by concatenation: through
    the slicing, XLA:CPU's gradient is three pads, which cost about three times as much
    (`lab/energy_speed.py`). A `custom_jvp`, so reverse mode, Hessian-vector products and
    higher derivatives all follow from it."""
    acc = _second_difference(x)
    return jnp.sum(m3[:, None, None] * acc * acc)


@masked_acceleration_energy.defjvp
def _masked_acceleration_energy_jvp(primals, tangents):
    x, m3 = primals
    dx, dm3 = tangents
    acc = _second_difference(x)
    square = acc * acc
    gradient = 2.0 * _second_difference_transpose(m3[:, None, None] * acc)
    value = jnp.sum(m3[:, None, None] * square)
    return value, jnp.sum(gradient * dx) + jnp.sum(dm3[:, None, None] * square)


class AccelerationTerm(AbstractTerm):
    """`λ_accel (fps/30)⁴ Σ_t Σ_i |v̂(t+1) − 2v̂(t) + v̂(t−1)|²` over triples of real frames.

    The `(fps/30)⁴` makes one weight set the same cut-off frequency at any frame rate.
    """

    weight: Float[Array, ""] = eqx.field(default=0.2, converter=_scalar)
    name: str = eqx.field(default="acceleration", static=True)

    def residuals(self, y, data):
        x = y[0]
        if x.shape[0] < 3:
            return jnp.zeros((0, x.shape[1], 3), x.dtype)
        acc = _second_difference(x)
        scale = (data.fps / 30.0) ** 2
        return (scale * jnp.sqrt(data.triple_mask()))[:, None, None] * acc

    def energy(self, y, data):
        # `weight · Σ residuals²`, its gradient formed directly (`masked_acceleration_energy`).
        x = y[0]
        if x.shape[0] < 3:
            return jnp.zeros((), x.dtype)
        return self.weight * (data.fps / 30.0) ** 4 * masked_acceleration_energy(x, data.triple_mask())

    def curvature(self, y, data):
        m3 = data.triple_mask()
        c = jnp.zeros_like(data.frame_mask).at[2:].add(m3).at[1:-1].add(4.0 * m3).at[:-2].add(m3)
        return 2.0 * (data.fps / 30.0) ** 4 * jnp.broadcast_to(c[:, None, None], y[0].shape)

    def temporal_stiffness(self, data):
        return (data.fps / 30.0) ** 4


class VelocityTerm(AbstractTerm):
    """`λ_vel (fps/30)² Σ_t Σ_i |v̂(t+1) − v̂(t)|²` over pairs of real frames (a first-order
    smoothness prior; the `(fps/30)²` keeps one weight meaning the same at any frame rate)."""

    weight: Float[Array, ""] = eqx.field(default=0.2, converter=_scalar)
    name: str = eqx.field(default="velocity", static=True)

    def residuals(self, y, data):
        x = y[0]
        m = data.frame_mask[1:] * data.frame_mask[:-1]
        return ((data.fps / 30.0) * jnp.sqrt(m))[:, None, None] * (x[1:] - x[:-1])

    def curvature(self, y, data):
        m = data.frame_mask[1:] * data.frame_mask[:-1]
        c = jnp.zeros_like(data.frame_mask).at[1:].add(m).at[:-1].add(m)
        return 2.0 * (data.fps / 30.0) ** 2 * jnp.broadcast_to(c[:, None, None], y[0].shape)


class DampingTerm(AbstractTerm):
    """`damping Σ_t Σ_i |v̂ − x0|²`: a tiny pull towards the initial guess that keeps joints no
    other term constrains (never observed, never predicted) well-posed."""

    weight: Float[Array, ""] = eqx.field(default=1e-6, converter=_scalar)
    name: str = eqx.field(default="damping", static=True)

    def residuals(self, y, data):
        return jnp.sqrt(data.frame_mask)[:, None, None] * (y[0] - data.anchor)

    def curvature(self, y, data):
        return 2.0 * jnp.broadcast_to(data.frame_mask[:, None, None], y[0].shape)


# ---------------------------------------------------------------------------------------
# Robust losses, as wrappers of any term


class AbstractRobust(AbstractTerm):
    """A robust loss `ρ` on a term's residual blocks: `weight · Σ_blocks ρ(|r_b|²)`, as the
    square-rooted residual `r_b sqrt(ρ(s)/s)`, `s = |r_b|²`. `scale` (the residual's unit, metres
    for position terms) is where the loss leaves the quadratic: `ρ(s) ≈ s` for `s ≪ scale²`.
    The weight and the name are the wrapped term's."""

    term: eqx.AbstractVar[AbstractTerm]
    scale: eqx.AbstractVar[Float[Array, ""]]

    @property
    def weight(self):
        return self.term.weight

    @property
    def name(self):
        return self.term.name

    @property
    def uses_lengths(self):  # type: ignore[override]
        return self.term.uses_lengths

    @abc.abstractmethod
    def ratio(self, s: Float[Array, "*blocks"]) -> Float[Array, "*blocks"]:
        """`ρ(s)/s`, finite at `s = 0` (where it is 1)."""

    def loss(self, s: Float[Array, "*blocks"]) -> Float[Array, "*blocks"]:
        """`ρ(s)` itself (default `s · ratio(s)`). A loss that overrides it with its closed form
        makes the energy's value and gradient cheaper: the energy is `weight · Σ ρ(|r_b|²)`, so
        it needs neither the square-rooted residual nor its derivative."""
        return s * self.ratio(s)

    @abc.abstractmethod
    def derivative(self, s: Float[Array, "*blocks"]) -> Float[Array, "*blocks"]:
        """`ρ'(s)`: the reweighting of the block (IRLS), for the preconditioner."""

    def residuals(self, y, data):
        r = self.term.residuals(y, data)
        return scale_last(r, jnp.sqrt(self.ratio(sum_squares(r, keepdims=True))))

    def energy(self, y, data):
        # `weight · Σ |residuals|²` without the square root: Huber's value and gradient in 0.38×
        # the time at 300 frames (lab/results/energy_speed.md).
        return self.weight * jnp.sum(self.loss(sum_squares(self.term.residuals(y, data))))

    def curvature(self, y, data):
        inner = self.term.curvature(y, data)
        if inner is None:
            return None
        r = self.term.residuals(y, data)
        if r.shape[:2] != inner.shape[:2]:  # blocks are not joint-frames: no per-joint reweighting
            return inner
        return inner * self.derivative(sum_squares(r, keepdims=True))

    def with_weight(self, weight):
        return eqx.tree_at(lambda t: t.term, self, self.term.with_weight(weight))


class Huber(AbstractRobust):
    """Huber loss: `ρ(s) = s` for `√s ≤ scale`, else `2·scale·√s − scale²` (linear growth)."""

    term: AbstractTerm
    scale: Float[Array, ""] = eqx.field(default=0.05, converter=_scalar)

    def ratio(self, s):
        safe = jnp.maximum(s, self.scale**2)
        return jnp.where(s <= self.scale**2, 1.0, (2.0 * self.scale * jnp.sqrt(safe) - self.scale**2) / safe)

    def loss(self, s):
        safe = jnp.maximum(s, self.scale**2)
        return jnp.where(s <= self.scale**2, s, 2.0 * self.scale * jnp.sqrt(safe) - self.scale**2)

    def derivative(self, s):
        safe = jnp.maximum(s, self.scale**2)
        return jnp.where(s <= self.scale**2, 1.0, self.scale / jnp.sqrt(safe))


class Cauchy(AbstractRobust):
    """Cauchy (Lorentzian) loss: `ρ(s) = scale² log(1 + s/scale²)` (logarithmic growth)."""

    term: AbstractTerm
    scale: Float[Array, ""] = eqx.field(default=0.05, converter=_scalar)

    def ratio(self, s):
        c2 = self.scale**2
        x = s / c2
        # log1p(x)/x, with its series near 0.
        return jnp.where(x < 1e-6, 1.0 - 0.5 * x, jnp.log1p(x) / jnp.maximum(x, 1e-6))

    def loss(self, s):
        c2 = self.scale**2
        return c2 * jnp.log1p(s / c2)

    def derivative(self, s):
        return 1.0 / (1.0 + s / self.scale**2)


class GemanMcClure(AbstractRobust):
    """Geman–McClure loss: `ρ(s) = s·scale² / (s + scale²)` (bounded by `scale²`: gross outliers
    stop pulling)."""

    term: AbstractTerm
    scale: Float[Array, ""] = eqx.field(default=0.05, converter=_scalar)

    def ratio(self, s):
        c2 = self.scale**2
        return c2 / (s + c2)

    def loss(self, s):
        c2 = self.scale**2
        return s * c2 / (s + c2)

    def derivative(self, s):
        c2 = self.scale**2
        return (c2 / (s + c2)) ** 2


# ---------------------------------------------------------------------------------------
# The composed energy


def energy_terms(terms: tuple[AbstractTerm, ...], y: Unknowns, data: EnergyArgs) -> dict[str, Float[Array, ""]]:
    """Each term's weighted value `weight · Σ r²`, by `name`."""
    return {t.name: t.energy(y, data) for t in terms}


def energy(terms: tuple[AbstractTerm, ...], y: Unknowns, data: EnergyArgs) -> Float[Array, ""]:
    """Eq. 9 generalised: `Σ_k weight_k Σ r_k(y)²` (the paper's `λ1 E1 + λ2 E2` for its terms)."""
    return sum((t.energy(y, data) for t in terms), jnp.zeros((), y[0].dtype))


def length_term(terms: tuple[AbstractTerm, ...]) -> AbstractBoneLengthTerm | None:
    """The term owning the lengths, or None. Raises `ValueError` when the composition is invalid."""
    owners = [t for t in terms if t.uses_lengths]
    if len(owners) > 1:
        raise ValueError(f"at most one bone-length term may own the lengths; got {[t.name for t in owners]}")
    if not owners:
        return None
    owner = owners[0]
    if isinstance(owner, AbstractRobust):
        raise ValueError(
            f"a robust loss on the bone-length term {owner.name!r} is not supported: the lengths are "
            "eliminated in closed form, which assumes the plain sum of squares"
        )
    if not isinstance(owner, AbstractBoneLengthTerm):
        raise ValueError(f"term {owner.name!r} uses the lengths but is not an AbstractBoneLengthTerm")
    return owner
