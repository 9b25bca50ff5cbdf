"""A `skeljax batch` killed with SIGKILL midway reruns to completion without redoing or losing
finished outputs; a long recording is read in memory proportional to its size."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import skeljax
from skeljax import synth

REPO = Path(__file__).resolve().parents[1]
N_FILES = 24


@pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="needs SIGKILL")
def test_batch_killed_midway_resumes_without_redoing_finished_files(tmp_path):
    src, out = tmp_path / "in", tmp_path / "out"
    src.mkdir()
    for k in range(N_FILES):
        _, noisy = synth.kinect_like_demo(seed=k, severity="mild", seconds=2.0)
        skeljax.write(src / f"clip{k:02d}.npz", noisy.clip.frames(slice(0, 40)))
    cmd = [sys.executable, "-m", "skeljax", "batch", str(src), "-o", str(out), "-q", "--batch-size", "2"]
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and proc.poll() is None:
        if len(list(out.glob("clip*.npz"))) >= 4:
            break
        time.sleep(0.01)
    assert proc.poll() is None, f"the batch ended before it could be killed: {proc.stderr.read().decode()[-2000:]}"
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    proc.stderr.close()
    finished = {p.name: p.stat().st_mtime_ns for p in out.glob("clip*.npz")}
    assert 4 <= len(finished) < N_FILES
    for name in finished:  # every output that exists is complete (atomic writes)
        (clip,) = skeljax.read(out / name)
        assert clip.bone_lengths is not None and np.isfinite(clip.positions).all()

    rerun = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0, rerun.stderr
    outputs = sorted(p.name for p in out.glob("clip*.npz"))
    assert outputs == [f"clip{k:02d}.npz" for k in range(N_FILES)]
    for name, stamp in finished.items():  # not redone
        assert (out / name).stat().st_mtime_ns == stamp
    report = json.loads((out / "batch_report.json").read_text())
    assert report["finished"]
    assert report["files"]["skipped"] == len(finished)
    assert report["files"]["done"] == N_FILES - len(finished) and report["files"]["failed"] == 0


MEMORY_SCRIPT = """
import resource, sys
import skeljax
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
clips = skeljax.read(sys.argv[1])
after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(len(clips), sum(c.n_frames for c in clips), (after - before) * 1024)
"""


@pytest.mark.skipif(sys.platform != "linux", reason="ru_maxrss in KiB is Linux's")
@pytest.mark.parametrize("fmt", ["csv"])
def test_a_long_recording_reads_in_memory_proportional_to_the_file(tmp_path, fmt):
    n = 9_000  # 5 minutes at 30 fps, two bodies
    rng = np.random.default_rng(0)
    bodies = 1 if fmt == "kinect_v2_csv" else 2
    clips = [skeljax.Clip(rng.normal(0, 0.3, (n, 25, 3)) + [0, 0, 2.5], body_id=str(b)) for b in range(bodies)]
    path = skeljax.write(tmp_path / "long.csv", clips, format=fmt)
    proc = subprocess.run([sys.executable, "-c", MEMORY_SCRIPT, str(path)], capture_output=True, text=True,
                          timeout=300, env=dict(os.environ, OPENBLAS_NUM_THREADS="1"))
    assert proc.returncode == 0, proc.stderr
    n_clips, frames, grown = (int(v) for v in proc.stdout.split())
    assert (n_clips, frames) == (bodies, bodies * n)
    # Measured 3-4x the file's size at 30 minutes (the text lines, then the parsed table).
    assert grown < 6 * path.stat().st_size + 64 * 2**20
