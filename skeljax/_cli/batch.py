"""`skeljax batch INPUT… -o OUTPUT_DIR`: refine a dataset, one output per input, resumable.

Exit status: 0 all succeeded, 1 some file failed; user errors raise `InputError` (the main CLI
prints `error: …` and exits 2).
"""

from __future__ import annotations

import contextlib
import dataclasses
import glob
import json
import sys
import threading
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, ClassVar

from ._common import (
    EXIT_FAILED,
    EXIT_OK,
    add_config_args,
    add_strategy_arg,
    add_units_arg,
    config_from_args,
    mean_cv,
    nan_to_none,
    write_json,
)

REPORT_NAME = "batch_report.json"


def _readable_extensions() -> set[str]:
    from .._io import FORMATS

    return {ext for f in FORMATS.values() if f.read is not None for ext in f.extensions}


def find_inputs(specs, output_dir: Path | None = None) -> list[Path]:
    """The input files of `skeljax batch`: each spec is a folder (its files with a readable
    extension, not recursive), a file, or a glob pattern (`**` recursive). Sorted, de-duplicated;
    files inside `output_dir` are left out of folders and globs. Raises `InputError` when a spec
    matches nothing."""
    from .._errors import InputError

    exts = _readable_extensions()
    out_resolved = output_dir.resolve() if output_dir is not None else None
    found: list[Path] = []
    for spec in specs:
        path = Path(spec)
        if path.is_dir():
            matches = sorted(p for p in path.iterdir()
                             if p.is_file() and not p.name.startswith(".") and p.suffix.lower() in exts)
            from_pattern = True
        elif path.is_file():
            matches, from_pattern = [path], False
        else:
            matches = sorted(Path(p) for p in glob.glob(str(spec), recursive=True) if Path(p).is_file())
            from_pattern = True
        if from_pattern and out_resolved is not None:
            matches = [p for p in matches if p.resolve().parent != out_resolved]
        if not matches:
            what = "folder has no readable files" if path.is_dir() else "no such file, and no file matches the pattern"
            raise InputError(f"{what} (readable extensions: {', '.join(sorted(exts))})", path=spec)
        found.extend(matches)
    unique, seen = [], set()
    for p in found:
        key = p.resolve()
        if key not in seen:
            seen.add(key)
            unique.append(p)
    return unique


def _output_format(name: str | None):
    from .._errors import InputError
    from .._io import FORMATS

    name = name or "npz"
    fmt = FORMATS.get(name)
    if fmt is None or fmt.write is None:
        writable = ", ".join(f"{n} ({'/'.join(f.extensions)})" for n, f in FORMATS.items() if f.write)
        raise InputError(f"cannot write format {name!r}; writable formats: {writable}")
    return fmt


class _Progress:
    """The status line on stderr: rewritten in place on a terminal (every clip), plain lines at
    most every `LOG_EVERY` seconds otherwise (a log file). Each `refine_batch` call first says
    how many programs it compiles ("compiling 3 programs for 5 length buckets…"), then a line per
    length bucket as its first solve compiles or loads the program, and when it is ready."""

    LOG_EVERY = 2.0

    def __init__(self, total_files: int, enabled: bool = True):
        self.total = total_files
        self.enabled = enabled
        self.tty = sys.stderr.isatty()
        self.start = time.perf_counter()
        self.last = -float("inf")
        self.files = self.clips = self.frames = 0
        self.refine_seconds = 0.0
        self.chunk_done = 0
        self.lock = threading.Lock()

    def _line(self) -> str:
        rate = self.frames / self.refine_seconds if self.refine_seconds > 0 else 0.0
        return (f"[{self.files}/{self.total} files] {self.clips + self.chunk_done} clips, {self.frames} frames, "
                f"{rate:,.0f} frames/s, {time.perf_counter() - self.start:.0f} s")

    def _show(self, line: str, force: bool = False) -> None:
        now = time.perf_counter()
        if self.tty:
            print("\r" + line.ljust(79), end="", file=sys.stderr, flush=True)
        elif force or now - self.last >= self.LOG_EVERY:
            print(line, file=sys.stderr, flush=True)
        else:
            return
        self.last = now

    def _say(self, line: str) -> None:
        """A line of its own (kept on a terminal: the status line continues below it)."""
        if self.tty:
            print("\r" + line.ljust(79), file=sys.stderr, flush=True)
            self.last = -float("inf")
        else:
            self._show(line, force=True)

    def event(self, ev: dict) -> None:
        """`refine_batch`'s progress callback."""
        if not self.enabled:
            return
        with self.lock:
            kind = ev["event"]
            if kind == "start":
                n, b = ev.get("programs"), ev["buckets"]
                buckets = f"{b} length bucket{'s' * (b != 1)}"
                if n is None:
                    self._say(f"{ev['clips']} clips in {buckets}: each bucket's program compiles on first use "
                              "unless JAX's cache holds it…")
                elif n:
                    self._say(f"compiling {n} program{'s' * (n != 1)} for {buckets} ({ev['clips']} clips; "
                              f"{b - n} loaded from the cache; kept there for later runs)…")
                else:
                    self._say(f"{ev['clips']} clips in {buckets}: every program loaded from the cache")
            elif kind == "bucket":
                what = "loading its program" if ev.get("cached") else "compiling its program"
                clips = f"{ev['clips']} clip{'s' * (ev['clips'] != 1)}"
                self._say(f"  {clips} of ≤ {ev['length']} frames ({ev['topology']}): {what}…")
            elif kind == "ready":
                self._say(f"  ≤ {ev['length']} frames ready in {ev['seconds']:.1f} s")
            elif kind == "clip":
                self.chunk_done += 1
                self._show(self._line())

    def update(self, files: int, clips: int, frames: int, refine_seconds: float) -> None:
        if not self.enabled:
            return
        with self.lock:
            self.files, self.clips, self.frames, self.refine_seconds = files, clips, frames, refine_seconds
            self.chunk_done = 0
            self._show(self._line(), force=True)

    def close(self) -> None:
        if self.enabled and self.tty:
            print(file=sys.stderr, flush=True)


