"""The warm path of `skeljax refine` (`skeljax._cli._lean`) and the lazy package it relies on.

One test compiles `refine_arrays` once (24 frames) through the CLI with the program store on;
the others are imports and tables.
"""

import ast
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import skeljax
from skeljax import synth
from skeljax._cli import _lean
from skeljax._cli import main as cli_main
from skeljax._cli import refine as refine_command
from skeljax._programs import program_key, program_store, reset_program_store
from skeljax._refine import clip_arrays

ROOT = Path(__file__).resolve().parents[1]


def test_importing_the_package_and_its_cli_imports_no_jax():
    code = ("import sys, skeljax, skeljax._cli; "
            "print(sorted(m for m in ('jax', 'equinox', 'optimistix', 'lineax') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    assert out.stdout.strip() == "[]"


def test_the_lazy_table_names_what_the_type_checking_block_imports():
    tree = ast.parse((ROOT / "skeljax" / "__init__.py").read_text())
    block = next(n for n in tree.body if isinstance(n, ast.If) and getattr(n.test, "id", "") == "TYPE_CHECKING")
    imported = {(f"skeljax.{n.module}", a.name) for n in block.body if isinstance(n, ast.ImportFrom) for a in n.names}
    table = {(module, name) for module, names in skeljax._EXPORTS.items() for name in names}
    assert imported == table
    for module, name in table:
        assert getattr(skeljax, name) is getattr(sys.modules[module], name)
    assert set(skeljax.__all__) == {name for _, name in table}
    with pytest.raises(AttributeError, match="no attribute 'nonexistent'"):
        _ = skeljax.nonexistent


def test_a_submodule_reached_as_an_attribute_is_imported_as_before_the_package_was_lazy():
    code = ("import sys, skeljax; f = skeljax._metrics.limb_bone_cv; "
            "print(f.__module__, 'skeljax._metrics' in sys.modules, hasattr(skeljax, '_no_such_module'))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    assert out.stdout.split() == ["skeljax._metrics", "True", "False"]


def test_a_request_naming_a_file_or_holding_a_date_takes_the_full_path(tmp_path):
    prior = tmp_path / "prior.npz"
    prior.write_bytes(b"")
    assert _lean.request_key({"terms": [{"type": "PosePriorTerm", "prior": str(prior)}]}) is None
    import datetime

    assert _lean.request_key({"when": datetime.date(2020, 1, 1)}) is None
    assert _lean.request_key({"lambda2": 2.0}) != _lean.request_key({"lambda2": 3.0})
    assert _lean.request_key({"lambda2": 2.0, "preset": "paper"}) == _lean.request_key({"preset": "paper", "lambda2": 2.0})


@pytest.fixture
def store_on(monkeypatch, tmp_path):
    monkeypatch.setenv("SKELJAX_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("SKELJAX_PROGRAM_CACHE", "on")  # conftest switches it off for the suite
    monkeypatch.delenv("SKELJAX_CLI_LEAN", raising=False)
    reset_program_store()
    yield tmp_path / "cache" / "programs"
    reset_program_store()


def _lines(text: str) -> list[str]:
    """stdout without the per-body seconds and the output's name."""
    import re

    return [re.sub(r"\d+\.\d+ s,", "_ s,", line) for line in text.splitlines() if not line.startswith("wrote ")]


def _same_npz(a: Path, b: Path) -> None:
    with np.load(a) as x, np.load(b) as y:
        assert sorted(x.files) == sorted(y.files)
        for k in x.files:
            assert x[k].dtype == y[k].dtype and np.array_equal(x[k], y[k]), k


def test_a_warm_refine_runs_the_stored_program_bit_for_bit_and_any_miss_takes_the_full_path(
    store_on, tmp_path, capsys, monkeypatch
):
    _, noisy = synth.kinect_like_demo(seed=1, severity="moderate", seconds=24 / 30)
    clip = noisy.clip.frames(slice(0, 24))
    src = tmp_path / "in.npz"
    skeljax.write(src, clip)
    clip = skeljax.read(src)[0]
    refine = ["refine", str(src), "--lambda2", "2.0", "-o"]

    assert cli_main([*refine, str(tmp_path / "full.npz")]) == 0  # compiles; writes the records
    full, err = capsys.readouterr()
    # It says so at once, on stderr (stdout is the same whether compiled or loaded).
    assert err.splitlines() == ["body 0: compiling the solver for 24 frames (the 24-frame bucket; once per machine "
                                "and length bucket; later runs load it)…"]
    records = store_on / "cli"
    assert len(list(records.glob("*.npz"))) == 1 and len(list(records.glob("*.json"))) == 1

    # The record's program key is the full path's own.
    config = skeljax.RefineConfig.from_dict({"lambda2": 2.0})
    (entry,) = (json.loads(p.read_text()) for p in records.glob("*.json"))
    assert entry["program"] == program_key("refine_arrays", clip_arrays(clip), config, clip.topology)

    # The warm path's results are `refine`'s, bit for bit.
    rkey, record = _lean.load_config({"lambda2": 2.0})
    (lean,) = _lean.refine_clips(rkey, record, [clip])
    ref = skeljax.refine(clip, config)
    for name in ("positions", "bone_lengths", "group_lengths", "reference_lengths", "reliable", "obs_weight",
                 "pred_weight", "prediction", "swapped"):
        a, b = getattr(lean, name), getattr(ref, name)
        assert a.dtype == b.dtype and np.array_equal(a, b), name
    for name in ("steps", "converged", "energy_initial", "energy_final", "term_values", "linear_steps", "swap_counts"):
        assert getattr(lean, name) == getattr(ref, name), name
    assert record.config_json == config.to_json() and record.swaps

    # The CLI takes it (the full path would fail here): the same lines, the same file.
    def no_full_path(*_):
        raise AssertionError("the full path ran")

    with monkeypatch.context() as m:
        m.setattr(refine_command, "_refine_one", no_full_path)
        assert cli_main([*refine, str(tmp_path / "warm.npz")]) == 0
    out, err = capsys.readouterr()
    assert _lines(out) == _lines(full) and err == ""
    _same_npz(tmp_path / "full.npz", tmp_path / "warm.npz")

    # Misses: a corrupt record, a missing program file, the path switched off: the full path, silently.
    (clip_record,) = records.glob("*.json")
    clip_record.write_text("{not json")
    assert _lean.refine_clips(rkey, record, [clip]) is None
    assert cli_main([*refine, str(tmp_path / "miss.npz")]) == 0
    out, err = capsys.readouterr()
    assert _lines(out) == _lines(full) and "compiling" not in err  # the stored program is loaded
    _same_npz(tmp_path / "full.npz", tmp_path / "miss.npz")
    assert json.loads(clip_record.read_text()) == entry  # rewritten by that run
    program_file = program_store().path(entry["program"])
    program_file.rename(program_file.with_suffix(".moved"))
    assert _lean.refine_clips(rkey, record, [clip]) is None
    program_file.with_suffix(".moved").rename(program_file)
    monkeypatch.setenv("SKELJAX_CLI_LEAN", "off")
    assert not _lean.enabled()
