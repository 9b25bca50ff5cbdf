"""Readers and writers: real files, round trips, format detection, error messages."""

import json
import zipfile

import numpy as np
import pytest

import skeljax
from skeljax import Clip, FormatError, InputError
from skeljax._io.azure import CONFIDENCE_TO_STATE, k4a_to_skeljax, skeljax_to_k4a
from skeljax._io.kinect_csv import read_kinect_v1_actions
from skeljax._topology import AZURE_KINECT, KINECT_V2, NUITRACK

# ---------------------------------------------------------------------------------------
# Real files
# ---------------------------------------------------------------------------------------

# file: (frames per body, tracked share per body) — measured with these readers.
NTU = {
    "S001C001P001R001A011.skeleton": ([82], [0.945]),
    "S001C003P008R002A058.skeleton": ([70, 70], [0.845, 0.925]),
    "S002C001P003R001A003.skeleton": ([100], [0.957]),
    "S003C001P015R001A034.skeleton": ([71], [0.887]),
    "S004C002P003R001A017.skeleton": ([124], [0.815]),
}
LABAN = {
    "Ges01_wavehand.csv": 154,
    "Ges02_balancinghands.csv": 161,
    "Ges03_drawlines.csv": 213,
    "Ges04_comehere.csv": 172,
    "Ges05_demopoint.csv": 190,
    "Ges06_chickenwing.csv": 160,
    "joints.csv": 371,
}
PRECOG = {"Seq1_1.csv": 232, "Seq1_2.csv": 260, "Seq2_1.csv": 147, "Seq2_2.csv": 244, "Seq3_1.csv": 207,
          "Seq3_2.csv": 262}


def _tracked_share(clip):
    return float(np.mean(clip.states == 2))


@pytest.mark.parametrize("name", sorted(NTU))
def test_ntu_real(shared_data, name):
    path = shared_data / "kinect_v2" / "ntu" / name
    assert skeljax.detect_format(path).name == "ntu"
    clips = skeljax.read(path)
    frames, shares = NTU[name]
    assert [c.n_frames for c in clips] == frames
    assert len({c.body_id for c in clips}) == len(clips)
    for c, share in zip(clips, shares, strict=True):
        assert c.topology is KINECT_V2 and c.n_joints == 25
        assert c.fps == 30.0
        np.testing.assert_allclose(c.timestamps, np.arange(c.n_frames) / 30.0)
        assert isinstance(c.body_id, str) and c.body_id.isdigit() and len(c.body_id) == 17
        assert set(np.unique(c.states).tolist()) <= {0, 1, 2}
        assert abs(_tracked_share(c) - share) < 0.001
        assert np.isfinite(c.positions).all()  # every body is present in every frame here
        tracked = c.states == 2
        z = c.positions[..., 2]
        assert (z[tracked] > 1.5).all() and (z < 5.0).all()  # metres in front of the sensor
        assert np.abs(c.positions[..., :2]).max() < 2.0
        # head above the spine base: y is up
        assert (c.positions[:, 3, 1] > c.positions[:, 0, 1]).all()
        assert c.source == str(path)


def test_ntu_values_match_text(shared_data):
    path = shared_data / "kinect_v2" / "ntu" / "S001C001P001R001A011.skeleton"
    lines = path.read_text().splitlines()
    (clip,) = skeljax.read(path)
    assert clip.body_id == lines[2].split()[0] == "72057594037931648"
    first = [float(v) for v in lines[4].split()]  # frame 0, body 0, joint 0 (SpineBase)
    np.testing.assert_array_equal(clip.positions[0, 0], first[:3])
    assert clip.states[0, 0] == int(first[11])
    # last joint (ThumbRight) of frame 1: frame 0 takes lines 2..29, frame 1's body count is on
    # line 30, its header and joint count on 31-32, its joints on 33..57
    last = [float(v) for v in lines[57 - 1].split()]
    np.testing.assert_array_equal(clip.positions[1, 24], last[:3])


def test_ntu_two_bodies_in_a058(shared_data):
    clips = skeljax.read(shared_data / "kinect_v2" / "ntu" / "S001C003P008R002A058.skeleton")
    assert [c.body_id for c in clips] == ["72057594037944738", "72057594037944734"]
    a, b = clips
    # two different people: their spine bases are far apart every frame
    assert (np.linalg.norm(a.positions[:, 0] - b.positions[:, 0], axis=-1) > 0.3).all()


def _ntu_text(frames):
    """NTU text for `frames`: a list of {bodyID: value}; joint j of a body is at (value, j, 3)."""
    out = [str(len(frames))]
    for bodies in frames:
        out.append(str(len(bodies)))
        for body_id, v in bodies.items():
            out += [f"{body_id} 0 1 1 1 1 0 0.1 -0.2 2", "25"]
            out += [f"{v} {j} 3.0 1 2 3 4 1 0 0 0 {j % 3}" for j in range(25)]
    return "\n".join(out) + "\n"


def test_ntu_tracks_with_gaps(tmp_path):
    path = tmp_path / "gaps.skeleton"
    path.write_text(_ntu_text([{"11": 0.0}, {"11": 0.1, "22": 1.1}, {"22": 1.2}, {}, {"11": 0.4, "22": 1.4}]))
    a, b = skeljax.read(path)
    assert (a.body_id, b.body_id) == ("11", "22")
    assert a.n_frames == 5 and b.n_frames == 4  # 11: frames 0..4, 22: frames 1..4
    np.testing.assert_allclose(a.timestamps, np.arange(5) / 30.0)
    np.testing.assert_allclose(b.timestamps, np.arange(1, 5) / 30.0)
    np.testing.assert_array_equal(a.positions[:, 7, 0], [0.0, 0.1, np.nan, np.nan, 0.4])
    np.testing.assert_array_equal(b.positions[:, 7, 0], [1.1, 1.2, np.nan, 1.4])
    np.testing.assert_array_equal(a.positions[4, :, 1], np.arange(25))
    assert (a.states[[2, 3]] == 0).all() and (b.states[2] == 0).all()
    np.testing.assert_array_equal(a.states[0], np.arange(25) % 3)
    path.write_text(_ntu_text([{"11": 0.0, "12": 0.1}]).replace("12 0 1 1 1 1 0", "11 0 1 1 1 1 0"))
    with pytest.raises(FormatError, match="line 30: body 2 of 2 in frame 0: bodyID 11 appears twice"):
        skeljax.read(path)
    path.write_text("0\n")
    assert skeljax.read(path) == []