def run_batch(
    inputs,
    output_dir,
    *,
    format: str | None = None,
    batch_size: int = 64,
    overwrite: bool = False,
    topology: str | None = None,
    input_format: str | None = None,
    config=None,
    strategy: str = "auto",
    progress: bool = True,
    out=None,
    dask=None,
    buckets: str | Sequence[int] | None = None,
    units: str | None = None,
) -> int:
    """Refine every body track of every input file, writing one output file per input.

    **Arguments:**

    - `inputs`: folders, files or glob patterns (see `find_inputs`).
    - `output_dir`: where `<input stem>.<ext>` outputs and `batch_report.json` go (created).
    - `format`: output format name (default `"npz"`; the extension is the format's first).
    - `batch_size`: clips collected before one `refine_batch` call (whole files are kept together).
    - `overwrite`: refine inputs whose output already exists (default: skip them, so an
      interrupted run resumes where it stopped; every output is written atomically).
    - `topology`, `input_format`: passed to `skeljax.read`.
    - `config`: a `RefineConfig` (default `RefineConfig()`); `strategy`: as in `refine_batch`.
    - `progress`: print a status line on stderr; `out`: where the summary goes (default stdout).
    - `buckets`: the padded lengths (`--buckets`): `None` or `"ladder"` (every clip in the
      smallest default bucket that holds it, the length `skeljax refine` solves it at: a file's
      result is `refine`'s whatever else the run holds), `"auto"` (`BucketPlan`: fewer, longer
      buckets for a small run, every default bucket for a large one; each chunk's choice counts
      the files still to come, which the programs it compiles will serve too; a clip padded
      longer than `refine` pads it moves by float32 rounding), or a sequence of frame counts.
    - `units`: a TRC output's marker units, `"mm"` (`None`: the writer's default, mm) or `"m"`
      (`--units`); an `InputError` for another value or another output format.
    - `dask`: run on a Dask cluster instead (`local:N`, `tcp://HOST:PORT`, a scheduler file, or
      a `distributed.Client`; see `skeljax._dask`): same outputs, report and exit status; the output folder must be on a
      file system every worker sees.

    Each output holds the provenance `skeljax refine` writes, in the same keys and forms
    (`skeljax._provenance`): `config`, `skeljax_version` and `solver` (NPZ keys, skeljax CSV
    header comment lines, an MCAP metadata record; formats of other tools have no place for it).

    **Returns:** 0 when every file has its output (written now or skipped), 1 when any failed;
    failures (file, stage, reason, per-body codes) are in `OUTPUT_DIR/batch_report.json` and the
    run goes on. A file fails when it cannot be read, holds no body, or a body cannot be refined
    (no data, non-finite result); a body whose solve ran out of steps is kept (its result is
    finite and close) and listed under `not_converged` in the report.
    Raises `InputError` for usage errors (no input matches, unknown format, two inputs with the
    same output name).
    """
    from .. import __version__
    from .._config import RefineConfig
    from .._errors import InputError

    out = sys.stdout if out is None else out
    config = RefineConfig() if config is None else config
    if batch_size < 1:
        raise InputError(f"--batch-size must be ≥ 1, got {batch_size}")
    fmt = _output_format(format)
    write_options = _write_options(units, fmt)
    buckets = parse_buckets(buckets)
    output_dir = Path(output_dir)
    if output_dir.exists() and not output_dir.is_dir():
        raise InputError("output path exists and is not a folder", path=output_dir)
    files = find_inputs(inputs, output_dir)
    ext = fmt.extensions[0]
    targets: dict[Path, Path] = {}
    by_output: dict[Path, Path] = {}
    for f in files:
        target = output_dir / (f.stem + ext)
        if target in by_output:
            raise InputError(f"two inputs would write the same output {target}: {by_output[target]} and {f}", path=f)
        if target.resolve() == f.resolve():
            raise InputError("the output would overwrite this input; choose another output folder", path=f)
        by_output[target] = f
        targets[f] = target
    output_dir.mkdir(parents=True, exist_ok=True)

    report = BatchReport(
        path=output_dir / REPORT_NAME, output_dir=str(output_dir), format=fmt.name,
        strategy=strategy if dask is None else f"dask:{dask if isinstance(dask, str) else 'client'}",
        config=config.summary(), version=__version__, total_files=len(files),
    )
    report.carry_over(targets, overwrite)
    bar = _Progress(len(files), progress)
    bar.update(0, 0, 0, 0.0)  # a first line at once: reading and compiling come next
    if dask is not None:
        _run_dask(dask, files, targets, fmt, config, overwrite, input_format, topology, batch_size, report, bar,
                  buckets, write_options)
        bar.close()
        final = report.write(finished=True)
        _print_summary(final, report.path, out)
        return EXIT_FAILED if report.failed else EXIT_OK
    pending: list[tuple[Path, list]] = []
    finished = set() if overwrite else {f for f in files if targets[f].exists()}  # outputs to keep
    todo = len(files) - len(finished)
    done = 0  # files of `todo` already handed to a chunk (or unreadable)
    for processed, f in enumerate(files, 1):
        target = targets[f]
        if f in finished:
            report.skipped.append({"file": str(f), "output": str(target)})
            continue
        clips = read_input(f, input_format, topology, report)
        if clips is None:
            done += 1
            continue
        pending.append((f, clips))
        if sum(len(cs) for _, cs in pending) >= batch_size:
            # The programs this chunk compiles serve the files still to come as well.
            _refine_files(pending, targets, fmt, config, strategy, report, bar.event,
                          batch_arguments(buckets, (todo - done) / len(pending)), write_options)
            done += len(pending)
            report.write_partial()
            pending = []
            bar.update(processed, report.clips, report.frames, report.refine_seconds)
    _refine_files(pending, targets, fmt, config, strategy, report, bar.event, batch_arguments(buckets, 1.0),
                  write_options)
    bar.update(len(files), report.clips, report.frames, report.refine_seconds)
    bar.close()
    final = report.write(finished=True)
    _print_summary(final, report.path, out)
    return EXIT_FAILED if report.failed else EXIT_OK


