"""Cluster dispatch: a grid search's blocks solved on a Dask cluster (`skeljax search --dask`,
`weight_grid(..., dask=...)`), the same statistics as in-process.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .._cache import enable_compilation_cache
from .._config import RefineConfig
from .._dask import _apply_jax_flags, _completed, _distributed, _jax_flags, _NoWorkers, worker_count
from .._errors import ClusterError
from ._lanes import _Bucket, block_statistics


def _block_task(arrays, targets, probes, weights, criteria, config: dict, topology, chunk, strategy,
                jax_flags: dict):
    """Run on a Dask worker: `block_statistics` of one block."""
    _apply_jax_flags(jax_flags)
    enable_compilation_cache()
    return block_statistics(arrays, targets, probes, weights, criteria, RefineConfig.from_dict(config), topology,
                            chunk=chunk, strategy=strategy)


def _on_cluster(client, buckets: list[_Bucket], weights: dict, config, *, chunk, strategy: str,
                tasks_per_worker: int = 4) -> list[tuple[dict, Any]]:
    """`search --dask` / `grid(…, dask=…)`: the buckets solved on a Dask cluster (`skeljax._dask`).

    The client reads the clips and plans the search as in-process (one `_Bucket` per set of inputs
    × topology × length bucket); each bucket is cut into blocks of grid points × clips of about
    equal cost (lanes × frames), about `tasks_per_worker` per worker in all, submitted bucket after
    bucket (each worker process compiles a bucket once at most; blocks are not pinned to workers:
    Dask strands a task pinned to a worker that dies). A worker returns only the criteria's
    additive statistics (`_block_task`); the client assembles them exactly where the in-process
    loop puts them, so the result is the same: per bucket `block_statistics`'s `(statistics,
    converged)` over all its points and clips. A block that kills workers repeatedly, or a cluster
    left without workers, is a `ClusterError`."""
    distributed = _distributed()
    flags = _jax_flags()
    config_dict = config.to_dict()
    worker_strategy = "vmap" if strategy == "vmap" else "loop"  # one thread per worker
    n_points = next(iter(weights.values())).size
    costs = [n_points * len(bk.columns) * bk.length for bk in buckets]
    share = sum(costs) / (tasks_per_worker * worker_count(client))
    blocks = []  # (bucket index, point indices, member slice)
    for k, (bk, cost) in enumerate(zip(buckets, costs)):
        b = len(bk.columns)
        parts = max(1, min(n_points * b, round(cost / share)))
        n_p = min(parts, n_points)
        n_m = min(b, math.ceil(parts / n_p))
        for pts in np.array_split(np.arange(n_points), n_p):
            for mem in np.array_split(np.arange(b), n_m):
                blocks.append((k, pts, slice(int(mem[0]), int(mem[-1]) + 1)))
    # Submitted bucket after bucket, without worker restrictions (see `skeljax._cli.batch.run_on_cluster`).
    futures = {}
    for i, (k, pts, mem) in enumerate(blocks):
        bk = buckets[k]
        futures[client.submit(
            _block_task, *bk.part(mem), {n: np.asarray(v)[pts] for n, v in weights.items()}, bk.criteria,
            config_dict, bk.topology, chunk, worker_strategy, flags, pure=False,
        )] = i
    out: list[tuple[dict, Any]] = []
    for bk in buckets:
        out.append(({}, np.zeros((n_points, len(bk.columns)), bool)))
    try:
        for fut in _completed(client, list(futures), distributed):
            k, pts, mem = blocks[futures[fut]]
            try:
                stats, ok = fut.result()
            except distributed.KilledWorker:
                bk = buckets[k]
                raise ClusterError(
                    f"a search block (bucket of {bk.length} frames, {bk.topology.name}, {mem.stop - mem.start} clips "
                    f"× {len(pts)} grid points) killed Dask workers repeatedly (a crash or out of memory); "
                    "give each worker more memory, or search fewer clips at a time"
                ) from None
            st, full_ok = out[k]
            for name, s in stats.items():
                if name not in st:
                    st[name] = np.zeros((n_points, len(buckets[k].columns), s.shape[-1]))
                st[name][pts[:, None], np.arange(mem.start, mem.stop)[None, :]] = s
            full_ok[pts[:, None], np.arange(mem.start, mem.stop)[None, :]] = ok
    except _NoWorkers as e:
        raise ClusterError(f"search: {e}") from None
    finally:
        for fut in futures:
            fut.cancel()
    return out
