"""JAX's persistent compilation cache, on by default: compile once per machine, not once per run.

The directory is `$SKELJAX_CACHE_DIR`, else `$XDG_CACHE_HOME/skeljax/jax`, else
`~/.cache/skeljax/jax`. `SKELJAX_CACHE_DIR=off` (or `0`, `none`, empty) switches it off; so does
`skeljax --no-cache`. A cache directory the user already gave JAX (`JAX_COMPILATION_CACHE_DIR`
or `jax.config`) is left alone. Concurrent processes may share the directory.

Its entries (and the program store's, `_programs`, in its `programs/` folder) are executable
code: whoever can write into the directory can run code in the next skeljax process that loads
them. So, as ssh treats `~/.ssh`:

- the directories skeljax creates are mode 0700 (any missing parents too) and the files it writes
  0600, whatever the umask (`make_private_dirs`, `write_private`; 0770 and 0640 in a cache
  shared under `SKELJAX_CACHE_TRUST=shared`);
- before a cache directory is used it is checked (`cache_problem`): it and each of its parents
  must be owned by the current user or root and writable by no one else (a parent may be
  world-writable if it is sticky, as `/tmp` is; the directory itself may not; a group is no one
  else where it is the owner's private group, as Debian's ssh allows), and so must its
  entries, except that below a private directory (owned by the user, mode 0700 or less) no one
  else can reach an entry, whatever its own mode bits (JAX writes its entries with the umask's
  mode), and below one others may not enter (0770, 0750) their write bit does not count. A directory that fails is not used: a `CacheTrustWarning` says once which and why, and
  the programs are compiled in memory; the refinement never fails for it;
- `SKELJAX_CACHE_TRUST=shared` (opt-in, for a cluster where the directory's group is trusted)
  allows a group-writable cache, and entries and parents owned by another user of one of the
  user's groups; writable by others is refused all the same.
"""

from __future__ import annotations

import functools
import os
import stat
import sys
import threading
import warnings
from pathlib import Path

_OFF = {"", "0", "off", "none", "false", "no"}
_lock = threading.Lock()
_done = False
_disabled = False

TRUST_ENV = "SKELJAX_CACHE_TRUST"
# Owners and mode bits are POSIX's: elsewhere (Windows, its ACLs) nothing is checked.
_POSIX = hasattr(os, "geteuid")
_SHARED = {"shared", "group"}
_PRIVATE = {"", "private", "user", "own"}


class CacheTrustWarning(UserWarning):
    """A cache directory (or an entry, or the program store's key) skeljax will not trust: it runs
    without it (compiling in memory), as the message says."""


def cache_dir() -> Path | None:
    """Where skeljax keeps compiled programs, or None when switched off."""
    env = os.environ.get("SKELJAX_CACHE_DIR")
    if env is not None:
        return None if env.strip().lower() in _OFF else Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "skeljax" / "jax"


# ---------------------------------------------------------------------------------------
# Trust


_warn_lock = threading.Lock()
_warned: set[str] = set()


def warn_once(message: str) -> None:
    """`message` as a `CacheTrustWarning` (on stderr by default), once per process. Never raises:
    where warnings are turned into errors it is written to stderr instead."""
    with _warn_lock:
        if message in _warned:
            return
        _warned.add(message)
    try:
        warnings.warn(message, CacheTrustWarning, stacklevel=3)
    except Exception:  # noqa: BLE001 (a filter turning warnings into errors: a cache must never fail a run)
        try:
            sys.stderr.write(f"CacheTrustWarning: {message}\n")
        except Exception:  # noqa: BLE001, S110
            pass


def shared_trust() -> bool:
    """Whether `SKELJAX_CACHE_TRUST=shared` (or `group`): the group of a cache is trusted."""
    value = os.environ.get(TRUST_ENV, "").strip().lower()
    if value in _SHARED:
        return True
    if value not in _PRIVATE:
        warn_once(f"skeljax: {TRUST_ENV}={value!r} is not a known value (`private`, the default, or `shared`): "
                  "treated as `private`")
    return False


def _groups() -> set[int]:
    try:
        return {os.getegid(), *os.getgroups()}
    except OSError:
        return {os.getegid()}


def _owner_problem(st: os.stat_result, shared: bool) -> str | None:
    if not _POSIX:
        return None
    uid = os.geteuid()
    if st.st_uid in (uid, 0):
        return None
    if shared and st.st_gid in _groups():
        return None
    return f"owned by uid {st.st_uid}, not by you (uid {uid}) or root"


@functools.lru_cache(maxsize=64)
def _private_group(uid: int, gid: int) -> bool:
    """Whether group `gid` is user `uid`'s own (a "user private group", as Debian's ssh allows:
    the user's primary group, of the user's name, with no other member)."""
    try:
        import grp
        import pwd

        owner, group = pwd.getpwuid(uid), grp.getgrgid(gid)
    except (ImportError, KeyError, OSError):
        return False
    return (group.gr_gid == owner.pw_gid and group.gr_name == owner.pw_name
            and all(m == owner.pw_name for m in group.gr_mem))