def _write_options(units: str | None, fmt) -> dict:
    """The writer keywords of `run_batch`'s output options (`units=` for TRC)."""
    from .._errors import InputError
    from ._common import TRC_UNITS

    if units is None:
        return {}
    if units not in TRC_UNITS:
        raise InputError(f"--units must be 'mm' or 'm', got {units!r}")
    if fmt.name != "trc":
        raise InputError(f"--units applies to TRC output (--format trc) only, not to format {fmt.name!r}")
    return {"units": units}


def _run_dask(spec, files, targets, fmt, config, overwrite, input_format, topology, batch_size, report, bar,
              buckets=None, write_options=None) -> None:
    """The batch on a Dask cluster: skip finished outputs here, refine the rest on the workers."""
    import math

    from .._dask import connect

    todo = []
    for f in files:
        if targets[f].exists() and not overwrite:
            report.skipped.append({"file": str(f), "output": str(targets[f])})
        else:
            todo.append(f)
    if not todo:
        return
    client, cluster = connect(spec)
    owned = client is not spec
    try:
        workers = max(1, len(client.scheduler_info().get("workers", {})))
        # About four tasks per worker (balance), each at most --batch-size files.
        per_task = max(1, min(batch_size, math.ceil(len(todo) / (4 * workers))))
        if bar.enabled:
            bar._show(f"Dask: {workers} workers, {math.ceil(len(todo) / per_task)} tasks of ≤ {per_task} files…",
                      force=True)
        skipped = len(report.skipped)
        # A worker's programs serve its later tasks too: about tasks / workers of them.
        reuse = max(1.0, math.ceil(len(todo) / per_task) / workers)
        run_on_cluster(
            client, todo, targets, fmt.name, config, input_format=input_format, topology=topology,
            files_per_task=per_task, report=report, batch_args=batch_arguments(buckets, reuse),
            write_options=write_options, on_task=lambda n: bar.update(skipped + n, report.clips, report.frames, report.refine_seconds),
        )
    finally:
        if owned:
            client.close()
        if cluster is not None:
            cluster.close()


