"""refine_batch (buckets, loop/vmap, sharding, failures) and the `skeljax batch` command.

Compilation dominates the run time here (≈ 10 s per program in float64), so every test uses clips
of 48 frames (one bucket) and the same static config `TIGHT`, sharing compiled programs with each
other and with tests/test_search.py.
"""

import functools
import itertools
import io
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import skeljax
from skeljax import synth
from skeljax._batch import (
    BatchFailure,
    BucketPlan,
    bucket_length,
    count_compilations,
    cpu_workers,
    default_bucket,
    default_strategy,
    ladder,
    refine_batch,
)
from skeljax._cli.batch import find_inputs, run_batch
from skeljax._topology import KINECT_V2_21

# Tight solver tolerances make "equal" meaningful: batched and single-clip solves then agree to
# ≈ 2e-8 m (measured); TOL states the guarantee with margin. (At 1e-10 L-BFGS's stopping test sits
# at float64 rounding noise: the same lanes sharded over 4 devices then ran to max_steps, at the
# same optimum.)
# The fill (tested in test_repetition) is off: batching is config-agnostic, and the fill's
# program compiles for minutes under vmap on 2 cores.
TIGHT = skeljax.RefineConfig(rtol=1e-9, atol=1e-9, fill=False)
TOL = 1e-6  # metres
FRAMES = 48
SUB = KINECT_V2_21.subset(
    [j for j in KINECT_V2_21.joints if j not in ("HandLeft", "HandRight", "FootLeft", "FootRight")], name="body17"
)
REPO = Path(__file__).resolve().parents[1]


@functools.cache
def demo(seed, frames=FRAMES):
    """Clean and Kinect-like clips of the built-in motion (cached: the subprocesses get these very
    arrays through files, never a regenerated copy)."""
    clean, noisy = synth.kinect_like_demo(seed=seed, severity="moderate", seconds=frames / 30.0)
    return clean.frames(slice(0, frames)), noisy.clip.frames(slice(0, frames))


def nan_clip(frames=FRAMES):
    return skeljax.Clip(np.full((frames, KINECT_V2_21.n_joints, 3), np.nan), topology=KINECT_V2_21)


SHARDED_SCRIPT = textwrap.dedent(
    """
    import os, sys
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    import skeljax
    from skeljax._batch import batch_sharding, refine_batch
    assert len(jax.devices()) == 4, jax.devices()
    assert len(batch_sharding().device_set) == 4
    clips = skeljax.read(sys.argv[2])
    config = skeljax.RefineConfig(rtol=1e-9, atol=1e-9, fill=False)  # as TIGHT
    res = refine_batch(clips, config, strategy="vmap")
    np.savez(sys.argv[1], positions=np.stack([r.positions for r in res]),
             lengths=np.stack([r.group_lengths for r in res]), devices=len(jax.devices()))
    """
)


def make_dataset(folder: Path) -> None:
    """Two good NPZ files (one with two bodies), a corrupt one, one without data, and a text file."""
    folder.mkdir()
    skeljax.write(folder / "a.npz", demo(0)[1])
    skeljax.write(folder / "b.npz", [demo(1)[1].replace(body_id="1"), demo(2)[1].replace(body_id="2")])
    (folder / "c.npz").write_bytes(b"this is not a zip archive")
    skeljax.write(folder / "d.npz", nan_clip())
    (folder / "notes.txt").write_text("not an input")


