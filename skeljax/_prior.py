"""A learned motion prior: a small temporal network that infills untrusted joints (not in the paper).

Where a limb is occluded or mistracked for more than a few frames, the clip alone does not say
where it went; how people move does. `MotionPrior` is a dilated temporal convolution network
(equinox) that reads a window of `window` frames of a skeleton together with a mask of the
joint-frames it may trust, and returns, for every joint-frame, a position and a standard
deviation (its confidence). `LearnedPriorTerm` puts it into the energy: it pulls the untrusted
joints towards the network's infill, weighted by that confidence. Clips of other topologies
(Kinect v1, Azure Kinect, NuiTrack) are mapped onto the model's joints by name
(`model_joint_map`); model joints a clip lacks are infilled (from a midpoint proxy where they
lie between two joints the clip has, `proxy_joints`), never pulled on.

**Normalisation** (`normalise_window`): per window, positions are taken relative to the mean
trusted root (`SpineBase`) position and rotated about the vertical (`+y`, camera coordinates as
`skeljax.synth.place_in_camera` makes them) so that the mean trusted left-minus-right direction of
the shoulders and hips is `+x`. Per joint and frame the network sees the *linear fill*
(`linear_fill`: the trusted positions, and between them linear interpolation in time; untrusted
positions are never read), the trusted flag and the log distance to the nearest trusted frame,
and predicts a correction of the linear fill (damped near trusted frames) and a standard
deviation; the inverse transform takes the positions back.

**Network** (`MotionPrior`): a 1×1 convolution to `channels`, residual blocks of a dilated
kernel-3 convolution and a 1×1 convolution (GELU), one per entry of `dilations` (receptive field
`1 + 2 Σ dilations` frames), and a 1×1 convolution to 3 coordinates and a log standard deviation
per joint. On a clip it runs on overlapping windows (hop `window / 2`, the last one aligned to the
clip's end) blended with triangular weights (`infill`).

**Training** (`train_motion_prior`): masked-motion modelling on clean motion capture: random
windows, Kinect-like jitter and bone breathing on the inputs (`skeljax.synth.corrupt` with its gross
errors switched off), and masks shaped like real tracking failures (`failure_mask`: limb-wise
stretches of 1–90 frames, log-uniform; whole-arm drops; isolated joint-frames; freezes and
hand-to-hip snaps reported as trusted); the loss is the Gaussian negative log-likelihood of the
hidden, frozen and snapped joint-frames' true positions. Fixed seeds; `benchmarks/train_prior.py` reproduces the packaged weights
(docs/learned_prior.md has the data card).

**File format** (`MotionPrior.save` / `load_motion_prior`): one `.npz` holding the leaves
`leaf_0 … leaf_n` of the network and a JSON `meta` with `format` (`"skeljax-motion-prior"`),
`version` (`FORMAT_VERSION`), the topology (`joints`, `parents`), the architecture, the frame rate
and a free-form `training` record. A file of another format, version or topology raises a clear
`InputError` / `ValueError`.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
from collections.abc import Sequence
from importlib import resources
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ._clip import Clip
from ._energy import AbstractTerm, EnergyArgs, _scalar
from ._errors import InputError
from ._topology import Topology, get_topology

FORMAT = "skeljax-motion-prior"
FORMAT_VERSION = 1
PACKAGED = "packaged"  # `LearnedPriorTerm(model=...)`: the weights shipped in skeljax/_data
_PACKAGED_FILE = "motion_prior_kinect_v2_21.npz"
_SIGMA_MIN, _SIGMA_MAX = 0.005, 1.0  # m: the range of the predicted standard deviation


# ---------------------------------------------------------------------------------------
# Normalisation


@functools.cache
def _pairs(joints: tuple[str, ...]) -> tuple[int, tuple[tuple[int, int], ...]]:
    index = {n: i for i, n in enumerate(joints)}
    root = index.get("SpineBase", 0)
    pairs = tuple((index[a], index[b]) for a, b in (("ShoulderLeft", "ShoulderRight"), ("HipLeft", "HipRight"))
                  if a in index and b in index)
    return root, pairs


def normalise_window(
    x: Float[Array, "frames joints 3"], trusted: Float[Array, "frames joints"], joints: tuple[str, ...]
) -> tuple[Float[Array, "frames joints 3"], Float[Array, " 3"], Float[Array, "3 3"]]:
    """Root- and heading-normalised positions of one window (module docstring).

    **Returns:** `local = (x − centre) @ Rᵀ` (metres), `centre` `[3]` and the rotation `R` `[3, 3]`
    about `+y`; `x ≈ local @ R + centre`.
    """
    root, pairs = _pairs(joints)
    m = trusted
    w_root = m[:, root]
    n_root = jnp.sum(w_root)
    all_mean = jnp.sum(x * m[..., None], axis=(0, 1)) / jnp.maximum(jnp.sum(m), 1.0)
    root_mean = jnp.sum(x[:, root] * w_root[:, None], axis=0) / jnp.maximum(n_root, 1.0)
    centre = jnp.where(n_root > 0, root_mean, all_mean)
    lateral = jnp.zeros(3, x.dtype)
    for a, b in pairs:
        both = (m[:, a] * m[:, b])[:, None]
        lateral = lateral + jnp.sum((x[:, a] - x[:, b]) * both, axis=0)
    lx, lz = lateral[0], lateral[2]
    norm = jnp.sqrt(lx * lx + lz * lz)
    ok = norm > 1e-6
    c = jnp.where(ok, lx / jnp.where(ok, norm, 1.0), 1.0)
    s = jnp.where(ok, lz / jnp.where(ok, norm, 1.0), 0.0)
    zero, one = jnp.zeros((), x.dtype), jnp.ones((), x.dtype)
    # R maps the lateral direction (c, 0, s) onto +x: a rotation about +y.
    rot = jnp.stack([jnp.stack([c, zero, s]), jnp.stack([zero, one, zero]), jnp.stack([-s, zero, c])])
    local = (x - centre[None, None]) @ rot.T
    return local, centre, rot


def linear_fill(local: Float[Array, "frames joints 3"], trusted: Float[Array, "frames joints"]
                ) -> tuple[Float[Array, "frames joints 3"], Float[Array, "frames joints"]]:
    """Per joint, linear interpolation in time between the nearest trusted frames (held constant
    before the first and after the last; 0 for a joint with no trusted frame), and the distance
    in frames to the nearest trusted frame (0 on trusted ones; the window length where none).
    The network predicts a correction of this fill."""
    t = local.shape[0]
    ok = trusted > 0
    frames = jnp.arange(t)[:, None]
    prev = jax.lax.cummax(jnp.where(ok, frames, -1), axis=0)
    nxt = jax.lax.cummin(jnp.where(ok, frames, t), axis=0, reverse=True)
    has_prev, has_next = prev >= 0, nxt < t
    p = jnp.clip(prev, 0, t - 1)
    q = jnp.clip(nxt, 0, t - 1)
    xp = jnp.take_along_axis(local, p[..., None], axis=0)
    xq = jnp.take_along_axis(local, q[..., None], axis=0)
    span = jnp.maximum(q - p, 1)
    a = jnp.where(has_prev & has_next, (frames - p) / span, jnp.where(has_next, 1.0, 0.0)).astype(local.dtype)
    fill = (1 - a)[..., None] * xp + a[..., None] * xq
    fill = jnp.where((has_prev | has_next)[..., None], fill, 0.0)
    fill = jnp.where(ok[..., None], local, fill)
    d_prev = jnp.where(has_prev, frames - prev, t)
    d_next = jnp.where(has_next, nxt - frames, t)
    return fill, jnp.minimum(d_prev, d_next).astype(local.dtype)


# ---------------------------------------------------------------------------------------
# The network


class _Block(eqx.Module):
    dilated: eqx.nn.Conv1d
    mix: eqx.nn.Conv1d

    def __call__(self, h):
        return h + self.mix(jax.nn.gelu(self.dilated(jax.nn.gelu(h))))


class MotionPrior(eqx.Module):
    """A temporal network infilling untrusted joint-frames (module docstring).

    **Fields:** the network's layers; static: `joints`, `parents` (the topology it was trained on,
    joint names and parent indices), `window` (frames per window), `channels`, `dilations`, `fps`
    (the frame rate it was trained at), `training` (a JSON string describing the training run).

    Calling it on one window, `prior(local, trusted)` with normalised positions `[window, joints, 3]`
    and a 0/1 `trusted` mask `[window, joints]`, returns normalised positions `[window, joints, 3]`
    and standard deviations `[window, joints]` (metres).
    """

    encode: eqx.nn.Conv1d
    blocks: tuple[_Block, ...]
    decode: eqx.nn.Conv1d
    joints: tuple[str, ...] = eqx.field(static=True)
    parents: tuple[int, ...] = eqx.field(static=True)
    window: int = eqx.field(static=True)
    channels: int = eqx.field(static=True)
    dilations: tuple[int, ...] = eqx.field(static=True)
    fps: float = eqx.field(static=True)
    training: str = eqx.field(static=True, default="{}")

    def __init__(self, topology: Topology | str = "kinect_v2_21", window: int = 128, channels: int = 96,
                 dilations: Sequence[int] = (1, 2, 4, 8, 16, 32, 1, 2), fps: float = 30.0, *,
                 key: Array | None = None, training: str = "{}"):
        topo = get_topology(topology)
        key = jax.random.PRNGKey(0) if key is None else key
        n = topo.n_joints
        keys = jax.random.split(key, 2 * len(dilations) + 2)
        self.encode = eqx.nn.Conv1d(5 * n, channels, 1, key=keys[0])
        blocks = []
        for i, d in enumerate(dilations):
            mix = eqx.nn.Conv1d(channels, channels, 1, key=keys[2 + 2 * i])
            mix = eqx.tree_at(lambda m: m.weight, mix, mix.weight * 0.1)  # near-identity blocks at start
            blocks.append(_Block(eqx.nn.Conv1d(channels, channels, 3, dilation=d, padding=d, key=keys[1 + 2 * i]), mix))
        self.blocks = tuple(blocks)
        decode = eqx.nn.Conv1d(channels, 4 * n, 1, key=keys[-1])
        self.decode = eqx.tree_at(lambda m: (m.weight, m.bias), decode, (decode.weight * 0.05, decode.bias * 0.05))
        self.joints = topo.joints
        self.parents = topo.parents
        self.window = int(window)
        self.channels = int(channels)
        self.dilations = tuple(int(d) for d in dilations)
        self.fps = float(fps)
        self.training = str(training)

    @property
    def n_joints(self) -> int:
        return len(self.joints)

    def __call__(self, local: Float[Array, "window joints 3"], trusted: Float[Array, "window joints"]
                 ) -> tuple[Float[Array, "window joints 3"], Float[Array, "window joints"]]:
        t, n = local.shape[0], self.n_joints
        dtype = local.dtype
        m = trusted.astype(dtype)
        base, gap = linear_fill(local, m)
        gap_feat = jnp.log1p(gap) / float(np.log(t + 1.0))
        feats = jnp.concatenate([base.reshape(t, 3 * n), m, gap_feat], axis=-1).T
        cast = lambda a: a.astype(dtype) if eqx.is_array(a) else a
        net = jax.tree_util.tree_map(cast, (self.encode, self.blocks, self.decode))
        h = net[0](feats)
        for block in net[1]:
            h = block(h)
        out = net[2](jax.nn.gelu(h)).T  # [window, 4 · joints]
        # A correction of the linear fill, damped near trusted frames (none on them, 1/4 one frame
        # away, 1/2 three frames away, → 1 deep inside a gap): short gaps stay near the interpolation.
        gate = (gap / (3.0 + gap))[..., None]
        pos = base + gate * out[:, : 3 * n].reshape(t, n, 3)
        log_sigma = jnp.clip(out[:, 3 * n:] - 3.0, float(np.log(_SIGMA_MIN)), float(np.log(_SIGMA_MAX)))
        return pos, jnp.exp(log_sigma)

    # -- files -----------------------------------------------------------------------
    def meta(self) -> dict[str, Any]:
        return {"format": FORMAT, "version": FORMAT_VERSION, "joints": list(self.joints),
                "parents": list(self.parents), "window": self.window, "channels": self.channels,
                "dilations": list(self.dilations), "fps": self.fps, "training": json.loads(self.training)}

    def save(self, path: str | os.PathLike) -> None:
        """Write the network as an `.npz` (float32 leaves and a JSON `meta`; module docstring)."""
        leaves = jax.tree_util.tree_leaves(eqx.filter(self, eqx.is_array))
        arrays = {f"leaf_{i}": np.asarray(a, np.float32) for i, a in enumerate(leaves)}
        with open(path, "wb") as f:
            np.savez_compressed(f, meta=np.asarray(json.dumps(self.meta())), **arrays)


def load_motion_prior(path: str | os.PathLike, topology: Topology | str | None = None) -> MotionPrior:
    """Read a `MotionPrior` written by `MotionPrior.save`.

    **Arguments:** `path`; `topology`: when given, the file must have been trained on it.

    **Returns:** the `MotionPrior`. Raises `InputError` naming the file when it is not a motion
    prior, has another format version, a wrong topology or inconsistent arrays.
    """
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            arrays = {k: z[k] for k in z.files if k.startswith("leaf_")}
    except OSError as e:
        raise InputError(f"cannot read motion prior: {e}", path=path) from None
    except (KeyError, ValueError) as e:
        raise InputError(f"not a motion prior file (see MotionPrior.save): {e}", path=path) from None
    if meta.get("format") != FORMAT:
        raise InputError(f"not a motion prior file: format {meta.get('format')!r}, expected {FORMAT!r}", path=path)
    if meta.get("version") != FORMAT_VERSION:
        raise InputError(f"motion prior format version {meta.get('version')!r}; this skeljax reads version "
                         f"{FORMAT_VERSION} (retrain with benchmarks/train_prior.py or upgrade skeljax)", path=path)
    joints = tuple(meta["joints"])
    if topology is not None:
        topo = get_topology(topology)
        if joints != topo.joints:
            raise InputError(f"motion prior trained on joints {list(joints)}, not on topology {topo.name!r} "
                             f"({list(topo.joints)})", path=path)
    try:
        topo = Topology(name="motion_prior", joints=joints, parents=tuple(meta["parents"]))
    except (ValueError, TypeError) as e:
        raise InputError(f"motion prior: bad topology: {e}", path=path) from None
    skeleton = MotionPrior(topo, window=meta["window"], channels=meta["channels"], dilations=meta["dilations"],
                           fps=meta["fps"], training=json.dumps(meta.get("training", {})))
    params, static = eqx.partition(skeleton, eqx.is_array)
    leaves, treedef = jax.tree_util.tree_flatten(params)
    if len(arrays) != len(leaves):
        raise InputError(f"motion prior: {len(arrays)} arrays for a network of {len(leaves)}", path=path)
    new = []
    for i, leaf in enumerate(leaves):
        a = arrays[f"leaf_{i}"]
        if a.shape != leaf.shape:
            raise InputError(f"motion prior: array {i} has shape {a.shape}, the network needs {leaf.shape}", path=path)
        new.append(jnp.asarray(a))
    return eqx.combine(jax.tree_util.tree_unflatten(treedef, new), static)


def packaged_prior_path() -> str:
    """The path of the weights shipped with skeljax (Kinect v2, 21 joints; docs/learned_prior.md)."""
    return str(resources.files("skeljax").joinpath("_data", _PACKAGED_FILE))


def _resolve(model: str | os.PathLike) -> tuple[str, tuple[int, int]]:
    """The absolute path of a model name and its file's (modification time, size): the cache
    key, so that a file retrained in place is read again."""
    path = packaged_prior_path() if str(model) == PACKAGED else os.path.abspath(os.fspath(model))
    st = os.stat(path)
    return path, (st.st_mtime_ns, st.st_size)


@functools.lru_cache(maxsize=16)
def _cached_prior(path: str, stamp: tuple[int, int]) -> MotionPrior:
    return load_motion_prior(path)


@functools.lru_cache(maxsize=16)
def _digest(path: str, stamp: tuple[int, int]) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def get_motion_prior(model: str | os.PathLike | MotionPrior = PACKAGED) -> MotionPrior:
    """A `MotionPrior`: as given, the packaged one (`"packaged"`), or read from a path (cached
    while the file is unchanged)."""
    if isinstance(model, MotionPrior):
        return model
    return _cached_prior(*_resolve(model))


def model_digest(model: str | os.PathLike = PACKAGED) -> str:
    """SHA-256 of a model file's bytes (`"packaged"`: the shipped weights). The network's weights
    are compiled into a refinement's program as constants, so the program store keys a
    configuration with the term on this digest, not on the path alone."""
    return _digest(*_resolve(model))


# ---------------------------------------------------------------------------------------
# Inference on a clip


def window_starts(n_frames: int, window: int) -> tuple[int, ...]:
    """Start frames of the windows covering `n_frames` (hop `window // 2`, the last at the end)."""
    if n_frames <= window:
        return (0,)
    hop = max(window // 2, 1)
    starts = list(range(0, n_frames - window + 1, hop))
    if starts[-1] != n_frames - window:
        starts.append(n_frames - window)
    return tuple(starts)


def infill(
    prior: MotionPrior, x: Float[Array, "frames joints 3"], trusted: Bool[Array, "frames joints"] | Float[Array, "frames joints"]
) -> tuple[Float[Array, "frames joints 3"], Float[Array, "frames joints"]]:
    """The network's positions and standard deviations (m) for a whole clip, from its trusted
    joint-frames (`trusted`; the other positions are never read, NaN included): overlapping
    windows blended with triangular weights (module docstring). Pure and jittable."""
    f, n = x.shape[0], x.shape[1]
    t = prior.window
    m = jnp.asarray(trusted).astype(x.dtype)
    x = jnp.where(m[..., None] > 0, jnp.nan_to_num(x), 0.0)
    pad = max(t - f, 0)
    if pad:
        x = jnp.concatenate([x, jnp.zeros((pad, n, 3), x.dtype)])
        m = jnp.concatenate([m, jnp.zeros((pad, n), x.dtype)])
    total = f + pad
    starts = np.asarray(window_starts(total, t))
    idx = starts[:, None] + np.arange(t)[None, :]  # [windows, window]

    def one(xw, mw):
        local, centre, rot = normalise_window(xw, mw, prior.joints)
        pos, sigma = prior(local, mw)
        return pos @ rot + centre[None, None], sigma

    pos, sigma = jax.vmap(one)(x[idx], m[idx])
    ramp = np.minimum(np.arange(t) + 1.0, t - np.arange(t)).astype(np.float64)
    w = np.zeros(total)
    np.add.at(w, idx, np.broadcast_to(ramp, idx.shape))
    wts = jnp.asarray((ramp[None, :] / w[idx]), x.dtype)  # [windows, window], sums to 1 per frame
    flat = idx.reshape(-1)
    out_pos = jnp.zeros((total, n, 3), x.dtype).at[flat].add((pos * wts[..., None, None]).reshape(-1, n, 3))
    out_var = jnp.zeros((total, n), x.dtype).at[flat].add((sigma**2 * wts[..., None]).reshape(-1, n))
    return out_pos[:f], jnp.sqrt(out_var[:f])


# ---------------------------------------------------------------------------------------
# The energy term


def stretch_lengths(trusted: Bool[Array, "frames joints"]) -> Int[Array, "frames joints"]:
    """Per joint-frame, the length (frames) of the stretch of consecutive untrusted frames it lies
    in; 0 on trusted joint-frames."""
    t = trusted.shape[0]
    frames = jnp.arange(t)[:, None]
    prev = jax.lax.cummax(jnp.where(trusted, frames, -1), axis=0)
    nxt = jax.lax.cummin(jnp.where(trusted, frames, t), axis=0, reverse=True)
    return jnp.where(trusted, 0, nxt - prev - 1)


# Other topologies onto the model's, by joint name: per preset, its names that differ from
# Kinect v2's (the rest match by name). A table applies to a clip that has its root joint.
# Kinect v1 is `skeljax._opensim.KINECT_V1` (HipCenter → SpineBase, Spine → SpineMid,
# ShoulderCenter → SpineShoulder; no Neck). Azure Kinect: PELVIS, SPINE_NAVEL, SPINE_CHEST, NECK,
# HEAD and the limbs by name (its clavicles, hand tips, thumbs and face joints are not mapped).
# NuiTrack: Waist, Torso, its Neck (at the neck base, where its collars are) onto SpineShoulder,
# Head and the limbs (no Neck, no feet).
_AZURE_TO_V2 = {"PELVIS": "SpineBase", "SPINE_NAVEL": "SpineMid", "SPINE_CHEST": "SpineShoulder", "NECK": "Neck",
                "HEAD": "Head", **{f"{a.upper()}_{s.upper()}": f"{a}{s}" for s in ("Left", "Right")
                                   for a in ("Shoulder", "Elbow", "Wrist", "Hand", "Hip", "Knee", "Ankle", "Foot")}}
_NUITRACK_TO_V2 = {"Waist": "SpineBase", "Torso": "SpineMid", "Neck": "SpineShoulder",
                   **{f"{s}{a}": f"{a}{s}" for s in ("Left", "Right")
                      for a in ("Shoulder", "Elbow", "Wrist", "Hand", "Hip", "Knee", "Ankle")}}


def _alias_tables() -> tuple[dict[str, str], ...]:
    from ._opensim import KINECT_V1

    return (dict(KINECT_V1), _AZURE_TO_V2, _NUITRACK_TO_V2)


def _canonical(joints: tuple[str, ...]) -> tuple[str, ...]:
    """The joints' Kinect v2 names: renamed by the table whose root (the name it maps onto
    SpineBase) the joints hold, else as they are."""
    for table in _alias_tables():
        root = next(k for k, v in table.items() if v == "SpineBase")
        if root in joints:
            return tuple(table.get(n, n) for n in joints)
    return tuple(joints)


MIN_MAPPED = 2 / 3  # of the model's joints a clip must have (by name, after mapping)


@functools.cache
def model_joint_map(model_joints: tuple[str, ...], clip_joints: tuple[str, ...], model: str = "") -> np.ndarray:
    """Per model joint, the index of the clip joint it is (int `[model_joints]`; −1 where the clip
    has none): matched by name after renaming both to Kinect v2's names (`_canonical`: Kinect v1,
    Azure Kinect and NuiTrack presets); the identity for a clip of the model's own topology, and a
    prefix for a superset of it (Kinect v2's 25 joints for the 21-joint model). Static: derived
    from the names alone, so it is fixed at trace time.

    Raises `ValueError` where the clip lacks the model's root (its first joint, `SpineBase` for
    the packaged model) or has fewer than `MIN_MAPPED` of its joints.
    """
    index: dict[str, int] = {}
    for i, n in enumerate(_canonical(clip_joints)):
        index.setdefault(n, i)
    canon = _canonical(model_joints)
    cols = np.asarray([index.get(n, -1) for n in canon], dtype=np.intp)
    missing = [model_joints[k] for k in np.flatnonzero(cols < 0)]
    root = model_joints[0]
    if cols[0] < 0 or np.mean(cols >= 0) < MIN_MAPPED:
        why = (f"its root {root!r} has no counterpart" if cols[0] < 0 else
               f"only {int(np.sum(cols >= 0))} of its {len(model_joints)} joints have one (at least "
               f"{int(np.ceil(MIN_MAPPED * len(model_joints)))} are needed)")
        raise ValueError(f"learned prior {model!r} was trained on joints {list(model_joints)}; this clip lacks "
                         f"{missing} (joints {list(clip_joints)}; mapped by name, Kinect v1, Azure Kinect and "
                         f"NuiTrack names included): {why}. Train one on this topology (skeljax.train_motion_prior)")
    cols.setflags(write=False)
    return cols


@functools.cache
def proxy_joints(model_parents: tuple[int, ...], cols: tuple[int, ...]) -> tuple[tuple[int, int, int], ...]:
    """For the model joints a clip lacks (`cols[j] < 0`, `model_joint_map`) that sit between a
    parent and a single child the clip has (Kinect v1's and NuiTrack's Neck, between SpineShoulder
    and Head): `(joint, parent's clip column, child's clip column)`. Their network input is the
    midpoint of the two, trusted where both are: a joint absent from every frame is a pattern the
    network never saw in training, and it degrades the infill of the others (docs/learned_prior.md).
    Static, like the map."""
    out = []
    for j, c in enumerate(cols):
        kids = [k for k, p in enumerate(model_parents) if p == j]
        p = model_parents[j]
        if c < 0 and p >= 0 and len(kids) == 1 and cols[p] >= 0 and cols[kids[0]] >= 0:
            out.append((j, int(cols[p]), int(cols[kids[0]])))
    return tuple(out)


def _model_name(value: Any) -> str:
    if isinstance(value, MotionPrior):
        raise TypeError("LearnedPriorTerm(model=...) takes a path or 'packaged' (save the MotionPrior first), "
                        "so that a configuration stays plain data")
    return str(os.fspath(value))


class LearnedPriorTerm(AbstractTerm):
    """A learned motion prior: `weight · Σ_t Σ_i (1 − r) · c · |v̂ − q|²` over the joint-frames
    that trust detection did not trust (`r` = `EnergyArgs.reliable`) in stretches of at least
    `min_frames` frames, with `q` the infill of the
    network (`MotionPrior`) run on the trusted observations before the solve, and its confidence
    `c = (sigma_ref / max(σ, sigma_floor))²` from the predicted standard deviation `σ` (unitless:
    1 where the network expects a `sigma_ref` error). The infill does not depend on the unknowns,
    so the term is quadratic in them.

    **Fields:** `weight` (default 0.05, with `min_frames` 45: on the held-out benchmark of
    `benchmarks/learned_prior.py` the setting that keeps clean frames within 1 % of the default
    configuration's error; docs/learned_prior.md); `model`: `"packaged"` (the default, the weights shipped with skeljax:
    Kinect v2 topology, 21 joints; docs/learned_prior.md) or the path of a `MotionPrior.save` file
    (read and checked when the term is built); `sigma_ref`, `sigma_floor` (m); `min_frames`: the
    term acts only inside untrusted stretches (per joint, consecutive untrusted frames) of at
    least this many frames (an array leaf, like the weight: variants share one program); shorter
    ones are left to the other terms, which fill them better (docs/learned_prior.md). The clip's joints
    are mapped onto the model's by name (`model_joint_map`: Kinect v1's HipCenter, Spine and
    ShoulderCenter onto SpineBase, SpineMid and SpineShoulder, Azure Kinect's and NuiTrack's
    names likewise); a model joint the clip lacks goes into the network untrusted and is
    infilled (where it sits between a parent and a single child the clip has, as Kinect v1's Neck
    does, its input is their midpoint, trusted where both are: `proxy_joints`); it gets no
    residual, and clip joints the model lacks (Kinect v2's hand tips) get none either. A clip without the model's root or with fewer than 2/3 of its
    joints raises `ValueError`. The clip must be at the model's frame rate (30 Hz for the
    packaged one; not checked).
    """

    weight: Float[Array, ""] = eqx.field(default=0.05, converter=_scalar)
    model: str = eqx.field(default=PACKAGED, static=True, converter=_model_name)
    sigma_ref: Float[Array, ""] = eqx.field(default=0.05, converter=_scalar)
    sigma_floor: Float[Array, ""] = eqx.field(default=0.02, converter=_scalar)
    min_frames: Float[Array, ""] = eqx.field(default=45.0, converter=_scalar)
    name: str = eqx.field(default="learned_prior", static=True)

    def __check_init__(self):
        super().__check_init__()
        try:
            get_motion_prior(self.model)
        except FileNotFoundError as e:
            raise InputError(f"motion prior not found: {e}", path=self.model) from None

    @property
    def prior(self) -> MotionPrior:
        return get_motion_prior(self.model)

    def program_identity(self) -> str:
        """What the program store adds to this term's key: the model file's digest (its weights
        become constants of the compiled program; a file retrained in place must not load the
        program of the old weights)."""
        return model_digest(self.model)

    def _columns(self, data: EnergyArgs) -> np.ndarray:
        """Per model joint, the clip's column (`model_joint_map`; −1 where the clip lacks it)."""
        return model_joint_map(self.prior.joints, tuple(data.joint_names), self.model)

    def target(self, data: EnergyArgs) -> tuple[Float[Array, "frames model_joints 3"], Float[Array, "frames model_joints"], np.ndarray]:
        """The infill `q`, the confidence `c` (both on the model's joints, gradient-free) and, per
        model joint, the clip's column (−1 where the clip lacks the joint: it goes in untrusted,
        so the network infills it, and gets no residual)."""
        cols = self._columns(data)
        have = cols >= 0
        take = np.where(have, cols, 0)
        ok = (data.reliable & data.valid) & (data.frame_mask[:, None] > 0)  # [frames, clip joints]
        trusted = ok[:, take] & jnp.asarray(have)[None, :]
        x = jax.lax.stop_gradient(data.observed[:, take])
        for j, a, b in proxy_joints(self.prior.parents, tuple(int(c) for c in cols)):
            x = x.at[:, j].set(0.5 * (data.observed[:, a] + data.observed[:, b]))
            trusted = trusted.at[:, j].set(ok[:, a] & ok[:, b])
        q, sigma = infill(self.prior, jax.lax.stop_gradient(x), trusted)
        c = (self.sigma_ref / jnp.maximum(sigma, self.sigma_floor)) ** 2
        return jax.lax.stop_gradient(q), jax.lax.stop_gradient(c), cols

    def _mask(self, data: EnergyArgs, cols: np.ndarray) -> Float[Array, "frames mapped"]:
        """1 on the untrusted joint-frames in untrusted stretches of ≥ `min_frames` frames, on the
        clip's columns `cols` (the mapped model joints, in the model's order)."""
        trusted = data.reliable[:, cols] | (data.frame_mask[:, None] <= 0)
        long = stretch_lengths(trusted) >= self.min_frames
        untrusted = (~trusted & long).astype(data.observed.dtype)
        return data.frame_mask[:, None] * untrusted

    def _mapped(self, data: EnergyArgs):
        """`q`, `c` `[frames, mapped]` on the model joints the clip has and their clip columns."""
        q, c, cols = self.target(data)
        keep = np.flatnonzero(cols >= 0)
        return q[:, keep], c[:, keep], cols[keep]

    def residuals(self, y, data):
        q, c, cols = self._mapped(data)
        w = self._mask(data, cols) * c
        return jnp.sqrt(w)[..., None] * (y[0][:, cols] - q.astype(y[0].dtype))

    def curvature(self, y, data):
        q, c, cols = self._mapped(data)
        w = self._mask(data, cols) * c
        return jnp.zeros_like(y[0]).at[:, cols].set(2.0 * jnp.broadcast_to(w[..., None], (*w.shape, 3)))


