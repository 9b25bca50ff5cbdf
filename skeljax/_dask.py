"""`--dask`: the Dask cluster (`distributed`, optional extra) under `skeljax batch` and `skeljax search`.

What both share, and nothing of either: connecting (`connect`, `connected`: an embedded
`LocalCluster`, a scheduler address or file), the client's JAX settings a worker adopts
(`_jax_flags`, `_apply_jax_flags`), tasks of files of similar size (`by_length`), and waiting on
a cluster that may lose its workers (`_completed`, `_NoWorkers`). The tasks themselves live with
what they run: the batch's in `skeljax._cli.batch` (`run_on_cluster`, `refine_files_task`), the
search's in `skeljax.search._dispatch` (`_on_cluster`, `_block_task`).

An embedded LocalCluster whose worker processes die is kept at strength: its nannies restart
them, and where one gives up (a restart slower than Dask's `lost-worker-timeout` under load)
the client starts a fresh one (`_heal`).
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

from ._errors import InputError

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