@pytest.mark.parametrize("name", sorted(LABAN))
def test_kinect_v2_csv_real(shared_data, name):
    path = shared_data / "kinect_v2" / "labanotation" / name
    assert skeljax.detect_format(path).name == "kinect_v2_csv"
    (clip,) = skeljax.read(path)
    assert clip.n_frames == LABAN[name] and clip.n_joints == 25
    assert clip.timestamps[0] == 0.0 and (np.diff(clip.timestamps) > 0).all()
    assert 29.99 < clip.fps < 30.01  # the fitted clock: Kinect v2's 30 Hz (the median step, 33.0 ms, says 30.3)
    assert set(np.unique(clip.states).tolist()) <= {1, 2}  # this recorder writes no 0 states
    tracked = clip.states == 2
    near = 0.5 if name == "joints.csv" else 1.0  # joints.csv: sitting about 1.3 m from the sensor
    assert (clip.positions[..., 2][tracked] > near).all() and (clip.positions[..., 2] < 4.0).all()
    if name == "joints.csv":  # seated: legs mostly inferred
        assert 0.30 < np.mean(clip.states == 1) < 0.33
        # some inferred leg joints are even placed behind the sensor (z < 0)
        assert np.nanmin(clip.positions[..., 2]) < 0
        assert (clip.states[clip.positions[..., 2] < 0.5] == 1).all()
    else:
        assert _tracked_share(clip) > 0.9


def test_kinect_v2_csv_values_match_text(shared_data):
    path = shared_data / "kinect_v2" / "labanotation" / "Ges01_wavehand.csv"
    rows = [line.split(",") for line in path.read_text().splitlines()]
    (clip,) = skeljax.read(path)
    assert rows[0][-1] == ""  # trailing comma
    np.testing.assert_array_equal(clip.positions[0, 0], [float(v) for v in rows[0][1:4]])
    np.testing.assert_array_equal(clip.positions[5, 24], [float(v) for v in rows[5][97:100]])
    assert clip.states[5, 24] == int(rows[5][100])
    assert clip.timestamps[10] == (int(rows[10][0]) - int(rows[0][0])) / 1e7
    steps = np.diff([int(r[0]) for r in rows])
    # the rate of the clock fitted to the ms-quantised ticks (33 and 34 ms steps), not the median step's
    from skeljax._timegrid import grid_period

    assert clip.fps == pytest.approx(1.0 / grid_period(clip.timestamps)) == pytest.approx(30.0, abs=0.01)
    assert 1e7 / np.median(steps) > 30.2


@pytest.mark.parametrize("name", sorted(PRECOG))
def test_kinect_v1_csv_real(shared_data, name):
    path = shared_data / "kinect_v1" / "precog" / name
    assert skeljax.detect_format(path).name == "kinect_v1_csv"
    (clip,) = skeljax.read(path)
    assert clip.n_frames == PRECOG[name] and clip.n_joints == 20
    assert clip.topology.name == "kinect_v1" and clip.fps == 30.0 and clip.timestamps is None
    assert (clip.states == 2).all()
    z = clip.positions[..., 2]
    assert (z > 1.5).all() and (z < 4.0).all()
    actions = read_kinect_v1_actions(path)
    assert actions.shape == (clip.n_frames,) and actions.dtype.kind == "i"
    assert set(actions.tolist()) <= set(range(8)) and len(set(actions.tolist())) == 6


def test_kinect_v1_values_match_text(shared_data):
    path = shared_data / "kinect_v1" / "precog" / "Seq1_1.csv"
    lines = path.read_text().splitlines()
    (clip,) = skeljax.read(path)
    fields = lines[1].split(";")
    np.testing.assert_array_equal(clip.positions[0, 0], [float(v) for v in fields[0].split()])
    np.testing.assert_array_equal(clip.positions[0, 19], [float(v) for v in fields[19].split()])
    fields = lines[-1].split(";")
    assert read_kinect_v1_actions(path)[-1] == int(fields[20])


def test_azure_csv_real(shared_data):
    path = shared_data / "azure_kinect" / "pymocapviewer" / "azure_positions.csv"
    assert skeljax.detect_format(path).name == "azure_csv"
    (clip,) = skeljax.read(path)
    assert clip.n_frames == 1105 and clip.n_joints == 32 and clip.topology is AZURE_KINECT
    assert clip.body_id == "1"
    assert clip.fps == pytest.approx(30.0, abs=0.01)
    assert clip.timestamps[0] == 0.0
    assert clip.timestamps[-1] == pytest.approx((37133555 - 333500) / 1e6)
    assert set(np.unique(clip.confidence).tolist()) == {0.0, 1.0, 2.0}
    np.testing.assert_array_equal(clip.states, CONFIDENCE_TO_STATE[clip.confidence.astype(int)])
    assert 0.94 < _tracked_share(clip) < 0.95
    # first row, PELVIS: 44.451725;85.544258;2215.282715 mm, x right, y down
    np.testing.assert_allclose(clip.positions[0, 0], [-0.044451725, -0.085544258, 2.215282715])
    z = clip.positions[..., 2]
    assert (z > 1.0).all() and (z < 3.0).all()
    # y up and x to the sensor's left, as in the Kinect v2 files: head above pelvis, and for a
    # person facing the sensor the left shoulder has the smaller x
    j = AZURE_KINECT.index
    assert np.mean(clip.positions[:, j["HEAD"], 1] > clip.positions[:, j["PELVIS"], 1]) > 0.98
    ntu = skeljax.read(path.parents[2] / "kinect_v2" / "ntu" / "S001C001P001R001A011.skeleton")[0]
    az_lr = np.mean(clip.positions[:, j["SHOULDER_LEFT"], 0] - clip.positions[:, j["SHOULDER_RIGHT"], 0])
    k2_lr = np.mean(ntu.positions[:, 4, 0] - ntu.positions[:, 8, 0])
    assert az_lr < 0 and k2_lr < 0