def run_on_cluster(
    client, todo: list[Path], targets: dict[Path, Path], fmt_name: str, config, *, input_format: str | None,
    topology: str | None, files_per_task: int, report, on_task: Callable[[int], None],
    batch_args: dict | None = None, write_options: dict | None = None,
) -> None:
    """Submit `todo` in tasks of `files_per_task` files (`skeljax._dask.by_length`: similar sizes
    together, in that order, so the buckets come one after another); merge each finished task's
    partial report into `report` and call `on_task(files_finished)`.

    Each task is a group of input files that one worker reads, refines (one compiled program per
    length bucket per worker process; with a shared file system the persistent compilation cache
    is shared too) and writes atomically into the output folder, which must therefore be reachable
    by every worker under the same path (a shared file system); the worker returns the files'
    report entries (`refine_files_task`), merged into `batch_report.json` after every task, so an
    interrupted client loses nothing finished. A worker that dies mid-task has its task rerun
    elsewhere by the scheduler; the files of a task that keeps killing workers are retried
    afterwards one at a time, alone on the cluster, and a file that kills a worker twice so is
    reported failed (stage `worker`), never retried forever."""
    from .. import _dask

    distributed = _dask._distributed()
    flags = _dask._jax_flags()
    config_dict = config.to_dict()

    def submit(group: list[Path]):
        return client.submit(
            refine_files_task, [str(f) for f in group], [str(targets[f]) for f in group], fmt_name, config_dict,
            input_format, topology, flags, batch_args, write_options, pure=False,
        )

    # No worker restrictions: Dask never moves a task restricted to a worker that died, even a
    # loose restriction, to the worker that replaces it (`no-worker` for ever, seen in the
    # worker-death test), so tasks are only ordered, not placed.
    groups = _dask.by_length(todo, files_per_task)
    futures = {submit(g): g for g in groups}
    finished = 0
    suspects: list[Path] = []

    def settle(group, fut) -> bool:
        """Merge one finished task; False when its worker died (the files become suspects)."""
        try:
            partial = fut.result()
            for category, message in partial.pop("warnings", ()):
                warnings.warn(message, category, stacklevel=2)
            report.absorb(partial)
        except distributed.KilledWorker:
            return False
        except Exception as e:  # the task itself raised: report its files, go on
            for f in group:
                report.fail(f, "worker", f"{type(e).__name__}: {e}")
        return True

    try:
        for fut in _dask._completed(client, list(futures), distributed):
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
            for _ in _dask._completed(client, [fut], distributed):
                pass
            if not settle([f], fut):
                report.fail(f, "worker", "refining this file killed a Dask worker twice (a crash or out of memory)")
            finished += 1
            report.write_partial()
            on_task(finished)
    except _dask._NoWorkers as e:
        done = {d["file"] for d in report.done} | {d["file"] for d in report.failed}
        for f in todo:
            if str(f) not in done:
                report.fail(f, "worker", str(e))
        report.write()


def _single_threaded_worker() -> bool:
    """Whether this runs on a Dask worker with one thread (False outside a worker)."""
    try:
        from distributed import get_worker

        return get_worker().state.nthreads == 1
    except Exception:  # not on a worker, or another distributed version's attributes
        return False


