"""The caches hold executable code (issue 39): what skeljax creates is private whatever the umask, a
cache directory others can write is refused (with a warning, the results unchanged), and the
program store loads only what its HMAC authenticates, never unpickling anything else.

The store tests use a tiny jitted function; one test refines a 15-frame clip (its program comes
from the suite's JAX cache, or compiles once); two run a fresh interpreter (JAX's cache is set up
once per process: as a Dask worker does, `_cli.batch.refine_files_task`)."""

import hashlib
import hmac
import json
import os
import pickle
import stat
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import skeljax
from skeljax import _cache, _programs, synth
from skeljax._cache import CacheTrustWarning, cache_problem
from skeljax._programs import ProgramStore, program_key, program_store, reset_program_store

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def own_key(monkeypatch, tmp_path):
    """A key of the test's own (never the user's), the default trust, every warning heard afresh."""
    monkeypatch.setenv("SKELJAX_KEY_FILE", str(tmp_path / "keys" / "program-key"))
    monkeypatch.delenv("SKELJAX_CACHE_TRUST", raising=False)
    monkeypatch.setattr(_cache, "_warned", set())
    yield
    reset_program_store()


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


def _dir(path, mode) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    path.chmod(mode)
    return path


def _group_of_others(path) -> Path:
    """`path` given to a group with members besides the user (its group-write bit then counts)."""
    if os.geteuid() == 0:
        os.chown(path, -1, 65534)
        return path
    for gid in os.getgroups():
        if not _cache._private_group(os.geteuid(), gid):
            os.chown(path, -1, gid)
            return path
    pytest.skip("the user is in no group but their own")


def _fn(x, y):
    return {"value": jnp.sin(x) + y.sum(), "scaled": 2 * x}


_X, _Y = np.linspace(0, 1, 5), np.arange(3.0)


# ---------------------------------------------------------------------------------------
# The checks, as ssh checks ~/.ssh


def test_a_directory_is_trusted_only_where_no_one_else_can_write(tmp_path, monkeypatch):
    assert cache_problem(_dir(tmp_path / "private", 0o700)) is None
    assert cache_problem(_dir(tmp_path / "readable", 0o755)) is None  # read by others, written by none
    assert "writable by others (mode 0777)" in cache_problem(_dir(tmp_path / "open", 0o777))
    assert "writable by others (mode 1777)" in cache_problem(_dir(tmp_path / "sticky", 0o1777))  # fine for a parent only
    group = _group_of_others(_dir(tmp_path / "group", 0o770))
    assert "writable by its group (mode 0770" in cache_problem(group)
    if _cache._private_group(os.geteuid(), os.getegid()):  # the user's own group (umask 002 systems)
        assert cache_problem(_dir(tmp_path / "own_group", 0o770)) is None
    # Parents: a sticky one (as /tmp) is fine, a world-writable one is not (the cache could be swapped).
    assert cache_problem(_dir(tmp_path / "sticky" / "mine", 0o700)) is None
    problem = cache_problem(_dir(tmp_path / "open" / "mine", 0o700))
    assert problem.startswith(f"its parent {tmp_path / 'open'} is writable by others")
    assert "its parent" in cache_problem(tmp_path / "open" / "not" / "yet")  # missing: judged by what exists
    assert cache_problem(tmp_path / "private" / "not" / "yet") is None
    # Entries: writable by others where they can reach them (a readable folder), not below a private one.
    readable = _dir(tmp_path / "r", 0o755)
    (readable / "entry").write_bytes(b"x")
    (readable / "entry").chmod(0o666)
    assert "its entry" in cache_problem(readable) and "writable by others" in cache_problem(readable)
    assert cache_problem(readable, depth=0) is None
    private = _dir(tmp_path / "p", 0o700)
    (private / "entry").write_bytes(b"x")
    (private / "entry").chmod(0o666)  # as JAX writes it under umask 0: no one else can reach it
    _dir(private / "sub", 0o777)
    assert cache_problem(private, depth=2) is None
    _dir(readable / "sub", 0o757)
    (readable / "entry").chmod(0o644)
    assert f"its entry {readable / 'sub'} is writable by others" in cache_problem(readable)
    # Below a folder others may not enter, their write bit does not count; the group's still does.
    closed = _dir(tmp_path / "c", 0o750)
    (closed / "entry").write_bytes(b"x")
    (closed / "entry").chmod(0o646)
    assert cache_problem(closed) is None
    (closed / "entry").chmod(0o664)
    assert "writable by its group" in cache_problem(_group_of_others(closed / "entry").parent)
    # The opt-in: the group trusted, others still not.
    monkeypatch.setenv("SKELJAX_CACHE_TRUST", "shared")
    assert cache_problem(tmp_path / "group") is None
    assert "writable by others" in cache_problem(tmp_path / "open")
    monkeypatch.setenv("SKELJAX_CACHE_TRUST", "everyone")
    with pytest.warns(CacheTrustWarning, match="not a known value"):
        assert "writable by its group" in cache_problem(tmp_path / "group")


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to give a file to another user")
def test_an_entry_or_directory_of_another_user_is_refused(tmp_path, monkeypatch):
    cache = _dir(tmp_path / "cache", 0o755)
    (cache / "entry").write_bytes(b"x")
    os.chown(cache / "entry", 65534, 65534)
    assert "owned by uid 65534" in cache_problem(cache)
    os.chown(cache / "entry", 0, 0)
    os.chown(cache, 65534, 65534)
    assert "owned by uid 65534" in cache_problem(cache)
    os.chown(cache, 65534, os.getegid())  # another user of a group of ours: trusted only with the opt-in
    monkeypatch.setenv("SKELJAX_CACHE_TRUST", "shared")
    assert cache_problem(cache) is None