def test_k4a_transform_is_a_rotation():
    r = np.diag(k4a_to_skeljax(np.eye(3) * 1000.0).diagonal())
    assert np.linalg.det(r) == pytest.approx(1.0)  # proper rotation, not a mirror
    p = np.array([[12.5, -300.0, 2000.0]])
    np.testing.assert_array_equal(skeljax_to_k4a(k4a_to_skeljax(p)), p)


# ---------------------------------------------------------------------------------------
# Synthetic clips
# ---------------------------------------------------------------------------------------

def _clip(topology="kinect_v2", n=12, seed=0, **kw):
    rng = np.random.default_rng(seed)
    t = skeljax.get_topology(topology)
    pos = rng.normal(scale=0.4, size=(n, t.n_joints, 3)) + np.array([0.1, 0.2, 2.5])
    states = rng.integers(0, 3, size=(n, t.n_joints)).astype(np.int8)
    if n > 3:
        pos[3, 1] = np.nan
    return Clip(positions=pos, states=states, topology=t, **kw)


def _same(a, b, atol=0.0):
    assert a.topology == b.topology and a.n_frames == b.n_frames
    np.testing.assert_allclose(a.positions, b.positions, rtol=0, atol=atol)
    np.testing.assert_array_equal(a.states, b.states)
    assert a.fps == b.fps


# ---------------------------------------------------------------------------------------
# NPZ
# ---------------------------------------------------------------------------------------

def test_npz_round_trip_multi_body(tmp_path):
    custom = KINECT_V2.subset(KINECT_V2.joints[:21], name="mine")
    a = _clip(
        fps=25.0, timestamps=np.arange(12) / 25.0 + 3.0, body_id="alice",
        bone_lengths=np.linspace(0.1, 0.5, 24), reliable=np.ones((12, 25), bool),
        confidence=np.full((12, 25), 0.5),
    )
    b = _clip(custom, n=5, seed=1)
    path = skeljax.write(tmp_path / "out.npz", [a, b])
    assert path == tmp_path / "out.npz" and path.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.npz"]  # no ".npz.npz", no temp left
    back = skeljax.read(path)
    assert len(back) == 2
    _same(a, back[0])
    _same(b, back[1])
    np.testing.assert_array_equal(back[0].timestamps, a.timestamps)
    np.testing.assert_array_equal(back[0].bone_lengths, a.bone_lengths)
    np.testing.assert_array_equal(back[0].reliable, a.reliable)
    np.testing.assert_array_equal(back[0].confidence, a.confidence)
    assert back[0].body_id == "alice" and back[1].body_id is None
    assert back[1].timestamps is None and back[1].bone_lengths is None and back[1].reliable is None
    # the documented key layout, readable by plain numpy without pickling
    with np.load(path, allow_pickle=False) as z:
        assert set(z.files) == {
            "positions", "states", "fps", "topology", "timestamps", "bone_lengths", "reliable",
            "confidence", "body_id", "n_bodies",
            "body1/positions", "body1/states", "body1/fps", "body1/topology",
        }
        assert z["states"].dtype == np.int8 and z["reliable"].dtype == bool
        assert str(z["topology"]) == "kinect_v2" and int(z["n_bodies"]) == 2
        assert json.loads(str(z["body1/topology"]))["name"] == "mine"
        assert z["positions"].shape == (12, 25, 3) and float(z["fps"]) == 25.0


def test_npz_single_body_has_no_n_bodies(tmp_path):
    path = skeljax.write(tmp_path / "one.npz", _clip())
    with np.load(path) as z:
        assert "n_bodies" not in z.files and "body1/positions" not in z.files
    assert len(skeljax.read(path)) == 1


def test_npz_minimal_file_defaults(tmp_path):
    pos = np.random.default_rng(0).normal(size=(4, 25, 3))
    pos[1, 2] = np.nan
    np.savez(tmp_path / "min.npz", positions=pos)
    (clip,) = skeljax.read(tmp_path / "min.npz")
    assert clip.topology is KINECT_V2 and clip.fps == 30.0 and clip.timestamps is None
    assert clip.states[1, 2] == 0 and (np.delete(clip.states.ravel(), 1 * 25 + 2) == 2).all()
    # reduction on read
    (small,) = skeljax.read(tmp_path / "min.npz", topology="kinect_v2_21")
    assert small.n_joints == 21


@pytest.mark.parametrize(
    "arrays, key, message",
    [
        ({"positions": np.zeros((4, 20, 3))}, "'topology'", "required when there are 20 joints"),
        ({"positions": np.zeros((4, 25))}, "'positions'", "expected a float"),
        ({"positions": np.zeros((4, 25, 3)), "states": np.full((4, 25), 3, np.int8)}, "'states'", "0, 1 or 2"),
        ({"positions": np.zeros((4, 25, 3)), "states": np.zeros((4, 24), np.int8)}, "'states'", "[4, 25]"),
        ({"positions": np.zeros((4, 25, 3)), "fps": np.array(-1.0)}, "'fps'", "positive"),
        ({"positions": np.zeros((4, 25, 3)), "topology": np.array("kinect_v1")}, "'positions'", "has 20"),
        ({"positions": np.zeros((4, 25, 3)), "topology": np.array("nope")}, "'topology'", "unknown topology"),
        ({"positions": np.zeros((4, 25, 3)), "timestamps": np.zeros(3)}, "'timestamps'", "shape (4,)"),
        ({"positions": np.zeros((4, 25, 3)), "n_bodies": np.array(2)}, "'body1/positions'", "missing key"),
        ({"states": np.zeros((4, 25), np.int8)}, "'positions'", "missing key"),
    ],
)
def test_npz_validation_errors(tmp_path, arrays, key, message):
    path = tmp_path / "bad.npz"
    np.savez(path, **arrays)
    with pytest.raises(FormatError) as e:
        skeljax.read(path)
    text = str(e.value)
    assert str(path) in text and key in text and message in text