def refine_files_task(
    files: list[str], targets: list[str], fmt_name: str, config: dict, input_format: str | None,
    topology: str | None, jax_flags: dict, batch_args: dict | None = None, write_options: dict | None = None,
) -> dict[str, Any]:
    """Run on a Dask worker: read, refine and write `files` (to `targets`) as `skeljax batch` does
    in-process (the same `_refine_files`, so each output carries the same provenance: `config`,
    `skeljax_version`, `solver`; `skeljax._provenance`); returns the partial report (see
    `BatchReport.partial`)."""
    from .. import _dask

    _dask._apply_jax_flags(jax_flags)  # before the modules that build JAX values on import
    from .._cache import enable_compilation_cache
    from .._config import RefineConfig
    from .._io import FORMATS

    enable_compilation_cache()
    report = BatchReport.scratch()
    pending = []
    # The worker's warnings (a file's dropped frames, …) go back with the result, so that the
    # client shows them as an in-process batch does, not in a worker's log; only on a worker of
    # one thread (`local:N`'s), since recording warnings is not thread-safe.
    record = _single_threaded_worker()
    with warnings.catch_warnings(record=True) if record else contextlib.nullcontext([]) as caught:
        if record:
            warnings.simplefilter("default")
        for f in files:
            _dask._maybe_crash(f)
            clips = read_input(f, input_format, topology, report)
            if clips is not None:
                pending.append((Path(f), clips))
        target_of = {Path(f): Path(t) for f, t in zip(files, targets, strict=True)}
        _refine_files(pending, target_of, FORMATS[fmt_name], RefineConfig.from_dict(config), "loop", report,
                      batch_args=batch_args, write_options=write_options)
    out = report.partial()
    out["warnings"] = [(w.category, str(w.message)) for w in caught]
    return out


