"""The groups of left/right pairs a tracker can exchange together, and the frames repaired per
group (numpy only: the CLI prints these counts on its lean path without importing JAX's solver
stack; the repair itself is `skeljax._swaps`)."""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
from jaxtyping import Array, Bool

from ._topology import Topology, _role


@dataclasses.dataclass(frozen=True)
class SwapGroup:
    """One group of symmetric pairs that a tracker can exchange together.

    **Fields:** `name` ("arms", "legs", or the top joint's name without its side); `pairs`:
    `(left, right)` joint indices, parents first; `depth`: each pair's level below the group's
    top pair (0); `below`: for each pair, the indices into `pairs` of the pairs at or below it.
    """

    name: str
    pairs: tuple[tuple[int, int], ...]
    depth: tuple[int, ...]
    below: tuple[tuple[int, ...], ...]


_ARM_ROLES = {"shoulder", "elbow", "wrist", "hand"}
_LEG_ROLES = {"hip", "knee", "ankle", "foot"}


def _group_name(topology: Topology, pairs) -> str:
    roles = {_role(topology.joints[a]) for a, _ in pairs}
    if roles & _ARM_ROLES and not roles & _LEG_ROLES:
        return "arms"
    if roles & _LEG_ROLES and not roles & _ARM_ROLES:
        return "legs"
    name = topology.joints[pairs[0][0]]
    for side in ("Left", "LEFT", "left", "_L", "L_", "_l"):
        name = name.replace(side, "")
    return name.strip("_") or topology.joints[pairs[0][0]]


@functools.cache
def swap_groups(topology: Topology) -> tuple[SwapGroup, ...]:
    """The groups of `topology.symmetric` pairs: a pair whose left joint's parent is no pair's
    left joint starts a group; the pairs whose left joints descend from it through pairs join it."""
    index = topology.index
    pair_of = {index[a]: index[b] for a, b in topology.symmetric}
    groups = []
    for a, b in sorted(pair_of.items()):
        if topology.parents[a] in pair_of:
            continue
        members, depth, stack = [], [], [(a, 0)]
        while stack:
            j, d = stack.pop(0)
            members.append((j, pair_of[j]))
            depth.append(d)
            stack.extend((c, d + 1) for c, p in enumerate(topology.parents) if p == j and c in pair_of)
        below = []
        for j, _ in members:
            def descends(c, j=j):
                while c != -1 and c != j:
                    c = topology.parents[c]
                return c == j
            below.append(tuple(k for k, (c, _) in enumerate(members) if descends(c)))
        groups.append(SwapGroup(_group_name(topology, members), tuple(members), tuple(depth), tuple(below)))
    names = [g.name for g in groups]
    return tuple(
        dataclasses.replace(g, name=f"{g.name}{names[:i].count(g.name) + 1}") if names.count(g.name) > 1 else g
        for i, g in enumerate(groups)
    )


def swap_counts(swapped: Bool[Array | np.ndarray, "frames joints"], topology: Topology) -> dict[str, int]:
    """Frames with a repaired swap, per group (`swap_groups` names), plus `"body"`: frames where
    every group's top pair was exchanged (a whole-body flip; those frames count there only)."""
    s = np.asarray(swapped, bool)
    groups = swap_groups(topology)
    if not groups:
        return {}
    per = np.stack([s[:, [j for pair in g.pairs for j in pair]].any(-1) for g in groups], axis=-1)
    body = np.stack([s[:, g.pairs[0][0]] for g in groups], axis=-1).all(-1) if len(groups) > 1 else np.zeros(len(s), bool)
    out = {g.name: int((per[:, i] & ~body).sum()) for i, g in enumerate(groups)}
    out["body"] = int(body.sum())
    return out
