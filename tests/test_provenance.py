"""Provenance everywhere (issue 36): every refined output — `skeljax refine`, `skeljax batch`
in-process and on a Dask worker; NPZ, skeljax CSV, MCAP — carries the configuration, the
skeljax version and the solver outcome in the same keys and forms, reads back, and `skeljax
info` shows it."""

import json

import numpy as np
import pytest
from helpers import noisy_clip

import skeljax
from skeljax._cli import main
from skeljax._io.csv_out import read_csv, read_csv_metadata, write_csv
from skeljax._io.mcap import PROVENANCE_RECORD, read_mcap, read_mcap_metadata, write_mcap
from skeljax._io.npz import read_npz_metadata
from skeljax._provenance import KEYS, provenance, read_metadata, read_provenance

FORMATS = ("npz", "csv", "mcap")


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """One two-body file refined by `skeljax refine` and by `skeljax batch`, to each format
    (one `--config`, the fill off: cheap to compile)."""
    root = tmp_path_factory.mktemp("provenance")
    (root / "in").mkdir()
    _, a = noisy_clip(40, sigma=0.01, seed=0)
    _, b = noisy_clip(40, sigma=0.01, seed=1)
    skeljax.write(root / "in" / "two.npz", [a.replace(body_id="7"), b.replace(body_id="9")])
    cfg = root / "cfg.toml"
    cfg.write_text("fill = false\nlambda2 = 2.0\n")
    for fmt in FORMATS:
        assert main(["refine", str(root / "in" / "two.npz"), "-o", str(root / f"refined.{fmt}"),
                     "--config", str(cfg)]) == 0
        assert main(["batch", str(root / "in"), "-o", str(root / f"batch_{fmt}"), "--format", fmt, "-q",
                     "--config", str(cfg)]) == 0
    return root


def _outcome_shape(solver):
    return [(sorted(s), sorted(s["terms"]), sorted(s["swaps"])) for s in solver]


@pytest.mark.parametrize("fmt", FORMATS)
def test_batch_output_carries_refines_provenance(runs, fmt, capsys):
    capsys.readouterr()
    by_refine = read_metadata(runs / f"refined.{fmt}")
    by_batch = read_metadata(runs / f"batch_{fmt}" / f"two.{fmt}")
    assert set(by_refine) == set(by_batch) == set(KEYS)
    assert by_batch["config"] == by_refine["config"] and by_batch["skeljax_version"] == skeljax.__version__
    assert by_refine["skeljax_version"] == skeljax.__version__
    config = skeljax.RefineConfig.from_json(by_batch["config"])  # the form `--config` reads
    assert config.fill is None and float(config.lambda2) == 2.0
    solved_r, solved_b = json.loads(by_refine["solver"]), json.loads(by_batch["solver"])
    assert len(solved_b) == 2 and _outcome_shape(solved_b) == _outcome_shape(solved_r)
    assert sorted(solved_b[0]) == ["converged", "steps", "swaps", "terms"]
    assert all(s["converged"] and s["steps"] > 0 for s in solved_b)
    assert set(solved_b[0]["terms"]) >= {"observation", "bone_lengths"}
    # The clips still read as before, both bodies in order.
    back = skeljax.read(runs / f"batch_{fmt}" / f"two.{fmt}")
    assert [c.n_frames for c in back] == [40, 40] and [c.body_id for c in back] == ["7", "9"]


def test_npz_provenance_keys_are_refines(runs):
    """The NPZ contract: the same keys, unicode scalars, beside the unchanged data keys."""
    with np.load(runs / "refined.npz") as r, np.load(runs / "batch_npz" / "two.npz") as b:
        assert set(b.files) == set(r.files)
        for key in KEYS:
            assert b[key].dtype.kind == "U" and b[key].shape == ()
    assert read_npz_metadata(runs / "batch_npz" / "two.npz").keys() == set(KEYS)


@pytest.mark.parametrize("fmt", FORMATS)
def test_info_shows_the_provenance_of_a_batch_output(runs, fmt, capsys):
    out = runs / f"batch_{fmt}" / f"two.{fmt}"
    capsys.readouterr()
    assert main(["info", str(out)]) == 0
    printed = capsys.readouterr().out
    assert f"refined by skeljax {skeljax.__version__}: lambda1" in printed and "lambda2 2" in printed
    assert printed.count("solver converged in") == 2
    assert main(["info", "--json", str(out)]) == 0
    made = json.loads(capsys.readouterr().out)["refined"]
    assert made == read_provenance(out) and made["config"]["lambda2"] == 2.0 and len(made["solver"]) == 2


def test_a_dask_worker_task_writes_the_same_provenance(runs):
    """`skeljax._cli.batch.refine_files_task` (what a worker runs; called here in-process) writes what the
    in-process batch writes. (tests/test_dask.py checks it on a LocalCluster too.)"""
    from skeljax import _dask
    from skeljax._cli.batch import refine_files_task

    out = runs / "worker" / "two.npz"
    out.parent.mkdir()
    config = skeljax.RefineConfig.from_json(read_metadata(runs / "refined.npz")["config"])
    part = refine_files_task([str(runs / "in" / "two.npz")], [str(out)], "npz", config.to_dict(), None, None,
                             _dask._jax_flags())
    assert len(part["done"]) == 1 and not part["failed"]
    by_worker, by_batch = read_metadata(out), read_metadata(runs / "batch_npz" / "two.npz")
    assert set(by_worker) == set(KEYS)
    assert by_worker["config"] == by_batch["config"] and by_worker["skeljax_version"] == by_batch["skeljax_version"]
    assert _outcome_shape(json.loads(by_worker["solver"])) == _outcome_shape(json.loads(by_batch["solver"]))