@dataclasses.dataclass
class BatchReport:
    """What a batch run did, written to `OUTPUT_DIR/batch_report.json` after every chunk.

    Cumulative over reruns: outputs an earlier run finished, and still on disk, are listed under
    `done_earlier` (with when), and every run appends one line to `runs`.
    """

    path: Path | None  # None: a Dask worker's scratch report, never written
    output_dir: str
    format: str
    strategy: str
    config: dict
    version: str
    total_files: int
    started: float = dataclasses.field(default_factory=time.time)
    wall0: float = dataclasses.field(default_factory=time.perf_counter)
    done: list = dataclasses.field(default_factory=list)
    skipped: list = dataclasses.field(default_factory=list)
    failed: list = dataclasses.field(default_factory=list)
    not_converged: list = dataclasses.field(default_factory=list)
    done_earlier: list = dataclasses.field(default_factory=list)
    runs: list = dataclasses.field(default_factory=list)
    clips: int = 0
    frames: int = 0
    refine_seconds: float = 0.0
    # Each bucket's first solve, which compiles (or loads) its program: its span (`perf_counter`
    # start and end) and frames; `compile_seconds` is the wall time while one ran.
    compile_frames: int = 0
    compile_spans: list = dataclasses.field(default_factory=list)
    cv_before: list = dataclasses.field(default_factory=list)
    cv_after: list = dataclasses.field(default_factory=list)
    swaps: dict = dataclasses.field(default_factory=dict)
    # When the report was last written (`perf_counter`) and how long that took (`write_partial`).
    last_write: float = dataclasses.field(default_factory=time.perf_counter, init=False, repr=False)
    write_seconds: float = dataclasses.field(default=0.0, init=False, repr=False)

    # The partial report is rewritten at most this often (seconds; `write_partial`).
    PARTIAL_EVERY: ClassVar[float] = 10.0

    def carry_over(self, targets: dict, overwrite: bool) -> None:
        """Keep an earlier report's finished entries whose outputs this run will not redo."""
        try:
            old = json.loads(self.path.read_text())
        except (OSError, ValueError):
            return
        if not isinstance(old, dict):
            return
        redo = {str(f) for f, t in targets.items() if overwrite or not t.exists()}
        seen = set()
        for entry in [*old.get("done_earlier", []), *old.get("done", [])]:
            if not isinstance(entry, dict) or entry.get("file") in redo or entry.get("file") in seen:
                continue
            if entry.get("output") and Path(entry["output"]).exists():
                entry.setdefault("finished_unix", old.get("started_unix"))
                seen.add(entry.get("file"))
                self.done_earlier.append(entry)
        self.runs = [r for r in old.get("runs", []) if isinstance(r, dict)]

    _PARTIAL = ("done", "failed", "not_converged", "clips", "frames", "refine_seconds", "cv_before", "cv_after")

    @classmethod
    def scratch(cls) -> BatchReport:
        """An empty report that is never written (a Dask worker's, see `partial`)."""
        return cls(path=None, output_dir="", format="", strategy="", config={}, version="", total_files=0)

    def partial(self) -> dict:
        """What a worker's files added (plain data, sent back to the client)."""
        return {**{k: getattr(self, k) for k in self._PARTIAL}, "swaps": dict(self.swaps)}

    def absorb(self, partial: dict) -> None:
        """Merge a worker's `partial` into this report."""
        for k in self._PARTIAL:
            setattr(self, k, getattr(self, k) + partial[k])
        for group, frames in partial.get("swaps", {}).items():
            self.swaps[group] = self.swaps.get(group, 0) + frames

    def compiled(self, seconds: float, frames: int, end: float | None = None) -> None:
        """A bucket's first solve of `seconds` and `frames` ended at `end` (`perf_counter`; now)."""
        end = time.perf_counter() if end is None else end
        self.compile_spans.append((end - seconds, end))
        self.compile_frames += frames

    @property
    def compile_seconds(self) -> float:
        """The wall time while a bucket's first solve ran: the union of their spans (first solves
        run side by side in threads)."""
        total, reach = 0.0, -float("inf")
        for start, stop in sorted(self.compile_spans):
            total += max(0.0, stop - max(start, reach))
            reach = max(reach, stop)
        return total

    def fail(self, file, stage: str, reason: str, **extra) -> None:
        self.failed.append({"file": str(file), "stage": stage, "reason": reason, **extra})

    def to_json(self, finished: bool) -> dict:
        rate = self.frames / self.refine_seconds if self.refine_seconds > 0 else None
        steady = self.refine_seconds - self.compile_seconds
        after = ((self.frames - self.compile_frames) / steady
                 if self.compile_seconds > 0 and steady > 0 and self.frames > self.compile_frames else None)
        mean = (lambda xs: nan_to_none(sum(xs) / len(xs)) if xs else None)  # noqa: E731
        wall = time.perf_counter() - self.wall0
        run = {"started_unix": self.started, "wall_seconds": wall, "done": len(self.done),
               "skipped": len(self.skipped), "failed": len(self.failed), "finished": finished}
        return {
            "command": "batch",
            "skeljax_version": self.version,
            "finished": finished,
            "started_unix": self.started,
            "wall_seconds": wall,
            "output_dir": self.output_dir,
            "format": self.format,
            "strategy": self.strategy,
            "config": self.config,
            "files": {"total": self.total_files, "done": len(self.done), "skipped": len(self.skipped),
                      "failed": len(self.failed)},
            "clips": self.clips,
            "frames": self.frames,
            "refine_seconds": self.refine_seconds,
            "frames_per_second": rate,
            "compile_seconds": self.compile_seconds,
            "frames_per_second_after_compile": after,
            "mean_bone_length_cv": {"before": mean(self.cv_before), "after": mean(self.cv_after)},
            "swaps_repaired": self.swaps,
            "not_converged": self.not_converged,
            "done": self.done,
            "skipped": self.skipped,
            "failed": self.failed,
            "done_earlier": self.done_earlier,
            "runs": [*self.runs, run],
        }

    def write(self, finished: bool = False) -> dict:
        start = time.perf_counter()
        data = self.to_json(finished)
        write_json(self.path, data)
        self.last_write = time.perf_counter()
        self.write_seconds = self.last_write - start
        return data

    def write_partial(self) -> None:
        """`write` the unfinished report, unless it was written less than `PARTIAL_EVERY` seconds
        ago or less than 20 times its last write's duration ago. It lists every finished file, so
        writing it after every chunk grew quadratically with the run: 2.2 s a write at 10⁵ files
        (37 MB), which after each chunk of 64 would have cost ≈ 30 min over an NTU-sized run. The
        outputs, not the report, are what a rerun skips, so a report that lags loses no work."""
        if time.perf_counter() - self.last_write >= max(self.PARTIAL_EVERY, 20.0 * self.write_seconds):
            self.write()


def read_input(path, input_format, topology, report: BatchReport) -> list | None:
    """The clips of one input, or `None` with the failure in `report` (an unreadable file or
    one without a body track is logged; the run goes on)."""
    from .. import read
    from .._errors import InputError

    try:
        clips = read(path, format=input_format, topology=topology)
    except Exception as e:
        report.fail(path, "read", str(e) if isinstance(e, InputError) else f"{type(e).__name__}: {e}")
        return None
    if not clips:
        report.fail(path, "read", "no body track in the file")
        return None
    return clips