def _mode_problem(st: os.stat_result, shared: bool, parent: bool, hidden: int = 0) -> str | None:
    """Whether `st` is writable by someone else; `hidden`: the write bits no one they stand for
    can use (`_hidden`: a folder above keeps them out)."""
    mode = st.st_mode & ~hidden
    if parent and stat.S_ISDIR(mode) and mode & stat.S_ISVTX:
        return None  # a sticky directory (/tmp): others cannot rename or remove what is ours in it
    if mode & stat.S_IWOTH:
        return f"writable by others (mode {stat.S_IMODE(mode):04o})"
    if mode & stat.S_IWGRP and not shared and not _private_group(st.st_uid, st.st_gid):
        return f"writable by its group (mode {stat.S_IMODE(mode):04o}, group {st.st_gid})"
    return None


_ALL = stat.S_IWGRP | stat.S_IWOTH


def _hidden(st: os.stat_result) -> int:
    """The write bits of what is below the (trusted) folder `st` that no one they stand for can
    reach: group and others' below a private folder (mode 0700), others' below one they may not
    enter (mode 0770, 0750…)."""
    if not stat.S_ISDIR(st.st_mode):
        return 0
    if not st.st_mode & 0o077:
        return _ALL
    return stat.S_IWOTH if not st.st_mode & 0o007 else 0


def _missing_parts(path: Path) -> tuple[Path, list[Path]]:
    """The deepest existing ancestor of `path` (or `path`) and the missing paths below it, top first."""
    missing = []
    while not os.path.lexists(path):
        missing.append(path)
        if path.parent == path:
            break
        path = path.parent
    return path, missing[::-1]


def _parents_problem(path: Path, shared: bool) -> str | None:
    """Whether `path`'s parents (`path` itself when `path` is one of them) may hold a cache."""
    for p in [*reversed(path.parents), path]:
        st = os.stat(p)
        problem = _owner_problem(st, shared) or _mode_problem(st, shared, parent=True)
        if problem:
            return f"its parent {p} is {problem}"
    return None


def _entries_problem(directory: Path, hidden: int, shared: bool, depth: int) -> str | None:
    if depth <= 0:
        return None
    try:
        entries = list(os.scandir(directory))
    except FileNotFoundError:
        return None
    for entry in entries:
        try:
            st = entry.stat()  # through a link: what is read is its target
        except FileNotFoundError:  # removed meanwhile (a temporary file), or a dangling link
            continue
        problem = _owner_problem(st, shared) or _mode_problem(st, shared, parent=False, hidden=hidden)
        if problem:
            return f"its entry {entry.path} is {problem}"
        if stat.S_ISDIR(st.st_mode):
            problem = _entries_problem(Path(entry.path), hidden | _hidden(st), shared, depth - 1)
            if problem:
                return problem
    return None


def cache_check(root: Path, sub: tuple[str, ...] = (), depth: int = 1) -> tuple[str | None, int]:
    """`(problem, hidden)` for the cache directory `root / sub…`: the reason not to trust it, or
    `None`, and the write bits of its entries no one else can use (`_hidden`). `root` (the
    directory the user chose) and its parents must be owned by the user or root and writable by
    no one else (a sticky parent such as /tmp may be); so must `sub`'s folders and the entries
    `depth` levels deep, except for the write bits a folder above hides (below a private folder
    only their owner counts: JAX writes its entries with the umask's mode). Missing directories
    are no problem (skeljax creates them private) where what exists above them is sound. OS
    errors are problems too."""
    if not _POSIX:
        return None, _ALL
    shared = shared_trust()
    created = stat.S_IWOTH if shared else _ALL  # the folders `make_private_dirs` would make
    try:
        top, missing = _missing_parts(Path(os.path.realpath(root)))
        if missing:
            return _parents_problem(top, shared), created
        problem = _parents_problem(top.parent, shared) if top.parent != top else None
        if problem:
            return problem, 0
        st = os.stat(top)
        if not stat.S_ISDIR(st.st_mode):
            return "not a directory", 0
        problem = _owner_problem(st, shared) or _mode_problem(st, shared, parent=False)
        if problem:
            return problem, 0
        hidden = _hidden(st)
        directory = top
        for name in sub:
            directory = directory / name
            try:
                st = os.stat(directory)
            except FileNotFoundError:
                return None, hidden | created
            problem = _owner_problem(st, shared) or _mode_problem(st, shared, parent=False, hidden=hidden)
            if problem:
                return f"its folder {directory} is {problem}", 0
            if not stat.S_ISDIR(st.st_mode):
                return f"{directory} is not a directory", 0
            hidden |= _hidden(st)
        return _entries_problem(directory, hidden, shared, depth), hidden
    except OSError as e:
        return f"not readable ({e.strerror or e})", 0


