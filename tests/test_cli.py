import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import noisy_clip

import skeljax
from skeljax._cli import main


@pytest.fixture
def npz(tmp_path):
    _, clip = noisy_clip(40, sigma=0.01)
    path = tmp_path / "in.npz"
    skeljax.write(path, clip)
    return path


def test_info_prints_bones_and_states(npz, capsys):
    assert main(["info", str(npz)]) == 0
    out = capsys.readouterr().out
    assert "40 frames" in out and "tracked 100.0%" in out and "ShoulderLeft-ElbowLeft" in out
    assert main(["info", "--json", str(npz)]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["bodies"][0]["frames"] == 40


def test_convert_round_trips(npz, tmp_path):
    out = tmp_path / "out.csv"
    assert main(["convert", str(npz), str(out)]) == 0
    back = skeljax.read(out)[0]
    np.testing.assert_allclose(back.positions, skeljax.read(npz)[0].positions, atol=1e-6)


def test_refine_writes_npz_with_contract_keys(npz, tmp_path, capsys):
    out = tmp_path / "refined.npz"
    assert main(["refine", str(npz), "-o", str(out)]) == 0
    assert "mean bone-length CV" in capsys.readouterr().out
    with np.load(out) as f:
        for key in ("positions", "states", "fps", "topology", "bone_lengths", "reliable"):
            assert key in f.files
        assert f["positions"].shape == (40, 21, 3) and f["reliable"].dtype == bool
        assert str(f["skeljax_version"]) == skeljax.__version__
        config = json.loads(str(f["config"]))
        solver = json.loads(str(f["solver"]))
    assert solver[0]["converged"] and set(solver[0]["terms"]) >= {"observation", "bone_lengths"}
    # The stored configuration is one `--config` reads, and it describes the run.
    assert skeljax.RefineConfig.from_dict(config).to_dict() == skeljax.RefineConfig().to_dict()
    assert skeljax.read(out)[0].n_frames == 40  # readers ignore the provenance keys
    capsys.readouterr()
    assert main(["info", str(out)]) == 0
    printed = capsys.readouterr().out
    assert f"refined by skeljax {skeljax.__version__}" in printed and "Huber" in printed
    assert "refined: reliable joint-frames" in printed and "converged in" in printed


def test_refine_mcap_has_raw_and_refined(npz, tmp_path):
    from skeljax._io.mcap import read_mcap

    out = tmp_path / "refined.mcap"
    assert main(["refine", str(npz), "-o", str(out), "--preset", "paper"]) == 0
    raw = read_mcap(out, channel="/skeleton/raw")[0]
    refined = read_mcap(out, channel="/skeleton")[0]
    np.testing.assert_allclose(raw.positions, skeljax.read(npz)[0].positions, atol=1e-9)
    assert not np.allclose(refined.positions, raw.positions)


def test_user_errors_are_one_line_and_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.skeleton"
    bad.write_text("3\n1\nnot a body line\n")
    assert main(["info", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and str(bad) in err and "line" in err and "Traceback" not in err
    assert main(["info", str(tmp_path / "missing.npz")]) == 2
    assert "no such file" in capsys.readouterr().err
    cfg = tmp_path / "cfg.json"
    cfg.write_text('{"solver": "nope"}')
    assert main(["refine", str(bad), "-o", str(tmp_path / "o.npz"), "--config", str(cfg)]) == 2
    assert "solver" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["refine"])
    assert e.value.code == 2


def test_demo_runs_end_to_end(tmp_path):
    out = tmp_path / "demo"
    proc = subprocess.run(
        [sys.executable, "-m", "skeljax", "demo", "-o", str(out), "--seconds", "3"],
        capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert "mean joint error" in proc.stdout
    for name in ("demo.npz", "demo_raw.npz", "demo_clean.npz", "demo.mcap"):
        assert (out / name).stat().st_size > 0
    from skeljax._provenance import read_metadata

    for name in ("demo.npz", "demo.mcap"):  # refined: with the provenance `skeljax refine` writes
        assert set(read_metadata(out / name)) == {"config", "skeljax_version", "solver"}
    raw = float(proc.stdout.split("raw input")[1].split("mm")[0])
    default = float(proc.stdout.split("skeljax default")[1].split("mm")[0])
    assert default < raw


def test_refine_with_a_toml_energy_and_flags(npz, tmp_path, capsys):
    cfg = tmp_path / "variant.toml"
    cfg.write_text('lambda2 = 3.0\n[[terms]]\ntype = "Huber"\nscale = 0.03\n'
                   'term = { type = "ObservationTerm", weight = 0.2 }\n'
                   '[[terms]]\ntype = "SymmetricBoneLengthTerm"\nweight = 1.0\n')
    out = tmp_path / "refined.npz"
    assert main(["refine", str(npz), "-o", str(out), "--config", str(cfg), "--lambda-accel", "0.1"]) == 0
    with np.load(out) as f:
        config = skeljax.RefineConfig.from_dict(json.loads(str(f["config"])))
    assert isinstance(config.terms[0], skeljax.Huber)
    assert float(config.lambda2) == 3.0 and float(config.lambda_accel) == pytest.approx(0.1)
    printed = capsys.readouterr().out
    assert "terms: " in printed and "observation" in printed
    cfg.write_text("lamda2 = 3.0\n")
    assert main(["refine", str(npz), "-o", str(out), "--config", str(cfg)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "variant.toml" in err and "lamda2" in err and "lambda2" in err
    assert len(err.splitlines()) == 1


def test_refine_rejects_nothing_to_refine_and_unwritable_outputs_before_work(tmp_path, capsys):
    pos = np.full((10, 21, 3), np.nan)
    empty = tmp_path / "empty.npz"
    skeljax.write(empty, skeljax.Clip(pos, topology="kinect_v2_21"))
    assert main(["refine", str(empty), "-o", str(tmp_path / "o.npz")]) == 2
    err = capsys.readouterr().err
    assert "empty.npz" in err and "nothing to refine" in err and "Warning" not in err
    assert not (tmp_path / "o.npz").exists()
    _, clip = noisy_clip(20)
    src = tmp_path / "in.npz"
    skeljax.write(src, clip)
    assert main(["refine", str(src), "-o", str(tmp_path / "o.parquet")]) == 2
    assert "o.parquet" in capsys.readouterr().err


def test_refine_turns_a_value_error_of_the_library_into_one_line(tmp_path, capsys):
    # Timestamps going back (readable: the skeljax CSV keeps its time column) cannot be gridded.
    _, clip = noisy_clip(10)
    times = np.array([0, 1, 2, 3, 2.5, 5, 6, 7, 8, 9]) / 30.0
    src = skeljax.write(tmp_path / "back.csv", clip.replace(timestamps=times), format="csv")
    assert main(["refine", str(src), "-o", str(tmp_path / "o.npz")]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"error: {src}: body 0: cannot refine: frame 4: timestamp 0.083333 s is before frame 3's (0.1 s)"
    assert not (tmp_path / "o.npz").exists()


def test_outputs_honour_the_umask(npz, tmp_path):
    import os

    old = os.umask(0o022)
    try:
        out = tmp_path / "copy.csv"
        assert main(["convert", str(npz), str(out)]) == 0
    finally:
        os.umask(old)
    assert out.stat().st_mode & 0o777 == 0o644


def test_info_into_a_closed_pipe_has_no_traceback(npz):
    proc = subprocess.run(f"{sys.executable} -m skeljax info {npz} | head -1", shell=True,
                          capture_output=True, text=True)
    assert proc.stdout.strip() and "Traceback" not in proc.stderr and "BrokenPipe" not in proc.stderr


def test_a_misspelt_flag_shows_the_subcommand_usage_and_the_near_name(npz, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["refine", str(npz), "-o", str(tmp_path / "o.npz"), "--lamda2", "3"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "usage: skeljax refine" in err and "did you mean --lambda2?" in err


def test_warnings_print_as_one_line_during_a_command_only(npz, monkeypatch):
    import warnings

    from skeljax._cli import info as info_command

    before, seen = warnings.formatwarning, []

    def run(args):  # the formatter the command's warnings meet
        seen.append(warnings.formatwarning(skeljax.TimestampWarning("a.csv: 3 timestamp(s) off the grid"),
                                           skeljax.TimestampWarning, "/x/_refine.py", 7, "grid = to_time_grid(clip)"))
        seen.append(warnings.formatwarning(DeprecationWarning("old"), DeprecationWarning, "/y.py", 1, "x"))
        return 0

    monkeypatch.setattr(info_command, "run", run)
    assert main(["info", str(npz)]) == 0
    assert seen == ["warning: a.csv: 3 timestamp(s) off the grid\n", "warning: DeprecationWarning: old\n"]
    assert warnings.formatwarning is before


def test_the_batch_report_counts_overlapping_first_solves_once():
    """Buckets' first solves run side by side in threads: the report's compile time is the wall
    time while any ran (the union of their spans), not their sum."""
    from skeljax._cli.batch import BatchReport

    report = BatchReport(path=Path("report.json"), output_dir="out", format="npz", strategy="threads", config={}, version="",
                         total_files=0)
    report.compiled(4.0, 100, end=10.0)  # 6–10 s
    report.compiled(3.0, 50, end=9.0)  # 6–9 s: inside the first
    report.compiled(2.0, 60, end=11.0)  # 9–11 s: overlaps its end
    report.compiled(1.0, 10, end=20.0)  # 19–20 s: apart
    assert report.compile_seconds == pytest.approx(6.0) and report.compile_frames == 220


def test_the_partial_batch_report_is_rewritten_at_most_every_ten_seconds_and_twenty_writes(tmp_path):
    """It lists every finished file, so rewriting it after every chunk would grow quadratically
    with the run; `write_partial` waits `PARTIAL_EVERY` seconds and 20 times the last write's
    duration, and `write` (the final report) always writes."""
    import time

    from skeljax._cli.batch import BatchReport

    path = tmp_path / "report.json"
    report = BatchReport(path=path, output_dir="out", format="npz", strategy="threads", config={}, version="",
                         total_files=3)
    report.write_partial()  # just created: too soon
    assert not path.exists()
    report.last_write = time.perf_counter() - BatchReport.PARTIAL_EVERY - 1.0
    report.write_partial()
    assert json.loads(path.read_text())["finished"] is False
    report.done.append({"file": "a"})
    report.write_seconds = 1.0  # a slow write: wait 20 s, not 10
    report.last_write = time.perf_counter() - 15.0
    report.write_partial()
    assert json.loads(path.read_text())["files"]["done"] == 0
    report.last_write = time.perf_counter() - 21.0
    report.write_partial()
    assert json.loads(path.read_text())["files"]["done"] == 1
    report.done.append({"file": "b"})
    report.write(finished=True)  # at once
    data = json.loads(path.read_text())
    assert data["finished"] is True and data["files"]["done"] == 2