def parse_buckets(value) -> str | tuple[int, ...]:
    """`--buckets` as given (`"auto"`, `"ladder"`, `"N,N,…"`, or a sequence of frame counts):
    `"auto"`, `"ladder"` or a tuple of sizes; `InputError` otherwise."""
    from .._errors import InputError

    if value is None:
        return "ladder"
    if isinstance(value, str):
        text = value.strip().lower()
        if text in ("auto", "ladder"):
            return text
        parts = [p for p in text.replace(" ", "").split(",") if p]
    else:
        parts = list(value)
    try:
        sizes = tuple(int(p) for p in parts)
    except (TypeError, ValueError):
        raise InputError(f"--buckets must be auto, ladder or frame counts such as 96,192,384; got {value!r}") from None
    if not sizes or min(sizes) < 1:
        raise InputError(f"--buckets: frame counts must be ≥ 1, got {value!r}")
    return sizes


def batch_arguments(buckets, reuse: float) -> dict:
    """`refine_batch`'s `bucket_sizes`/`plan` for a `parse_buckets` value; `reuse` is how many
    times over this call's programs will serve clips like these (`BucketPlan.reuse`)."""
    from .._batch import BucketPlan

    if buckets == "auto":
        return {"plan": BucketPlan(reuse=max(1.0, float(reuse)))}
    if isinstance(buckets, tuple):
        return {"bucket_sizes": list(buckets)}
    return {}  # "ladder": each clip at the length `skeljax refine` solves it at


def _refine_files(pending, targets, fmt, config, strategy, report: BatchReport, progress=None,
                  batch_args: dict | None = None, write_options: dict | None = None) -> None:
    """Refine the clips of `pending` files in one `refine_batch` call (`batch_args`: its
    `bucket_sizes` or `plan`); write (with the writer keywords `write_options`, e.g. TRC `units`) each file's output, with the provenance `skeljax refine`
    writes (`skeljax._provenance.write_refined`: `config`, `skeljax_version`, `solver` in NPZ,
    CSV and MCAP outputs). Also what a Dask worker runs (`refine_files_task`)."""
    from .._batch import BatchFailure, refine_batch
    from .._provenance import write_refined

    if not pending:
        return
    clips = [c for _, cs in pending for c in cs]

    def on_event(ev: dict) -> None:
        if ev["event"] == "ready":  # a bucket's first solve: compiling or loading its program
            report.compiled(ev["seconds"], ev["frames"])
        if progress is not None:
            progress(ev)

    config_json = config.to_json()
    t = time.perf_counter()
    try:
        results = refine_batch(clips, config, strategy=strategy, progress=on_event, **(batch_args or {}))
    except Exception as e:  # refine_batch isolates clips; this is a last resort
        results = [BatchFailure(i, c, "error", f"{type(e).__name__}: {e}") for i, c in enumerate(clips)]
    report.refine_seconds += time.perf_counter() - t
    k = 0
    for f, cs in pending:
        res = results[k : k + len(cs)]
        k += len(cs)
        # A solve that ran out of steps still holds a finite, nearly converged result: keep it
        # (as `skeljax refine` does) and say so in the report.
        slow = [(i, r) for i, r in enumerate(res)
                if isinstance(r, BatchFailure) and r.code == "not_converged" and r.result is not None]
        res = [r.result if isinstance(r, BatchFailure) and r.code == "not_converged" and r.result is not None
               else r for r in res]
        bad = [(i, r) for i, r in enumerate(res) if isinstance(r, BatchFailure)]
        if bad:
            report.fail(f, "refine", "; ".join(f"body {i}: {r.reason}" for i, r in bad),
                        bodies=[{"body": i, "code": r.code, "reason": r.reason} for i, r in bad])
            continue
        try:
            write_refined(targets[f], res, config_json, format=fmt.name, **(write_options or {}))
        except Exception as e:
            report.fail(f, "write", f"{type(e).__name__}: {e}")
            continue
        n_frames = sum(c.n_frames for c in cs)
        report.done.append({"file": str(f), "output": str(targets[f]), "bodies": len(cs), "frames": n_frames,
                            "steps": [r.steps for r in res], "converged": [r.converged for r in res],
                            "swaps": [r.swap_counts for r in res], "finished_unix": time.time()})
        for i, r in slow:
            report.not_converged.append({"file": str(f), "body": i, "steps": r.result.steps, "reason": r.reason})
        report.clips += len(cs)
        report.frames += n_frames
        for c, r in zip(cs, res):
            report.cv_before.append(mean_cv(c.positions, c.topology))
            report.cv_after.append(mean_cv(r.positions, c.topology))
            for group, frames in r.swap_counts.items():
                report.swaps[group] = report.swaps.get(group, 0) + frames


