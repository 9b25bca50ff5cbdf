# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Energy variants: a new term in a few lines, compared with the default on ground truth
#
# skeljax's energy is a tuple of terms (`skeljax.AbstractTerm`), each a weighted sum of squared
# residuals. A research variant is a new term class and a new tuple: nothing in the solver changes.
# Here we write a **jerk penalty** (third differences of the joint trajectories) using only the
# public API, add it to the default composition, and measure it against ground truth on the
# built-in synthetic Kinect recordings (`skeljax.synth`: clean motion, Kinect-like corruption).

# %%
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import skeljax


class JerkTerm(skeljax.AbstractTerm):
    """`weight · (fps/30)⁶ Σ_t Σ_i |x(t+2) − 3x(t+1) + 3x(t) − x(t−1)|²` over real frames."""

    weight: jax.Array = eqx.field(default=0.05, converter=jnp.asarray)
    name: str = eqx.field(default="jerk", static=True)

    def residuals(self, y, data):
        x, m = y[0], data.frame_mask
        jerk = x[3:] - 3 * x[2:-1] + 3 * x[1:-2] - x[:-3]
        real = m[3:] * m[2:-1] * m[1:-2] * m[:-3]
        return ((data.fps / 30.0) ** 3 * jnp.sqrt(real))[:, None, None] * jerk


# %% [markdown]
# The term gives no curvature hint, so the solver probes its Hessian diagonal itself
# (`skeljax._solve.probed_curvature`): correct for any term, and cheap for local ones.
# Variants are configurations, all through the same `skeljax.refine`: here the default and the
# default with the jerk term (robust data terms and the other built-in variants are measured in
# `benchmarks/results/accuracy.md`).

# %%
default = skeljax.RefineConfig()
variants = {
    "default": default,
    "default + jerk": default.replace(terms=(*default.terms, JerkTerm(0.05))),
}
# 96 frames each: a length bucket of the grid below, so it reuses the compiled program.
clips = [skeljax.synth.kinect_like_demo(seed=s, severity="moderate", seconds=3.2) for s in (0, 1)]
rows = {}
for name, config in variants.items():
    errors, steps = [], []
    for clean, noisy in clips:
        r = skeljax.refine(noisy.clip, config)
        errors.append(skeljax.mean_joint_error(r.positions, clean.positions))
        steps.append(r.steps)
    rows[name] = (1000 * np.mean(errors), np.mean(steps))
raw = 1000 * np.mean([skeljax.mean_joint_error(n.clip.positions, c.positions) for c, n in clips])
print(f"{'':<20} {'MPJPE (mm)':>11} {'steps':>6}")
print(f"{'raw input':<20} {raw:>11.2f}")
for name, (e, s) in rows.items():
    print(f"{name:<20} {e:>11.2f} {s:>6.0f}")

# %% [markdown]
# A term's weight is a leaf like any other: a grid over it is one compiled program per length
# bucket (`skeljax.search.weight_grid`), and `skeljax.search.tune` differentiates through the
# solve with respect to it.

# %%
import matplotlib.pyplot as plt

grid = skeljax.search.weight_grid(
    [n.clip for _, n in clips], {"jerk": [0.01, 0.3, 10.0]}, references=[c for c, _ in clips],
    config=variants["default + jerk"], strategy="loop",
)
fig, ax = plt.subplots(figsize=(5, 3))
ax.semilogx(grid.weights["jerk"], 1000 * grid.values, "o-", label="default + jerk")
ax.axhline(rows["default"][0], color="grey", ls="--", label="default")
ax.set_xlabel("jerk weight")
ax.set_ylabel("MPJPE (mm)")
ax.legend()
fig.tight_layout()
plt.show()