def test_npz_never_unpickles(tmp_path):
    path = tmp_path / "pickled.npz"
    np.savez(path, positions=np.zeros((2, 25, 3)), body_id=np.array([{"evil": 1}], dtype=object))
    with pytest.raises(FormatError, match="pickl|Object arrays") as e:
        skeljax.read(path)
    assert str(path) in str(e.value)
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(FormatError, match="not a readable NPZ"):
        skeljax.read(tmp_path / "junk.npz", format="npz")


# ---------------------------------------------------------------------------------------
# skeljax CSV
# ---------------------------------------------------------------------------------------

def test_csv_round_trip(tmp_path):
    a = _clip(body_id="72057594037931648", timestamps=np.arange(12) / 30.0 + 0.5)
    b = _clip(n=4, seed=2)  # no body id → its index; no timestamps
    path = skeljax.write(tmp_path / "out.csv", [a, b], format="csv")
    text = path.read_text().splitlines()
    assert text[0] == "# skeljax csv fps=30.0 topology=kinect_v2"
    assert text[1].startswith("frame,time,body,SpineBase.x,SpineBase.y,SpineBase.z,SpineBase.state,SpineMid.x")
    assert len(text) == 2 + 12 + 4
    assert skeljax.detect_format(path).name == "csv"
    back = skeljax.read(path)
    assert [c.body_id for c in back] == ["72057594037931648", "1"]
    _same(a, back[0], atol=5.1e-7)  # %.6f: to the micrometre
    _same(b, back[1], atol=5.1e-7)
    np.testing.assert_allclose(back[0].timestamps, a.timestamps, atol=5.1e-7)
    assert back[1].timestamps is None  # time column was frame / fps
    assert np.isnan(back[0].positions[3, 1]).all() and back[0].states[3, 1] == 0
    # the file is a plain table for other tools
    row = text[2 + 12].split(",")
    assert row[:3] == ["0", "0.000000", "1"] and row[3] == f"{b.positions[0, 0, 0]:.6f}"


def test_csv_reliable_column_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    a = _clip(body_id="a").replace(reliable=rng.random((12, 25)) > 0.3)
    b = _clip(n=4, seed=2, body_id="b")  # no reliable flags: empty fields, read back as None
    path = skeljax.write(tmp_path / "r.csv", [a, b], format="csv")
    header = path.read_text().splitlines()[1].split(",")
    assert header[3:8] == ["SpineBase.x", "SpineBase.y", "SpineBase.z", "SpineBase.state", "SpineBase.reliable"]
    back = skeljax.read(path)
    np.testing.assert_array_equal(back[0].reliable, a.reliable)
    assert back[1].reliable is None
    _same(a, back[0], atol=5.1e-7)
    # A bad flag names the line and the joint.
    lines = path.read_text().splitlines()
    cells = lines[2].split(",")
    cells[7] = "2"
    lines[2] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(FormatError, match=r"line 3.*joint SpineBase: reliable: expected 0 or 1, got 2"):
        skeljax.read(path)


def test_csv_custom_topology_round_trip(tmp_path):
    t = skeljax.Topology("two arms", ("root joint", "left hand", "right hand"), (-1, 0, 0),
                         symmetric=(("left hand", "right hand"),))
    clip = Clip(positions=np.arange(18, dtype=float).reshape(2, 3, 3) / 7, topology=t, fps=60.0)
    path = skeljax.write(tmp_path / "c.csv", clip, format="csv")
    (back,) = skeljax.read(path)
    assert back.topology == t and back.fps == 60.0
    _same(clip, back, atol=5.1e-7)


def test_csv_writer_refuses_mixed_clips(tmp_path):
    with pytest.raises(InputError, match="one topology"):
        skeljax.write(tmp_path / "m.csv", [_clip(), _clip("kinect_v2_21")], format="csv")
    with pytest.raises(InputError, match="one fps"):
        skeljax.write(tmp_path / "m.csv", [_clip(), _clip(fps=15.0)], format="csv")
    with pytest.raises(InputError, match="distinct"):
        skeljax.write(tmp_path / "m.csv", [_clip(body_id="x"), _clip(body_id="x")], format="csv")
    assert not list(tmp_path.iterdir())  # the atomic writer left nothing behind


def test_csv_is_the_default_for_writing_dot_csv(tmp_path):
    assert skeljax.detect_format(tmp_path / "x.csv", for_writing=True).name == "csv"


# ---------------------------------------------------------------------------------------
# Kinect v2 CSV
# ---------------------------------------------------------------------------------------

def test_kinect_v2_csv_round_trip(tmp_path):
    clip = _clip(timestamps=np.arange(12) / 30.0)
    path = skeljax.write(tmp_path / "k.csv", clip, format="kinect_v2_csv")
    line = path.read_text().splitlines()[1]
    assert line.startswith("333333,") and line.endswith(",") and len(line.split(",")) == 102
    assert skeljax.detect_format(path).name == "kinect_v2_csv"
    (back,) = skeljax.read(path)
    np.testing.assert_array_equal(back.positions, clip.positions)  # shortest round-trip floats
    np.testing.assert_array_equal(back.states, clip.states)
    np.testing.assert_allclose(back.timestamps, clip.timestamps, atol=1e-7)  # 100 ns ticks
    assert back.fps == pytest.approx(30.0, rel=1e-5)


