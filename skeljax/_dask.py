"""`skeljax batch --dask …`: the same batch on a Dask cluster (`distributed`, optional extra).

The client finds the inputs and skips finished outputs, exactly as in-process; each task is a
group of consecutive input files that one worker reads, refines (one compiled program per length
bucket per worker process; with a shared file system the persistent compilation cache is shared
too) and writes atomically into the output folder, which must therefore be reachable by every
worker under the same path (a shared file system). The worker returns the files' report entries;
the client merges them into `batch_report.json` after every task, so an interrupted client loses
nothing finished. A worker that dies mid-task has its task rerun elsewhere by the scheduler; the
files of a task that keeps killing workers are retried afterwards one at a time, alone on the
cluster, and a file that kills a worker twice so is reported failed (stage `worker`), never
retried forever.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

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
        # A task that kills its worker twice is reported (KilledWorker), not retried forever.
        with dask.config.set({"distributed.scheduler.allowed-failures": 1}):
            cluster = distributed.LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                               dashboard_address=":0")
            return distributed.Client(cluster), cluster
    if "://" in spec:
        return distributed.Client(spec, timeout="30s"), None
    if Path(spec).is_file():
        return distributed.Client(scheduler_file=spec, timeout="30s"), None
    raise InputError(f"--dask: expected local:N, a scheduler address (tcp://HOST:PORT) or a scheduler file, got {spec!r}")


def refine_files_task(
    files: list[str], targets: list[str], fmt_name: str, config: dict, input_format: str | None,
    topology: str | None, x64: bool,
) -> dict[str, Any]:
    """Run on a worker: read, refine and write `files` (to `targets`) as `skeljax batch` does
    in-process; returns the partial report (see `BatchReport.partial`)."""
    import jax

    jax.config.update("jax_enable_x64", bool(x64))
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
    _refine_files(pending, target_of, FORMATS[fmt_name], RefineConfig.from_dict(config), "loop", report)
    return report.partial()


def run_on_cluster(
    client, todo: list[Path], targets: dict[Path, Path], fmt_name: str, config, *, input_format: str | None,
    topology: str | None, files_per_task: int, report, on_task: Callable[[int], None],
) -> None:
    """Submit `todo` in tasks of `files_per_task` consecutive files; merge each finished task's
    partial report into `report` and call `on_task(files_finished)`."""
    distributed = _distributed()
    import jax

    x64 = bool(jax.config.jax_enable_x64)
    config_dict = config.to_dict()

    def submit(group: list[Path]):
        return client.submit(
            refine_files_task, [str(f) for f in group], [str(targets[f]) for f in group], fmt_name, config_dict,
            input_format, topology, x64, pure=False,
        )

    groups = [todo[i : i + files_per_task] for i in range(0, len(todo), files_per_task)]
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
            report.write()
            on_task(finished)
        for f in suspects:
            fut = submit([f])
            for _ in _completed(client, [fut], distributed):
                pass
            if not settle([f], fut):
                report.fail(f, "worker", "refining this file killed a Dask worker twice (a crash or out of memory)")
            finished += 1
            report.write()
            on_task(finished)
    except _NoWorkers as e:
        done = {d["file"] for d in report.done} | {d["file"] for d in report.failed}
        for f in todo:
            if str(f) not in done:
                report.fail(f, "worker", str(e))
        report.write()


NO_WORKER_GRACE = 180.0  # seconds without any worker before the client gives up


class _NoWorkers(RuntimeError):
    pass


def _completed(client, futures, distributed):
    """`as_completed(futures)`, but raises `_NoWorkers` when the cluster has had no worker for
    `NO_WORKER_GRACE` seconds (all died and none restarted), instead of waiting forever."""
    import time

    pending = set(futures)
    empty_since = None
    while pending:
        try:
            done, pending = distributed.wait(list(pending), timeout=10, return_when="FIRST_COMPLETED")
        except TimeoutError:  # nothing finished within 10 s: are there workers at all?
            done = set()
        yield from done
        if done:
            empty_since = None
            continue
        if client.scheduler_info().get("workers"):
            empty_since = None
        elif empty_since is None:
            empty_since = time.monotonic()
        elif time.monotonic() - empty_since > NO_WORKER_GRACE:
            raise _NoWorkers(f"no Dask worker left for {NO_WORKER_GRACE:.0f} s; rerun to retry these files")