@pytest.fixture(scope="module", autouse=True)
def background(tmp_path_factory):
    """Start the two subprocess runs at once (4-device sharding; `python -m skeljax batch`), so
    they compile while the other tests run."""
    root = tmp_path_factory.mktemp("background")
    make_dataset(root / "in")
    (root / "tight.toml").write_text("fill = false\n")  # as TIGHT
    skeljax.write(root / "three.npz", [demo(s)[1] for s in range(3)])
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    jobs = {
        "sharded": subprocess.Popen(
            [sys.executable, "-c", SHARDED_SCRIPT, str(root / "sharded.npz"), str(root / "three.npz")],
            env=dict(env, XLA_FLAGS=(env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4").strip()),
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        ),
        "cli": subprocess.Popen(
            [sys.executable, "-m", "skeljax", "--float64", "batch", str(root / "in"), "-o", str(root / "out"),
             "-q", "--config", str(root / "tight.toml"), "--rtol", "1e-9", "--atol", "1e-9"],
            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        ),
    }
    yield root, jobs
    for proc in jobs.values():
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.fixture(scope="module")
def data():
    """Three 48-frame Kinect-like clips, a 40-frame clip of another topology, an all-missing clip
    and an empty one; their single-clip `refine` results (None where refine cannot run)."""
    pairs = [demo(s) for s in range(3)]
    other = demo(3)[1].frames(slice(0, 40)).to_topology(SUB)
    clips = [p[1] for p in pairs] + [other, nan_clip(), nan_clip(0)]
    single = [skeljax.refine(c, TIGHT) for c in clips[:4]] + [None, None]
    return clips, single


def test_default_buckets():
    assert [default_bucket(n) for n in (1, 16, 17, 24, 25, 33, 48, 49, 65, 97, 129, 300, 385)] == [
        16, 16, 24, 24, 32, 48, 48, 64, 96, 128, 192, 384, 512,
    ]
    for n in range(17, 3000):
        b = default_bucket(n)
        assert n <= b and (b - n) / b < 1 / 3 + 1e-12
    assert bucket_length(48, [50, 100]) == 50
    assert bucket_length(60, [50, 100]) == 100
    assert bucket_length(150, [50, 100]) == default_bucket(150) == 192
    assert default_strategy() == ("threads" if cpu_workers() > 1 else "loop")  # on a CPU


def _plan_cost(plan, sizes, cached):
    load = min(plan.load_seconds, plan.compile_seconds)  # a stored program never costs more than compiling
    return (sum(load if cached(b) else plan.compile_seconds for b in set(sizes))
            + plan.reuse * plan.frame_seconds * sum(sizes))


def test_bucket_plan_is_the_cheapest_subset_of_the_ladder():
    rng = np.random.default_rng(0)
    for _ in range(150):
        lengths = [int(n) for n in rng.integers(1, 700, size=rng.integers(1, 10))]
        plan = BucketPlan(compile_seconds=float(rng.choice([0.0, 0.5, 3.0, 8.0, 50.0])),
                          frame_seconds=float(rng.choice([1e-4, 4e-4, 1e-2])), reuse=float(rng.choice([1, 10])))
        sizes = ladder(min(lengths), max(lengths))
        held = {int(b) for b in rng.permutation(sizes)[: rng.integers(0, len(sizes) + 1)]}
        chosen = plan.choose(lengths, lambda b: b in held)
        assert all(b >= n and b in sizes for b, n in zip(chosen, lengths))
        # Every subset of the ladder holding its top (brute force) costs at least as much.
        best = min(
            _plan_cost(plan, [min(b for b in (*sub, sizes[-1]) if b >= n) for n in lengths], lambda b: b in held)
            for r in range(len(sizes)) for sub in itertools.combinations(sizes[:-1], r)
        )
        assert _plan_cost(plan, chosen, lambda b: b in held) == pytest.approx(best, rel=1e-12, abs=1e-12)


def test_bucket_plan_trades_compilations_against_padding():
    lengths = [70, 82, 100, 124, 160, 190, 213, 371]
    # Compiling is free: each clip in its own default bucket (the rule before 0.5.3).
    assert BucketPlan(compile_seconds=0.0).choose(lengths) == [default_bucket(n) for n in lengths]
    # ... whatever the store holds (a load never costs more than the free compilation).
    assert BucketPlan(compile_seconds=0.0).choose(lengths, lambda b: b == 96) == [default_bucket(n) for n in lengths]
    # A few clips: one program for all (padding 8 clips to 384 frames costs ≈ 1.2 s, a second
    # program 8 s).
    assert BucketPlan().choose(lengths) == [384] * len(lengths)
    # The same clips as one chunk of a long run: the padding counts for every later chunk too.
    assert BucketPlan(reuse=1000.0).choose(lengths) == [default_bucket(n) for n in lengths]
    # A program in the store costs a load, not a compilation: with 128 held (and the padding
    # counted 10 times over), the short clips use it; without it, 384 serves all.
    assert BucketPlan(reuse=10.0).choose(lengths, lambda b: b == 128) == [128] * 4 + [384] * 4
    assert BucketPlan(reuse=10.0).choose(lengths) == [384] * len(lengths)
    assert BucketPlan().choose([]) == []
    assert ladder(70, 371) == [96, 128, 192, 256, 384] and ladder(5, 5) == [16]
    with pytest.raises(ValueError, match="reuse"):
        BucketPlan(reuse=0.5)
    with pytest.raises(ValueError, match="frame_seconds"):
        BucketPlan(frame_seconds=-1.0)


def test_pad_clips_masks_padding():
    _, clip = demo(0)
    pos = clip.positions.copy()
    pos[5, 3] = np.nan
    clip = clip.replace(positions=pos)
    a = skeljax.pad_clips([clip], 64)
    assert a.positions.shape == (1, 64, 21, 3)
    assert a.frame_mask[0].tolist() == [True] * 48 + [False] * 16
    assert not a.valid[0, 48:].any() and not a.valid[0, 5, 3] and a.valid[0, 5, 2]
    assert (a.positions[0, 48:] == 0).all() and (a.states[0, 48:] == 0).all()
    np.testing.assert_array_equal(a.positions[0, :5], clip.positions[:5])
    assert a.speed_limits.shape == (1, 21)


def test_loop_equals_single_refine_padding_and_topologies(data):
    clips, single = data
    results = refine_batch(clips, TIGHT, strategy="loop")
    assert len(results) == len(clips)
    for i in range(4):
        r, s = results[i], single[i]
        assert isinstance(r, skeljax.Refined) and r.converged
        assert r.positions.shape == clips[i].positions.shape
        assert r.clip.topology == clips[i].topology
        np.testing.assert_allclose(r.positions, s.positions, rtol=0, atol=TOL)
        np.testing.assert_allclose(r.group_lengths, s.group_lengths, rtol=0, atol=TOL)
        np.testing.assert_array_equal(r.reliable, s.reliable)
        np.testing.assert_allclose(r.obs_weight, s.obs_weight, rtol=0, atol=1e-12)
    # The 40-frame clip of the other topology ran padded to 48 frames, as `refine` runs it: the
    # same program, the same bits.
    assert bucket_length(clips[3].n_frames) == FRAMES and clips[3].topology == SUB
    np.testing.assert_array_equal(results[3].positions, single[3].positions)
    # Bad data gets its own failure record, in place.
    assert isinstance(results[4], BatchFailure) and results[4].code == "no_data" and results[4].index == 4
    assert isinstance(results[5], BatchFailure) and results[5].code == "empty" and results[5].result is None
    # The same solves on a thread pool: the same programs, the same numbers, the same order.
    threaded = refine_batch(clips, TIGHT, strategy="threads", workers=2)
    for r, t in zip(results[:4], threaded[:4]):
        np.testing.assert_array_equal(t.positions, r.positions)
    assert [type(t) for t in threaded] == [type(r) for r in results]


def test_a_clips_result_does_not_depend_on_the_rest_of_the_batch(data):
    """Issue 36: by default every clip runs at `refine`'s padded length, so its result is
    `refine`'s bit for bit, alone or among longer and shorter clips, in any order, looped or on
    threads; a `BucketPlan` or explicit sizes may pad it longer (another program: solver
    rounding, here within TOL)."""
    clips, single = data
    longer = demo(10, frames=60)[1]  # bucket 64: before 0.5.12 a small batch padded everything to it
    shorter = [demo(11)[1].frames(slice(0, 37)), clips[3]]
    rng = np.random.default_rng(36)
    for trial in range(3):
        pool = [(i, clips[i]) for i in range(3)] + [(None, c) for c in [longer, *shorter]]
        picked = [pool[k] for k in rng.permutation(len(pool))[: rng.integers(3, len(pool) + 1)]]
        if not any(i is not None for i, _ in picked):
            picked.append((0, clips[0]))
        strategy = ("loop", "threads")[trial % 2]
        results = refine_batch([c for _, c in picked], TIGHT, strategy=strategy)
        for (i, _), r in zip(picked, results):
            if i is not None:
                np.testing.assert_array_equal(r.positions, single[i].positions)
    # Random plans and sizes pad the 48-frame clips to 64 frames or not: another program, the
    # same optimum to the solver's precision.
    for plan_seed in range(2):
        sizes = sorted(set(rng.choice([48, 64], size=rng.integers(1, 3)).tolist()))
        out = refine_batch([clips[0], longer], TIGHT, bucket_sizes=sizes if plan_seed else None,
                           plan=None if plan_seed else BucketPlan(compile_seconds=float(rng.uniform(1, 20))))
        np.testing.assert_allclose(out[0].positions, single[0].positions, rtol=0, atol=TOL)


def test_threads_start_every_buckets_first_solve_at_once(data):
    """With threads the buckets' first solves (which compile their programs) run side by side: the
    first bucket's callback waits for the second bucket to start, which it could not if they ran
    one after another; the results are the loop's."""
    import threading

    clips, _ = data
    started, events = threading.Event(), []

    def progress(ev):
        events.append((ev["event"], ev.get("topology")))
        if ev["event"] == "bucket":
            if sum(e == "bucket" for e, _ in events) == 2:
                started.set()
            else:
                assert started.wait(120), "the second bucket's first solve did not start meanwhile"

    picked = [clips[0], clips[3], clips[1]]  # two topologies: two buckets
    threaded = refine_batch(picked, TIGHT, strategy="threads", workers=2, progress=progress)
    kinds = [e for e, _ in events]
    assert started.is_set() and kinds.count("ready") == 2
    # A bucket's first clip is reported done after its bucket's "ready" line, not before it.
    assert kinds.index("ready") < kinds.index("clip")
    looped = refine_batch(picked, TIGHT, strategy="loop")
    for t, r in zip(threaded, looped):
        np.testing.assert_array_equal(t.positions, r.positions)


def test_explicit_bucket_equals_unpadded(data):
    clips, single = data
    (r,) = refine_batch(clips[:1], TIGHT, bucket_sizes=[FRAMES])
    np.testing.assert_array_equal(r.positions, single[0].positions)  # the very program refine runs


def test_refine_solves_at_its_bucket_as_unpadded(data):
    """`refine` pads a clip to its default bucket (`refine_length`): clips of 37 and 45 frames
    share the 48-frame program, and the result is the unpadded solve's to solver precision (the
    energy, lengths and predictions ignore padded frames)."""
    from skeljax._host import MAX_PADDED_REFINE, refine_length
    from skeljax._refine import clip_arrays, refine_arrays

    clips, _ = data
    skeljax.refine(clips[0], TIGHT)  # the 48-frame program (compiled by the tests above)
    short = [clips[1].frames(slice(0, 45)), clips[2].frames(slice(0, 37))]
    with count_compilations() as c:
        padded = [skeljax.refine(clip, TIGHT) for clip in short]
    assert c.count == 0, c.names
    for clip, r in zip(short, padded):
        assert r.positions.shape == clip.positions.shape and r.obs_weight.shape == clip.positions.shape[:2]
    exact = refine_arrays(clip_arrays(short[1]), TIGHT, short[1].topology)  # at the clip's own length
    np.testing.assert_allclose(padded[1].positions, np.asarray(exact.solution.y[0]), rtol=0, atol=TOL)
    assert [refine_length(n) for n in (1, 37, 48, 49, 300, MAX_PADDED_REFINE, MAX_PADDED_REFINE + 1)] == [
        16, 48, 48, 64, 384, MAX_PADDED_REFINE, MAX_PADDED_REFINE + 1]


def test_second_batch_compiles_nothing(data):
    clips, _ = data
    refine_batch(clips[:4], TIGHT, strategy="loop")  # warm (already compiled by earlier tests)
    fresh = [demo(s)[1] for s in (7, 8)] + [demo(9)[1].frames(slice(0, 37)).to_topology(SUB)]
    with count_compilations() as c:
        results = refine_batch(fresh, TIGHT, strategy="loop")
    assert c.count == 0, c.names
    assert all(isinstance(r, skeljax.Refined) for r in results)


@pytest.mark.parametrize("strategy", ["loop", "threads", pytest.param("vmap", marks=pytest.mark.slow)])
def test_a_failing_clip_is_isolated(data, strategy):
    clips, single = data
    pos = clips[1].positions.copy()
    pos[10:, 5] = 1e200  # garbage coordinates: the energy overflows to inf, the iterates to NaN
    bad = clips[1].replace(positions=pos)
    results = refine_batch([clips[0], bad, clips[2]], TIGHT, strategy=strategy)
    r = results[1]
    assert isinstance(r, BatchFailure) and r.code == "nonfinite" and r.index == 1
    assert "non-finite" in r.reason and r.result is not None and not r.result.converged
    for i in (0, 2):  # its neighbours (in the same vmapped batch too) are unaffected
        np.testing.assert_allclose(results[i].positions, single[i].positions, rtol=0, atol=TOL)


def test_vmap_equals_single_refine_and_reuses_compilation(data):
    clips, single = data
    results = refine_batch(clips[:3], TIGHT, strategy="vmap")  # 3 clips → 4 lanes (a power of two)
    for r, s in zip(results, single[:3]):
        assert isinstance(r, skeljax.Refined)
        np.testing.assert_allclose(r.positions, s.positions, rtol=0, atol=TOL)
        np.testing.assert_allclose(r.group_lengths, s.group_lengths, rtol=0, atol=TOL)
    with count_compilations() as c:
        again = refine_batch([demo(5)[1], clips[0], demo(6)[1]], TIGHT, strategy="vmap")
    assert c.count == 0, c.names
    np.testing.assert_allclose(again[1].positions, results[0].positions, rtol=0, atol=TOL)


def test_sharded_over_four_devices_equals_single_device(data, background):
    clips, single = data
    root, jobs = background
    log, _ = jobs["sharded"].communicate(timeout=300)
    assert jobs["sharded"].returncode == 0, log
    sharded = np.load(root / "sharded.npz")
    assert int(sharded["devices"]) == 4
    local = refine_batch(clips[:3], TIGHT, strategy="vmap")  # one device
    for i, r in enumerate(local):
        np.testing.assert_allclose(sharded["positions"][i], r.positions, rtol=0, atol=TOL)
        np.testing.assert_allclose(sharded["lengths"][i], r.group_lengths, rtol=0, atol=TOL)
        np.testing.assert_allclose(sharded["positions"][i], single[i].positions, rtol=0, atol=TOL)


# ---------------------------------------------------------------------------------------
# skeljax batch


def test_batch_command_end_to_end(tmp_path, data, background):
    _clips, single = data
    root, jobs = background
    src = root / "in"  # read-only here; the `python -m skeljax` run writes to root / "out"
    out = tmp_path / "out"
    log = tmp_path / "log.txt"
    with open(log, "w") as fh:
        rc = run_batch([src], out, config=TIGHT, batch_size=2, progress=False, out=fh)
    text = log.read_text()
    assert rc == 1
    assert sorted(p.name for p in out.iterdir()) == ["a.npz", "b.npz", "batch_report.json"]
    (a,) = skeljax.read(out / "a.npz")
    np.testing.assert_allclose(a.positions, single[0].positions, rtol=0, atol=TOL)
    assert a.bone_lengths is not None and a.reliable is not None
    b = skeljax.read(out / "b.npz")
    assert [c.body_id for c in b] == ["1", "2"]  # every body kept, in order
    for c, s in zip(b, single[1:3]):
        np.testing.assert_allclose(c.positions, s.positions, rtol=0, atol=TOL)
    report = json.loads((out / "batch_report.json").read_text())
    assert report["finished"] and report["files"] == {"total": 4, "done": 2, "skipped": 0, "failed": 2}
    assert report["clips"] == 3 and report["frames"] == 3 * FRAMES
    failed = {Path(f["file"]).name: f for f in report["failed"]}
    assert failed["c.npz"]["stage"] == "read" and "c.npz" in failed["c.npz"]["reason"]
    assert failed["d.npz"]["stage"] == "refine" and failed["d.npz"]["bodies"][0]["code"] == "no_data"
    cv = report["mean_bone_length_cv"]
    assert cv["after"] < 0.2 * cv["before"]
    assert report["config"]["rtol"] == 1e-9 and report["frames_per_second"] > 0
    assert "done" in text and "failed: " in text and "mean bone-length CV" in text

    # Resume: finished outputs are skipped (untouched), the failures are retried and fail again.
    stamp = (out / "a.npz").stat().st_mtime_ns
    with open(log, "w") as fh:
        assert run_batch([str(src / "*.npz")], out, config=TIGHT, progress=False, out=fh) == 1
    report = json.loads((out / "batch_report.json").read_text())
    assert report["files"] == {"total": 4, "done": 0, "skipped": 2, "failed": 2}
    assert (out / "a.npz").stat().st_mtime_ns == stamp
    # The report is cumulative: the first run's finished clips are kept, with when.
    assert sorted(Path(d["file"]).name for d in report["done_earlier"]) == ["a.npz", "b.npz"]
    assert all(d["finished_unix"] > 0 and d["steps"] for d in report["done_earlier"])
    assert [r["done"] for r in report["runs"]] == [2, 0]
    # --overwrite refines again; only good files: exit 0.
    with open(log, "w") as fh:
        rc = run_batch([src / "a.npz", src / "b.npz"], out, config=TIGHT, overwrite=True, progress=False, out=fh)
    assert rc == 0
    assert json.loads((out / "batch_report.json").read_text())["files"]["done"] == 2
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]

    proc = jobs["cli"]
    stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 1, stderr
    out_sub = root / "out"
    assert sorted(p.name for p in out_sub.iterdir()) == ["a.npz", "b.npz", "batch_report.json"]
    np.testing.assert_allclose(skeljax.read(out_sub / "a.npz")[0].positions, a.positions, rtol=0, atol=TOL)
    assert "skipped" in stdout and "report:" in stdout


def test_batch_command_other_format_progress_and_usage_errors(tmp_path, data, capsys):
    from skeljax._cli import main

    clips, single = data
    src = tmp_path / "in"
    src.mkdir()
    skeljax.write(src / "walk.npz", clips[0])
    out = tmp_path / "out"
    assert run_batch([src], out, format="csv", config=TIGHT, buckets="ladder") == 0
    captured = capsys.readouterr()
    assert "[1/1 files] 1 clips, 48 frames" in captured.err and "frames/s" in captured.err
    assert "done" in captured.out and "report:" in captured.out
    assert (out / "walk.csv").is_file()
    np.testing.assert_allclose(skeljax.read(out / "walk.csv")[0].positions, single[0].positions, atol=1e-5)
    with pytest.raises(skeljax.InputError, match="no file matches"):
        find_inputs([str(tmp_path / "missing*.npz")])
    with pytest.raises(skeljax.InputError, match="cannot write format 'ntu'"):
        run_batch([src], out, format="ntu", progress=False)
    (src / "sub").mkdir()
    skeljax.write(src / "sub" / "walk.npz", clips[1])
    with pytest.raises(skeljax.InputError, match="same output"):
        run_batch([src, src / "sub"], tmp_path / "out2", progress=False)
    # (--float64: main() sets the process-wide x64 flag, which the test session keeps on.)
    assert main(["--float64", "batch", str(tmp_path / "nothing*"), "-o", str(tmp_path / "o")]) == 2
    for bad in ("fast", "0,96", ""):
        with pytest.raises(skeljax.InputError, match="--buckets"):
            run_batch([src], tmp_path / "o3", buckets=bad, progress=False)
    assert main(["--float64", "batch", str(src), "-o", str(tmp_path / "o4"), "--buckets", "96;192"]) == 2
    assert "--buckets" in capsys.readouterr().err


def test_batch_command_bucket_arguments():
    from skeljax._cli.batch import batch_arguments, parse_buckets

    assert parse_buckets("auto") == parse_buckets(" AUTO ") == "auto"
    # The default: each clip at refine's length, so a file's result does not depend on the run.
    assert parse_buckets(None) == parse_buckets("ladder") == "ladder" and parse_buckets("96, 192,384") == (96, 192, 384)
    assert parse_buckets([64, 128]) == (64, 128)
    assert batch_arguments((64, 128), 5.0) == {"bucket_sizes": [64, 128]}
    # Each chunk of a long run counts the files still to come (the programs it compiles serve them).
    assert batch_arguments("auto", 40.0) == {"plan": BucketPlan(reuse=40.0)}
    assert batch_arguments("auto", 0.2) == {"plan": BucketPlan(reuse=1.0)}
    assert batch_arguments("ladder", 1.0) == {}  # refine_batch's default: refine_length per clip


def test_batch_command_keeps_a_result_that_ran_out_of_steps(tmp_path, data, monkeypatch):
    import skeljax._batch as batch_module

    clips, single = data
    real = batch_module.refine_batch

    def out_of_steps(clips_, config=None, **kw):  # the first clip's solve "hits max_steps"
        res = real(clips_, config, **kw)
        return [BatchFailure(0, clips_[0], "not_converged", "ran out of steps", res[0]), *res[1:]]

    monkeypatch.setattr(batch_module, "refine_batch", out_of_steps)
    src = tmp_path / "in"
    src.mkdir()
    skeljax.write(src / "w.npz", clips[0])
    summary = io.StringIO()
    assert run_batch([src], tmp_path / "out", config=TIGHT, progress=False, out=summary) == 0
    np.testing.assert_allclose(skeljax.read(tmp_path / "out" / "w.npz")[0].positions, single[0].positions, atol=TOL)
    report = json.loads((tmp_path / "out" / "batch_report.json").read_text())
    assert report["files"]["done"] == 1 and report["not_converged"][0]["body"] == 0
    assert "not converged within max_steps" in summary.getvalue()