def test_kinect_v2_csv_real_round_trip(shared_data, tmp_path):
    (clip,) = skeljax.read(shared_data / "kinect_v2" / "labanotation" / "Ges06_chickenwing.csv")
    (back,) = skeljax.read(skeljax.write(tmp_path / "k.csv", clip, format="kinect_v2_csv"))
    np.testing.assert_array_equal(back.positions, clip.positions)
    np.testing.assert_array_equal(back.states, clip.states)
    np.testing.assert_allclose(back.timestamps, clip.timestamps, atol=1e-9)
    assert back.fps == clip.fps


def test_kinect_v2_csv_writer_checks(tmp_path):
    with pytest.raises(InputError, match="exactly one body"):
        skeljax.write(tmp_path / "k.csv", [_clip(), _clip()], format="kinect_v2_csv")
    with pytest.raises(InputError, match="convert it first"):
        skeljax.write(tmp_path / "k.csv", _clip("kinect_v2_21"), format="kinect_v2_csv")


# ---------------------------------------------------------------------------------------
# Azure Kinect CSV and JSON
# ---------------------------------------------------------------------------------------

def test_azure_csv_real_round_trip(shared_data, tmp_path):
    (clip,) = skeljax.read(shared_data / "azure_kinect" / "pymocapviewer" / "azure_positions.csv")
    path = skeljax.write(tmp_path / "a.csv", clip, format="azure_csv")
    assert path.read_text().startswith("timestamp;body_idx;PELVIS (c);PELVIS (x);PELVIS (y);PELVIS (z);")
    assert skeljax.detect_format(path).name == "azure_csv"
    (back,) = skeljax.read(path)
    np.testing.assert_allclose(back.positions, clip.positions, rtol=1e-15, atol=0)
    np.testing.assert_array_equal(back.states, clip.states)
    np.testing.assert_array_equal(back.confidence, clip.confidence)
    np.testing.assert_allclose(back.timestamps, clip.timestamps, atol=1e-9)
    assert back.body_id == "1"


def test_azure_csv_two_bodies_with_gaps(tmp_path):
    header = "timestamp;body_idx;" + ";".join(f"{j} (c);{j} (x);{j} (y);{j} (z)" for j in AZURE_KINECT.joints)

    def row(t, body, x):
        return f"{t};{body};" + ";".join(f"3;{x + k};{-100 - k};{2000 + k}" for k in range(32))

    rows = [row(1000, 0, 1), row(34333, 0, 2), row(34333, 7, 50), row(34333, 7, 50),  # repeat dropped
            row(67666, 7, 51), row(101000, 0, 4)]
    path = tmp_path / "two.csv"
    path.write_text(header + "\n" + "\n".join(rows) + "\n")
    a, b = skeljax.read(path)
    assert (a.body_id, b.body_id) == ("0", "7")
    assert a.n_frames == 4 and b.n_frames == 2  # body 0 spans all 4 timestamps, body 7 two
    np.testing.assert_allclose(a.timestamps, [0, 0.033333, 0.066666, 0.1])
    np.testing.assert_allclose(b.timestamps, [0.033333, 0.066666])
    assert np.isnan(a.positions[2]).all() and (a.states[2] == 0).all()  # absent at 67666
    assert (a.states[[0, 1, 3]] == 2).all() and (a.confidence[[0, 1, 3]] == 3).all()
    np.testing.assert_allclose(a.positions[0, 5], [-0.006, 0.105, 2.005])  # (6, -105, 2005) mm
    np.testing.assert_allclose(b.positions[1, 0], [-0.051, 0.1, 2.0])
    # round trip of both bodies
    back = skeljax.read(skeljax.write(tmp_path / "again.csv", [a, b], format="azure_csv"))
    for x, y in zip([a, b], back, strict=True):
        np.testing.assert_allclose(y.positions, x.positions, rtol=1e-15)
        np.testing.assert_array_equal(y.states, x.states)
        assert y.body_id == x.body_id
    # a different row for the same body and time is refused
    path.write_text(header + "\n" + "\n".join([rows[0], rows[2], row(34333, 7, 60)]) + "\n")
    with pytest.raises(FormatError, match="different row for body 7") as e:
        skeljax.read(path)
    assert e.value.line == 4 and f"{path}: line 4" in str(e.value)


def _offline_processor_json(path, names=AZURE_KINECT.joints):
    """A file in the layout of Azure-Kinect-Samples' offline_processor (nlohmann::json, keys sorted)."""
    rng = np.random.default_rng(3)
    frames, truth = [], {}
    for f in range(5):
        bodies = []
        for body_id, present in ((1, f <= 3), (2, f in (1, 2, 4))):
            if not present:
                continue
            p = rng.normal(scale=300.0, size=(32, 3)) + [0.0, 0.0, 2500.0]
            truth[(f, body_id)] = p
            order = [AZURE_KINECT.index[n] for n in names]
            bodies.append({
                "body_id": body_id,
                "joint_orientations": [[1.0, 0.0, 0.0, 0.0]] * 32,
                "joint_positions": p[order].tolist(),
            })
        frames.append({"bodies": bodies, "frame_id": f, "num_bodies": len(bodies),
                       "timestamp_usec": 200000 + 33333 * f})
    doc = {
        "bone_list": [["SPINE_CHEST", "SPINE_NAVEL"], ["SPINE_NAVEL", "PELVIS"]],
        "frames": frames,
        "joint_names": list(names),
        "k4abt_sdk_version": "1.1.2",
        "source_file": "recording.mkv",
    }
    path.write_text(json.dumps(doc, indent=4))
    return truth