# ---------------------------------------------------------------------------------------
# What skeljax creates


def test_what_skeljax_creates_is_private_under_a_permissive_umask(tmp_path, monkeypatch):
    monkeypatch.delenv("SKELJAX_KEY_FILE")
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "config"))  # the default place of the key
    monkeypatch.setenv("SKELJAX_CACHE_DIR", str(tmp_path / "a" / "cache"))
    monkeypatch.setenv("SKELJAX_PROGRAM_CACHE", "on")
    reset_program_store()
    old = os.umask(0)
    try:
        store = program_store()
        key = program_key("fn", _X, _Y)
        store.get(key, _fn, _X, _Y)
    finally:
        os.umask(old)
    for d in (tmp_path / "a", tmp_path / "a" / "cache", store.directory, tmp_path / "config",
              tmp_path / "config" / "skeljax"):
        assert _mode(d) == 0o700, d
    assert store.directory == tmp_path / "a" / "cache" / "programs"
    assert _mode(store.path(key)) == 0o600
    assert _mode(tmp_path / "config" / "skeljax" / "program-key") == 0o600
    assert sorted(p.name for p in store.directory.iterdir()) == [f"{key}.bin"]  # no temporary file left
    again = ProgramStore(store.directory)
    again.get(key, _fn, _X, _Y)
    assert again.stats.loaded == 1 and again.stats.rejected == 0


def test_a_file_is_made_once_and_private_without_hard_links_too(tmp_path, monkeypatch):
    old = os.umask(0)
    try:
        assert _cache.write_private(tmp_path / "a", b"one", replace=False)
        assert not _cache.write_private(tmp_path / "a", b"two", replace=False)  # the first one stays
        monkeypatch.setattr(os, "link", lambda *_: (_ for _ in ()).throw(PermissionError("no hard links")))
        assert _cache.write_private(tmp_path / "b", b"one", replace=False)
        assert not _cache.write_private(tmp_path / "b", b"two", replace=False)
    finally:
        os.umask(old)
    assert (tmp_path / "a").read_bytes() == (tmp_path / "b").read_bytes() == b"one"
    assert _mode(tmp_path / "a") == _mode(tmp_path / "b") == 0o600
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b"]