def cache_problem(root: Path, sub: tuple[str, ...] = (), depth: int = 1) -> str | None:
    """The reason not to trust the cache directory `root / sub…`, or `None` (`cache_check`)."""
    return cache_check(root, sub, depth)[0]


def entry_problem(path: Path, hidden: int) -> str | None:
    """The reason not to load the entry `path` of a trusted directory (`cache_check`'s
    `hidden`), or `None`: owned by someone else, writable by others where they can reach it."""
    try:
        st = os.stat(path)
    except OSError as e:
        return f"not readable ({e.strerror or e})"
    if not _POSIX:
        return None
    shared = shared_trust()
    if not stat.S_ISREG(st.st_mode):
        return "not a regular file"
    return _owner_problem(st, shared) or _mode_problem(st, shared, parent=False, hidden=hidden)


def untrusted_message(directory: Path, problem: str, what: str = "cache directory") -> str:
    return (f"skeljax: not using the {what} {directory}: {problem}. Compiled programs loaded from it could run "
            f"code of whoever can write there, so skeljax compiles in memory instead (slower, same results). "
            f"Make it yours and private (`chmod 700 {directory}`, `chmod -R go-w {directory}`), delete it (skeljax "
            f"creates it afresh), point SKELJAX_CACHE_DIR elsewhere or set SKELJAX_CACHE_DIR=off; on a cluster "
            f"whose group you trust, {TRUST_ENV}=shared allows a group-writable cache.")


# ---------------------------------------------------------------------------------------
# Private directories and files


def make_private_dirs(path: Path, group: bool = False) -> None:
    """`path` and any missing parents created mode 0700 whatever the umask (existing ones are
    left as they are); with `group` (a cache shared under `SKELJAX_CACHE_TRUST=shared`) 0770,
    keeping the set-group-ID bit a parent passes on. Raises `OSError`."""
    mode = 0o770 if group else 0o700
    _, missing = _missing_parts(Path(path))
    for p in missing:
        try:
            os.mkdir(p, mode)
        except FileExistsError:  # another process made it meanwhile: checked by the caller
            continue
        # The umask may have taken bits off (0o100 would leave it unusable); Linux gives a folder
        # made in a set-group-ID one that bit too, which chmod would clear.
        os.chmod(p, mode | (os.stat(p).st_mode & stat.S_ISGID if group else 0))
    if not Path(path).is_dir():
        raise NotADirectoryError(str(path))


def _write_fd(fd: int, data: bytes, mode: int) -> None:
    """Write `data` to the new file `fd` (closed after), its mode `mode` whatever the umask."""
    try:
        if hasattr(os, "fchmod"):
            os.fchmod(fd, mode)
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view):]
        os.fsync(fd)
    finally:
        os.close(fd)


def write_private(path: Path, data: bytes, *, replace: bool = True, mode: int = 0o600) -> bool:
    """Write `data` to `path` as a file of `mode` (0600) whatever the umask, atomically: to a
    temporary name in its folder, then renamed (`replace`) or linked there only if `path` does not
    exist yet (returns whether it was written). Raises `OSError`."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o600)
    try:
        _write_fd(fd, data, mode)
        if replace:
            os.replace(tmp, path)
            return True
        try:
            os.link(tmp, path)
        except FileExistsError:
            return False
        except OSError:  # a file system without hard links: made in place, exclusively
            try:
                fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o600)
            except FileExistsError:
                return False
            _write_fd(fd, data, mode)
        return True
    finally:
        if os.path.lexists(tmp):
            os.unlink(tmp)


# ---------------------------------------------------------------------------------------
# JAX's cache


def enable_compilation_cache() -> Path | None:
    """Point JAX's persistent compilation cache at `cache_dir()` (once per process; idempotent).
    Returns the directory in use, or None (off, not writable, or not trusted: then JAX compiles
    as usual, and `cache_problem` says why, once, as a `CacheTrustWarning`)."""
    global _done
    import jax

    with _lock:
        current = jax.config.jax_compilation_cache_dir
        if _done or current:
            _done = True
            return Path(current) if current else None
        _done = True
        path = cache_dir()
        if path is None:
            return None
        problem = cache_problem(path)
        if problem is None and not path.is_dir():
            try:
                make_private_dirs(path, group=shared_trust())
            except OSError:
                return None
            problem = cache_problem(path)  # what was made, and what another process may have made meanwhile
        if problem is not None:
            warn_once(untrusted_message(path, problem))
            return None
        jax.config.update("jax_compilation_cache_dir", str(path))
        # Every program of skeljax is worth keeping: small ones compile in ~1 s each too.
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
        return path


def disable_compilation_cache() -> None:
    """Keep this process from switching the cache on (the CLI's `--no-cache`); the program store
    (`_programs`) stays off too."""
    global _done, _disabled
    with _lock:
        _done = _disabled = True


def cache_disabled() -> bool:
    """Whether `disable_compilation_cache` was called in this process."""
    return _disabled