@pytest.mark.parametrize("shuffled", [False, True])
def test_azure_offline_processor_json(tmp_path, shuffled):
    names = AZURE_KINECT.joints[::-1] if shuffled else AZURE_KINECT.joints
    path = tmp_path / "bt.json"
    truth = _offline_processor_json(path, names)
    assert skeljax.detect_format(path).name == "azure_json"
    a, b = skeljax.read(path)
    assert (a.body_id, b.body_id) == ("1", "2")
    assert a.n_frames == 4 and b.n_frames == 4  # body 2: frames 1..4, absent in frame 3
    np.testing.assert_allclose(a.timestamps, np.arange(4) * 0.033333)
    np.testing.assert_allclose(b.timestamps, (1 + np.arange(4)) * 0.033333)
    np.testing.assert_allclose(a.positions[2], k4a_to_skeljax(truth[(2, 1)]))
    np.testing.assert_allclose(b.positions[3], k4a_to_skeljax(truth[(4, 2)]))
    assert np.isnan(b.positions[2]).all() and (b.states[2] == 0).all()
    assert (a.states == 2).all() and a.confidence is None
    assert a.fps == pytest.approx(30.0, abs=0.01)


def test_azure_json_errors(tmp_path):
    path = tmp_path / "bad.json"
    _offline_processor_json(path)
    doc = json.loads(path.read_text())
    doc["frames"][2]["bodies"][0]["joint_positions"] = doc["frames"][2]["bodies"][0]["joint_positions"][:31]
    path.write_text(json.dumps(doc))
    with pytest.raises(FormatError, match=r"frames\[2\]\.bodies\[0\]\.joint_positions: expected shape \(32, 3\)") as e:
        skeljax.read(path)
    assert e.value.frame == 2 and str(path) in str(e.value)
    path.write_text('{"frames": [\n{"timestamp_usec": 1,\n}]}')
    with pytest.raises(FormatError, match="invalid JSON") as e:
        skeljax.read(path, format="azure_json")
    assert e.value.line == 3


# ---------------------------------------------------------------------------------------
# NuiTrack CSV
# ---------------------------------------------------------------------------------------

# Column order of NuiTrack's documented sample (3DiVi/nuitrack-sdk doc/CSV_Recorder.md).
_NT_COLUMNS = [
    ("JOINT_WAIST", False), ("JOINT_TORSO", True), ("JOINT_NECK", True), ("JOINT_HEAD", False),
    ("JOINT_RIGHT_COLLAR", False), ("JOINT_LEFT_COLLAR", False), ("JOINT_LEFT_SHOULDER", True),
    ("JOINT_LEFT_ELBOW", True), ("JOINT_LEFT_WRIST", False), ("JOINT_LEFT_HAND", False),
    ("JOINT_RIGHT_SHOULDER", True), ("JOINT_RIGHT_ELBOW", True), ("JOINT_RIGHT_WRIST", False),
    ("JOINT_RIGHT_HAND", False), ("JOINT_LEFT_HIP", True), ("JOINT_LEFT_KNEE", True),
    ("JOINT_LEFT_ANKLE", False), ("JOINT_RIGHT_HIP", True), ("JOINT_RIGHT_KNEE", True),
    ("JOINT_RIGHT_ANKLE", False),
]


def _nuitrack_file(path, scale=1.0):
    """A documented-layout file: metres (or mm with scale=1000), a repeated row, .rot columns."""
    header = ["timestamp", "serial", "id"]
    for name, rot in _NT_COLUMNS:
        header += [f"{name}.x", f"{name}.y", f"{name}.z"] + ([f"{name}.rot"] if rot else [])
    rng = np.random.default_rng(5)
    truth = {}
    lines = [",".join(header)]
    for f, t in enumerate([1715151474879921, 1715151474913237, 1715151474913237, 1715151474946595]):
        if f == 2:
            lines.append(lines[-1])  # NuiTrack repeats rows verbatim
            continue
        p = rng.normal(scale=0.3, size=(20, 3)) + [0.0, 0.5, 3.3]
        fields = [str(t), "AS3M323001D", "1"]
        for name, rot in _NT_COLUMNS:
            j = NUITRACK.index["".join(w.capitalize() for w in name[len("JOINT_"):].split("_"))]
            if name == "JOINT_RIGHT_COLLAR":
                p[j] = p[NUITRACK.index["LeftCollar"]]  # both collars share one point
            fields += [repr(float(v * scale)) for v in p[j]] + (["123.4"] if rot else [])
        truth[t] = p
        lines.append(",".join(fields))
    path.write_text("\n".join(lines) + "\n")
    return truth


@pytest.mark.parametrize("scale", [1.0, 1000.0])
def test_nuitrack_documented_layout(tmp_path, scale):
    path = tmp_path / "SkeletonData.csv"
    truth = _nuitrack_file(path, scale)
    assert skeljax.detect_format(path).name == "nuitrack_csv"
    (clip,) = skeljax.read(path)
    assert clip.topology is NUITRACK and clip.body_id == "1"
    assert clip.n_frames == 3  # the repeated row is dropped
    np.testing.assert_allclose(clip.timestamps, [0, 0.033316, 0.066674])
    assert clip.fps == pytest.approx(1 / 0.033337, rel=1e-3)
    first = truth[1715151474879921]
    np.testing.assert_allclose(clip.positions[0], first * [-1, 1, 1], rtol=1e-12)  # x to the left
    assert (clip.states == 2).all()
    np.testing.assert_array_equal(clip.positions[:, NUITRACK.index["LeftCollar"]],
                                  clip.positions[:, NUITRACK.index["RightCollar"]])