def test_the_warning_never_fails_a_run(capsys):
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # as `python -W error` would
        _cache.warn_once("skeljax: a test message")
        _cache.warn_once("skeljax: a test message")
    assert capsys.readouterr().err == "CacheTrustWarning: skeljax: a test message\n"  # once


_PROCESS = textwrap.dedent("""
    import json, os, sys, warnings
    import jax, jax.numpy as jnp
    if sys.argv[1] == "umask0":
        os.umask(0)
    from skeljax import _cache, _programs
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        path = _cache.enable_compilation_cache()
        jax.jit(lambda x: jnp.cos(x) * 3)(jnp.arange(4.0)).block_until_ready()
        store = _programs.program_store()
    print(json.dumps({"path": None if path is None else str(path), "jax": jax.config.jax_compilation_cache_dir,
                      "store": None if store is None else str(store.directory),
                      "warnings": [f"{w.category.__name__}: {w.message}" for w in caught]}))
""")


def _process(mode: str, cache: Path, tmp_path: Path) -> dict:
    env = dict(os.environ, SKELJAX_CACHE_DIR=str(cache), SKELJAX_PROGRAM_CACHE="on",
               SKELJAX_KEY_FILE=str(tmp_path / "keys" / "program-key"), JAX_PLATFORMS="cpu")
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    proc = subprocess.run([sys.executable, "-c", _PROCESS, mode], env=env, capture_output=True, text=True,
                          timeout=300, cwd=ROOT, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.splitlines()[-1])


def test_jax_cache_directories_are_private_under_a_permissive_umask(tmp_path):
    cache = tmp_path / "x" / "y" / "jax"
    out = _process("umask0", cache, tmp_path)
    assert out["path"] == out["jax"] == str(cache) and out["warnings"] == []
    assert out["store"] == str(cache / "programs")
    for d in (tmp_path / "x", tmp_path / "x" / "y", cache):
        assert _mode(d) == 0o700, d
    entries = [p for p in cache.iterdir() if p.is_file()]
    assert entries  # JAX wrote its entry (with the umask's mode, 0666: only the folder keeps others out)
    assert cache_problem(cache) is None  # so the next process trusts it all the same


def test_a_new_process_refuses_an_open_cache_and_says_so(tmp_path):
    """What each Dask worker does on its own (`_cli.batch.refine_files_task`): JAX's cache and the store
    looked up in the worker's environment, and refused there."""
    cache = _dir(tmp_path / "scratch", 0o777)
    out = _process("plain", cache, tmp_path)
    assert out["path"] is None and out["jax"] is None and out["store"] is None
    (warning,) = out["warnings"]  # once, for both caches
    assert warning.startswith(f"CacheTrustWarning: skeljax: not using the cache directory {cache}: writable by "
                              "others (mode 0777)")
    assert "chmod 700" in warning and "SKELJAX_CACHE_TRUST=shared" in warning
    assert list(cache.iterdir()) == []  # nothing read or written there


# ---------------------------------------------------------------------------------------
# A refused directory: the refinement runs all the same


def test_a_cache_others_can_write_is_refused_and_the_result_is_unchanged(tmp_path, monkeypatch):
    clip = synth.demo_motion(seconds=0.5)
    reference = skeljax.refine(clip)  # the suite's caches (the store off: conftest)
    scratch = _dir(tmp_path / "scratch", 0o777)  # a shared scratch folder
    monkeypatch.setenv("SKELJAX_CACHE_DIR", str(scratch))
    monkeypatch.setenv("SKELJAX_PROGRAM_CACHE", "on")
    monkeypatch.setattr(_cache, "_done", False)  # as a new process
    reset_program_store()
    before = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", None)
    try:
        with pytest.warns(CacheTrustWarning) as caught:
            refined = skeljax.refine(clip)
            assert jax.config.jax_compilation_cache_dir is None and program_store() is None
    finally:
        jax.config.update("jax_compilation_cache_dir", before)
    messages = [str(w.message) for w in caught if w.category is CacheTrustWarning]
    assert len(messages) == 1 and f"not using the cache directory {scratch}: writable by others" in messages[0]
    assert list(scratch.iterdir()) == []
    np.testing.assert_array_equal(refined.positions, reference.positions)
    assert refined.converged == reference.converged and refined.steps == reference.steps


