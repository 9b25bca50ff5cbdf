"""`skeljax batch --dask …`: the same batch on a Dask cluster (`distributed`, optional extra).

The client finds the inputs and skips finished outputs, exactly as in-process; each task is a
group of input files of similar size (`by_length`; consecutive groups on the same worker) that
one worker reads, refines (one compiled program per length bucket per worker process; with a
shared file system the persistent compilation cache is shared too) and writes atomically into the output folder, which must therefore be reachable by every
worker under the same path (a shared file system). The worker returns the files' report entries;
the client merges them into `batch_report.json` after every task, so an interrupted client loses
nothing finished. A worker that dies mid-task has its task rerun elsewhere by the scheduler; the
files of a task that keeps killing workers are retried afterwards one at a time, alone on the
cluster, and a file that kills a worker twice so is reported failed (stage `worker`), never
retried forever.

`skeljax search --dask` / `search.grid(…, dask=…)` (`search_on_cluster`): the client reads the
clips and plans the search as in-process (`skeljax.search._Bucket`: one per set of inputs ×
topology × length bucket); each bucket is cut into blocks of (grid points × clips) of about equal
cost, about four per worker, submitted bucket after bucket (each worker process compiles a
bucket once at most; blocks are not pinned to workers: Dask strands a task pinned to a worker
that dies). A worker returns only the
criteria's additive statistics; the client assembles them exactly where the in-process loop
puts them, so the result is the same.

An embedded LocalCluster whose worker processes die is kept at strength: its nannies restart
them, and where one gives up (a restart slower than Dask's `lost-worker-timeout` under load)
the client starts a fresh one (`_heal`).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ._errors import ClusterError, InputError

INSTALL_HINT = "--dask needs the optional extra: pip install 'skeljax[dask]' (dask[distributed])"
# Test-only fault injection: a worker exits hard before reading a file whose name contains
# NAME (`NAME`: every time; `NAME@DIR`: the first time only, remembered by a marker in DIR).
CRASH_ENV = "SKELJAX_TEST_WORKER_CRASH_ON"


def _maybe_crash(path: str) -> None:
    for spec in filter(None, os.environ.get(CRASH_ENV, "").split(",")):  # comma-separated specs
        name, _, marks = spec.partition("@")
        if name not in Path(path).name:
            continue
        if marks:
            mark = Path(marks) / f"{Path(path).name}.crashed"
            if mark.exists():
                continue
            mark.touch()
        os._exit(70)


def _distributed():
    try:
        import distributed
    except ImportError:
        raise InputError(INSTALL_HINT) from None
    return distributed


def connect(spec):
    """A `distributed.Client` for `spec`: `local:N` (an embedded `LocalCluster` of N worker
    processes, one thread each), `tcp://HOST:PORT` (or any scheduler address), or the path of a
    scheduler file (`dask scheduler --scheduler-file F`). Returns `(client, cluster or None)`;
    a `distributed.Client` is used as it is (the caller keeps it: `(None, None)` to close)."""
    distributed = _distributed()
    import dask

    if isinstance(spec, distributed.Client):
        return spec, None

    if spec.startswith("local:") or spec == "local":
        text = spec.partition(":")[2] or str(os.cpu_count() or 1)
        try:
            n = int(text)
            if n < 1:
                raise ValueError
        except ValueError:
            raise InputError(f"--dask local:N needs a positive worker count, got {spec!r}") from None
        # A task that kills its worker twice is reported (KilledWorker), not retried forever. A
        # worker compiling a program holds the GIL long enough (33 s measured, a loaded machine)
        # for Dask's 30 s TCP timeout to drop its connection: the scheduler then counts it dead.
        with dask.config.set({"distributed.scheduler.allowed-failures": 1, "distributed.comm.timeouts.tcp": "600s"}):
            cluster = distributed.LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                               dashboard_address=":0")
            return distributed.Client(cluster), cluster
    if "://" in spec:
        return distributed.Client(spec, timeout="30s"), None
    if Path(spec).is_file():
        return distributed.Client(scheduler_file=spec, timeout="30s"), None
    raise InputError(f"--dask: expected local:N, a scheduler address (tcp://HOST:PORT) or a scheduler file, got {spec!r}")


# The client's JAX settings a worker adopts: the same numerics, and the same compiled programs
# (they are part of the persistent cache's key, so a worker loads what the client compiled).
JAX_FLAGS = ("jax_enable_x64", "jax_numpy_rank_promotion", "jax_numpy_dtype_promotion")


def _jax_flags() -> dict:
    import jax

    return {k: getattr(jax.config, k) for k in JAX_FLAGS}


def _apply_jax_flags(flags: dict) -> None:
    import jax

    for k, v in flags.items():
        jax.config.update(k, v)


@contextlib.contextmanager
def connected(spec):
    """`connect(spec)` as a context: yields the client; closes what it opened (a
    `distributed.Client` passed in is left open)."""
    client, cluster = connect(spec)
    try:
        yield client
    finally:
        if client is not spec:
            client.close()
        if cluster is not None:
            cluster.close()


def worker_count(client) -> int:
    """Workers the scheduler knows now (at least 1, for planning)."""
    return max(1, len(client.scheduler_info().get("workers", {})))


def search_block_task(arrays, targets, probes, weights, criteria, config: dict, topology, chunk, strategy,
                      jax_flags: dict):
    """Run on a worker: `skeljax.search.block_statistics` of one block."""
    _apply_jax_flags(jax_flags)
    from ._cache import enable_compilation_cache
    from ._config import RefineConfig
    from .search import block_statistics

    enable_compilation_cache()
    return block_statistics(arrays, targets, probes, weights, criteria, RefineConfig.from_dict(config), topology,
                            chunk=chunk, strategy=strategy)


def search_on_cluster(client, buckets, weights: dict, config, *, chunk, strategy: str,
                      tasks_per_worker: int = 4) -> list[tuple[dict, Any]]:
    """The search's buckets (`skeljax.search._Bucket`) solved on the cluster: each cut into blocks
    of grid points × clips (about `tasks_per_worker` blocks per worker in all, by cost = lanes ×
    frames), submitted bucket after bucket. Returns per bucket `block_statistics`'s `(statistics, converged)`
    over all its points and clips, as in-process. A block that kills workers repeatedly, or a
    cluster left without workers, is a `ClusterError`."""
    import math

    import numpy as np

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
    # Submitted bucket after bucket, without worker restrictions (see `run_on_cluster`).
    futures = {}
    for i, (k, pts, mem) in enumerate(blocks):
        bk = buckets[k]
        futures[client.submit(
            search_block_task, *bk.part(mem), {n: np.asarray(v)[pts] for n, v in weights.items()}, bk.criteria,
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


def refine_files_task(
    files: list[str], targets: list[str], fmt_name: str, config: dict, input_format: str | None,
    topology: str | None, jax_flags: dict, batch_args: dict | None = None,
) -> dict[str, Any]:
    """Run on a worker: read, refine and write `files` (to `targets`) as `skeljax batch` does
    in-process (the same `_refine_files`, so each output carries the same provenance: `config`,
    `skeljax_version`, `solver`; `skeljax._provenance`); returns the partial report (see
    `BatchReport.partial`)."""
    _apply_jax_flags(jax_flags)
    from ._cache import enable_compilation_cache
    from ._cli.batch import BatchReport, _refine_files, read_input
    from ._config import RefineConfig
    from ._io import FORMATS

    enable_compilation_cache()
    report = BatchReport.scratch()
    pending = []
    for f in files:
        _maybe_crash(f)
        clips = read_input(f, input_format, topology, report)
        if clips is not None:
            pending.append((Path(f), clips))
    target_of = {Path(f): Path(t) for f, t in zip(files, targets, strict=True)}
    _refine_files(pending, target_of, FORMATS[fmt_name], RefineConfig.from_dict(config), "loop", report,
                  batch_args=batch_args)
    return report.partial()


def _size(path: Path) -> int:
    try:
        return Path(path).stat().st_size
    except OSError:
        return 0


def by_length(files: list[Path], per_task: int) -> list[list[Path]]:
    """Tasks of `per_task` files in the order of their size on disk (a proxy for their frames,
    hence their length bucket, known without opening them): a task holds clips of one or two
    neighbouring buckets, and the buckets come one after another."""
    order = sorted(files, key=lambda f: (_size(f), str(f)))
    return [order[i : i + per_task] for i in range(0, len(order), per_task)]


def run_on_cluster(
    client, todo: list[Path], targets: dict[Path, Path], fmt_name: str, config, *, input_format: str | None,
    topology: str | None, files_per_task: int, report, on_task: Callable[[int], None],
    batch_args: dict | None = None,
) -> None:
    """Submit `todo` in tasks of `files_per_task` files (`by_length`: similar sizes together, in
    that order, so the buckets come one after another); merge each finished task's partial report
    into `report` and call `on_task(files_finished)`."""
    distributed = _distributed()
    flags = _jax_flags()
    config_dict = config.to_dict()

    def submit(group: list[Path]):
        return client.submit(
            refine_files_task, [str(f) for f in group], [str(targets[f]) for f in group], fmt_name, config_dict,
            input_format, topology, flags, batch_args, pure=False,
        )

    # No worker restrictions: Dask never moves a task restricted to a worker that died, even a
    # loose restriction, to the worker that replaces it (`no-worker` for ever, seen in the
    # worker-death test), so tasks are only ordered, not placed.
    groups = by_length(todo, files_per_task)
    futures = {submit(g): g for g in groups}
    finished = 0
    suspects: list[Path] = []

    def settle(group, fut) -> bool:
        """Merge one finished task; False when its worker died (the files become suspects)."""
        try:
            report.absorb(fut.result())
        except distributed.KilledWorker:
            return False
        except Exception as e:  # the task itself raised: report its files, go on
            for f in group:
                report.fail(f, "worker", f"{type(e).__name__}: {e}")
        return True

    try:
        for fut in _completed(client, list(futures), distributed):
            group = futures.pop(fut)
            if not settle(group, fut):
                # Every task queued on a dying worker is blamed, not only the one that killed
                # it: retry these files afterwards, one at a time, so that the blame is exact.
                suspects.extend(group)
                continue
            finished += len(group)
            report.write_partial()
            on_task(finished)
        for f in suspects:
            fut = submit([f])
            for _ in _completed(client, [fut], distributed):
                pass
            if not settle([f], fut):
                report.fail(f, "worker", "refining this file killed a Dask worker twice (a crash or out of memory)")
            finished += 1
            report.write_partial()
            on_task(finished)
    except _NoWorkers as e:
        done = {d["file"] for d in report.done} | {d["file"] for d in report.failed}
        for f in todo:
            if str(f) not in done:
                report.fail(f, "worker", str(e))
        report.write()


NO_WORKER_GRACE = 180.0  # seconds without any worker before the client gives up
POLL_SECONDS = 10.0  # how often the client checks the cluster while nothing finishes


class _NoWorkers(RuntimeError):
    pass


def _heal(client) -> None:
    """Bring an embedded cluster (`LocalCluster`, any `SpecCluster`) back to its planned
    strength: a nanny whose worker restart took longer than Dask's `lost-worker-timeout` (15 s;
    a loaded machine, workers importing JAX) is closed by the cluster and never replaced unless
    asked; `scale` to the same size starts what is missing. A no-op for external clusters."""
    cluster = getattr(client, "cluster", None)
    spec = getattr(cluster, "worker_spec", None)
    if spec is None:
        return
    live = {d.get("name") for d in client.scheduler_info().get("workers", {}).values()}
    if len(live) < len(spec) and len(getattr(cluster, "workers", {})) < len(spec):
        cluster.scale(len(spec))


def _completed(client, futures, distributed, grace: float | None = None):
    """`as_completed(futures)`, but raises `_NoWorkers` when the cluster has had no worker for
    `grace` seconds (default `NO_WORKER_GRACE`: all died and none restarted), instead of waiting
    forever; an embedded cluster is healed (`_heal`) meanwhile."""
    import time

    grace = NO_WORKER_GRACE if grace is None else grace
    pending = set(futures)
    empty_since = None
    while pending:
        try:
            done, pending = distributed.wait(list(pending), timeout=POLL_SECONDS, return_when="FIRST_COMPLETED")
        except TimeoutError:  # nothing finished meanwhile: are there workers at all?
            done = set()
        yield from done
        if done:
            empty_since = None
            continue
        _heal(client)
        if client.scheduler_info().get("workers"):
            empty_since = None
        elif empty_since is None:
            empty_since = time.monotonic()
        elif time.monotonic() - empty_since > grace:
            raise _NoWorkers(
                f"no Dask worker has been connected to the scheduler for {grace:.0f} s (all died and none "
                "restarted); rerun to retry"
            )