def test_nuitrack_round_trip_and_missing_joints(tmp_path):
    a = _clip("nuitrack", n=6, body_id="3", timestamps=np.arange(6) / 30.0)
    b = _clip("nuitrack", n=3, seed=9, timestamps=(np.arange(3) + 2) / 30.0)
    # the export has no states: every present joint reads back as tracked
    a = a.replace(states=np.where(np.isnan(a.positions[..., 0]), 0, 2).astype(np.int8))
    b = b.replace(states=np.full((3, 20), 2, np.int8))
    path = skeljax.write(tmp_path / "n.csv", [a, b], format="nuitrack_csv")
    assert path.read_text().startswith("timestamp,serial,id,JOINT_WAIST.x,JOINT_WAIST.y,JOINT_WAIST.z,JOINT_TORSO.x")
    assert skeljax.detect_format(path).name == "nuitrack_csv"
    back = skeljax.read(path)
    assert [c.body_id for c in back] == ["3", "1"]
    for x, y in zip([a, b], back, strict=True):
        np.testing.assert_array_equal(y.positions, x.positions)
        np.testing.assert_array_equal(y.states, x.states)
        np.testing.assert_allclose(y.timestamps, x.timestamps, atol=1e-6)
    assert back[0].states[3, 1] == 0 and np.isnan(back[0].positions[3, 1]).all()


# ---------------------------------------------------------------------------------------
# Detection
# ---------------------------------------------------------------------------------------

CSV_FORMATS = ("kinect_v2_csv", "kinect_v1_csv", "azure_csv", "nuitrack_csv", "csv")


def _sniffers_claiming(path):
    head = path.read_bytes()[:8192]
    return [f.name for f in skeljax.FORMATS.values() if f.name in CSV_FORMATS and f.sniff(path, head)]


def test_csv_sniffers_are_exclusive(shared_data, tmp_path):
    cases = {
        shared_data / "kinect_v2" / "labanotation" / "joints.csv": "kinect_v2_csv",
        shared_data / "kinect_v1" / "precog" / "Seq2_1.csv": "kinect_v1_csv",
        shared_data / "azure_kinect" / "pymocapviewer" / "azure_positions.csv": "azure_csv",
    }
    _nuitrack_file(tmp_path / "nt.csv")
    cases[tmp_path / "nt.csv"] = "nuitrack_csv"
    cases[skeljax.write(tmp_path / "own.csv", _clip(), format="csv")] = "csv"
    for path, name in cases.items():
        assert _sniffers_claiming(path) == [name], path
        assert skeljax.detect_format(path).name == name


def test_detection_by_content_without_extension(shared_data, tmp_path):
    src = shared_data / "azure_kinect" / "pymocapviewer" / "azure_positions.csv"
    (tmp_path / "data.txt").write_bytes(src.read_bytes())
    assert skeljax.detect_format(tmp_path / "data.txt").name == "azure_csv"
    npz = skeljax.write(tmp_path / "x.npz", _clip())
    (tmp_path / "x.bin").write_bytes(npz.read_bytes())
    assert skeljax.detect_format(tmp_path / "x.bin").name == "npz"


def test_unrecognised_csv(tmp_path):
    path = tmp_path / "other.csv"
    path.write_text("a,b,c\n1,2,3\n")
    with pytest.raises(InputError, match="unrecognised file format") as e:
        skeljax.read(path)
    assert str(path) in str(e.value)


# ---------------------------------------------------------------------------------------
# Errors on malformed input
# ---------------------------------------------------------------------------------------

def _ntu_lines(shared_data):
    return (shared_data / "kinect_v2" / "ntu" / "S001C003P008R002A058.skeleton").read_text().splitlines()


def test_ntu_truncated(shared_data, tmp_path):
    lines = _ntu_lines(shared_data)
    path = tmp_path / "cut.skeleton"
    path.write_text("\n".join(lines[:1000]) + "\n")  # cut inside a body's joint lines
    with pytest.raises(FormatError) as e:
        skeljax.read(path)
    msg = str(e.value)
    assert msg.startswith(f"{path}: line 1001: file ends early: expected 25 joint lines")
    assert "frame 18" in msg and e.value.line == 1001
    path.write_text("\n".join(lines[:2]) + "\n")  # stops after a body count
    with pytest.raises(FormatError, match="line 3: file ends early: expected the header line of body 1 of 2 in frame 0"):
        skeljax.read(path)


def test_ntu_non_number(shared_data, tmp_path):
    lines = _ntu_lines(shared_data)
    # frame 0 body 0: header line 3, count line 4, joints on lines 5..29 → ElbowLeft is line 10
    fields = lines[9].split()
    fields[2] = "3.5x"
    lines[9] = " ".join(fields)
    path = tmp_path / "bad.skeleton"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(FormatError) as e:
        skeljax.read(path)
    assert str(e.value).startswith(f"{path}: line 10: joint ElbowLeft: field 3 (z): expected a number, got '3.5x'")
    assert e.value.joint == "ElbowLeft"


@pytest.mark.parametrize(
    "line_index, new, message",
    [
        (1, "two", "line 2: expected the body count of frame 0 (an integer), got 'two'"),
        (3, "24", "line 4: body 1 of 2 in frame 0: expected 25 joints (Kinect v2), got 24"),
        (2, "72057594037944738 0 1", "line 3: body 1 of 2 in frame 0: expected a body header of 10 fields"),
        (4, "0.1 0.2 3.0 1 2 3 4 0 0 0 1 7", "line 5: joint SpineBase: joint trackingState of frame 0: expected 0, 1 or 2, got 7"),
        (5, "0.1 0.2 3.0", "line 6: joint SpineMid: expected 12 fields, got 3"),
    ],
)
def test_ntu_malformed_lines(shared_data, tmp_path, line_index, new, message):
    lines = _ntu_lines(shared_data)
    lines[line_index] = new
    path = tmp_path / "bad.skeleton"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(FormatError) as e:
        skeljax.read(path)
    assert str(e.value).startswith(f"{path}: {message}")


def test_ntu_trailing_garbage(shared_data, tmp_path):
    path = tmp_path / "extra.skeleton"
    path.write_text("\n".join(_ntu_lines(shared_data)) + "\n\n1\n")
    with pytest.raises(FormatError, match="unexpected content after the last of 70 frames"):
        skeljax.read(path)