def test_a_group_writable_store_is_refused_unless_the_group_is_trusted(tmp_path, monkeypatch):
    cache = _group_of_others(_dir(tmp_path / "cache", 0o770))
    key = program_key("fn", _X, _Y)
    store = ProgramStore(cache / "programs", root=cache)
    with pytest.warns(CacheTrustWarning, match="writable by its group"):
        out = store.get(key, _fn, _X, _Y)(_X, _Y)
    np.testing.assert_allclose(out["value"], np.sin(_X) + 3.0)
    assert store.stats.compiled == 1 and list(cache.iterdir()) == []  # compiled in memory only
    assert not store.path(key).exists() and store.load_executable(key) is None
    monkeypatch.setenv("SKELJAX_CACHE_TRUST", "shared")
    monkeypatch.setenv("SKELJAX_CACHE_DIR", str(cache))
    monkeypatch.setenv("SKELJAX_PROGRAM_CACHE", "on")
    reset_program_store()
    cache.chmod(0o2770)  # as a cluster's shared folder is set up: its group passed on
    shared = program_store()  # one folder per key: users with keys of their own keep apart
    assert shared.directory == cache / "programs" / _programs.key_id(_programs.program_secret())
    shared.get(key, _fn, _X, _Y)
    assert shared.path(key).is_file() and ProgramStore(shared.directory, root=cache).load_executable(key)
    # What it creates there the group may use (read, not write, the entries: the key decides).
    assert _mode(cache / "programs") == _mode(shared.directory) == 0o2770
    assert _mode(shared.path(key)) == 0o640


def test_a_key_others_can_read_is_refused(tmp_path, monkeypatch):
    key_file = tmp_path / "keys" / "program-key"
    _dir(key_file.parent, 0o700)
    key_file.write_text("ab" * 32)
    key_file.chmod(0o644)
    store = ProgramStore(_dir(tmp_path / "cache", 0o700))
    with pytest.warns(CacheTrustWarning, match=r"its key .*program-key has mode 0644: others could read"):
        assert not store.usable()
    key_file.chmod(0o640)
    monkeypatch.setenv("SKELJAX_CACHE_TRUST", "shared")  # a key the group shares
    assert ProgramStore(tmp_path / "cache").usable()
    monkeypatch.delenv("SKELJAX_CACHE_TRUST")
    key_file.chmod(0o600)
    key_file.write_text("not a key")
    with pytest.warns(CacheTrustWarning, match="holds no key"):
        assert not ProgramStore(tmp_path / "cache").usable()
    monkeypatch.setenv("SKELJAX_KEY_FILE", str(_dir(tmp_path / "open", 0o777) / "program-key"))
    with pytest.warns(CacheTrustWarning, match="the folder of its key"):
        assert not ProgramStore(tmp_path / "cache").usable()
    assert not (tmp_path / "open" / "program-key").exists()


# ---------------------------------------------------------------------------------------
# What the store loads


