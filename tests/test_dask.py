"""`skeljax batch --dask` and `skeljax search --dask`: on an embedded LocalCluster of 2 processes,
the same outputs, report, search table, JSON and picked config as in-process; resumable; a worker
that dies is survived, a file that keeps killing workers is reported failed; the guards (no
worker left, the extra not installed) say what happened."""

import io
import json
import sys
import types

import numpy as np
import pytest

import skeljax
from skeljax import _dask, synth
from skeljax._cli import main
from skeljax._cli.batch import run_batch
from skeljax._cli.search import run_search
from skeljax._dask import CRASH_ENV, INSTALL_HINT
from skeljax._provenance import read_metadata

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
        # The provenance `skeljax refine` writes (issue 36): the same keys, config and version.
        meta_here, meta_there = read_metadata(here / f"c{k}.npz"), read_metadata(there / f"c{k}.npz")
        assert set(meta_there) == set(meta_here) == {"config", "skeljax_version", "solver"}
        assert meta_there["config"] == meta_here["config"] and meta_there["skeljax_version"] == skeljax.__version__
        assert [sorted(s) for s in json.loads(meta_there["solver"])] == [["converged", "steps", "swaps", "terms"]]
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


def test_a_workers_warnings_reach_the_client(tmp_path, client):
    """A file that warns on a worker (a dropped frame) warns on the client, as in-process: the
    task records its warnings and the client re-emits them (the CLI prints them as one line)."""
    from skeljax._timegrid import TimestampWarning

    src = tmp_path / "in"
    src.mkdir()
    _, noisy = synth.kinect_like_demo(seed=0, severity="moderate", seconds=1.5)
    clip = noisy.clip.frames(slice(0, 40))
    times = np.delete(np.arange(41) / 30.0, 20)  # the frame at slot 20 was dropped
    skeljax.write(src / "gap.npz", clip.replace(timestamps=times))
    with pytest.warns(TimestampWarning, match=r"gap\.npz: 1 dropped frame\(s\)"):
        assert run_batch([src], tmp_path / "there", progress=False, dask=client) == 0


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


def _search(tmp_path, name, files, refs, **kw):
    """`skeljax search` over `files`: (printed table without the timing line, JSON, written config)."""
    out, buf = tmp_path / f"{name}.json", io.StringIO()
    cfg = tmp_path / f"{name}.toml"
    run_search(files, references=refs, ratios=[2.0, 20.0, 200.0], accel_ratios=[0.5, 2.0], criterion="block_holdout",
               output=out, widen=0, strategy="loop", write_config_to=cfg, out=buf, **kw)
    table = [line for line in buf.getvalue().splitlines() if not line.startswith(("best:", "wrote"))]
    return table, json.loads(out.read_text()), cfg.read_text()


@pytest.mark.slow  # heavy (≥ 35 s on 2 cores): `pytest -m slow`
def test_dask_search_equals_in_process(tmp_path, client):
    src = tmp_path / "in"
    _dataset(src, n=3)
    (src / "bad.npz").unlink()
    files = sorted(src.glob("c*.npz"))
    refs = []
    for k, f in enumerate(files):  # ground truth of the same 40 frames, so mpjpe is reported too
        clean, _ = synth.kinect_like_demo(seed=k, severity="moderate", seconds=1.5)
        refs.append(tmp_path / f"{f.stem}_gt.npz")
        skeljax.write(refs[-1], clean.frames(slice(0, 40)))
    t_here, j_here, c_here = _search(tmp_path, "here", files, refs)
    t_there, j_there, c_there = _search(tmp_path, "there", files, refs, dask=client)
    assert t_there == t_here and c_there == c_here
    assert j_here["engine"] == "in-process" and j_there["engine"] == "dask:client"
    for data in (j_here, j_there):  # wall times and the engine are allowed to differ
        for k in ("seconds", "engine"):
            data.pop(k)
        for r in data["rounds"]:
            r.pop("seconds")
    _assert_close(j_there, j_here)
    assert "mpjpe" in j_there["all_values"] and all(v is not None for v in j_there["values"])


