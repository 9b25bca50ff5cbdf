"""The on-disk caches: where they live, the program store's keys, a corrupt entry, progress lines.

The store tests use a tiny jitted function (compiles in well under a second); one test compiles
`refine_arrays` once (24 frames) and runs `skeljax batch` and `refine` through the store.
"""

import io
import json
import os
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import skeljax
from skeljax import _cache, _programs, synth
from skeljax._programs import (
    ProgramStore,
    program_key,
    program_store,
    reset_program_store,
)
from skeljax._refine import clip_arrays

@pytest.fixture(autouse=True)
def _own_key(monkeypatch, tmp_path_factory):
    """The store's HMAC key of these tests' own, never the user's (`SKELJAX_KEY_FILE`)."""
    monkeypatch.setenv("SKELJAX_KEY_FILE", str(tmp_path_factory.mktemp("key") / "program-key"))


# ---------------------------------------------------------------------------------------
# Where the caches live


@pytest.mark.parametrize(
    ("env", "expected"),
    [
        ({"SKELJAX_CACHE_DIR": "/x/c", "XDG_CACHE_HOME": "/x/xdg"}, "/x/c"),
        ({"XDG_CACHE_HOME": "/x/xdg"}, "/x/xdg/skeljax/jax"),
        ({"HOME": "/x/home"}, "/x/home/.cache/skeljax/jax"),
        ({"SKELJAX_CACHE_DIR": "off", "XDG_CACHE_HOME": "/x/xdg"}, None),
        ({"SKELJAX_CACHE_DIR": " None "}, None),
        ({"SKELJAX_CACHE_DIR": ""}, None),
    ],
)
def test_cache_directory_selection(monkeypatch, env, expected):
    for name in ("SKELJAX_CACHE_DIR", "XDG_CACHE_HOME"):
        monkeypatch.delenv(name, raising=False)
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    got = _cache.cache_dir()
    assert (None if got is None else str(got)) == expected


