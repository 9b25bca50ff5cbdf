"""`skeljax batch --dask`: on an embedded LocalCluster of 2 processes, the same outputs, report
and exit codes as in-process; resumable; a worker that dies is survived, a file that keeps
killing workers is reported failed."""

import json

import numpy as np
import pytest

import skeljax
from skeljax import synth
from skeljax._cli.batch import run_batch
from skeljax._dask import CRASH_ENV

pytest.importorskip("distributed")


def _dataset(folder, n=4):
    folder.mkdir()
    for k in range(n):
        _, noisy = synth.kinect_like_demo(seed=k, severity="moderate", seconds=1.5)
        skeljax.write(folder / f"c{k}.npz", noisy.clip.frames(slice(0, 40)))
    (folder / "bad.npz").write_bytes(b"not a zip archive")


def _report(out):
    return json.loads((out / "batch_report.json").read_text())


@pytest.fixture(scope="module")
def client():
    from skeljax._dask import connect

    client, cluster = connect("local:2")
    yield client
    client.close()
    cluster.close()


def test_dask_batch_equals_in_process_and_resumes(tmp_path, client):
    src = tmp_path / "in"
    _dataset(src)
    here, there = tmp_path / "here", tmp_path / "there"
    assert run_batch([src], here, progress=False) == 1  # bad.npz fails to read
    assert run_batch([src], there, progress=False, dask=client) == 1
    for k in range(4):
        (a,), (b,) = skeljax.read(here / f"c{k}.npz"), skeljax.read(there / f"c{k}.npz")
        np.testing.assert_allclose(b.positions, a.positions, rtol=0, atol=1e-5)
        np.testing.assert_allclose(b.bone_lengths, a.bone_lengths, rtol=0, atol=1e-5)
    r_here, r_there = _report(here), _report(there)
    assert r_there["files"] == r_here["files"] == {"total": 5, "done": 4, "skipped": 0, "failed": 1}
    assert r_there["clips"] == r_here["clips"] and r_there["frames"] == r_here["frames"]
    assert r_there["failed"][0]["stage"] == "read" and "bad.npz" in r_there["failed"][0]["reason"]
    assert r_there["strategy"] == "dask:client" and r_there["finished"]
    # Rerun: every finished output is skipped, untouched.
    stamps = {p.name: p.stat().st_mtime_ns for p in there.glob("c*.npz")}
    assert run_batch([src], there, progress=False, dask=client) == 1
    assert _report(there)["files"] == {"total": 5, "done": 0, "skipped": 4, "failed": 1}
    assert {p.name: p.stat().st_mtime_ns for p in there.glob("c*.npz")} == stamps


@pytest.mark.slow  # ~1–4 min: five worker deaths and restarts (each re-imports JAX)
def test_dead_workers_are_survived_and_a_killer_file_is_reported(tmp_path, monkeypatch):
    src, out, marks = tmp_path / "in", tmp_path / "out", tmp_path / "marks"
    _dataset(src, n=4)
    (src / "bad.npz").unlink()
    marks.mkdir()
    # c1 kills its worker once (its task is rerun and succeeds); c3 every time.
    monkeypatch.setenv(CRASH_ENV, f"c1@{marks},c3")
    assert run_batch([src], out, progress=False, dask="local:1") == 1
    report = _report(out)
    assert report["files"] == {"total": 4, "done": 3, "skipped": 0, "failed": 1}
    (failed,) = report["failed"]
    assert failed["stage"] == "worker" and failed["file"].endswith("c3.npz")
    assert sorted(p.name for p in out.glob("c*.npz")) == ["c0.npz", "c1.npz", "c2.npz"]
    assert (marks / "c1.npz.crashed").exists()


def test_a_bad_cluster_spec_is_a_usage_error(tmp_path):
    src = tmp_path / "in"
    _dataset(src, n=1)
    with pytest.raises(skeljax.InputError, match="local:N needs a positive worker count"):
        run_batch([src], tmp_path / "out", progress=False, dask="local:zero")
    with pytest.raises(skeljax.InputError, match="expected local:N, a scheduler address"):
        run_batch([src], tmp_path / "out", progress=False, dask="nowhere")