def _print_summary(rep: dict, report_path: Path, out) -> None:
    files = rep["files"]
    done_clips = rep["clips"]
    print(f"\n{'':<10} {'files':>7} {'clips':>7} {'frames':>9}", file=out)
    print(f"{'done':<10} {files['done']:>7} {done_clips:>7} {rep['frames']:>9}", file=out)
    print(f"{'skipped':<10} {files['skipped']:>7}", file=out)
    print(f"{'failed':<10} {files['failed']:>7}", file=out)
    rate = rep["frames_per_second"]
    print(f"throughput: {'–' if rate is None else f'{rate:,.0f}'} frames/s refining "
          f"({rep['refine_seconds']:.1f} s), {rep['wall_seconds']:.1f} s in all", file=out)
    after = rep.get("frames_per_second_after_compile")
    if after is not None:
        print(f"            {after:,.0f} frames/s after compiling or loading the programs "
              f"({rep['compile_seconds']:.1f} s: each length bucket's first clip)", file=out)
    cv = rep["mean_bone_length_cv"]
    if cv["before"] is not None and cv["after"] is not None:
        print(f"mean bone-length CV: {cv['before']:.2%} → {cv['after']:.2%}", file=out)
    swaps = rep.get("swaps_repaired") or {}
    if any(swaps.values()):
        print("left/right swaps repaired (frames): " + ", ".join(f"{g} {n}" for g, n in swaps.items()), file=out)
    if rep["not_converged"]:
        print(f"not converged within max_steps (result kept, listed in the report): "
              f"{len(rep['not_converged'])} clips", file=out)
    for f in rep["failed"][:10]:
        print(f"failed: {f['file']} ({f['stage']}): {f['reason']}", file=out)
    if len(rep["failed"]) > 10:
        print(f"… and {len(rep['failed']) - 10} more", file=out)
    print(f"report: {report_path}", file=out)


def run(args) -> int:
    return run_batch(
        args.inputs, args.output, format=args.output_format, batch_size=args.batch_size,
        overwrite=args.overwrite, topology=args.topology, input_format=args.input_format,
        config=config_from_args(args), strategy=args.strategy, progress=not args.quiet, dask=args.dask,
        buckets=args.buckets, units=args.units,
    )


def register_parser(subparsers) -> None:
    """Register `skeljax batch INPUT… -o OUTPUT_DIR [--format …] [--batch-size …] [--overwrite]`."""
    p = subparsers.add_parser(
        "batch", help="refine a dataset: every file of a folder or glob, one output per input, resumable",
        description="Refine every body track of every input file. Outputs are OUTPUT_DIR/<input stem>.npz "
                    "(or the --format's extension), written atomically; existing outputs are skipped "
                    "unless --overwrite, so a rerun resumes. Failures are logged to "
                    f"OUTPUT_DIR/{REPORT_NAME} and the run goes on. Exit status: 0 all succeeded, "
                    "1 some file failed, 2 usage error.",
    )
    p.add_argument("inputs", nargs="+", metavar="INPUT_DIR_OR_GLOB", help="folders, files or glob patterns")
    p.add_argument("-o", "--output", type=Path, required=True, metavar="OUTPUT_DIR")
    p.add_argument("--format", dest="output_format", default="npz",
                   help="output format name (default npz; e.g. kinect_v2_csv, csv, mcap, trc, c3d)")
    add_units_arg(p)
    p.add_argument("--input-format", help="input format (default: detected per file)")
    p.add_argument("--topology", help="reduce or map inputs to this topology (e.g. kinect_v2_21)")
    p.add_argument("--batch-size", type=int, default=64, help="clips per refine_batch call (default 64)")
    p.add_argument("--buckets", default="ladder", metavar="auto|ladder|N,N,…",
                   help="padded clip lengths: ladder (default: each clip in the smallest of 16, 24, 32, 48, "
                        "64, 96, … frames that holds it, as skeljax refine solves it, so a file's result does "
                        "not depend on the other files), auto (fewer, longer buckets for a small run, where "
                        "compiling would cost more than the padding; results then move by float32 rounding "
                        "with the run's other files), or frame counts such as 96,192,384")
    p.add_argument("--overwrite", action="store_true", help="refine again where an output exists")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress line")
    p.add_argument("--dask", metavar="CLUSTER",
                   help="run on Dask: local:N (N worker processes here), tcp://HOST:PORT or a scheduler file; "
                        "outputs must be on a file system the workers share (extra: skeljax[dask])")
    add_config_args(p)
    add_strategy_arg(p)
    p.set_defaults(func=run)