@pytest.fixture
def fresh_store(monkeypatch, tmp_path):
    """`program_store()` re-read from the environment, with the cache in `tmp_path`."""
    monkeypatch.setenv("SKELJAX_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("SKELJAX_PROGRAM_CACHE", "on")  # conftest switches it off for the suite
    reset_program_store()
    yield tmp_path / "cache"
    reset_program_store()


def test_program_store_sits_in_the_cache_directory_and_switches_off(fresh_store, monkeypatch):
    store = program_store()
    assert store is not None and store.directory == fresh_store / "programs"
    assert program_store() is store  # one per process
    for off in ("off", "0", "no"):
        monkeypatch.setenv("SKELJAX_PROGRAM_CACHE", off)
        reset_program_store()
        assert program_store() is None
    monkeypatch.delenv("SKELJAX_PROGRAM_CACHE")  # the default: on
    reset_program_store()
    assert program_store() is not None
    monkeypatch.setenv("SKELJAX_PROGRAM_CACHE", "on")
    monkeypatch.setenv("SKELJAX_CACHE_DIR", "off")
    reset_program_store()
    assert program_store() is None
    monkeypatch.setenv("SKELJAX_CACHE_DIR", str(fresh_store))
    monkeypatch.setattr(_cache, "_disabled", True)  # what `skeljax --no-cache` sets
    reset_program_store()
    assert program_store() is None


# ---------------------------------------------------------------------------------------
# Keys


@pytest.fixture(scope="module")
def short():
    _, noisy = synth.kinect_like_demo(seed=1, severity="moderate", seconds=24 / 30)
    return noisy.clip.frames(slice(0, 24))


class _UserTerm(skeljax.AbstractTerm):
    """A term from outside skeljax: its code may change under the same name."""

    weight: jax.Array = eqx.field(default=0.1, converter=jnp.asarray)
    name: str = eqx.field(default="user", static=True)

    def residuals(self, y, data):
        return y[0] - data.observed


def test_keys_follow_the_static_configuration_shapes_and_dtypes(short):
    arrays, topo = clip_arrays(short), short.topology
    sub = short.to_topology(topo.subset([j for j in topo.joints if j not in ("HandLeft", "HandRight")], name="no_hands"))
    config = skeljax.RefineConfig()
    key = program_key("refine_arrays", arrays, config, topo)
    assert key is not None and key == program_key("refine_arrays", arrays, skeljax.RefineConfig(), topo)
    # Array leaves are inputs of the program: their values share it.
    assert program_key("refine_arrays", arrays, config.replace(lambda2=3.0, lambda_accel=0.5), topo) == key
    changed = [
        program_key("refine_arrays", arrays, config.replace(rtol=1e-7), topo),  # static solver field
        program_key("refine_arrays", arrays, config.replace(solver="bfgs"), topo),
        program_key("refine_arrays", arrays, config.replace(max_steps=99), topo),
        program_key("refine_arrays", arrays, skeljax.RefineConfig.paper(), topo),
        program_key("refine_arrays", arrays, config.replace(init_frames=30), topo),  # static option
        program_key("refine_arrays", clip_arrays(short.frames(slice(0, 23))), config, topo),  # shape
        program_key("refine_arrays", clip_arrays(short, dtype=np.float32), config, topo),  # dtype
        program_key("refine_arrays", clip_arrays(sub), config, sub.topology),  # topology
        program_key("solve", arrays, config, topo),  # another program
    ]
    assert None not in changed and len({key, *changed}) == len(changed) + 1


def test_a_configuration_with_a_user_class_is_not_keyed(short):
    config = skeljax.RefineConfig()
    config = config.replace(terms=(*config.terms, _UserTerm()))
    assert program_key("refine_arrays", clip_arrays(short), config, short.topology) is None
    keys = []
    jax.jit(lambda x: keys.append(program_key("f", x)) or x)(np.zeros(3))  # under a transformation
    assert keys == [None] and program_key("f", np.zeros(3)) is not None


def test_the_source_and_the_jax_flags_are_part_of_the_key(short, monkeypatch):
    args = (clip_arrays(short), skeljax.RefineConfig(), short.topology)
    key = program_key("refine_arrays", *args)
    monkeypatch.setattr(_programs, "_source_hash", lambda: "edited")
    monkeypatch.setattr(_programs, "_environment", _programs._environment.__wrapped__)
    assert program_key("refine_arrays", *args) != key
    monkeypatch.undo()
    with jax.numpy_rank_promotion("allow"):  # conftest sets "raise"
        assert program_key("refine_arrays", *args) != key


# ---------------------------------------------------------------------------------------
# The store


class _Out(eqx.Module):
    value: jax.Array
    scaled: jax.Array
    label: str = eqx.field(static=True)


def _fn(x, y):
    return _Out(value=jnp.sin(x) + y.sum(), scaled=2 * x, label="out")



# What the store is for is a *new* process loading what an earlier one saved, and the tests below
# point JAX's persistent cache at their own directory (process-wide settings): each runs in a
# fresh interpreter of its own. (The run-time failure once blamed on loading into a process that
# had compiled other programs was a re-serialised executable served by JAX's cache: see
# `test_a_compilation_served_by_jax_cache_is_compiled_afresh_before_it_is_saved`.)
_ISOLATED = "SKELJAX_TEST_PROGRAMS_ISOLATED"


def _in_fresh_process(test_name: str) -> bool:
    """True inside the fresh process (run the body); else run `test_name` there and check it."""
    if os.environ.get(_ISOLATED) == test_name:
        return True
    import subprocess

    env = dict(os.environ, **{_ISOLATED: test_name})
    proc = subprocess.run(  # noqa: PLW1510 (the return code is asserted below)
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", f"{__file__}::{test_name}"],
        env=env, capture_output=True, text=True, timeout=600, cwd=os.path.dirname(__file__),
    )
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
    assert "1 passed" in proc.stdout
    return False


def test_programs_load_from_disk_and_a_corrupt_entry_recompiles(tmp_path):
    if not _in_fresh_process("test_programs_load_from_disk_and_a_corrupt_entry_recompiles"):
        return
    x, y = np.linspace(0, 1, 5), np.arange(3.0)
    key = program_key("fn", x, y)
    first = ProgramStore(tmp_path)
    out = first.get(key, _fn, x, y)(x, y)
    assert first.stats.compiled == 1 and first.stats.loaded == 0 and first.path(key).is_file()
    np.testing.assert_allclose(out.value, np.sin(x) + 3.0)
    assert out.label == "out"
    # A new process (a new store): loaded, not compiled; the same results, on other values too.
    second = ProgramStore(tmp_path)
    program = second.get(key, _fn, x, y)
    assert second.stats.compiled == 0 and second.stats.loaded == 1
    x2 = x + 1
    np.testing.assert_allclose(program(x2, y).value, np.sin(x2) + 3.0)
    np.testing.assert_allclose(program(x2, y).scaled, 2 * x2)
    # Bit rot, a truncated write, garbage: compiled again, no error, the entry rewritten.
    good = first.path(key).read_bytes()
    for bad in (good[:-1] + bytes([good[-1] ^ 1]), good[: len(good) // 2], b"junk", b""):
        first.path(key).write_bytes(bad)
        store = ProgramStore(tmp_path)
        np.testing.assert_allclose(store.get(key, _fn, x, y)(x, y).value, out.value)
        assert store.stats.rejected == 1 and store.stats.compiled == 1
        assert ProgramStore(tmp_path)._load(key) is not None  # rewritten whole


def _jax_cache_in(directory) -> None:
    """JAX's persistent cache in `directory`, keeping every compilation (this process only)."""
    from jax.experimental.compilation_cache import compilation_cache as jax_cache

    jax.config.update("jax_compilation_cache_dir", str(directory))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    jax_cache.reset_cache()


def _jax_cache_holding_fn(tmp_path):
    """JAX's cache in `tmp_path/jax`, filled with `_fn`'s program by a store in `tmp_path/a`:
    `(x, y, key)`, its arguments and key."""
    _jax_cache_in(tmp_path / "jax")
    x, y = np.linspace(0, 1, 5), np.arange(3.0)
    key = program_key("fn", x, y)
    ProgramStore(tmp_path / "a").get(key, _fn, x, y)
    return x, y, key


def test_a_compilation_served_by_jax_cache_is_compiled_afresh_before_it_is_saved(tmp_path):
    """XLA:CPU drops kernels when it serialises an executable it deserialised (what JAX's cache
    returns on a hit): the copy loads, then fails with "Function reduce_add_fusion not found"
    (`lab/program_store_repro.py`). The store must save a fresh compilation instead."""
    if not _in_fresh_process("test_a_compilation_served_by_jax_cache_is_compiled_afresh_before_it_is_saved"):
        return
    x, y, key = _jax_cache_holding_fn(tmp_path)
    hits = _programs._jax_cache_hits()
    entries = sorted((tmp_path / "jax").iterdir())
    store = ProgramStore(tmp_path / "b")
    program = store.get(key, _fn, x, y)  # JAX's cache serves it, then a fresh compilation is saved
    assert _programs._jax_cache_hits() == hits + 1 and store.path(key).is_file()
    assert sorted((tmp_path / "jax").iterdir()) == entries  # the bypassed compilation wrote nothing there
    assert jax.config.jax_enable_compilation_cache  # switched back on
    np.testing.assert_array_equal(program(x, y).value, jax.jit(_fn)(x, y).value)
    loaded = ProgramStore(tmp_path / "b")
    out = loaded.get(key, _fn, x, y)(x + 1, y)  # what a new process does
    assert loaded.stats.loaded == 1 and loaded.stats.rejected == 0 and loaded.stats.compiled == 0
    np.testing.assert_array_equal(out.value, jax.jit(_fn)(x + 1, y).value)
    np.testing.assert_array_equal(out.scaled, 2 * (x + 1))


def test_jax_listeners_cleared_by_other_code_do_not_let_a_cache_served_program_be_saved(tmp_path):
    """Other code may clear JAX's event listeners (a test did, then a stored program failed in
    the CLI's warm path): the store registers its listener again and still saves a fresh
    compilation that runs when loaded."""
    if not _in_fresh_process("test_jax_listeners_cleared_by_other_code_do_not_let_a_cache_served_program_be_saved"):
        return
    from skeljax._batch import count_compilations

    x, y, key = _jax_cache_holding_fn(tmp_path)
    with count_compilations():
        pass
    jax.monitoring.clear_event_listeners()
    hits = _programs._jax_cache_hits()
    store = ProgramStore(tmp_path / "b")
    with count_compilations() as c:
        store.get(key, _fn, x, y)  # JAX's cache serves it, then a fresh compilation is saved
    assert _programs._jax_cache_hits() == hits + 1 and store.path(key).is_file()
    assert c.count >= 1  # the compilation counter heard it too
    loaded = ProgramStore(tmp_path / "b")
    out = loaded.get(key, _fn, x, y)(x + 1, y)
    assert loaded.stats.loaded == 1 and loaded.stats.rejected == 0 and loaded.stats.compiled == 0
    np.testing.assert_array_equal(out.value, jax.jit(_fn)(x + 1, y).value)


def test_threads_compiling_jax_cache_hits_at_once_save_runnable_programs(tmp_path):
    """`skeljax batch` may compile several buckets' programs in threads: JAX's cache is bypassed
    one compilation at a time, switched back on after, and every saved entry runs when loaded."""
    if not _in_fresh_process("test_threads_compiling_jax_cache_hits_at_once_save_runnable_programs"):
        return
    from concurrent.futures import ThreadPoolExecutor

    _jax_cache_in(tmp_path / "jax")
    y = np.arange(3.0)
    xs = [np.linspace(0, 1, n) for n in (4, 5, 6, 7)]  # four shapes: four programs
    keys = [program_key("fn", x, y) for x in xs]
    first = ProgramStore(tmp_path / "a")
    for k, x in zip(keys, xs, strict=True):
        first.get(k, _fn, x, y)  # JAX's cache holds all four
    hits, entries = _programs._jax_cache_hits(), sorted((tmp_path / "jax").iterdir())
    store = ProgramStore(tmp_path / "b")
    with ThreadPoolExecutor(4) as pool:
        outs = list(pool.map(lambda kx: store.get(kx[0], _fn, kx[1], y)(kx[1], y), zip(keys, xs, strict=True)))
    assert _programs._jax_cache_hits() == hits  # counted per thread: this one saw none
    assert jax.config.jax_enable_compilation_cache and all(store.path(k).is_file() for k in keys)
    assert store.stats.compiled == 4 and sorted((tmp_path / "jax").iterdir()) == entries
    loaded = ProgramStore(tmp_path / "b")
    for k, x, out in zip(keys, xs, outs, strict=True):
        np.testing.assert_array_equal(loaded.get(k, _fn, x, y)(x, y).value, out.value)
    assert loaded.stats.loaded == 4 and loaded.stats.rejected == 0 and loaded.stats.compiled == 0


def test_the_store_prunes_least_recently_used_files(tmp_path):
    store = ProgramStore(tmp_path, limit_bytes=0)
    x = np.zeros(3)
    store.get(program_key("a", x), jnp.sin, x)
    assert list(tmp_path.glob("*.bin")) == []  # over the limit at once: nothing is kept
    store = ProgramStore(tmp_path)
    keys = [program_key(n, x) for n in "abc"]
    for k in keys:
        store.get(k, jnp.cos, x)
    sizes = sorted(p.stat().st_size for p in tmp_path.glob("*.bin"))
    os.utime(store.path(keys[0]), (1, 1))  # the oldest
    store.limit_bytes = sum(sizes) - 1
    store.prune()
    assert not store.path(keys[0]).exists() and store.path(keys[1]).exists() and store.path(keys[2]).exists()


def test_batch_logs_programs_buckets_and_rates_and_a_new_process_loads_them(fresh_store, short, capsys):
    """One compilation: `skeljax batch` twice (the second time as a new process would: a new
    store, loading from disk), then `refine` with other weights sharing the program."""
    if not _in_fresh_process("test_batch_logs_programs_buckets_and_rates_and_a_new_process_loads_them"):
        return
    from skeljax._cli.batch import run_batch

    src = fresh_store.parent / "in"
    src.mkdir()
    for i, n in enumerate((24, 20, 17)):  # one bucket: 24 frames
        skeljax.write(src / f"c{i}.npz", short.frames(slice(0, n)))
    config = skeljax.RefineConfig()
    out = fresh_store.parent / "out"
    logs = []
    for _ in range(2):
        reset_program_store()
        assert run_batch([src], out, config=config, overwrite=True) in (0, 1)
        logs.append(capsys.readouterr())
        store = program_store()
    first, second = logs
    assert "\r" not in first.err  # a log gets plain lines
    assert first.err.splitlines()[0].startswith("[0/3 files]")  # a line at once
    assert "compiling 1 program for 1 length bucket (3 clips; 0 loaded from the cache" in first.err
    assert f"3 clips of ≤ 24 frames ({short.topology.name}): compiling its program…" in first.err
    assert "  ≤ 24 frames ready in" in first.err
    assert "frames/s after compiling or loading the programs" in first.out
    assert "3 clips in 1 length bucket: every program loaded from the cache" in second.err
    assert "loading its program…" in second.err
    assert store.stats.loaded == 1 and store.stats.compiled == 0
    report = json.loads((out / "batch_report.json").read_text())
    assert report["compile_seconds"] > 0 and report["frames_per_second_after_compile"] > 0
    # `refine` runs that very program (other weights are inputs of it).
    refined = skeljax.refine(short, config)
    assert store.stats.compiled == 0
    np.testing.assert_array_equal(refined.positions, skeljax.read(out / "c0.npz")[0].positions)
    assert skeljax.refine(short, config.replace(lambda2=2.0)).converged and store.stats.compiled == 0


def test_progress_lines_on_a_terminal_rewrite_in_place(monkeypatch):
    from skeljax._cli import batch as cli_batch

    err = io.StringIO()
    err.isatty = lambda: True
    monkeypatch.setattr(sys, "stderr", err)
    bar = cli_batch._Progress(2)
    bar.event({"event": "start", "clips": 5, "buckets": 3, "programs": 1})
    bar.event({"event": "bucket", "topology": "t", "length": 24, "clips": 2, "cached": False})
    bar.event({"event": "clip", "index": 0, "ok": True})
    bar.event({"event": "ready", "topology": "t", "length": 24, "cached": False, "seconds": 1.5, "frames": 20})
    text = err.getvalue()
    assert "\rcompiling 1 program for 3 length buckets (5 clips; 2 loaded from the cache" in text
    assert "\r[0/2 files] 1 clips" in text and "≤ 24 frames ready in 1.5 s" in text
