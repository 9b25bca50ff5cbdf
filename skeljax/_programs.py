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

Files are `<cache_dir>/programs/<key>.bin` (mode 0600, in a folder of mode 0700): a magic line,
an HMAC-SHA256 of the key and the payload, then the payload (a pickle of the executable, its JAX
tree definitions and, pickled apart, its output template: `load_executable` loads a program
without importing the classes of its outputs, as the CLI's warm path does, `skeljax._cli._lean`);
they are written to a temporary name and renamed (safe with concurrent processes). The files
are executable code, and a pickle runs code as it loads, so nothing is unpickled before its HMAC
verifies: the HMAC's key (`program_key_file`: `$SKELJAX_KEY_FILE`, else
`$XDG_CONFIG_HOME/skeljax/program-key`, else `~/.config/skeljax/program-key`) is 32 random
bytes made on first use, mode 0600 in a folder of mode 0700, so no one who can write into the
cache (but cannot read the user's key) can make an entry that loads; the directory itself is
checked as ssh checks `~/.ssh` before it is used (`_cache.cache_check`; `SKELJAX_CACHE_TRUST`).
(An HMAC rather than a pickle-free format: what `serialize_executable` makes is itself a
pickle, loaded by JAX's own unpickler, and the tree definitions and templates hold classes; the
HMAC covers all those bytes before any of them is read.) A file that does not verify or does
not load is ignored, with a `CacheTrustWarning`, and replaced after the program compiles: a
corrupt, foreign or tampered entry costs a compilation, never an error. The format is part of
every key, so the entries of format 3 (a plain SHA-256, which anyone can recompute) are never
looked up again (the least recently used, they are pruned first), and one planted under a new
name is refused for its format before anything of it is read. With `SKELJAX_CACHE_TRUST=shared`
each key has a folder of its own, `<cache_dir>/programs/<key id>/` (mode 0770, files 0640: users
sharing the cache but not a key do not replace each other's entries; give them one key, a file
of the group's mode 0640, through `SKELJAX_KEY_FILE` to share the programs too).

Only a *freshly compiled* executable is saved. On XLA:CPU (jaxlib 0.10.2) serialising an
executable that was itself deserialised drops kernels: the copy loads, then fails at run time
with `NOT_FOUND: Function reduce_add_fusion not found` (`lab/program_store_repro.py`). JAX's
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
import hmac
import importlib.metadata
import io
import os
import pickle
import platform
import secrets
import stat
import threading
import time
import types
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np

# 2: entries of format 1 may hold re-serialised (broken) executables; 3: the output template is
# pickled apart, so that an executable loads without importing the classes of its outputs; 4: an
# HMAC with the user's key instead of a plain SHA-256 (anyone could recompute that one).
FORMAT = "skeljax-program-4"
_MAGIC = b"SKELJAX-PROGRAM 4\n"
_MAC_LENGTH = 64  # hexadecimal HMAC-SHA256
KEY_ENV = "SKELJAX_KEY_FILE"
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
        # What a value reads at trace time beyond its fields (a file's contents) it names itself.
        identity = getattr(value, "program_identity", None)
        extra = (("identity", identity()),) if callable(identity) else ()
        return ("object", cls.__module__, cls.__qualname__, fields, *extra)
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


# ---------------------------------------------------------------------------------------
# The key of the store's HMAC


def program_key_file() -> Path:
    """Where the user's key for the store's HMAC is: `$SKELJAX_KEY_FILE`, else
    `$XDG_CONFIG_HOME/skeljax/program-key`, else `~/.config/skeljax/program-key`."""
    env = os.environ.get(KEY_ENV, "").strip()
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "skeljax" / "program-key"


class _KeyError(Exception):
    """The store's key cannot be had safely (the message says why)."""


_keys_lock = threading.Lock()


def _read_key(path: Path, shared: bool) -> bytes | None:
    """The key in `path`, or `None` where there is no file; `_KeyError` where it is not the
    user's alone (the group may read it with `SKELJAX_CACHE_TRUST=shared`) or not a key."""
    from ._cache import _POSIX, _owner_problem

    try:
        fd = os.open(path, os.O_RDONLY)  # its owner and mode are checked on what was opened
    except FileNotFoundError:
        return None
    except OSError as e:
        raise _KeyError(f"its key {path} is not readable ({e.strerror or e})") from None
    with os.fdopen(fd, "rb") as f:
        st = os.fstat(f.fileno())
        if not stat.S_ISREG(st.st_mode):
            raise _KeyError(f"its key {path} is not a regular file")
        problem = _owner_problem(st, shared)
        if problem:
            raise _KeyError(f"its key {path} is {problem} (delete it: a new key is made)")
        allowed = 0o640 if shared else 0o600
        if _POSIX and st.st_mode & 0o777 & ~allowed:
            raise _KeyError(f"its key {path} has mode {stat.S_IMODE(st.st_mode):04o}: others could read or change "
                            f"it (`chmod {'640' if shared else '600'} {path}`, or delete it: a new key is made)")
        text = f.read(4096).strip()
    try:
        key = bytes.fromhex(text.decode("ascii"))
    except (UnicodeDecodeError, ValueError):
        key = b""
    if len(key) < 32:
        raise _KeyError(f"its key {path} holds no key (64 or more hexadecimal digits; delete it: a new key is made)")
    return key


def _folder_problem(folder: Path, problem: str) -> str:
    what = f"{problem[4:]}" if problem.startswith("its ") else f"it is {problem}"
    return (f"the folder of its key, {folder}: {what} (`chmod 700 {folder}`, or point {KEY_ENV} at a file in a "
            "folder of your own)")


def program_secret() -> bytes:
    """The user's key for the store's HMAC (`program_key_file`), made on first use: 32 random
    bytes, hexadecimal in a file of mode 0600 in a folder of mode 0700. Raises `_KeyError` where
    it cannot be had safely: a file others may read or change, in a folder others may write."""
    from ._cache import cache_problem, make_private_dirs, shared_trust, write_private

    path = program_key_file()
    with _keys_lock:
        shared = shared_trust()
        folder = path.parent
        problem = cache_problem(folder, depth=0)
        if problem:
            raise _KeyError(_folder_problem(folder, problem))
        key = _read_key(path, shared)
        if key is None:
            try:
                make_private_dirs(folder)
                problem = cache_problem(folder, depth=0)
                if problem:
                    raise _KeyError(_folder_problem(folder, problem))
                write_private(path, secrets.token_bytes(32).hex().encode() + b"\n", replace=False)
            except OSError as e:
                raise _KeyError(f"its key {path} cannot be made ({e.strerror or e})") from None
            key = _read_key(path, shared)  # ours, or another process's made meanwhile
            if key is None:
                raise _KeyError(f"its key {path} vanished as it was made")
        return key


def key_message(directory: Path, problem: str) -> str:
    """The warning where the store's key cannot be had safely."""
    return (f"skeljax: not using the program store {directory}: {problem}. Without a key only you can read, "
            "skeljax cannot tell the entries it wrote from planted ones, so it compiles in memory instead "
            "(slower, same results).")


def key_id(secret: bytes) -> str:
    """A name for a key that tells nothing of it (the folder of its entries in a shared cache)."""
    return hmac.new(secret, b"skeljax program store key id", hashlib.sha256).hexdigest()[:16]


@dataclasses.dataclass
class StoreStats:
    """What a `ProgramStore` did in this process (for the CLI's messages and the benchmarks)."""

    loaded: int = 0
    compiled: int = 0
    rejected: int = 0
    load_seconds: float = 0.0
    compile_seconds: float = 0.0


class ProgramStore:
    """Compiled programs by key: in memory for this process, on disk in `directory`.

    Before its first read or write the directory is checked (`_cache.cache_check`, from `root`,
    the cache directory the user chose, by default `directory` itself) and the user's key is
    read (`program_secret`): where either fails a `CacheTrustWarning` says why, once, and the
    store keeps programs in memory only. `secret` (tests) is the key to use instead."""

    def __init__(self, directory: Path, limit_bytes: int | None = None, *, root: Path | None = None,
                 secret: bytes | None = None):
        self.directory = Path(directory)
        self.root = self.directory if root is None else Path(root)
        self._secret = secret
        self._trust: tuple[bool, int] | None = None  # (usable, the write bits no one else can use), once checked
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

    def usable(self) -> bool:
        """Whether the directory may be read and written: checked once (`_cache.cache_check`,
        its entries two levels deep) and the user's key at hand (`program_secret`); if not, a
        `CacheTrustWarning` says why, once, and the store keeps its programs in memory."""
        if self._trust is not None:
            return self._trust[0]
        from ._cache import cache_check, untrusted_message, warn_once

        with self._lock:
            if self._trust is None:
                try:
                    sub = self.directory.relative_to(self.root).parts
                except ValueError:
                    self.root, sub = self.directory, ()
                problem, hidden = cache_check(self.root, sub, depth=2)
                if problem is not None:
                    warn_once(untrusted_message(self.root, problem))
                elif self._secret is None:
                    try:
                        self._secret = program_secret()
                    except _KeyError as e:
                        problem = str(e)
                        warn_once(key_message(self.directory, problem))
                self._trust = (problem is None, hidden)
        return self._trust[0]

    def has(self, key: str) -> bool:
        """Whether `key` is loaded here or has a file (not verified)."""
        return key in self._memory or (self.usable() and self.path(key).is_file())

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
                usable = self.usable()
                program, compiled = compile_program(fn, *args, fresh=usable)
                self._count(compiled=1, compile_seconds=time.perf_counter() - start)
                if compiled is not None and usable:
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

    def _mac(self, key: str, payload: bytes) -> bytes:
        """The HMAC of an entry: of the format, its key (an entry does not verify under another
        name) and its payload, with the user's key."""
        return hmac.new(self._secret, _MAGIC + key.encode() + b"\n" + payload, hashlib.sha256).hexdigest().encode()

    def _reject(self, path: Path, why: str) -> None:
        from ._cache import warn_once

        self._count(rejected=1)
        warn_once(f"skeljax: ignored the compiled program {path}: {why}; nothing of it was loaded, the program "
                  "is compiled afresh and the file replaced")

    def load_executable(self, key: str) -> tuple[Any, bytes] | None:
        """The executable of `key` from its file, and its output template still pickled (loading
        it imports the classes of the outputs), or `None` where the store is not usable, there is
        no file, or it does not verify (its HMAC, checked before anything is unpickled) or load
        (counted as `rejected`, with a `CacheTrustWarning`). The executable's first call is the
        caller's to check (see `Program`)."""
        if not self.usable():
            return None
        from ._cache import entry_problem

        path = self.path(key)
        start = time.perf_counter()
        if not os.path.lexists(path):
            return None
        problem = entry_problem(path, hidden=self._trust[1])
        if problem is not None:
            self._reject(path, f"it is {problem}")
            return None
        try:
            blob = path.read_bytes()
        except OSError:
            return None
        head = blob[: len(_MAGIC)]
        mac, payload = blob[len(_MAGIC) : len(_MAGIC) + _MAC_LENGTH], blob[len(_MAGIC) + _MAC_LENGTH + 1 :]
        if head != _MAGIC or not hmac.compare_digest(mac, self._mac(key, payload)):
            if head != _MAGIC and head.startswith(b"SKELJAX-PROGRAM "):
                why = f"it is of another format ({head.decode(errors='replace').strip()!r}, not {FORMAT!r})"
            else:
                why = "it failed its authentication check (corrupt, made with another key, or tampered with)"
            self._reject(path, why)
            return None
        try:
            entry = pickle.loads(payload)  # authenticated: written by this user's skeljax
            if entry.get("key") != key:
                raise ValueError("key mismatch")
            from jax.experimental import serialize_executable

            compiled = serialize_executable.deserialize_and_load(entry["executable"], entry["in_tree"], entry["out_tree"])
        except Exception:  # noqa: BLE001 (an entry of an older skeljax or JAX: compile instead, and overwrite it)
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
            from ._cache import make_private_dirs, shared_trust, write_private

            group = shared_trust()  # a cache the group shares: its members may read (not write) entries
            make_private_dirs(self.directory, group=group)
            write_private(self.path(key), _MAGIC + self._mac(key, payload) + b"\n" + payload,
                          mode=0o640 if group else 0o600)
            self.prune()
        except Exception:  # noqa: BLE001 (a backend that cannot serialise, a full disk: the program still runs)
            return

    def prune(self) -> None:
        """Delete the least recently used files while the store holds more than `limit_bytes`."""
        if not self.usable():
            return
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
    """The process's `ProgramStore` in `<cache_dir()>/programs` (on by default; with
    `SKELJAX_CACHE_TRUST=shared`, `<cache_dir()>/programs/<key id>`), or `None` when switched
    off: `SKELJAX_PROGRAM_CACHE=off` (or `0`, `no`, empty), `SKELJAX_CACHE_DIR=off` or
    `skeljax --no-cache`, or where its directory or the user's key cannot be trusted
    (`ProgramStore.usable`: a `CacheTrustWarning` says why, once; programs go through
    `jax.jit`, compiled in memory where JAX's cache is refused too)."""
    from ._cache import cache_dir, cache_disabled, shared_trust, warn_once

    with _store_lock:
        if not _store:
            root = cache_dir()
            off = os.environ.get("SKELJAX_PROGRAM_CACHE", "on").strip().lower() in _OFF
            store = None
            if not (root is None or off or cache_disabled()):
                directory = root / "programs"
                secret = None
                if shared_trust():  # users sharing the cache, each with a key, keep apart
                    try:
                        secret = program_secret()
                        directory = directory / key_id(secret)
                    except _KeyError as e:
                        warn_once(key_message(directory, str(e)))
                        directory = None
                if directory is not None:
                    store = ProgramStore(directory, root=root, secret=secret)
                    if not store.usable():
                        store = None
            _store.append(store)
        return _store[0]


def reset_program_store() -> None:
    """Forget the process's store (it is looked up again, from the environment, on next use)."""
    with _store_lock:
        _store.clear()
