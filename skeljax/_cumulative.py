"""Running sums, maxima and minima along the frame axis, as one sequential `lax.scan`.

JAX lowers `cumsum`, `cummax` and `cummin` to a reduce-window as long as the axis, which XLA:CPU
(jaxlib 0.10.2) runs far slower than a loop over the frames: over a `[385, 767]` array (the
repetition fill's offset diagonals at 384 frames) 2.3 ms against 0.22 ms for a running sum and 4.1
against 0.14 ms for an integer running maximum; 4–6× over `[384, 25]` and 5–10× over `[8192, 25]`
(`lab/results/cumulative.md`). Maxima and minima are exact either way; a sequential sum
rounds differently from XLA's (float32: about 3·10⁻⁵ relative after 385 terms against 1·10⁻⁵).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Shaped


def _running(op, x: Shaped[Array, "frames *rest"], reverse: bool, start=None) -> Shaped[Array, "frames *rest"]:
    """`op` accumulated over the frames from `start` (default: the first frame taken, which
    `op` leaves unchanged when it is idempotent, as max and min are)."""

    def step(carry, row):
        carry = op(carry, row)
        return carry, carry

    if x.shape[0] == 0:
        return x
    if start is None:
        start = x[-1] if reverse else x[0]
    _, out = jax.lax.scan(step, start, x, reverse=reverse)
    return out


def running_sum(x: Shaped[Array, "frames *rest"], reverse: bool = False) -> Shaped[Array, "frames *rest"]:
    """`jnp.cumsum(x, axis=0)` (from the last frame with `reverse`)."""
    return _running(jnp.add, x, reverse, jnp.zeros(x.shape[1:], x.dtype))


def running_max(x: Shaped[Array, "frames *rest"], reverse: bool = False) -> Shaped[Array, "frames *rest"]:
    """`jax.lax.cummax(x, axis=0, reverse=reverse)`, the same values."""
    return _running(jnp.maximum, x, reverse)


def running_min(x: Shaped[Array, "frames *rest"], reverse: bool = False) -> Shaped[Array, "frames *rest"]:
    """`jax.lax.cummin(x, axis=0, reverse=reverse)`, the same values."""
    return _running(jnp.minimum, x, reverse)
