"""Whole compiled programs kept on disk: a warm run skips tracing, lowering and compiling.

JAX's persistent compilation cache (`_cache`) saves the XLA compilation, but every new process
still traces and lowers the program to compute its key: for `refine_arrays` that is 2–6 s on a
2-core CPU, most of a warm `skeljax refine` after the imports. A `ProgramStore` keeps the
*executable* itself (`jax.experimental.serialize_executable`) under a key computed without
tracing (`program_key`): the format, the versions of skeljax (with a hash of its source files),
JAX, jaxlib, equinox, optimistix and lineax, the backend, the CPU, the JAX flags that change a
traced program, the configuration's structure and static values, the topology, and the shapes
and dtypes of every array argument. A key that cannot be computed safely (a configuration with a
class from outside those packages, whose code may change under the same name) is `None`: those
configurations go through `jax.jit` and the compilation cache as before.

Files are `<cache_dir>/programs/<key>.bin`: a magic line, a SHA-256 of the payload, then the
payload (a pickle of the executable, its JAX tree definitions and, pickled apart, its output
template: `load_executable` loads a program without importing the classes of its outputs, as the
CLI's warm path does, `skeljax._cli._lean`); they are written to a temporary name and renamed (safe with concurrent
processes). A file that does not verify or does not load is ignored (and replaced after the
program compiles): a corrupt entry costs a compilation, never an error. The files are executable
code: the directory is the user's own, like JAX's cache (never load one from elsewhere).

Only a *freshly compiled* executable is saved. On XLA:CPU (jaxlib 0.10.2) serialising an
executable that was itself deserialised drops kernels: the copy loads, then fails at run time
with `NOT_FOUND: Function reduce_add_fusion not found` (`benchmarks/program_store_repro.py`). JAX's
persistent compilation cache hands back exactly such an executable on a hit, so a program whose
compilation JAX's cache served (`/jax/compilation_cache/cache_hits`, counted per thread) is
compiled once more with that cache bypassed before it is saved. A loaded program's first call
is still checked, and compiled afresh on failure (an entry written by an older skeljax).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import importlib.metadata
import io
import os
import pickle
import platform
import threading
import time
import types
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np

# 2: entries of format 1 may hold re-serialised (broken) executables; 3: the output template is
# pickled apart, so that an executable loads without importing the classes of its outputs.
FORMAT = "skeljax-program-3"
_MAGIC = b"SKELJAX-PROGRAM 3\n"
# Where a configuration's classes and functions may come from (their versions are in the key).
_KNOWN_PACKAGES = ("skeljax", "optimistix", "equinox", "lineax", "jax", "jaxlib", "numpy", "builtins")
_OFF = {"", "0", "off", "none", "false", "no"}
# The store keeps at most this much (least recently used files go first); SKELJAX_PROGRAM_CACHE_MB.
DEFAULT_LIMIT_MB = 512
_FLAGS = ("jax_enable_x64", "jax_numpy_rank_promotion", "jax_numpy_dtype_promotion",
          "jax_default_matmul_precision", "jax_debug_nans", "jax_debug_infs", "jax_disable_jit")


@functools.cache
def _source_hash() -> str:
    """SHA-256 of skeljax's own source files (so an edited checkout never loads a stale program)."""
    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(str(path.relative_to(root)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()


@functools.cache
def _environment() -> tuple:
    """What the machine and the installed packages add to every key."""
    from . import __version__

    versions = []
    for dist in ("jax", "jaxlib", "equinox", "optimistix", "lineax", "numpy", "ml_dtypes"):
        try:
            versions.append((dist, importlib.metadata.version(dist)))
        except importlib.metadata.PackageNotFoundError:
            versions.append((dist, None))
    cpu = ""
    try:  # XLA:CPU compiles for this CPU's features: a shared home on other CPUs must not load it
        with open("/proc/cpuinfo") as f:
            cpu = next((line for line in f if line.startswith(("flags", "Features"))), "")
    except OSError:
        pass
    device = jax.devices()[0]
    return (FORMAT, __version__, _source_hash(), tuple(versions), os.environ.get("XLA_FLAGS", ""), platform.machine(),
            hashlib.sha256(cpu.encode()).hexdigest(), device.platform, device.device_kind,
            getattr(device.client, "platform_version", ""), len(jax.devices()), tuple(sorted(compiler_options().items())))


class _Unkeyable(Exception):
    """A value whose identity across processes cannot be told from its description."""


def _known(obj) -> bool:
    module = getattr(obj, "__module__", None) or ""
    return module.split(".")[0] in _KNOWN_PACKAGES


def _describe(value) -> Any:
    """A plain, process-independent description of a configuration value: types by name (from
    the known packages only), static values by value, arrays by shape and dtype (their values
    are inputs of the program). Raises `_Unkeyable` for anything else."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return (type(value).__name__, repr(value))
    if isinstance(value, jax.core.Tracer):  # under a transformation: the caller traces as usual
        raise _Unkeyable(value)
    if isinstance(value, (jax.Array, np.ndarray, np.generic)):
        return ("array", tuple(np.shape(value)), str(value.dtype), bool(getattr(value, "weak_type", False)))
    if isinstance(value, (tuple, list)):
        return (type(value).__name__, tuple(_describe(v) for v in value))
    if isinstance(value, (set, frozenset)):
        return ("set", tuple(sorted(repr(_describe(v)) for v in value)))
    if isinstance(value, dict):
        return ("dict", tuple((repr(k), _describe(v)) for k, v in sorted(value.items(), key=lambda kv: repr(kv[0]))))
    if isinstance(value, type):
        if not _known(value):
            raise _Unkeyable(value)
        return ("type", value.__module__, value.__qualname__)
    if isinstance(value, (types.FunctionType, types.BuiltinFunctionType)) or type(value).__name__ in (
        "PjitFunction", "ufunc", "_JitWrapper",
    ):
        qualname = getattr(value, "__qualname__", "")
        if not _known(value) or "<lambda>" in qualname or "<locals>" in qualname:
            raise _Unkeyable(value)
        return ("function", value.__module__, qualname)
    if isinstance(value, functools.partial):
        return ("partial", _describe(value.func), _describe(value.args), _describe(value.keywords))
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        cls = type(value)
        if not _known(cls):
            raise _Unkeyable(cls)
        fields = tuple((f.name, _describe(getattr(value, f.name))) for f in dataclasses.fields(value))
        return ("object", cls.__module__, cls.__qualname__, fields)
    raise _Unkeyable(value)


def program_key(name: str, *args) -> str | None:
    """The store key of program `name` called on `args` (configurations, topologies, arrays,
    any mix of pytrees of them), or `None` when it cannot be computed safely (a class or function
    from outside the known packages, a tracer: then the caller traces and compiles as usual)."""
    try:
        description = (name, _describe(args), tuple((f, str(getattr(jax.config, f, None))) for f in _FLAGS))
    except _Unkeyable:
        return None
    text = repr((_environment(), description)).encode()
    return hashlib.sha256(text).hexdigest()


def is_array(x) -> bool:
    """`equinox.is_array` (a JAX or NumPy array or NumPy scalar), without importing equinox."""
    return isinstance(x, (jax.Array, np.ndarray, np.generic))


def _template(tree):
    """`tree` with every array replaced by zeros of its shape and dtype (a picklable skeleton)."""
    return jax.tree.map(lambda x: np.zeros(x.shape, x.dtype) if is_array(x) else x, tree)


def _fill(template, leaves: list):
    """`template` with its array leaves replaced, in order, by `leaves`."""
    flat, treedef = jax.tree.flatten(template)
    it = iter(leaves)
    return jax.tree.unflatten(treedef, [next(it) if is_array(x) else x for x in flat])


def array_leaves(tree) -> list:
    """The array leaves of `tree`, in order: the arguments a program of it is called with."""
    return [x for x in jax.tree.leaves(tree) if is_array(x)]


class Program:
    """A loaded executable of `fn(*args)` for one key: call it with arguments of the same structure,
    shapes and dtypes as those it was compiled for; returns the output pytree."""

    def __init__(self, compiled, template, recompile: Callable | None = None):
        self.compiled = compiled
        self.template = template
        # For a program loaded from disk: its first call is checked, and compiled afresh if it
        # fails (XLA CPU executables deserialised here were seen to miss kernels at run time).
        self.recompile = recompile

    def __call__(self, *args):
        leaves = array_leaves(args)
        if self.recompile is None:
            return _fill(self.template, self.compiled(*leaves))
        try:
            out = jax.block_until_ready(self.compiled(*leaves))
        except jax.errors.JaxRuntimeError:
            self.compiled = self.recompile()
            out = self.compiled(*leaves)
        self.recompile = None
        return _fill(self.template, out)


_CACHE_HIT = "/jax/compilation_cache/cache_hits"
_hits = threading.local()
_listen_lock = threading.Lock()
_bypass_lock = threading.Lock()
# XLA:CPU options for every program the store compiles: the older (non-MLIR) fusion emitters
# compile the refinement program of a 100-frame clip in ≈ 2/3 of the CPU time of the default
# ones, with fewer kernels, the same results to float32 rounding and no slower a solve (measured:
# README, "Compiled once per machine"). Other backends get none.
CPU_COMPILER_OPTIONS = {"xla_cpu_use_fusion_emitters": False}
_DUMP_OFF = {"xla_dump_hlo_as_text": False}  # the default, so the same code


# An event sent to see whether a listener of ours is still registered (`_jax_cache_hits`,
# `_batch.count_compilations`): other code may clear JAX's listeners.
LISTENER_PROBE = "/skeljax/listener_probe"


def _count_hit(event: str, **_) -> None:
    if event == _CACHE_HIT:
        _hits.count = getattr(_hits, "count", 0) + 1
    elif event == LISTENER_PROBE:
        _hits.heard = True


def _jax_cache_hits() -> int:
    """JAX persistent-cache hits in this thread so far (JAX records the event in the compiling
    thread). The listener is registered again whenever a probe event goes unheard: other code
    may clear JAX's listeners (`jax.monitoring.clear_event_listeners`), and a hit then went
    uncounted, so the store saved what JAX's cache served, a program that fails when loaded."""
    with _listen_lock:
        _hits.heard = False
        jax.monitoring.record_event(LISTENER_PROBE)
        if not _hits.heard:
            jax.monitoring.register_event_listener(_count_hit)
    return getattr(_hits, "count", 0)


@contextlib.contextmanager
def _without_jax_cache():
    """JAX's persistent compilation cache switched off while the body compiles (one at a time:
    it is process-wide; another thread compiling meanwhile compiles instead of loading)."""
    from jax.experimental.compilation_cache import compilation_cache as jax_cache

    with _bypass_lock:
        was = jax.config.jax_enable_compilation_cache
        jax.config.update("jax_enable_compilation_cache", False)
        jax_cache.reset_cache()  # JAX remembers whether the cache is used: look again
        try:
            yield
        finally:
            jax.config.update("jax_enable_compilation_cache", was)
            jax_cache.reset_cache()


def compiler_options() -> dict:
    """The XLA options the store compiles with: `CPU_COMPILER_OPTIONS` on the CPU backend, none
    elsewhere."""
    return dict(CPU_COMPILER_OPTIONS) if jax.default_backend() == "cpu" else {}


def _compile(lowered, options: dict):
    """`lowered.compile` with `options`; without them where this XLA does not know one."""
    if options:
        try:
            return lowered.compile(compiler_options=options)
        except jax.errors.JaxRuntimeError as e:
            if "No such compile option" not in str(e):
                raise
            options = {k: v for k, v in options.items() if k not in CPU_COMPILER_OPTIONS}
    return lowered.compile(compiler_options=options) if options else lowered.compile()


def compile_program(fn: Callable, *args, fresh: bool = False) -> tuple[Program, Any]:
    """Trace, lower and compile `fn(*args)` (array leaves traced, the rest static). Returns the
    `Program` and the `jax.stages.Compiled` to serialise, or `None` in its place where `fresh`
    and no freshly compiled executable could be had (see the module's docstring: an executable
    served by JAX's persistent cache must not be serialised). With `fresh`, a cache hit is
    compiled once more, that cache bypassed; the `Program` keeps the first executable."""
    import equinox as eqx

    dynamic, static = eqx.partition(args, is_array)
    leaves, treedef = jax.tree.flatten(dynamic)
    templates = []

    def flat(*xs):
        out = fn(*eqx.combine(jax.tree.unflatten(treedef, xs), static))
        templates.append(_template(out))
        return array_leaves(out)

    lowered = jax.jit(flat).lower(*leaves)
    options = compiler_options()
    before = _jax_cache_hits() if fresh else 0
    compiled = _compile(lowered, options)
    program = Program(compiled, templates[0])
    if not fresh or _jax_cache_hits() == before:
        return program, compiled
    with _without_jax_cache():
        before = _jax_cache_hits()
        # JAX keeps each lowering's executable in memory and would hand back the first: an
        # option that changes no code (dumping is off) makes it another compilation.
        again = _compile(lowered, {**options, **_DUMP_OFF})
        if _jax_cache_hits() != before:  # served from JAX's cache after all: do not save it
            return program, None
    return program, again


@dataclasses.dataclass
class StoreStats:
    """What a `ProgramStore` did in this process (for the CLI's messages and the benchmarks)."""

    loaded: int = 0
    compiled: int = 0
    rejected: int = 0
    load_seconds: float = 0.0
    compile_seconds: float = 0.0


class ProgramStore:
    """Compiled programs by key: in memory for this process, on disk in `directory`."""

    def __init__(self, directory: Path, limit_bytes: int | None = None):
        self.directory = Path(directory)
        if limit_bytes is None:
            try:
                limit_bytes = int(float(os.environ.get("SKELJAX_PROGRAM_CACHE_MB", DEFAULT_LIMIT_MB)) * 2**20)
            except ValueError:
                limit_bytes = DEFAULT_LIMIT_MB * 2**20
        self.limit_bytes = limit_bytes
        self.stats = StoreStats()
        self._memory: dict[str, Program] = {}
        self._locks: dict[str, threading.Lock] = {}
        self._lock = threading.Lock()

    def _count(self, **increments) -> None:
        """Add to `stats` (threads may compile or load at once)."""
        with self._lock:
            for name, value in increments.items():
                setattr(self.stats, name, getattr(self.stats, name) + value)

    def path(self, key: str) -> Path:
        return self.directory / f"{key}.bin"

    def has(self, key: str) -> bool:
        """Whether `key` is loaded here or has a file (not verified)."""
        return key in self._memory or self.path(key).is_file()

    def get(self, key: str, fn: Callable, *args) -> Program:
        """The program of `key`: from memory, else from its file, else compiled (and saved)."""
        program = self._memory.get(key)
        if program is not None:
            return program
        with self._lock:
            lock = self._locks.setdefault(key, threading.Lock())
        with lock:  # two threads wanting one program compile it once
            program = self._memory.get(key)
            if program is None:
                program = self._load(key)
                if program is not None:
                    program.recompile = lambda: self._recompile(key, fn, args)
            if program is None:
                start = time.perf_counter()
                program, compiled = compile_program(fn, *args, fresh=True)
                self._count(compiled=1, compile_seconds=time.perf_counter() - start)
                if compiled is not None:
                    self._save(key, compiled, program.template)
            self._memory[key] = program
            return program

    def _recompile(self, key: str, fn: Callable, args) -> Any:
        """A loaded program failed to run: drop its file and compile it here (not saved again)."""
        self._count(rejected=1)
        with contextlib.suppress(OSError):
            self.path(key).unlink()
        start = time.perf_counter()
        _, compiled = compile_program(fn, *args)
        self._count(compiled=1, compile_seconds=time.perf_counter() - start)
        return compiled

    def template(self, key: str) -> Any:
        """The output template (arrays as zeros) of the program of `key` loaded or compiled in
        this process, or `None`."""
        program = self._memory.get(key)
        return None if program is None else program.template

    def load_executable(self, key: str) -> tuple[Any, bytes] | None:
        """The executable of `key` from its file, and its output template still pickled (loading
        it imports the classes of the outputs), or `None` where there is no file or it does not
        verify or load (counted as `rejected`). The executable's first call is the caller's to
        check (see `Program`)."""
        path = self.path(key)
        start = time.perf_counter()
        try:
            blob = path.read_bytes()
        except OSError:
            return None
        try:
            head, digest, payload = blob[: len(_MAGIC)], blob[len(_MAGIC) : len(_MAGIC) + 64], blob[len(_MAGIC) + 65 :]
            if head != _MAGIC or hashlib.sha256(payload).hexdigest().encode() != digest:
                raise ValueError("checksum mismatch")
            entry = pickle.loads(payload)  # plain types and JAX tree definitions only
            if entry.get("key") != key:
                raise ValueError("key mismatch")
            from jax.experimental import serialize_executable

            compiled = serialize_executable.deserialize_and_load(entry["executable"], entry["in_tree"], entry["out_tree"])
        except Exception:  # noqa: BLE001 (a corrupt or foreign entry: compile instead, and overwrite it)
            self._count(rejected=1)
            return None
        self._count(loaded=1, load_seconds=time.perf_counter() - start)
        with contextlib.suppress(OSError):
            os.utime(path)  # recently used: pruned last
        return compiled, entry["template"]

    def _load(self, key: str) -> Program | None:
        loaded = self.load_executable(key)
        if loaded is None:
            return None
        try:
            template = pickle.loads(loaded[1])
        except Exception:  # noqa: BLE001 (a class that moved or no longer exists: compile afresh)
            self._count(rejected=1)
            return None
        return Program(loaded[0], template)

    def _save(self, key: str, compiled, template) -> None:
        try:
            from jax.experimental import serialize_executable

            executable, in_tree, out_tree = serialize_executable.serialize(compiled)
            buf = io.BytesIO()
            pickle.dump({"key": key, "executable": executable, "in_tree": in_tree, "out_tree": out_tree,
                         "template": pickle.dumps(template, protocol=pickle.HIGHEST_PROTOCOL)},
                        buf, protocol=pickle.HIGHEST_PROTOCOL)
            payload = buf.getvalue()
            self.directory.mkdir(parents=True, exist_ok=True)
            tmp = self.directory / f".{key}.{os.getpid()}.{threading.get_ident()}.tmp"
            tmp.write_bytes(_MAGIC + hashlib.sha256(payload).hexdigest().encode() + b"\n" + payload)
            os.replace(tmp, self.path(key))
            self.prune()
        except Exception:  # noqa: BLE001 (a backend that cannot serialise, a full disk: the program still runs)
            return

    def prune(self) -> None:
        """Delete the least recently used files while the store holds more than `limit_bytes`."""
        entries = []
        for p in self.directory.glob("*.bin"):
            with contextlib.suppress(OSError):
                st = p.stat()
                entries.append((st.st_mtime, st.st_size, p))
        total = sum(size for _, size, _ in entries)
        for _, size, p in sorted(entries, key=lambda e: e[0]):
            if total <= self.limit_bytes:
                break
            with contextlib.suppress(OSError):
                p.unlink()
                total -= size


_store_lock = threading.Lock()
_store: list[ProgramStore | None] = []


def program_store() -> ProgramStore | None:
    """The process's `ProgramStore` in `<cache_dir()>/programs` (on by default), or `None` when
    switched off: `SKELJAX_PROGRAM_CACHE=off` (or `0`, `no`, empty), `SKELJAX_CACHE_DIR=off` or
    `skeljax --no-cache`."""
    from ._cache import cache_dir, cache_disabled

    with _store_lock:
        if not _store:
            root = cache_dir()
            off = os.environ.get("SKELJAX_PROGRAM_CACHE", "on").strip().lower() in _OFF
            _store.append(None if root is None or off or cache_disabled() else ProgramStore(root / "programs"))
        return _store[0]


def reset_program_store() -> None:
    """Forget the process's store (it is looked up again, from the environment, on next use)."""
    with _store_lock:
        _store.clear()