def _assert_close(a, b, path="json"):
    """Equal JSON, floats to 1e-6 relative."""
    if isinstance(b, dict):
        assert isinstance(a, dict) and a.keys() == b.keys(), path
        for k in b:
            _assert_close(a[k], b[k], f"{path}.{k}")
    elif isinstance(b, list):
        assert isinstance(a, list) and len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_close(x, y, f"{path}[{i}]")
    elif isinstance(b, float) and not isinstance(b, bool):
        assert a == pytest.approx(b, rel=1e-6, abs=0), path
    else:
        assert a == b, path


class _FakeClient:
    """A client whose scheduler has no worker (or `live`), and an embedded cluster of `planned`."""

    def __init__(self, live=0, planned=None):
        self.live, self.scaled = live, []
        if planned is not None:
            self.cluster = types.SimpleNamespace(worker_spec=dict.fromkeys(range(planned)), workers={},
                                                 scale=self.scaled.append)

    def scheduler_info(self):
        return {"workers": {f"w{k}": {"name": k} for k in range(self.live)}}


def _never_done(futures, timeout, return_when):
    raise TimeoutError


def test_no_worker_guard_gives_up_with_a_clear_message(monkeypatch):
    monkeypatch.setattr(_dask, "POLL_SECONDS", 0.0)
    fake = types.SimpleNamespace(wait=_never_done)
    client = _FakeClient(live=0, planned=2)
    with pytest.raises(_dask._NoWorkers, match=r"no Dask worker has been connected to the scheduler for 0 s"):
        list(_dask._completed(client, ["f"], fake, grace=0.0))
    # Meanwhile the embedded cluster was asked back to strength (nannies that gave up replaced).
    assert client.scaled and set(client.scaled) == {2}


def test_no_worker_left_fails_the_unfinished_files(tmp_path, monkeypatch):
    from skeljax._cli.batch import BatchReport, run_on_cluster

    def stuck(client, futures, distributed, grace=None):
        raise _dask._NoWorkers("no Dask worker has been connected to the scheduler for 180 s")
        yield

    monkeypatch.setattr(_dask, "_completed", stuck)
    client = types.SimpleNamespace(submit=lambda *a, **k: object(), scheduler_info=lambda: {"workers": {"w": {}}})
    report = BatchReport(path=tmp_path / "batch_report.json", output_dir=str(tmp_path), format="npz",
                         strategy="dask:client", config={}, version="", total_files=2)
    files = [tmp_path / "a.npz", tmp_path / "b.npz"]
    run_on_cluster(client, files, {f: f for f in files}, "npz", skeljax.RefineConfig(), input_format=None,
                   topology=None, files_per_task=1, report=report, on_task=lambda n: None)
    assert [d["file"] for d in report.failed] == [str(f) for f in files]
    assert all(d["stage"] == "worker" and "180 s" in d["reason"] for d in report.failed)


def test_heal_leaves_a_full_or_external_cluster_alone():
    full = _FakeClient(live=2, planned=2)
    _dask._heal(full)
    assert full.scaled == []
    _dask._heal(_FakeClient(live=0))  # no cluster object: an external scheduler, nothing to do


def test_without_the_extra_dask_says_how_to_install_it(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "distributed", None)  # `import distributed` raises ImportError
    src = tmp_path / "in"
    _dataset(src, n=1)
    with pytest.raises(skeljax.InputError, match=r"pip install 'skeljax\[dask\]'"):
        run_batch([src], tmp_path / "out", progress=False, dask="local:1")
    assert main(["batch", str(src), "-o", str(tmp_path / "out"), "--dask", "local:2", "-q"]) == 2
    assert INSTALL_HINT in capsys.readouterr().err
    assert main(["search", str(src / "c0.npz"), "-o", str(tmp_path / "s.json"), "--dask", "local:2"]) == 2
    assert INSTALL_HINT in capsys.readouterr().err


def test_batch_tasks_group_files_of_similar_size(tmp_path):
    sizes = {"a": 50, "b": 10, "c": 40, "d": 20, "e": 30}
    for name, n in sizes.items():
        (tmp_path / f"{name}.npz").write_bytes(b"x" * n)
    groups = _dask.by_length(sorted(tmp_path.glob("*.npz")), 2)
    assert [[p.stem for p in g] for g in groups] == [["b", "d"], ["e", "c"], ["a"]]
