"""`python -m benchmarks`: the product benchmarks' listing and its recorded run times."""

import json
import subprocess
import sys
from pathlib import Path


REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from benchmarks import __main__ as index  # noqa: E402


def test_every_product_benchmark_exists_has_quick_and_is_listed():
    text = index.listing()
    for name in index.PRODUCT:
        assert (REPO / "benchmarks" / f"{name}.py").exists(), name
        assert f"  {name} " in text
        first, quick = index.summary(name)
        assert first and quick, f"benchmarks/{name}.py needs a docstring and a --quick mode"


def test_a_full_or_quick_run_is_timed_and_recorded(tmp_path, monkeypatch):
    monkeypatch.setattr(index, "RUN_TIMES", tmp_path / "run_times.json")
    script = tmp_path / "fake.py"
    script.write_text("import sys\nsys.exit(1 if '--fail' in sys.argv else 0)\n")
    monkeypatch.setattr(index, "HERE", tmp_path)
    assert index.run("fake", ["--quick"]) == 0
    assert index.run("fake", []) == 0
    assert index.run("fake", ["--other"]) == 0  # another option: not the full run, not recorded
    assert index.run("fake", ["--fail"]) == 1
    times = json.loads((tmp_path / "run_times.json").read_text())
    assert set(times["fake"]) == {"quick", "full"}
    assert times["fake"]["quick"]["seconds"] >= 0 and times["fake"]["full"]["version"]
    assert index._full_seconds("fake", times) == times["fake"]["full"]["seconds"]


def test_an_unknown_name_is_a_usage_error():
    out = subprocess.run([sys.executable, "-m", "benchmarks", "no_such_bench"], cwd=REPO, capture_output=True, text=True)
    assert out.returncode == 2 and "no product benchmark" in out.stderr