class _Plant:
    """A pickle that creates a file when loaded."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (Path.touch, (Path(self.path),))


def _old_entry(payload: bytes) -> bytes:
    """An entry of format 3: a plain SHA-256, which anyone can compute."""
    return b"SKELJAX-PROGRAM 3\n" + hashlib.sha256(payload).hexdigest().encode() + b"\n" + payload


def test_a_planted_entry_is_never_unpickled(tmp_path):
    probe = tmp_path / "probe"
    pickle.loads(pickle.dumps(_Plant(probe)))
    assert probe.exists()  # the payload is live
    marker = tmp_path / "pwned"
    payload = pickle.dumps(_Plant(marker))
    cache = _dir(tmp_path / "cache", 0o700)
    key = program_key("fn", _X, _Y)
    planted = {
        "format 3, its SHA-256 right": _old_entry(payload),
        "format 4, a SHA-256 for the HMAC": _programs._MAGIC + hashlib.sha256(payload).hexdigest().encode() + b"\n" + payload,
        "format 4, another user's key": _programs._MAGIC
        + hmac.new(b"k" * 32, _programs._MAGIC + key.encode() + b"\n" + payload, hashlib.sha256).hexdigest().encode()
        + b"\n" + payload,
    }
    for what, blob in planted.items():
        store = ProgramStore(cache)
        store.path(key).write_bytes(blob)
        with pytest.warns(CacheTrustWarning, match="ignored the compiled program"):
            assert store.load_executable(key) is None, what  # as the CLI's warm path asks
            out = store.get(key, _fn, _X, _Y)(_X, _Y)
        assert not marker.exists(), what
        np.testing.assert_allclose(out["value"], np.sin(_X) + 3.0)
        assert store.stats.rejected == 2 and store.stats.compiled == 1 and store.stats.loaded == 0, what
        loaded = ProgramStore(cache)  # replaced by a real entry
        loaded.get(key, _fn, _X, _Y)
        assert loaded.stats.loaded == 1 and loaded.stats.rejected == 0, what
        _cache._warned.clear()


def test_a_tampered_entry_is_rejected_and_recompiled(tmp_path):
    cache = _dir(tmp_path / "cache", 0o700)
    key, other = program_key("fn", _X, _Y), program_key("other", _X, _Y)
    ProgramStore(cache).get(key, _fn, _X, _Y)
    good = ProgramStore(cache).path(key).read_bytes()
    head = len(_programs._MAGIC) + 65
    tampered = {
        "a payload byte changed": good[:-1] + bytes([good[-1] ^ 1]),
        "the HMAC changed": good[: head - 2] + (b"0" if good[head - 2 : head - 1] != b"0" else b"1") + good[head - 1 :],
        "another entry's file": None,
    }
    for what, blob in tampered.items():
        store = ProgramStore(cache)
        if blob is None:  # a sound entry of `key` under the name of `other`: its HMAC covers its key
            store.path(other).write_bytes(good)
            key_used = other
        else:
            store.path(key).write_bytes(blob)
            key_used = key
        with pytest.warns(CacheTrustWarning, match="failed its authentication check"):
            out = store.get(key_used, _fn, _X, _Y)(_X, _Y)
        np.testing.assert_allclose(out["scaled"], 2 * _X)
        assert store.stats.rejected == 1 and store.stats.compiled == 1, what
        assert ProgramStore(cache).load_executable(key_used) is not None, what  # rewritten, sound
        _cache._warned.clear()
    # An entry others could have written is refused before it is read.
    store = ProgramStore(_dir(tmp_path / "readable", 0o755))
    store.get(key, _fn, _X, _Y)
    store.path(key).chmod(0o646)
    with pytest.warns(CacheTrustWarning, match="writable by others"):
        assert ProgramStore(tmp_path / "readable").load_executable(key) is None


def test_a_dask_worker_checks_its_own_cache(tmp_path, monkeypatch):
    """`skeljax batch --dask`: each worker process sets up its caches from its own environment
    (`_cli.batch.refine_files_task` calls `enable_compilation_cache`, then the store), so each checks
    the directory it would use, and refuses an open one on its own."""
    pytest.importorskip("distributed")
    from skeljax._dask import connected

    cache = _dir(tmp_path / "scratch", 0o777)
    monkeypatch.setenv("SKELJAX_CACHE_DIR", str(cache))  # what the worker processes inherit
    monkeypatch.setenv("SKELJAX_PROGRAM_CACHE", "on")

    def on_worker():
        import os
        import warnings

        from skeljax import _cache, _programs

        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            path = _cache.enable_compilation_cache()
            store = _programs.program_store()
        return os.getpid(), path, store is None, [str(w.message) for w in caught
                                                  if w.category is _cache.CacheTrustWarning]

    with connected("local:1") as client:
        pid, path, no_store, messages = client.submit(on_worker, pure=False).result(timeout=120)
    assert pid != os.getpid() and path is None and no_store
    assert len(messages) == 1 and f"not using the cache directory {cache}: writable by others" in messages[0]
    assert list(cache.iterdir()) == []
