"""Anatomical plausibility and a learned pose prior, as energy terms (not in the paper).

Three `AbstractTerm`s that bring in information the paper's energy does not use:

- `JointLimitTerm`: elbows and knees are hinges. Their flexion angle (0 for a straight limb) is
  penalised beyond `max_flexion_deg`, and bending the wrong way (an elbow bending backwards, a
  knee forwards) beyond `hyperextension_deg`, relative to a body frame derived from the torso.
- `TorsoTerm`: no limb through the torso. The torso is an elliptic cylinder between the hip and
  shoulder midpoints; the forearms, hands, shanks and feet are pushed out of its inside.
- `PosePriorTerm`: a low-dimensional Gaussian (probabilistic PCA) on the bone directions in the
  torso-aligned body frame (scale-free), fitted at run time on motion capture the user supplies
  (`fit_pose_prior`), saved and loaded as a small `.npz` (`PosePrior.save` / `PosePrior.load`).

**Structure from the topology** (`body_layout`). The terms read the bone tree, the symmetric pairs
and the joint names that `EnergyArgs` carries (static). The *top pairs* are the symmetric pairs
whose parent is in no pair (shoulders or clavicles, hips, eyes, …); the arm pair is the top pair
whose chain holds an elbow, wrist or hand, the leg pair the one holding a knee, ankle or foot
(joint roles by name, as `Topology.speed_limits` and the swap groups read them). A hinge is a
joint of a symmetric pair whose role is elbow or knee, with its parent and its distal child (the
child whose role is wrist or ankle, else the one with the largest subtree). A topology without an
arm and a leg pair has no body frame (no torso residuals, no wrong-way residuals); one without
elbows or knees has no hinge residuals; either gives zero-size residuals, never an error.

**Body frame** (per frame, `body_frame`): origin the hip midpoint, `up` towards the shoulder
midpoint, `left` the sum of the left-minus-right vectors of shoulders and hips made orthogonal to
`up`, `forward = left × up` (where the person faces). Every length is normalised with a floor
(`_EPS` = 0.1 mm), so coincident joints give finite values and gradients.

**Wrong-way bending.** With the limb hanging down (upper arm or thigh along `−up`) an elbow flexes
forward and a knee backward. For any other direction `û` of the upper segment the reference flexion
direction is that one carried along by the rotation taking `−up` to `û` (a swing without twist),
scaled by `(1 + (−up)·û)/2`: trusted fully for a hanging limb, half for a horizontal one, and not at
all for one pointing straight up, where the swing (and the anatomy: an arm overhead can flex either
way) is undetermined. The residual is `l · relu(−s − sin(hyperextension))` with `s` the component
of the lower segment's unit direction, perpendicular to `û`, along that reference; `l` is the
lower bone's reference length (metres), so residuals are in metres like the data terms'.

Residuals are `relu(·)`, so the energy is hinge-squared: zero with a continuous gradient inside
the plausible region, quadratic outside.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
from collections.abc import Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._clip import Clip
from ._energy import AbstractTerm, EnergyArgs, _scalar
from ._errors import InputError
from ._tables import build
from ._topology import Topology, _role, get_topology

_EPS = 1e-4  # metres: the floor of every normalisation (finite gradients at coincident joints)
_ARM = {"elbow", "wrist", "hand"}
_LEG = {"knee", "ankle", "foot"}


# ---------------------------------------------------------------------------------------
# Static structure


@dataclasses.dataclass(frozen=True)
class BodyLayout:
    """What the anatomical terms need of a topology (joint indices; see the module docstring).

    **Fields:** `shoulders`, `hips`: `(left, right)` joints of the arm and leg top pairs, or
    `None`; `hinges`: `(proximal, hinge, distal, bone)` per elbow and knee (`bone` the index of
    the hinge→distal bone); `hinge_side`: +1 for an elbow (flexes forward), −1 for a knee;
    `torso_points`: joints kept out of the torso; `torso_segments`: bones whose midpoints are.
    """

    shoulders: tuple[int, int] | None
    hips: tuple[int, int] | None
    hinges: tuple[tuple[int, int, int, int], ...]
    hinge_side: tuple[float, ...]
    torso_points: tuple[int, ...]
    torso_segments: tuple[tuple[int, int], ...]

    @property
    def has_frame(self) -> bool:
        return self.shoulders is not None and self.hips is not None


@functools.cache
def _layout(names: tuple[str, ...], parents: tuple[int, ...], symmetric: tuple[tuple[int, int], ...]) -> BodyLayout:
    n = len(parents)
    children = [[c for c in range(n) if parents[c] == j] for j in range(n)]

    def subtree(j: int) -> list[int]:
        out, stack = [], [j]
        while stack:
            k = stack.pop()
            out.append(k)
            stack.extend(children[k])
        return out

    roles = [_role(nm) for nm in names] if len(names) == n else ["torso"] * n
    pair_of = dict(symmetric)
    in_pair = set(pair_of) | set(pair_of.values())
    tops = [(a, b) for a, b in symmetric if parents[a] not in in_pair]

    def pick(kind: set[str]) -> tuple[int, int] | None:
        cands = [(len(subtree(a)), (a, b)) for a, b in tops if kind & {roles[k] for k in subtree(a)}]
        return max(cands)[1] if cands else None

    shoulders, hips = pick(_ARM), pick(_LEG)
    while shoulders is not None:  # from clavicles or collars down to the shoulder joints
        a, b = shoulders
        below = [(c, pair_of[c]) for c in children[a] if c in pair_of and roles[c] == roles[a] == "shoulder"]
        if not below:
            break
        shoulders = below[0]
    if shoulders == hips:
        shoulders = hips = None
    bone_of = {c: i for i, c in enumerate(c for c in range(n) if parents[c] >= 0)}
    hinges, side, points, segments = [], [], [], []
    for a, b in symmetric:
        for j in (a, b):
            if roles[j] not in ("elbow", "knee") or parents[j] < 0 or not children[j]:
                continue
            distal = [c for c in children[j] if roles[c] in ("wrist", "ankle")]
            d = distal[0] if distal else max(children[j], key=lambda c: len(subtree(c)))
            hinges.append((parents[j], j, d, bone_of[d]))
            side.append(1.0 if roles[j] == "elbow" else -1.0)
            points.extend(subtree(j))
            segments.append((j, d))
    return BodyLayout(shoulders, hips, tuple(hinges), tuple(side), tuple(sorted(set(points))), tuple(segments))


def body_layout(topology: Topology | str) -> BodyLayout:
    """The `BodyLayout` of a topology (preset name or `Topology`)."""
    t = get_topology(topology)
    return _layout(t.joints, t.parents, tuple((t.index[a], t.index[b]) for a, b in t.symmetric))


def _data_layout(data: EnergyArgs, n_joints: int) -> BodyLayout:
    parents = [-1] * n_joints
    for p, c in zip(data.parents, data.children):
        parents[c] = p
    return _layout(tuple(data.joint_names), tuple(parents), tuple(data.symmetric_joints))


# ---------------------------------------------------------------------------------------
# Geometry (pure functions of arrays)


def _norm(v: Float[Array, "*s 3"]) -> Float[Array, "*s"]:
    return jnp.sqrt(jnp.sum(v * v, axis=-1) + _EPS * _EPS)


def _unit(v: Float[Array, "*s 3"]) -> Float[Array, "*s 3"]:
    return v / _norm(v)[..., None]


def _dot(a: Float[Array, "*s 3"], b: Float[Array, "*s 3"]) -> Float[Array, "*s"]:
    return jnp.sum(a * b, axis=-1)


def body_frame(joints: Float[Array, "frames joints 3"], layout: BodyLayout) -> tuple[Float[Array, "frames 3"], Float[Array, "frames 3 3"]]:
    """The torso-aligned body frame of each frame (module docstring).

    **Arguments:** `joints` `[frames, joints, 3]` (m); `layout` with a frame (`has_frame`).

    **Returns:** `origin` `[frames, 3]` (the hip midpoint, m) and `axes` `[frames, 3, 3]`, rows
    `left`, `up`, `forward` (unit vectors; `axes @ (x − origin)` are body coordinates).
    """
    (sl, sr), (hl, hr) = layout.shoulders, layout.hips
    hip_mid = 0.5 * (joints[:, hl] + joints[:, hr])
    sh_mid = 0.5 * (joints[:, sl] + joints[:, sr])
    up = _unit(sh_mid - hip_mid)
    lateral = (joints[:, sl] - joints[:, sr]) + (joints[:, hl] - joints[:, hr])
    left = _unit(lateral - _dot(lateral, up)[:, None] * up)
    forward = jnp.cross(left, up)
    return hip_mid, jnp.stack([left, up, forward], axis=1)


def hinge_residuals(
    joints: Float[Array, "frames joints 3"],
    layout: BodyLayout,
    lengths: Float[Array, " hinges"],
    max_flexion: Float[Array, ""],
    hyperextension: Float[Array, ""],
) -> Float[Array, "frames hinges 2"]:
    """Joint-limit residuals (m) of every hinge: `l · relu(cos(max_flexion) − cos θ)` (flexed too far)
    and `l · relu(−s − sin(hyperextension))` (bent the wrong way; module docstring), angles in radians,
    `l` the `[hinges]` lengths (m) of the lower segments."""
    h = jnp.asarray([list(t[:3]) for t in layout.hinges], dtype=jnp.int32).reshape(-1, 3)
    upper = _unit(joints[:, h[:, 1]] - joints[:, h[:, 0]])
    lower = _unit(joints[:, h[:, 2]] - joints[:, h[:, 1]])
    cos_flex = _dot(upper, lower)
    too_far = jax.nn.relu(jnp.cos(max_flexion) - cos_flex)
    if layout.has_frame:
        _, axes = body_frame(joints, layout)
        side = jnp.asarray(layout.hinge_side, joints.dtype)
        down = jnp.broadcast_to(-axes[:, None, 1], upper.shape)
        v = side[None, :, None] * axes[:, None, 2]  # flexion direction of the hanging limb
        c = _dot(down, upper)[..., None]
        k = jnp.cross(down, upper)
        # (1 + c) · R v for the rotation R taking `down` to `upper` (Rodrigues, without the division).
        ref = 0.5 * ((1.0 + c) * c * v + (1.0 + c) * jnp.cross(k, v) + _dot(k, v)[..., None] * k)
        perp = lower - cos_flex[..., None] * upper
        wrong = jax.nn.relu(-_dot(perp, ref) - jnp.sin(hyperextension))
    else:
        wrong = jnp.zeros_like(too_far)
    return lengths[None, :, None] * jnp.stack([too_far, wrong], axis=-1)


def torso_residuals(
    joints: Float[Array, "frames joints 3"],
    layout: BodyLayout,
    width_scale: Float[Array, ""],
    depth_ratio: Float[Array, ""],
) -> Float[Array, "frames points 1"]:
    """How deep (m) each limb point is inside the torso, `relu(min(b (1 − ρ), h, H − h))`: `ρ` the
    elliptic radius `√((x_left/a)² + (x_fwd/b)²)` about the hip–shoulder axis, `h` the height above
    the hips, `H` the torso's height; half-width `a = width_scale ·` the mean of the half shoulder
    and half hip widths, half-depth `b = depth_ratio · a` (m)."""
    origin, axes = body_frame(joints, layout)
    (sl, sr), (hl, hr) = layout.shoulders, layout.hips
    pts = [joints[:, list(layout.torso_points)]]
    if layout.torso_segments:
        s = np.asarray(layout.torso_segments)
        pts.append(0.5 * (joints[:, s[:, 0]] + joints[:, s[:, 1]]))
    q = jnp.concatenate(pts, axis=1) - origin[:, None]
    local = jnp.einsum("fij,fpj->fpi", axes, q)
    height = _dot(0.5 * (joints[:, sl] + joints[:, sr]) - origin, axes[:, 1])[:, None]
    a = width_scale * 0.25 * (_norm(joints[:, sl] - joints[:, sr]) + _norm(joints[:, hl] - joints[:, hr]))[:, None] + _EPS
    b = depth_ratio * a
    rho = jnp.sqrt((local[..., 0] / a) ** 2 + (local[..., 2] / b) ** 2 + _EPS * _EPS)
    depth = jnp.minimum(jnp.minimum(b * (1.0 - rho), local[..., 1]), height - local[..., 1])
    return jax.nn.relu(depth)[..., None]


def pose_features(joints: Float[Array, "frames joints 3"], layout: BodyLayout, bones: tuple[tuple[int, int], ...]) -> Float[Array, "frames features"]:
    """Every bone's unit direction in the body frame (`[frames, 3 · bones]`: left, up, forward per
    bone; scale-free and invariant under rigid motion)."""
    b = np.asarray(bones, dtype=np.intp).reshape(-1, 2)
    _, axes = body_frame(joints, layout)
    d = _unit(joints[:, b[:, 1]] - joints[:, b[:, 0]])
    return jnp.einsum("fij,fbj->fbi", axes, d).reshape(joints.shape[0], -1)


# ---------------------------------------------------------------------------------------
# Terms


def _empty(x: Float[Array, "frames joints 3"], block: int) -> Float[Array, "frames 0 block"]:
    return jnp.zeros((x.shape[0], 0, block), x.dtype)


class JointLimitTerm(AbstractTerm):
    """Elbows and knees as hinges: `weight · Σ_t Σ_hinges |r|²` with the residuals of
    `hinge_residuals` (m), zero inside `[−hyperextension_deg, max_flexion_deg]` (degrees)."""

    weight: Float[Array, ""] = eqx.field(default=1.0, converter=_scalar)
    max_flexion_deg: Float[Array, ""] = eqx.field(default=160.0, converter=_scalar)
    hyperextension_deg: Float[Array, ""] = eqx.field(default=15.0, converter=_scalar)
    name: str = eqx.field(default="joint_limits", static=True)

    def residuals(self, y, data):
        x = y[0]
        layout = _data_layout(data, x.shape[1])
        if not layout.hinges:
            return _empty(x, 2)
        group = jnp.asarray(data.group)[jnp.asarray([t[3] for t in layout.hinges])]
        r = hinge_residuals(x, layout, data.reference_lengths[group], jnp.deg2rad(self.max_flexion_deg),
                            jnp.deg2rad(self.hyperextension_deg))
        return jnp.sqrt(data.frame_mask)[:, None, None] * r

    def curvature(self, y, data):
        # Gauss–Newton diagonal, approximately: an active hinge's residual moves by ~1 per metre of
        # its distal joint and by ~l/|u| per metre of its proximal joint (the hinge takes both).
        x = y[0]
        layout = _data_layout(data, x.shape[1])
        out = jnp.zeros_like(x)
        if not layout.hinges:
            return out
        h = np.asarray([t[:3] for t in layout.hinges])
        active = jnp.any(self.residuals(y, data) > 0, axis=-1).astype(x.dtype)
        group = jnp.asarray(data.group)[jnp.asarray([t[3] for t in layout.hinges])]
        ratio = data.reference_lengths[group][None, :] / _norm(x[:, h[:, 1]] - x[:, h[:, 0]])
        out = out.at[:, h[:, 2]].add(2.0 * active[..., None])
        out = out.at[:, h[:, 1]].add((2.0 * active * (1.0 + ratio) ** 2)[..., None])
        return out.at[:, h[:, 0]].add((2.0 * active * ratio**2)[..., None])


class TorsoTerm(AbstractTerm):
    """No limb through the torso: `weight · Σ_t Σ_points depth²` with the penetration depths of
    `torso_residuals` (m)."""

    weight: Float[Array, ""] = eqx.field(default=1.0, converter=_scalar)
    width_scale: Float[Array, ""] = eqx.field(default=1.0, converter=_scalar)
    depth_ratio: Float[Array, ""] = eqx.field(default=0.6, converter=_scalar)
    name: str = eqx.field(default="torso", static=True)

    def residuals(self, y, data):
        x = y[0]
        layout = _data_layout(data, x.shape[1])
        if not layout.has_frame or not layout.torso_points:
            return _empty(x, 1)
        r = torso_residuals(x, layout, self.width_scale, self.depth_ratio)
        return jnp.sqrt(data.frame_mask)[:, None, None] * r

    def curvature(self, y, data):
        # Gauss–Newton diagonal, approximately: a point inside moves its depth by ~1 per metre
        # (a segment's midpoint by 1/2 per metre of either end); the torso's joints are left out.
        x = y[0]
        layout = _data_layout(data, x.shape[1])
        out = jnp.zeros_like(x)
        if not layout.has_frame or not layout.torso_points:
            return out
        active = (self.residuals(y, data)[..., 0] > 0).astype(x.dtype)
        n = len(layout.torso_points)
        out = out.at[:, np.asarray(layout.torso_points)].add(2.0 * active[:, :n, None])
        if layout.torso_segments:
            s = np.asarray(layout.torso_segments)
            half = 0.5 * active[:, n:, None]
            out = out.at[:, s[:, 0]].add(half).at[:, s[:, 1]].add(half)
        return out


def _array(x) -> Array:
    return jnp.asarray(np.asarray(x, dtype=np.float64), dtype=jnp.result_type(float))


class PosePrior(eqx.Module):
    """A probabilistic-PCA model of `pose_features` (bone directions in the body frame).

    **Fields:** `mean` `[features]`; `components` `[k, features]` (orthonormal rows); `scales`
    `[k]` (standard deviation along each); `residual_scale` (standard deviation of the rest, per
    feature); `joints`, `parents`, `symmetric` (static): the topology it was fitted on (joint
    names, parent indices, `(left, right)` index pairs); `frames`: training frames (information).
    """

    mean: Float[Array, " features"] = eqx.field(converter=_array)
    components: Float[Array, "k features"] = eqx.field(converter=_array)
    scales: Float[Array, " k"] = eqx.field(converter=_array)
    residual_scale: Float[Array, ""] = eqx.field(converter=_scalar)
    joints: tuple[str, ...] = eqx.field(static=True, converter=lambda v: tuple(str(s) for s in v))
    parents: tuple[int, ...] = eqx.field(static=True, converter=lambda v: tuple(int(p) for p in v))
    symmetric: tuple[tuple[int, int], ...] = eqx.field(static=True, converter=lambda v: tuple((int(a), int(b)) for a, b in v))
    frames: int = eqx.field(static=True, default=0, converter=int)

    @property
    def layout(self) -> BodyLayout:
        return _layout(self.joints, self.parents, self.symmetric)

    @property
    def bones(self) -> tuple[tuple[int, int], ...]:
        return tuple((p, c) for c, p in enumerate(self.parents) if p >= 0)

    def mahalanobis_residuals(self, features: Float[Array, "frames features"]) -> Float[Array, "frames n"]:
        """`[frames, k + features]` residuals whose squared sum is the PPCA Mahalanobis distance:
        the coefficients over `scales`, then the remainder over `residual_scale`."""
        delta = features - self.mean[None]
        coeff = delta @ self.components.T
        rest = delta - coeff @ self.components
        return jnp.concatenate([coeff / self.scales[None], rest / self.residual_scale], axis=-1)

    def save(self, path: str | os.PathLike) -> None:
        """Write the prior as an `.npz` (arrays plus the topology as JSON)."""
        meta = {"joints": list(self.joints), "parents": list(self.parents),
                "symmetric": [list(p) for p in self.symmetric], "frames": self.frames}
        with open(path, "wb") as f:
            np.savez(f, mean=np.asarray(self.mean), components=np.asarray(self.components),
                     scales=np.asarray(self.scales), residual_scale=np.asarray(self.residual_scale),
                     topology=np.asarray(json.dumps(meta)))

    @classmethod
    def load(cls, path: str | os.PathLike) -> PosePrior:
        """Read a prior written by `save`. Raises `InputError` naming the file."""
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z["topology"]))
                return cls(mean=z["mean"], components=z["components"], scales=z["scales"],
                           residual_scale=float(z["residual_scale"]), joints=meta["joints"],
                           parents=meta["parents"], symmetric=meta["symmetric"], frames=meta.get("frames", 0))
        except OSError as e:
            raise InputError(f"cannot read pose prior: {e}", path=path) from None
        except (KeyError, ValueError, TypeError) as e:
            raise InputError(f"not a pose prior file (see PosePrior.save): {e}", path=path) from None


def _as_prior(value: Any) -> PosePrior:
    if isinstance(value, PosePrior):
        return value
    if isinstance(value, (str, os.PathLike)):
        return PosePrior.load(value)
    if isinstance(value, dict):
        fields = dict(value)
        kind = fields.pop("type", "PosePrior")  # a table `to_dict` wrote names its type
        if kind != "PosePrior":
            raise ValueError(f"prior: expected a table of PosePrior's fields, got one of type {kind!r}")
        return build(PosePrior, fields, "prior")
    raise TypeError(f"prior must be a PosePrior, a path to its .npz or a table of its fields, got {type(value).__name__}")


class PosePriorTerm(AbstractTerm):
    """A learned pose prior: `weight · Σ_t d_M(pose_t)²`, the PPCA Mahalanobis distance (unitless)
    of each frame's bone directions in the body frame (`PosePrior`). `prior` is a `PosePrior`, or
    in a configuration file the path of its `.npz` (read when the configuration is built; the
    configuration then serialises the fitted arrays, so a refined file's provenance is
    self-contained). The clip's topology must be the prior's."""

    prior: PosePrior = eqx.field(converter=_as_prior)
    weight: Float[Array, ""] = eqx.field(default=1e-4, converter=_scalar)
    name: str = eqx.field(default="pose_prior", static=True)

    def _check(self, data: EnergyArgs) -> None:
        if tuple(data.joint_names) != self.prior.joints or data.children != tuple(c for _, c in self.prior.bones):
            raise ValueError(f"pose prior fitted on joints {list(self.prior.joints)}; this clip's are "
                             f"{list(data.joint_names)}: fit one on this topology (fit_pose_prior)")

    def residuals(self, y, data):
        x = y[0]
        self._check(data)
        features = pose_features(x, self.prior.layout, self.prior.bones)
        return jnp.sqrt(data.frame_mask)[:, None] * self.prior.mahalanobis_residuals(features)

    def curvature(self, y, data):
        # Gauss–Newton diagonal, approximately: a bone's unit direction moves by ~1/|bone| per metre
        # of either end, weighted by the mean precision of its three features (body frame ignored).
        x = y[0]
        self._check(data)
        p = self.prior
        w = p.components
        precision = jnp.sum(w * w / p.scales[:, None] ** 2, axis=0) + (1.0 - jnp.sum(w * w, axis=0)) / p.residual_scale**2
        b = np.asarray(p.bones)
        per_bone = jnp.mean(precision.reshape(-1, 3), axis=-1)[None, :] / _norm(x[:, b[:, 1]] - x[:, b[:, 0]]) ** 2
        c = 2.0 * (data.frame_mask[:, None] * per_bone)[..., None]
        return jnp.zeros_like(x).at[:, b[:, 1]].add(c).at[:, b[:, 0]].add(c)


# ---------------------------------------------------------------------------------------
# Fitting


def _mirror(positions: np.ndarray, topology: Topology) -> np.ndarray:
    """The mirror image (x negated, left and right joints exchanged)."""
    perm = np.arange(topology.n_joints)
    for a, b in topology.symmetric:
        i, j = topology.index[a], topology.index[b]
        perm[i], perm[j] = j, i
    out = positions[:, perm].copy()
    out[..., 0] *= -1
    return out


def fit_pose_prior(
    clips: Sequence[Clip],
    topology: Topology | str | None = None,
    n_components: int = 12,
    mirror: bool = True,
    min_residual_scale: float = 0.02,
) -> PosePrior:
    """Fit a `PosePrior` (probabilistic PCA on `pose_features`) to clean motion.

    **Arguments:**

    - `clips`: clean clips (motion capture); frames with a missing joint are skipped.
    - `topology`: the topology to fit on (clips are reduced to it); default the first clip's.
    - `n_components`: the number `k` of principal directions kept.
    - `mirror`: also fit the mirror image of every frame (a left/right symmetric prior).
    - `min_residual_scale`: floor of the remainder's standard deviation (unit-vector units).

    **Returns:** the `PosePrior` (`PosePrior.save` writes it). Raises `ValueError` without frames.
    """
    if not clips:
        raise ValueError("fit_pose_prior: no clips")
    topo = get_topology(topology) if topology is not None else clips[0].topology
    layout = body_layout(topo)
    if not layout.has_frame:
        raise ValueError(f"topology {topo.name!r} has no arm and leg pairs: no body frame for a pose prior")
    bones = tuple((p, c) for c, p in enumerate(topo.parents) if p >= 0)
    feats = []
    for clip in clips:
        c = clip if clip.topology == topo else clip.to_topology(topo)
        pos = np.asarray(c.positions, np.float64)
        pos = pos[np.isfinite(pos).all(axis=(1, 2))]
        for p in [pos, _mirror(pos, topo)] if mirror else [pos]:
            if len(p):
                feats.append(np.asarray(pose_features(jnp.asarray(p), layout, bones), np.float64))
    if not feats:
        raise ValueError("fit_pose_prior: no complete frame in the clips")
    z = np.concatenate(feats)
    mean = z.mean(axis=0)
    cov = np.cov(z - mean, rowvar=False)
    evals, evecs = np.linalg.eigh(cov)
    order = np.argsort(evals)[::-1]
    evals, evecs = np.maximum(evals[order], 0.0), evecs[:, order]
    k = int(min(n_components, z.shape[1] - 1))
    rest = float(np.sqrt(np.mean(evals[k:]))) if k < len(evals) else min_residual_scale
    return PosePrior(
        mean=mean, components=evecs[:, :k].T, scales=np.sqrt(np.maximum(evals[:k], rest**2)),
        residual_scale=max(rest, min_residual_scale), joints=topo.joints, parents=topo.parents,
        symmetric=tuple((topo.index[a], topo.index[b]) for a, b in topo.symmetric), frames=len(z),
    )

