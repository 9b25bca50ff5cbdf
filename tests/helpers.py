"""Small deterministic test clips: a symmetric skeleton with constant bone lengths in smooth motion."""

import os

import numpy as np

import skeljax
from skeljax._topology import KINECT_V2_21


def clean_motion(n_frames=60, topology=KINECT_V2_21, seed=0, fps=30.0):
    """Positions [F, J, 3] (metres, camera coordinates, ~2.5 m in front) with exact constant bone
    lengths, left/right symmetric, every bone rotating smoothly."""
    rng = np.random.default_rng(seed)
    J = topology.n_joints
    offsets = rng.normal(size=(J, 3))
    offsets /= np.linalg.norm(offsets, axis=1, keepdims=True)
    offsets *= rng.uniform(0.12, 0.4, (J, 1))
    for a, b in topology.symmetric:
        offsets[topology.index[b]] = offsets[topology.index[a]] * np.array([-1.0, 1.0, 1.0])
    t = np.arange(n_frames) / fps
    pos = np.zeros((n_frames, J, 3))
    order, stack = [], [topology.parents.index(-1)]
    while stack:
        j = stack.pop()
        order.append(j)
        stack.extend(c for c, p in enumerate(topology.parents) if p == j)
    for j in order:
        p = topology.parents[j]
        if p < 0:
            pos[:, j] = np.stack([0.3 * np.sin(t), 0.9 + 0.05 * np.cos(2 * t), 2.5 + 0.2 * np.sin(0.5 * t)], 1)
            continue
        ang = 0.7 * np.sin(2 * np.pi * 0.4 * t + j)
        c, s = np.cos(ang), np.sin(ang)
        o = offsets[j]
        pos[:, j] = pos[:, p] + np.stack([c * o[0] - s * o[2], np.full(n_frames, o[1]), s * o[0] + c * o[2]], 1)
    return pos


def true_lengths(pos, topology=KINECT_V2_21):
    bones = np.array(topology.bones)
    return np.linalg.norm(pos[0, bones[:, 1]] - pos[0, bones[:, 0]], axis=-1)


def noisy_clip(n_frames=60, sigma=0.01, seed=0, topology=KINECT_V2_21):
    clean = clean_motion(n_frames, topology, seed)
    rng = np.random.default_rng(seed + 1)
    noisy = clean + rng.normal(scale=sigma, size=clean.shape)
    return clean, skeljax.Clip(noisy, topology=topology)


def float32_env(**extra: str) -> dict[str, str]:
    """This process's environment without `JAX_ENABLE_X64` (the suite runs in float64), plus
    `extra`: for a subprocess that runs skeljax in float32, as the CLI does by default."""
    env = {k: v for k, v in os.environ.items() if k != "JAX_ENABLE_X64"}
    env.update(extra)
    return env
