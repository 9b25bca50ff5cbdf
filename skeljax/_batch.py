"""Many clips at once: length buckets, one compiled solve per bucket shape, per-clip failures.

`refine_batch` pads clips into a few length buckets (frame masks make the padding inert: it adds
nothing to the energy, the reference lengths or the predictions), solves each bucket with one
compiled program, and unpads with `unpack`. Two ways to run a bucket:

- `"vmap"`: one `jax.vmap` of `refine_arrays` over the clips of a bucket, with the batch axis
  sharded over every JAX device (a 1-D `NamedSharding` mesh). Every clip of a vmapped batch runs
  until the slowest has converged (a batched `while_loop` is a loop of selects), which on a CPU
  costs more than it saves; on accelerators the batch fills the device.
- `"loop"`: the same padded, compiled (un-vmapped) solve called once per clip. Padding to buckets
  still matters here: it bounds the number of compilations (≈ 5–10 s each) by the number of
  bucket lengths instead of the number of distinct clip lengths.
- `"threads"`: the loop's solves on a pool of threads, one per CPU core (XLA:CPU runs a small
  solve on the calling thread and releases the GIL, so they run in parallel).

`strategy="auto"` (the default) picks `"threads"` on a multi-core CPU, where it measured fastest
(benchmarks/results/batch.md: ≈ 1.9× the loop on 2 cores, the loop 3–5× vmap), and `"vmap"` on
GPUs and TPUs.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor

import equinox as eqx
import jax
import numpy as np
import optimistix as optx
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from ._cache import enable_compilation_cache
from ._clip import Clip
from ._config import RefineConfig
from ._host import MIN_BUCKET as MIN_BUCKET
from ._host import default_bucket as default_bucket
from ._host import refine_length
from ._programs import LISTENER_PROBE
from ._refine import (
    ClipArrays,
    Refined,
    RefinedArrays,
    at_input_frames,
    pad_clips,
    refine_arrays,
    refine_program_key,
    run_refine_arrays,
    unpack,
)
from ._timegrid import TimeGrid, to_time_grid
from ._topology import Topology

STRATEGIES = ("auto", "threads", "loop", "vmap")
# Most clips one vmapped program takes (before padding to the device count); larger buckets are cut.
DEFAULT_CHUNK = 64



@dataclasses.dataclass(frozen=True, eq=False)
class BatchFailure:
    """A clip of a batch that could not be refined; the rest of the batch is unaffected.

    **Fields:**

    - `index`: position of the clip in the input list.
    - `clip`: the input `Clip`.
    - `code`: `"empty"` (no frames), `"no_data"` (no finite joint position), `"nonfinite"`
      (NaN/inf in the result or the solve, e.g. from absurd coordinates), `"not_converged"` (the
      solver hit `max_steps`; the result is finite and usually close: `result` holds it),
      `"diverged"`, or `"error"` (an exception while solving this clip alone).
    - `reason`: a human-readable sentence.
    - `result`: the (unconverged) `Refined` where a solve ran to the end, else `None`.
    """

    index: int
    clip: Clip
    code: str
    reason: str
    result: Refined | None = None


def bucket_length(n_frames: int, bucket_sizes: Sequence[int] | None = None) -> int:
    """The bucket of a clip: the smallest of `bucket_sizes` that holds `n_frames` frames;
    `default_bucket` when `bucket_sizes` is None or none is long enough."""
    if bucket_sizes:
        fits = [int(b) for b in bucket_sizes if int(b) >= n_frames]
        if fits:
            return min(fits)
    return default_bucket(n_frames)


def ladder(low: int, high: int) -> list[int]:
    """The default buckets (`default_bucket`'s values) from the one holding `low` frames to the
    one holding `high`, ascending."""
    sizes = [default_bucket(low)]
    while sizes[-1] < default_bucket(high):
        sizes.append(default_bucket(sizes[-1] + 1))
    return sizes


@dataclasses.dataclass(frozen=True)
class BucketPlan:
    """How `refine_batch(plan=...)` (and `skeljax batch --buckets auto`) chooses its padded
    lengths: the buckets (a subset of the default ones, `ladder`) that minimise the estimated
    wall time of the call,

        compile_seconds · (programs to compile) + load_seconds · (programs in the store)
        + reuse · frame_seconds · Σ_clips (the clip's padded length),

    solved exactly by dynamic programming over the ladder (`choose`). Each bucket costs a
    program (≈ 6–10 s to trace and compile on a 2-core CPU, nothing once the program store
    holds it) and padding costs solve time (the solve runs over every padded frame): a small
    batch pads its clips to a few long buckets, a large one uses every default bucket (each clip
    in the smallest default bucket that holds it, as `compile_seconds = 0` always does).

    **Fields:** `compile_seconds` (8.0: trace and compile one program, measured 6.3–9.5 s on this
    project's 2-core CPU); `load_seconds` (0.5: load one from the program store); `frame_seconds`
    (4e-4: wall seconds per padded frame of a solve, threads on both cores; measured 0.45 ms on
    the shared Kinect recordings); `reuse` (1.0: how many times over the chosen programs will
    serve clips like these, e.g. the whole run's clips over this call's when a long job calls
    `refine_batch` in chunks, as `skeljax batch` does: a program compiled now serves the later
    chunks too, so their padding counts as well).
    """

    compile_seconds: float = 8.0
    load_seconds: float = 0.5
    frame_seconds: float = 4e-4
    reuse: float = 1.0

    def __post_init__(self):
        for name in ("compile_seconds", "load_seconds", "frame_seconds"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"BucketPlan.{name} must be ≥ 0, got {getattr(self, name)}")
        if not self.reuse >= 1:
            raise ValueError(f"BucketPlan.reuse must be ≥ 1, got {self.reuse}")

    def choose(self, lengths: Sequence[int], cached: Callable[[int], bool | None] | None = None) -> list[int]:
        """The bucket of each of `lengths` (frames, ≥ 1), in order. `cached(size)` says whether
        the program of a bucket `size` is in the store (`True`: `load_seconds` instead of
        `compile_seconds`, the smaller of the two); default: none is."""
        if not len(lengths):
            return []
        sizes = ladder(min(lengths), max(lengths))
        slot = {s: i for i, s in enumerate(sizes)}
        counts = np.zeros(len(sizes), np.int64)
        for n in lengths:
            counts[slot[default_bucket(n)]] += 1
        # A stored program costs a load, but never more than compiling it would.
        load = min(self.load_seconds, self.compile_seconds)
        fixed = [load if cached is not None and cached(s) else self.compile_seconds for s in sizes]
        # best[k]: the least cost of buckets up to sizes[k], with sizes[k] one of them; the clips
        # whose default bucket lies in (sizes[j], sizes[k]] go to sizes[k].
        best, prev = [0.0] * len(sizes), [-1] * len(sizes)
        for k, size in enumerate(sizes):
            padding = self.reuse * self.frame_seconds * size
            best[k], prev[k] = min(
                ((0.0 if j < 0 else best[j]) + fixed[k] + padding * int(counts[j + 1 : k + 1].sum()), j)
                for j in range(-1, k)
            )
        chosen, k = [], len(sizes) - 1
        while k >= 0:
            chosen.append(sizes[k])
            k = prev[k]
        return [min(b for b in chosen if b >= n) for n in lengths]


def cpu_workers() -> int:
    """CPU cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def default_strategy() -> str:
    """`"threads"` on a multi-core CPU (measured fastest there), `"loop"` on one core, `"vmap"`
    on accelerators."""
    if jax.default_backend() != "cpu":
        return "vmap"
    return "threads" if cpu_workers() > 1 else "loop"


# ---------------------------------------------------------------------------------------
# Compilation counting (for tests and benchmarks)

_COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"
_counters: list[CompileCounter] = []
_counter_lock = threading.Lock()
_heard: list[bool] = []


@dataclasses.dataclass
class CompileCounter:
    """How many XLA compilations ran inside `count_compilations()` (and of which functions)."""

    count: int = 0
    names: list[str] = dataclasses.field(default_factory=list)


def _on_event(event: str, duration_secs: float, **kwargs) -> None:
    if event == LISTENER_PROBE:
        _heard.append(True)
    if event != _COMPILE_EVENT:
        return
    with _counter_lock:
        for c in _counters:
            c.count += 1
            c.names.append(str(kwargs.get("fun_name", "?")))


@contextlib.contextmanager
def count_compilations() -> Iterator[CompileCounter]:
    """Count XLA backend compilations in a block (via `jax.monitoring`):
    `with count_compilations() as c: ...; c.count`."""
    with _counter_lock:
        # Registered again if a probe goes unheard (other code may clear JAX's listeners).
        _heard.clear()
        jax.monitoring.record_event_duration_secs(LISTENER_PROBE, 0.0)
        if not _heard:
            jax.monitoring.register_event_duration_secs_listener(_on_event)
        counter = CompileCounter()
        _counters.append(counter)
    try:
        yield counter
    finally:
        with _counter_lock:
            _counters.remove(counter)


# ---------------------------------------------------------------------------------------
# Padding




# ---------------------------------------------------------------------------------------
# The compiled programs


def config_lanes(config: RefineConfig, n: int) -> RefineConfig:
    """`config` with every array leaf (weights, σ, …) broadcast to `[n]`: one value per vmap
    lane. Non-array leaves (the solver's tolerances and functions) stay as they are."""
    return jax.tree.map(
        lambda x: np.array(np.broadcast_to(np.asarray(x), (n, *np.shape(x)))) if eqx.is_array(x) else x, config
    )


def take_lane(tree, i: int):
    """Lane `i` of every array leaf (numpy 0-d arrays stay arrays: scalars would be static)."""
    return jax.tree.map(lambda a: np.asarray(a[i]) if eqx.is_array(a) else a, tree)


@eqx.filter_jit
def _solve_lanes(arrays: ClipArrays, configs: RefineConfig, topology: Topology) -> RefinedArrays:
    # One lane per (clip, config) pair: the config's array leaves are batched too, so a λ grid and
    # a batch of clips are the same compiled program.
    return eqx.filter_vmap(lambda a, c: refine_arrays(a, c, topology))(arrays, configs)


def batch_sharding(devices: Sequence[jax.Device] | None = None) -> NamedSharding:
    """A `NamedSharding` splitting axis 0 (the batch) over `devices` (default: all), 1-D mesh `"batch"`."""
    devices = list(jax.devices() if devices is None else devices)
    return NamedSharding(Mesh(np.asarray(devices), ("batch",)), PartitionSpec("batch"))


def solve_lanes(
    arrays: ClipArrays,
    configs: RefineConfig,
    topology: Topology,
    devices: Sequence[jax.Device] | None = None,
) -> RefinedArrays:
    """Run `refine_arrays` on stacked lanes (axis 0 of every array and config leaf), the lane axis
    sharded over `devices`; lanes are padded to a multiple of the device count with copies of lane
    0 and cut again. Returns numpy-backed `RefinedArrays` with a leading lane axis."""
    sharding = batch_sharding(devices)
    n_dev = sharding.mesh.devices.size
    n = arrays.positions.shape[0]
    pad = -n % n_dev
    if pad:
        def grow(x):
            return np.concatenate([x, np.repeat(x[:1], pad, axis=0)]) if eqx.is_array(x) else x
        arrays = jax.tree.map(grow, arrays)
        configs = jax.tree.map(grow, configs)
    dynamic, static = eqx.partition((arrays, configs), eqx.is_array)
    arrays, configs = eqx.combine(jax.device_put(dynamic, sharding), static)
    out = jax.device_get(jax.block_until_ready(_solve_lanes(arrays, configs, topology)))
    return jax.tree.map(lambda x: x[:n], out) if pad else out


def _padded_batch_size(n: int, n_devices: int, chunk: int) -> int:
    """Batch sizes are powers of two (bounded shapes, so bounded compilations), at most `chunk`,
    rounded up to a multiple of the device count."""
    size = min(1 << max(n - 1, 0).bit_length(), max(chunk, 1))
    return -(-size // n_devices) * n_devices


# ---------------------------------------------------------------------------------------
# Public entry point


def _pre_check(clip: Clip) -> tuple[str, str] | None:
    if clip.n_frames == 0:
        return "empty", "the clip has no frames"
    if not np.isfinite(np.asarray(clip.positions)).all(axis=-1).any():
        return "no_data", "no finite joint position in any frame"
    return None


_MESSAGES = {
    optx.RESULTS[optx.RESULTS.successful]: "successful",
    optx.RESULTS[optx.RESULTS.nonlinear_max_steps_reached]: "max_steps_reached",
    optx.RESULTS[optx.RESULTS.nonlinear_divergence]: "diverged",
    optx.RESULTS[optx.RESULTS.nonfinite]: "nonfinite",
}


def _outcome(index: int, clip: Clip, out: RefinedArrays, seconds: float) -> Refined | BatchFailure:
    """A `Refined`, or a `BatchFailure` carrying it, from one clip's (numpy) outputs."""
    refined = unpack(clip, out, n_frames=clip.n_frames, seconds=seconds)
    message = optx.RESULTS[out.solution.result]
    name = _MESSAGES.get(message, "other")
    if not (np.isfinite(refined.positions).all() and np.isfinite(refined.bone_lengths).all()):
        return BatchFailure(index, clip, "nonfinite", "the solve produced non-finite positions (NaN or inf)", refined)
    if name == "successful":
        return refined
    if name == "max_steps_reached":
        return BatchFailure(
            index, clip, "not_converged",
            f"the solver did not converge within max_steps = {refined.steps} steps", refined,
        )
    if name == "diverged":
        return BatchFailure(index, clip, "diverged", "the solver diverged", refined)
    if name == "nonfinite":
        return BatchFailure(index, clip, "nonfinite", "non-finite values (NaN or inf) appeared in the solve", refined)
    return BatchFailure(index, clip, "error", f"the solver reported: {message}", refined)


def _solve_one(index: int, clip: Clip, length: int, config: RefineConfig, topology: Topology):
    start = time.perf_counter()
    try:
        # The program `refine` compiles, at the bucket's length (so they share compilations).
        arrays = ClipArrays.from_clip(clip, length)
        out = jax.device_get(jax.block_until_ready(run_refine_arrays(arrays, config, topology)))
        return _outcome(index, clip, out, time.perf_counter() - start)
    except Exception as e:  # one clip's trouble never aborts the batch
        return BatchFailure(index, clip, "error", f"{type(e).__name__}: {e}")


def _run_loop(items, length, config, topology, results):
    for index, clip in items:
        results[index] = _solve_one(index, clip, length, config, topology)


def _first_solve(bucket, config, results, progress, cached) -> None:
    """The first clip of a bucket, alone: its solve compiles (or loads) the bucket's program.
    Reports `bucket` before and `ready` (with the wall time) after."""
    (topology, length), items = bucket
    index, clip = items[0]
    _notify(progress, event="bucket", topology=topology.name, length=length, clips=len(items), cached=cached)
    start = time.perf_counter()
    outcome = _solve_one(index, clip, length, config, topology)
    _notify(progress, event="ready", topology=topology.name, length=length, cached=cached,
            seconds=time.perf_counter() - start, frames=clip.n_frames)
    results[index] = outcome  # reports the clip done after its bucket's "ready"


def _run_threads(buckets, config, results, workers: int, progress=None, cached=None):
    """Every clip of every bucket on a pool of threads (XLA runs each solve on the calling thread
    and releases the GIL). Each bucket's first clip runs alone and compiles (or loads) its
    program; the buckets' first clips come first in the queue, so that programs compile side by
    side (XLA compiles with the GIL released), and a bucket's other clips are queued when its
    first is done (by the job that ran it), so no thread waits on a compilation."""
    cached = cached or {}
    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:

        def first_then_rest(key, items):
            _first_solve((key, items), config, results, progress, cached.get(key))
            topology, length = key
            return [(index, pool.submit(_solve_one, index, clip, length, config, topology)) for index, clip in items[1:]]

        firsts = [pool.submit(first_then_rest, key, items) for key, items in buckets.items()]
        for first in firsts:
            for index, fut in first.result():
                results[index] = fut.result()


def _run_vmap(items, length, config, topology, results, chunk, devices, progress=None):
    n_dev = len(jax.devices()) if devices is None else len(devices)
    for lo in range(0, len(items), chunk):
        part = items[lo : lo + chunk]
        start = time.perf_counter()
        _vmap_chunk(part, length, config, topology, results, _padded_batch_size(len(part), n_dev, chunk), devices)
        if lo == 0:  # the first chunk compiled the program
            _notify(progress, event="ready", topology=topology.name, length=length, cached=None,
                    seconds=time.perf_counter() - start, frames=sum(c.n_frames for _, c in part))


def _vmap_chunk(part, length, config, topology, results, size, devices) -> None:
    # Fill the padded batch with copies of the first clip: real, well-posed data.
    clips = [c for _, c in part] + [part[0][1]] * (size - len(part))
    start = time.perf_counter()
    try:
        out = solve_lanes(pad_clips(clips, length), config_lanes(config, size), topology, devices)
    except Exception:
        # Something went wrong for the batch as a whole: isolate the clips one by one.
        _run_loop(part, length, config, topology, results)
        return
    seconds = (time.perf_counter() - start) / len(part)
    for i, (index, clip) in enumerate(part):
        try:
            results[index] = _outcome(index, clip, take_lane(out, i), seconds)
        except Exception as e:
            results[index] = BatchFailure(index, clip, "error", f"{type(e).__name__}: {e}")


class _Results:
    """The per-clip outputs, reporting each one as it is set (thread-safe: one slot per clip)."""

    def __init__(self, n: int, progress):
        self.items: list = [None] * n
        self.progress = progress

    def __setitem__(self, index: int, value) -> None:
        self.items[index] = value
        _notify(self.progress, event="clip", index=index, ok=not isinstance(value, BatchFailure))


def _notify(progress, **event) -> None:
    if progress is not None:
        progress(event)


def refine_batch(
    clips: Sequence[Clip],
    config: RefineConfig | None = None,
    *,
    bucket_sizes: Sequence[int] | None = None,
    strategy: str = "auto",
    chunk: int = DEFAULT_CHUNK,
    devices: Sequence[jax.Device] | None = None,
    workers: int | None = None,
    progress: Callable[[dict], None] | None = None,
    plan: BucketPlan | None = None,
) -> list[Refined | BatchFailure]:
    """Refine many clips (Algorithm 1 of the paper on each), one compiled program per bucket shape.

    **Arguments:**

    - `clips`: the clips, of any lengths and topologies (grouped by topology, then bucketed by
      length).
    - `config`: one `RefineConfig` shared by every clip; default `RefineConfig()`.
    - `bucket_sizes`: padded lengths to use (frames); a clip longer than every given size falls
      back to `default_bucket`. Default: each clip at the length `refine` solves it at
      (`refine_length`: its default bucket, 16, 24, 32, 48, 64, 96, …), so that a clip's result
      is `refine`'s, bit for bit with `"loop"` or `"threads"`, whatever else is in the batch.
    - `plan`: a `BucketPlan`, to choose fewer, longer buckets where compiling would cost more
      than the padding (a small batch's first run). A clip padded to another length runs
      another program, and float32 rounding then moves its result: ≤ 0.02 mm on most
      recordings, up to ≈ 4 mm on a clip with long untrusted stretches at its ends, where the
      energy is nearly flat (docs/datasets.md, "Same results however they are run").
    - `strategy`: `"loop"` (one compiled solve per clip, per bucket shape), `"threads"` (the same
      solves on `workers` threads at once), `"vmap"` (one vmapped solve per chunk of a bucket,
      batch axis sharded over `devices`), or `"auto"` (`default_strategy()`: threads on a
      multi-core CPU, vmap on accelerators).
    - `chunk`: most clips in one vmapped program (batches are padded to a power of two ≤ `chunk`,
      then to a multiple of the device count, with copies of a real clip).
    - `devices`: the devices to shard over with `"vmap"`; default `jax.devices()`.
    - `workers`: threads for `"threads"`; default the usable CPU cores (`cpu_workers()`).
    - `progress`: called with a dict per event, from any thread: `{"event": "start", "clips",
      "buckets", "programs"}` (`programs`: how many of the buckets' programs must be compiled,
      the others being in the program store; `None` when unknown), `{"event": "bucket",
      "topology", "length", "clips", "cached"}` before a bucket's first solve (which compiles its
      program unless `cached`), `{"event": "ready", "topology", "length", "cached", "seconds",
      "frames"}` after it (its wall time: compiling or loading the program, and that first
      solve; for `"vmap"` the bucket's first chunk), `{"event": "clip", "index", "ok"}` as each
      clip finishes.

    **Returns:** one entry per input clip, in order: a `Refined` (its `seconds` is the clip's share
    of its bucket's wall time), or a `BatchFailure` when the clip has no data, the solver did not
    converge (the unconverged `Refined` is in `failure.result`), produced non-finite values, or
    raised. A failing clip never aborts the batch.
    """
    config = RefineConfig() if config is None else config
    enable_compilation_cache()
    strategy = default_strategy() if strategy == "auto" else strategy
    if strategy not in STRATEGIES:
        raise ValueError(f"strategy must be one of {STRATEGIES}, got {strategy!r}")
    results = _Results(len(clips), progress)
    work: dict[Topology, list[tuple[int, Clip]]] = {}
    grids: dict[int, TimeGrid] = {}
    for index, clip in enumerate(clips):
        bad = _pre_check(clip)
        if bad is not None:
            results[index] = BatchFailure(index, clip, *bad)
            continue
        if config.time_grid:
            try:
                grid = to_time_grid(clip)
            except ValueError as e:
                results[index] = BatchFailure(index, clip, "error", str(e))
                continue
            if not grid.regular:
                grids[index], clip = grid, grid.clip
        work.setdefault(clip.topology, []).append((index, clip))
    stored: dict[tuple[Topology, int], bool | None] = {}  # the store's answers, asked once per bucket

    def in_store(bucket: tuple[Topology, int], clip: Clip) -> bool | None:
        if bucket not in stored:
            stored[bucket] = _program_cached(bucket, clip, config)
        return stored[bucket]

    buckets = _buckets(work, bucket_sizes, plan, None if strategy == "vmap" else in_store)
    cached = {} if strategy == "vmap" else {key: in_store(key, items[0][1]) for key, items in buckets.items()}
    known = bool(cached) and all(c is not None for c in cached.values())
    _notify(progress, event="start", clips=len(clips), buckets=len(buckets),
            programs=sum(not c for c in cached.values()) if known else None)
    if strategy == "threads":
        _run_threads(buckets, config, results, cpu_workers() if workers is None else workers, progress, cached)
        return _at_input_frames(results.items, clips, grids)
    for (topology, length), items in buckets.items():
        if strategy == "vmap":
            _notify(progress, event="bucket", topology=topology.name, length=length, clips=len(items), cached=None)
            _run_vmap(items, length, config, topology, results, chunk, devices, progress)
        else:
            _first_solve(((topology, length), items), config, results, progress, cached.get((topology, length)))
            _run_loop(items[1:], length, config, topology, results)
    return _at_input_frames(results.items, clips, grids)


def _buckets(work: dict[Topology, list[tuple[int, Clip]]], bucket_sizes, plan: BucketPlan | None,
             in_store: Callable[[tuple[Topology, int], Clip], bool | None] | None,
             ) -> dict[tuple[Topology, int], list[tuple[int, Clip]]]:
    """The clips of each topology (`(index, clip)`, in input order) by bucket: `bucket_sizes`
    where given, else `plan`'s choice, asking `in_store((topology, size), clip)` whether the
    program store holds a bucket's program (`None`: it holds none of them, as for `"vmap"`);
    without a plan, each clip's `refine_length` (the length `refine` solves it at)."""
    buckets: dict[tuple[Topology, int], list[tuple[int, Clip]]] = {}
    for topology, items in work.items():
        lengths = [clip.n_frames for _, clip in items]
        if bucket_sizes:
            sizes = [bucket_length(n, bucket_sizes) for n in lengths]
        elif plan is None:
            sizes = [refine_length(n) for n in lengths]
        else:
            shortest = min((clip for _, clip in items), key=lambda c: c.n_frames)  # fits every candidate size

            def cached(size, clip=shortest):
                return in_store is not None and bool(in_store((topology, size), clip))
            sizes = plan.choose(lengths, cached)
        for (index, clip), size in zip(items, sizes):
            buckets.setdefault((topology, size), []).append((index, clip))
    return buckets


def _program_cached(bucket: tuple[Topology, int], clip: Clip, config: RefineConfig) -> bool | None:
    """Whether the program store holds the compiled program of `bucket` (`None`: the store is
    off or cannot key this configuration)."""
    topology, length = bucket
    store, key = refine_program_key(ClipArrays.from_clip(clip, length), config, topology)
    return None if key is None else store.has(key)


def _at_input_frames(items: list, clips: Sequence[Clip], grids: dict[int, TimeGrid]) -> list:
    """Results of time-gridded clips taken back to their input's frames (and input clip)."""
    for index, grid in grids.items():
        item, clip = items[index], clips[index]
        if isinstance(item, BatchFailure):
            result = None if item.result is None else at_input_frames(item.result, clip, grid)
            items[index] = dataclasses.replace(item, clip=clip, result=result)
        elif item is not None:
            items[index] = at_input_frames(item, clip, grid)
    return items