def test_kinect_v2_csv_non_number(shared_data, tmp_path):
    src = shared_data / "kinect_v2" / "labanotation" / "Ges01_wavehand.csv"
    rows = [line.split(",") for line in src.read_text().splitlines()]
    rows[2][1 + 4 * 5 + 1] = "abc"  # ElbowLeft.y on line 3
    path = tmp_path / "bad.csv"
    path.write_text("\n".join(",".join(r) for r in rows) + "\n")
    with pytest.raises(FormatError) as e:
        skeljax.read(path)
    assert str(e.value) == f"{path}: line 3: joint ElbowLeft: field 23 (ElbowLeft.y): expected a number, got 'abc'"
    rows[2][1 + 4 * 5 + 1] = "0.5"
    rows[4][4] = "5"  # SpineBase state
    path.write_text("\n".join(",".join(r) for r in rows) + "\n")
    with pytest.raises(FormatError, match="line 5: joint SpineBase: trackingState: expected 0, 1 or 2, got 5"):
        skeljax.read(path)
    rows[4][4] = "2"
    rows[6] = rows[6][:50]
    path.write_text("\n".join(",".join(r) for r in rows) + "\n")
    with pytest.raises(FormatError, match="line 7: expected 101 fields, got 50"):
        skeljax.read(path, format="kinect_v2_csv")


def test_kinect_v1_csv_errors(shared_data, tmp_path):
    lines = (shared_data / "kinect_v1" / "precog" / "Seq1_1.csv").read_text().splitlines()
    fields = lines[3].split(";")
    fields[4] = "0.1 x 2.9"
    lines[3] = ";".join(fields)
    path = tmp_path / "bad.csv"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(FormatError) as e:
        skeljax.read(path)
    assert str(e.value) == f"{path}: line 4: joint ShoulderLeft: field 14 (ShoulderLeft.y): expected a number, got 'x'"
    path.write_text("HipCenter; Spine\n0 0 1;0 0 2\n")
    with pytest.raises(FormatError, match="line 1: header: expected the 20 Kinect v1 joint names"):
        skeljax.read(path, format="kinect_v1_csv")


def test_azure_csv_errors(shared_data, tmp_path):
    lines = (shared_data / "azure_kinect" / "pymocapviewer" / "azure_positions.csv").read_text().splitlines()
    fields = lines[7].split(";")
    fields[2 + 4 * 3 + 2] = "1.2.3"  # NECK (y) on line 8
    lines[7] = ";".join(fields)
    path = tmp_path / "bad.csv"
    path.write_text("\n".join(lines[:20]) + "\n")
    with pytest.raises(FormatError) as e:
        skeljax.read(path)
    assert str(e.value) == f"{path}: line 8: joint NECK: field 17 (NECK (y)): expected a number, got '1.2.3'"
    fields[2 + 4 * 3 + 2] = "0"
    fields[2] = "4"
    lines[7] = ";".join(fields)
    path.write_text("\n".join(lines[:20]) + "\n")
    with pytest.raises(FormatError, match="line 8: joint PELVIS: confidence: expected a k4abt level 0, 1, 2 or 3, got 4"):
        skeljax.read(path)


def test_nuitrack_and_own_csv_errors(tmp_path):
    path = tmp_path / "nt.csv"
    _nuitrack_file(path)
    lines = path.read_text().splitlines()
    fields = lines[2].split(",")
    fields[0] = "soon"
    lines[2] = ",".join(fields)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(FormatError) as e:
        skeljax.read(path)
    assert str(e.value) == f"{path}: line 3: field 1 (timestamp): expected a number, got 'soon'"
    own = skeljax.write(tmp_path / "own.csv", _clip(), format="csv")
    lines = own.read_text().splitlines()
    fields = lines[4].split(",")
    fields[3 + 4 * 2 + 3] = "9"  # Neck.state of frame 2
    lines[4] = ",".join(fields)
    own.write_text("\n".join(lines) + "\n")
    with pytest.raises(FormatError, match=f"{own}: line 5: joint Neck: state: expected 0, 1 or 2, got 9"):
        skeljax.read(own)
    own.write_text("# skeljax csv fps=30.0 topology=kinect_v9\nframe\n")
    with pytest.raises(FormatError, match="line 1: header line: topology: unknown topology 'kinect_v9'"):
        skeljax.read(own)


def test_not_text(tmp_path):
    path = tmp_path / "bin.skeleton"
    path.write_bytes(b"12\n\xff\xfe\x00")
    with pytest.raises(FormatError, match="line 2: not a text file"):
        skeljax.read(path)


def test_zip_with_unexpected_members_is_still_npz(tmp_path):
    path = tmp_path / "x.npz"
    np.savez(path, positions=np.zeros((1, 25, 3)), note=np.array("hello"))
    with zipfile.ZipFile(path) as z:
        assert "note.npy" in z.namelist()
    (clip,) = skeljax.read(path)
    assert clip.n_frames == 1


def test_readers_refuse_inf_fields_and_implausible_coordinates(tmp_path):
    clip = _clip(timestamps=np.arange(12) / 30.0)
    path = skeljax.write(tmp_path / "k.csv", clip, format="kinect_v2_csv")
    lines = path.read_text().splitlines()
    fields = lines[6].split(",")
    fields[9] = "inf"  # Neck.x on line 7
    lines[6] = ",".join(fields)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(FormatError) as e:
        skeljax.read(path)
    assert str(e.value) == f"{path}: line 7: joint Neck: field 10 (Neck.x): expected a finite number, got 'inf'"
    far = clip.positions.copy()
    far[1, 4, 2] = 2500.0  # millimetres written as metres
    mm = skeljax.write(tmp_path / "mm.npz", clip.replace(positions=far))
    with pytest.raises(FormatError) as e:
        skeljax.read(mm)
    assert e.value.frame == 1 and e.value.joint == "ShoulderLeft"
    assert str(e.value).startswith(f"{mm}: frame 1: joint ShoulderLeft: coordinate z = 2500 m is not a plausible")