# ---------------------------------------------------------------------------------------
# Training


@dataclasses.dataclass(frozen=True)
class _Chains:
    arms: tuple[tuple[int, ...], ...]  # per side: shoulder, elbow, wrist, hand
    legs: tuple[tuple[int, ...], ...]  # per side: knee, ankle, foot (hip first)


def _chains(joints: tuple[str, ...]) -> _Chains:
    index = {n: i for i, n in enumerate(joints)}
    arms, legs = [], []
    for side in ("Left", "Right"):
        arm = [index[f"{j}{side}"] for j in ("Shoulder", "Elbow", "Wrist", "Hand") if f"{j}{side}" in index]
        leg = [index[f"{j}{side}"] for j in ("Hip", "Knee", "Ankle", "Foot") if f"{j}{side}" in index]
        arms.append(tuple(arm))
        legs.append(tuple(leg))
    return _Chains(tuple(arms), tuple(legs))


def _log_uniform(rng: np.random.Generator, lo: int, hi: int) -> int:
    return int(np.clip(np.round(np.exp(rng.uniform(np.log(lo), np.log(hi + 1)))), lo, hi))


def failure_mask(rng: np.random.Generator, frames: int, joints: tuple[str, ...], events: float = 2.0,
                 max_frames: int = 90) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A training mask shaped like real tracking failures.

    **Returns:** `hidden` bool `[frames, joints]` (joint-frames the network must infill: limb-wise
    stretches of a log-uniform 1–`max_frames` frames from the elbow, wrist, knee or ankle down,
    whole-arm drops from the shoulder, ~1 % isolated joint-frames), `frozen` int `[frames,
    joints]`: −1 where the input is true, else the frame whose position the input repeats (a
    freeze the tracker reports as tracked), and `snapped` int `[frames, joints]`: −1, else the
    joint (the same side's hip) at which the input puts a wrist and hand (Kinect's guess for a
    hidden hand: a hand-to-hip snap; reported tracked, with a random middle part of it hidden, as
    trust detection catches part of such a snap). `events` is the mean number of failure events.
    """
    n = len(joints)
    hidden = rng.random((frames, n)) < 0.01
    frozen = np.full((frames, n), -1)
    snapped = np.full((frames, n), -1)
    ch = _chains(joints)
    for _ in range(1 + rng.poisson(events)):
        length = min(_log_uniform(rng, 1, max_frames), frames)
        start = int(rng.integers(0, frames - length + 1))
        kind = rng.random()
        side = int(rng.integers(2))
        if kind < 0.45:  # a limb from the elbow or wrist down
            arm = ch.arms[side]
            chain = arm[int(rng.integers(1, max(len(arm) - 1, 2))):] if len(arm) > 2 else arm
        elif kind < 0.6:  # a whole arm
            chain = ch.arms[side]
        elif kind < 0.85:  # a leg from the knee or ankle down
            leg = ch.legs[side]
            chain = leg[int(rng.integers(1, max(len(leg) - 1, 2))):] if len(leg) > 2 else leg
        elif kind < 0.93 or len(ch.arms[side]) < 3 or not ch.legs[side]:  # a freeze, reported tracked
            chain = ch.arms[side][1:] if rng.random() < 0.7 else ch.legs[side][1:]
            frozen[start:start + length, list(chain)] = start
            continue
        else:  # a hand-to-hip snap: the wrist and hand at the hip, reported tracked
            chain = ch.arms[side][2:]
            snapped[start:start + length, list(chain)] = ch.legs[side][0]
            if rng.random() < 0.5:
                a, b = sorted(int(v) for v in rng.integers(start, start + length + 1, 2))
                hidden[a:b, list(chain)] = True
            continue
        hidden[start:start + length, list(chain)] = True
    frozen[hidden] = -1
    snapped[hidden] = -1
    frozen[snapped >= 0] = -1
    return hidden, frozen, snapped


def _mirror_perm(joints: tuple[str, ...]) -> np.ndarray:
    index = {n: i for i, n in enumerate(joints)}
    perm = np.arange(len(joints))
    for name, i in index.items():
        for a, b in (("Left", "Right"), ("Right", "Left")):
            if name.endswith(a) and name[: -len(a)] + b in index:
                perm[i] = index[name[: -len(a)] + b]
    return perm


def prior_loss(prior: MotionPrior, inputs, trusted, targets, weight) -> Float[Array, ""]:
    """Mean Gaussian negative log-likelihood (3-D, per joint-frame, metres) of `targets` under
    the network's output on the normalised `inputs`, over the joint-frames with `weight` > 0,
    plus the squared error in units of 10 cm (a well-conditioned start; a larger unit would let
    long gaps' errors drown the short ones'). Batched `[batch, window, …]`."""

    def one(x, m, y, w):
        local, centre, rot = normalise_window(x, m, prior.joints)
        pos, sigma = prior(local, m)
        e2 = jnp.sum((pos - (y - centre[None, None]) @ rot.T) ** 2, axis=-1)
        nll = 0.5 * e2 / sigma**2 + 3.0 * jnp.log(sigma)
        return jnp.sum(w * (nll + 0.5 * e2 / 0.1**2)), jnp.sum(w)

    total, count = jax.vmap(one)(inputs, trusted, targets, weight)
    return jnp.sum(total) / jnp.maximum(jnp.sum(count), 1.0)


class TrainingData(eqx.Module):
    """Training windows' sources: `clean` and `noisy` positions `[clips, frames, joints, 3]` of
    equal-length pieces (metres, camera coordinates), as `prepare_training_data` builds them."""

    clean: np.ndarray
    noisy: np.ndarray


def prepare_training_data(clips: Sequence[Clip], window: int, topology: Topology | str = "kinect_v2_21",
                          fps: float = 30.0, placements: int = 2, seed: int = 0) -> TrainingData:
    """Clean clips → placed in front of a virtual camera (random yaw ±60°, depth 1.8–3.5 m,
    height 0.7–1.1 m), Kinect-like jitter and breathing added (`synth.corrupt` with the mild,
    moderate or severe noise and no gross errors), cut into pieces of `window` frames (hop
    `window // 4`). Clips shorter than a window are skipped."""
    from . import synth

    topo = get_topology(topology)
    rng = np.random.default_rng(seed)
    quiet = {k: 0.0 for k in ("outlier_rate", "swap_rate", "limb_swap_rate", "body_swap_rate", "occlusion_rate",
                              "collapse_rate", "snap_rate", "mirror_rate", "rotate_arm_rate", "rotate_leg_rate")}
    models = [dataclasses.replace(synth.noise_model(s), **quiet) for s in ("mild", "moderate", "severe")]
    clean, noisy = [], []
    for i, clip in enumerate(clips):
        c = clip if clip.topology == topo else clip.to_topology(topo)
        if abs(c.fps - fps) > 1e-6:
            c = synth.resample(c, fps)
        if c.n_frames < window:
            continue
        for k in range(placements):
            placed = synth.place_in_camera(c, distance=rng.uniform(1.8, 3.5), height=rng.uniform(0.7, 1.1),
                                           yaw=rng.uniform(-60, 60))
            cor = synth.corrupt(placed, models[(i + k) % 3], seed=int(rng.integers(1 << 30)))
            for s in range(0, c.n_frames - window + 1, max(window // 4, 1)):
                clean.append(np.asarray(placed.positions[s:s + window], np.float32))
                noisy.append(np.asarray(cor.clip.positions[s:s + window], np.float32))
    if not clean:
        raise ValueError(f"prepare_training_data: no clip has {window} frames")
    return TrainingData(np.stack(clean), np.nan_to_num(np.stack(noisy)))


def sample_batch(rng: np.random.Generator, data: TrainingData, batch: int, joints: tuple[str, ...],
                 mirror: bool = True) -> tuple[np.ndarray, ...]:
    """`inputs, trusted, targets, weight` for one batch of random windows (`failure_mask`)."""
    idx = rng.integers(0, data.clean.shape[0], batch)
    y = data.clean[idx].copy()
    x = data.noisy[idx].copy()
    t, n = y.shape[1], y.shape[2]
    perm = _mirror_perm(joints)
    trusted = np.ones((batch, t, n), np.float32)
    weight = np.zeros((batch, t, n), np.float32)
    for b in range(batch):
        if mirror and rng.random() < 0.5:
            y[b], x[b] = y[b][:, perm], x[b][:, perm]
            y[b][..., 0] *= -1
            x[b][..., 0] *= -1
        hidden, frozen, snapped = failure_mask(rng, t, joints)
        fr, jn = np.nonzero(frozen >= 0)
        x[b][fr, jn] = x[b][frozen[fr, jn], jn]
        fr, jn = np.nonzero(snapped >= 0)
        x[b][fr, jn] = x[b][fr, snapped[fr, jn]] + rng.normal(0.0, 0.03, 3)  # one offset per window
        wrong = (frozen >= 0) | (snapped >= 0)
        trusted[b][hidden] = 0.0
        x[b][hidden] = 0.0
        weight[b][hidden] = 1.0
        weight[b][wrong] = 1.0
        weight[b] += 0.05 * (~hidden & ~wrong)  # a little denoising on the trusted ones
    return x, trusted, y, weight


def train_motion_prior(
    clips: Sequence[Clip] | TrainingData,
    *,
    steps: int = 3000,
    batch: int = 32,
    learning_rate: float = 2e-3,
    seed: int = 0,
    topology: Topology | str = "kinect_v2_21",
    window: int = 128,
    channels: int = 96,
    dilations: Sequence[int] = (1, 2, 4, 8, 16, 32, 1, 2),
    fps: float = 30.0,
    validation: TrainingData | None = None,
    log=None,
    log_every: int = 100,
    training: dict | None = None,
) -> tuple[MotionPrior, list[dict]]:
    """Train a `MotionPrior` by masked-motion modelling on clean motion (module docstring).

    **Arguments:** `clips` (clean clips, e.g. motion capture read with `skeljax.read`, or a
    `prepare_training_data` result); `steps` of Adam (`optax.adamw`, cosine-decayed
    `learning_rate`, gradient clipping at 1) on `batch` windows; `seed` fixes everything;
    `topology`, `window`, `channels`, `dilations`, `fps`: the network; `validation`: windows to
    report the loss on (fixed masks; the parameters at the logged step of the lowest validation
    loss are returned: early stopping); `log`: a callable taking one line; `training`: a record
    stored in the file's metadata.

    **Returns:** the trained `MotionPrior` and the history (`step`, `loss`, `val_loss`).
    """
    import optax

    topo = get_topology(topology)
    data = clips if isinstance(clips, TrainingData) else prepare_training_data(clips, window, topo, fps, seed=seed)
    key = jax.random.PRNGKey(seed)
    prior = MotionPrior(topo, window=window, channels=channels, dilations=dilations, fps=fps, key=key,
                        training=json.dumps(training or {}))
    schedule = optax.warmup_cosine_decay_schedule(0.0, learning_rate, min(200, steps // 10 + 1), max(steps, 2),
                                                  learning_rate * 0.05)
    opt = optax.chain(optax.clip_by_global_norm(1.0), optax.adamw(schedule, weight_decay=1e-4))
    params, static = eqx.partition(prior, eqx.is_array)
    state = opt.init(params)

    @jax.jit
    def step(params, state, x, m, y, w):
        def loss_fn(p):
            return prior_loss(eqx.combine(p, static), x, m, y, w)

        loss, grads = jax.value_and_grad(loss_fn)(params)
        updates, state = opt.update(grads, state, params)
        return optax.apply_updates(params, updates), state, loss

    eval_loss = jax.jit(lambda p, x, m, y, w: prior_loss(eqx.combine(p, static), x, m, y, w))
    val_batch = None
    if validation is not None:
        vrng = np.random.default_rng(seed + 1)
        val_batch = [sample_batch(vrng, validation, batch, topo.joints, mirror=False) for _ in range(4)]
    rng = np.random.default_rng(seed)
    history, running = [], []
    best, best_loss = params, np.inf
    for i in range(1, steps + 1):
        x, m, y, w = sample_batch(rng, data, batch, topo.joints)
        params, state, loss = step(params, state, x, m, y, w)
        running.append(float(loss))
        if i % log_every == 0 or i == steps:
            rec = {"step": i, "loss": float(np.mean(running))}
            running = []
            if val_batch is not None:
                rec["val_loss"] = float(np.mean([eval_loss(params, *b) for b in val_batch]))
                if rec["val_loss"] < best_loss:
                    best, best_loss = params, rec["val_loss"]
            history.append(rec)
            if log is not None:
                log(json.dumps(rec))
    return eqx.combine(best if val_batch is not None else params, static), history