def test_other_tools_formats_are_written_without_it(tmp_path):
    """A format with no place for metadata (the Kinect v2 CSV of other tools) is written as
    before: `write_refined` needs only the clips then."""
    from types import SimpleNamespace

    from skeljax._provenance import write_refined
    from skeljax._topology import KINECT_V2

    _, clip = noisy_clip(10, sigma=0.01, topology=KINECT_V2)
    out = write_refined(tmp_path / "k.csv", [SimpleNamespace(clip=clip)], "{}", format="kinect_v2_csv")
    plain = skeljax.write(tmp_path / "plain.csv", clip, format="kinect_v2_csv")
    assert out.read_bytes() == plain.read_bytes()
    assert read_metadata(out) == {} and read_provenance(out) is None


META = {"config": json.dumps({"lambda2": 2.0, "note": "a # and = inside, ünïcode"}), "skeljax_version": "9.9",
        "solver": json.dumps([{"steps": 3, "converged": True, "terms": {"observation": float("nan")}, "swaps": {}}])}


def test_csv_metadata_round_trips_and_the_clips_read_as_before(tmp_path):
    _, clip = noisy_clip(12, sigma=0.01)
    clip = clip.replace(reliable=np.ones((12, clip.n_joints), bool))
    plain, tagged = tmp_path / "plain.csv", tmp_path / "tagged.csv"
    write_csv(plain, [clip])
    write_csv(tagged, [clip], metadata=META)
    lines = tagged.read_text().splitlines()
    assert lines[0].startswith("# skeljax csv fps=") and lines[1:4] == [f"# {k}={v}" for k, v in META.items()]
    assert lines[4].startswith("frame,time,body,")
    assert read_csv_metadata(tagged) == META and read_csv_metadata(plain) == {}
    (a,), (b,) = read_csv(plain), read_csv(tagged)
    np.testing.assert_array_equal(b.positions, a.positions)
    np.testing.assert_array_equal(b.states, a.states)
    np.testing.assert_array_equal(b.reliable, a.reliable)
    assert skeljax.read(tagged)[0].n_frames == 12  # detected as the skeljax CSV still
    # Free comment lines in the header block are allowed and ignored.
    lines.insert(1, "# written by hand: not a key")
    tagged.write_text("\n".join(lines) + "\n")
    assert read_csv_metadata(tagged) == META
    np.testing.assert_array_equal(read_csv(tagged)[0].positions, a.positions)
    # A bad column line is reported at its own line number.
    lines[5] = lines[5].replace("frame,", "frames,", 1)
    tagged.write_text("\n".join(lines) + "\n")
    with pytest.raises(skeljax.FormatError, match="line 6"):
        read_csv(tagged)
    for bad in ({"a b": "x"}, {"k=v": "x"}, {"": "x"}, {"k": "two\nlines"}, {"k": "x\u2028y"}):
        with pytest.raises(skeljax.InputError, match="metadata"):
            write_csv(tmp_path / "bad.csv", [clip], metadata=bad)


def test_mcap_metadata_round_trips_and_survives_a_cut_off_file(tmp_path):
    _, clip = noisy_clip(12, sigma=0.01)
    plain, tagged = tmp_path / "plain.mcap", tmp_path / "tagged.mcap"
    write_mcap(plain, [clip])
    write_mcap(tagged, [clip], raw=[clip], metadata=META)
    assert read_mcap_metadata(tagged) == META and read_mcap_metadata(plain) == {}
    assert read_mcap_metadata(tagged, "skeljax.topology")["fps"] == repr(clip.fps)
    np.testing.assert_array_equal(read_mcap(tagged)[0].positions, read_mcap(plain)[0].positions)
    from mcap.reader import make_reader

    with open(tagged, "rb") as f:  # a plain metadata record any MCAP tool lists
        (record,) = [m for m in make_reader(f).iter_metadata() if m.name == PROVENANCE_RECORD]
    assert record.metadata == META
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(tagged.read_bytes()[: tagged.stat().st_size // 2])
    assert read_mcap_metadata(cut) == META


def test_provenance_builder_is_refines_format():
    """`provenance` from `Refined`s and a config: the config's JSON, the version, per body
    steps / converged / terms / swaps (the keys `skeljax refine` has always written)."""
    _, clip = noisy_clip(20, sigma=0.01)
    config = skeljax.RefineConfig(fill=False)
    r = skeljax.refine(clip, config)
    made = provenance([r, r], config)
    assert made == provenance([r, r], config.to_json())
    assert made["config"] == config.to_json() and made["skeljax_version"] == skeljax.__version__
    assert json.loads(made["solver"]) == [{"steps": r.steps, "converged": r.converged, "terms": r.term_values,
                                           "swaps": r.swap_counts}] * 2
