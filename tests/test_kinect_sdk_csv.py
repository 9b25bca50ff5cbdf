"""The Kinect v1 SDK CSV (format `kinect_v1_sdk_csv`): layout, axis mapping, timing, errors, detection."""

import numpy as np
import pytest

import skeljax
from skeljax import FormatError
from skeljax._io.kinect_sdk_csv import _FROM_FILE
from skeljax._topology import KINECT_V1

NAME = "kinect_v1_sdk_csv"
HEADER = [f"{j}{c}" for j in KINECT_V1.joints for c in ("X", "Y", "Z", "Q0", "Q1", "Q2", "Q3")] + ["Ticks"]
LIFTING = ("real_gt", "lifting_kinect_v1", "kinect")
LIFTING_FILES = ["1l.csv", "1r.csv", "1u.csv", "1w.csv", "2l.csv", "2r.csv", "2u.csv", "2w.csv",
                 "3l.csv", "3r.csv", "3u.csv", "3w.csv"]


def _body(n=8, seed=0):
    """Positions [n, 20, 3] in skeljax's camera frame (x to the sensor's left, y up, z depth):
    a person facing the sensor 2.5 m away, their left limbs at -x, feet pointing to -z."""
    rng = np.random.default_rng(seed)
    rest = {
        "HipCenter": (0, 0, 0), "Spine": (0, 0.07, 0), "ShoulderCenter": (0, 0.4, 0), "Head": (0, 0.58, 0),
        "ShoulderLeft": (-0.18, 0.36, 0), "ElbowLeft": (-0.22, 0.1, 0), "WristLeft": (-0.24, -0.14, 0),
        "HandLeft": (-0.24, -0.22, 0), "ShoulderRight": (0.18, 0.36, 0), "ElbowRight": (0.22, 0.1, 0),
        "WristRight": (0.24, -0.14, 0), "HandRight": (0.24, -0.22, 0), "HipLeft": (-0.09, -0.05, 0),
        "KneeLeft": (-0.1, -0.5, 0), "AnkleLeft": (-0.1, -0.88, 0), "FootLeft": (-0.1, -0.93, -0.08),
        "HipRight": (0.09, -0.05, 0), "KneeRight": (0.1, -0.5, 0), "AnkleRight": (0.1, -0.88, 0),
        "FootRight": (0.1, -0.93, -0.08),
    }
    pos = np.array([rest[j] for j in KINECT_V1.joints], dtype=float)[None] + np.array([0.05, 0.1, 2.5])
    pos = pos + rng.normal(scale=0.005, size=(n, 20, 3))
    return np.round(pos, 3)  # the real files print millimetres


def _ticks(n, start=12824650):
    """A ~33.35 ms clock quantised to whole ms, as the real files' (steps of 33 and 34 here)."""
    return np.floor(start + 33.35 * np.arange(n)).astype(np.int64)


def _lines(pos, ticks, header=HEADER):
    """The file's text lines: skeljax (x, y, z) written as the file's X = z, Y = x, Z = y."""
    lines = [",".join(header)]
    for f in range(len(pos)):
        values = {}
        for j, name in enumerate(KINECT_V1.joints):
            x, y, z = pos[f, j]
            values.update({f"{name}X": z, f"{name}Y": x, f"{name}Z": y,
                           f"{name}Q0": 0.999, f"{name}Q1": 0.035, f"{name}Q2": -0.008, f"{name}Q3": 0.04})
        values["Ticks"] = ticks[f]
        lines.append(",".join(f"{values[c]:g}" if c != "Ticks" else str(values[c]) for c in header))
    return lines


def _write(path, lines):
    path.write_text("\n".join(lines) + "\n")
    return path


def test_read_values_axes_times_fps(tmp_path):
    # steps of 34 and 32 ms alternately, as in the real files: the median step (34 ms) is not the period
    steps = np.array([34, 32] * 30 + [34])
    ticks = np.concatenate([[12824650], 12824650 + np.cumsum(steps)])
    pos = _body(len(ticks))
    path = _write(tmp_path / "take.csv", _lines(pos, ticks))
    assert skeljax.detect_format(path).name == NAME
    (clip,) = skeljax.read(path)
    assert clip.topology == KINECT_V1
    np.testing.assert_allclose(clip.positions, pos, atol=1e-9)
    assert (clip.states == 2).all()
    np.testing.assert_allclose(clip.times, (ticks - ticks[0]) / 1000.0)
    assert clip.times[0] == 0.0
    assert clip.source == str(path)
    assert clip.fps == pytest.approx(1000.0 / steps.mean(), rel=1e-3)  # 30.29 Hz: the fitted clock
    assert np.median(steps) == 34 and abs(clip.fps - 1000.0 / 34) > 0.8
    # a dropped frame (a double step) does not lower the rate
    dropped = ticks.copy()
    dropped[30:] += 33
    (clip,) = skeljax.read(_write(tmp_path / "dropped.csv", _lines(pos, dropped)))
    assert clip.fps == pytest.approx(1000.0 / steps.mean(), rel=2e-3)
    # a ~33.35 ms clock quantised to whole ms (steps of 33 and 34 here): ≈ 29.985 Hz
    ticks = _ticks(121)
    (clip,) = skeljax.read(_write(tmp_path / "clock.csv", _lines(_body(121), ticks)))
    assert clip.fps == pytest.approx(29.985, abs=0.01)


def test_a_repeated_tick_is_read_and_left_to_the_time_grid(tmp_path):
    """A frame logged twice (the same tick) is not a format error: the reader keeps both rows and
    the time grid gives the repeat its first occurrence's slot, with a warning naming the frame."""
    from skeljax._timegrid import to_time_grid

    ticks = np.insert(_ticks(40), 20, _ticks(40)[19])  # row 20 repeats row 19's tick
    (clip,) = skeljax.read(_write(tmp_path / "repeat.csv", _lines(_body(41), ticks)))
    assert clip.n_frames == 41 and clip.fps == pytest.approx(29.985, abs=0.02)
    with pytest.warns(UserWarning, match=r"1 frame\(s\) repeat an earlier frame's time slot \(frames 20\)"):
        grid = to_time_grid(clip)
    assert grid.slot[20] == grid.slot[19]


def test_axis_mapping_is_a_rotation_keeping_left_at_minus_x(tmp_path):
    # one frame, named coordinates in the file's frame (X depth, Y lateral with the left at -Y, Z up)
    pos = _body(1)
    lines = _lines(pos, _ticks(1))
    fields = lines[1].split(",")
    k = HEADER.index("ShoulderLeftX")
    fields[k: k + 3] = ["2.6", "-0.15", "0.4"]
    lines[1] = ",".join(fields)
    (clip,) = skeljax.read(_write(tmp_path / "one.csv", lines))
    np.testing.assert_allclose(clip.positions[0, KINECT_V1.index["ShoulderLeft"]], [-0.15, 0.4, 2.6])
    # the permutation x = Y, y = Z, z = X is proper (no mirror)
    m = np.zeros((3, 3))
    m[np.arange(3), list(_FROM_FILE)] = 1.0
    assert np.linalg.det(m) == pytest.approx(1.0)
    i = KINECT_V1.index
    p = clip.positions[0]
    assert p[i["ShoulderLeft"], 0] < p[i["ShoulderRight"], 0]  # the person's left at -x, as in Kinect data
    assert p[i["Head"], 1] > p[i["HipCenter"], 1]  # up is +y
    assert p[i["FootLeft"], 2] < p[i["AnkleLeft"], 2]  # toes towards the sensor


def test_missing_joints_are_nan_with_state_0(tmp_path):
    pos = _body(4)
    lines = _lines(pos, _ticks(4))
    rows = [line.split(",") for line in lines]
    k = HEADER.index("HandLeftX")
    rows[1][k: k + 3] = ["", "", ""]  # empty fields
    k = HEADER.index("FootRightX")
    rows[2][k: k + 3] = ["0", "0", "0"]  # the SDK's "no position"
    k = HEADER.index("HeadY")
    rows[3][k] = "nan"  # one coordinate missing: the joint is missing
    (clip,) = skeljax.read(_write(tmp_path / "gaps.csv", [",".join(r) for r in rows]))
    missing = {(0, "HandLeft"), (1, "FootRight"), (2, "Head")}
    for f in range(4):
        for j, name in enumerate(KINECT_V1.joints):
            gone = (f, name) in missing
            assert np.isnan(clip.positions[f, j]).all() == gone
            assert clip.states[f, j] == (0 if gone else 2)
    # a single zero coordinate is a position (a joint on the sensor's axis), not a gap
    rows = [line.split(",") for line in _lines(pos, _ticks(4))]
    rows[1][HEADER.index("SpineY")] = "0"
    (clip,) = skeljax.read(_write(tmp_path / "axis.csv", [",".join(r) for r in rows]))
    assert (clip.states == 2).all() and clip.positions[0, KINECT_V1.index["Spine"], 0] == 0.0


def test_columns_by_name_quaternions_optional(tmp_path):
    pos, ticks = _body(5), _ticks(5)
    positions_only = ["Ticks"] + [c for c in HEADER if c[-1] in "XYZ"][::-1]
    path = _write(tmp_path / "reordered.csv", _lines(pos, ticks, header=positions_only))
    assert skeljax.detect_format(path).name == NAME
    np.testing.assert_allclose(skeljax.read(path)[0].positions, pos, atol=1e-9)


def test_errors_name_file_line_and_column(tmp_path):
    pos, ticks = _body(5), _ticks(5)
    lines = _lines(pos, ticks)
    bad = list(lines)
    fields = bad[3].split(",")
    k = HEADER.index("ElbowLeftY")
    fields[k] = "0.1x"
    bad[3] = ",".join(fields)
    path = _write(tmp_path / "bad.csv", bad)
    with pytest.raises(FormatError) as e:
        skeljax.read(path)
    assert str(e.value) == (
        f"{path}: line 4: joint ElbowLeft: field {k + 1} (ElbowLeftY): expected a number, got '0.1x'"
    )
    assert e.value.line == 4 and e.value.joint == "ElbowLeft"

    short = list(lines)
    short[2] = short[2].rsplit(",", 1)[0]
    path = _write(tmp_path / "short.csv", short)
    with pytest.raises(FormatError, match=r"short\.csv: line 3: expected 141 fields, got 140"):
        skeljax.read(path)

    back = _lines(pos, np.array([10, 43, 77, 70, 110]))
    with pytest.raises(FormatError, match=r"line 5: Ticks 70 goes back \(previous row: 77\); ticks must not decrease"):
        skeljax.read(_write(tmp_path / "back.csv", back))

    no_ticks = list(lines)
    fields = no_ticks[2].split(",")
    fields[-1] = ""
    no_ticks[2] = ",".join(fields)
    with pytest.raises(FormatError, match=r"line 3: field 141 \(Ticks\): expected a number of milliseconds"):
        skeljax.read(_write(tmp_path / "noticks.csv", no_ticks))

    # header errors (the format named, since a broken header is not detected as this format)
    header = list(HEADER)
    header.remove("KneeLeftZ")
    path = _write(tmp_path / "h1.csv", [",".join(header), "1"])
    with pytest.raises(FormatError, match=r"line 1: header: missing column KneeLeftZ$"):
        skeljax.read(path, format=NAME)
    path = _write(tmp_path / "h2.csv", [",".join(HEADER + ["Extra"]), "1"])
    with pytest.raises(FormatError, match=r"line 1: header: field 142: unknown column 'Extra'"):
        skeljax.read(path, format=NAME)
    path = _write(tmp_path / "h3.csv", [",".join(HEADER)])
    with pytest.raises(FormatError, match=r"line 1: no data rows after the header"):
        skeljax.read(path)


CSV_FORMATS = ("kinect_v2_csv", "kinect_v1_csv", "azure_csv", "nuitrack_csv", "csv", NAME)


def _claiming(path):
    head = path.read_bytes()[:8192]
    return [f.name for f in skeljax.FORMATS.values() if ".csv" in f.extensions and f.sniff(path, head)]


def test_detection_among_csv_formats(tmp_path):
    assert {f.name for f in skeljax.FORMATS.values() if ".csv" in f.extensions} == set(CSV_FORMATS)
    sdk = _write(tmp_path / "sdk.csv", _lines(_body(3), _ticks(3)))
    own = skeljax.write(tmp_path / "own.csv", skeljax.Clip(_body(3), topology=KINECT_V1), format="csv")
    for path, name in {sdk: NAME, own: "csv"}.items():
        assert _claiming(path) == [name], path
        assert skeljax.detect_format(path).name == name
    assert NAME not in _claiming(_write(tmp_path / "other.csv", ["a,b,c", "1,2,3"]))
    # a header with a column it does not know is not claimed (and so not misread)
    assert _claiming(_write(tmp_path / "extra.csv", [",".join(HEADER + ["Frame"]), "1"])) == []


def test_detection_does_not_steal_real_csv_files(shared_data):
    cases = {
        ("kinect_v2", "labanotation", "joints.csv"): "kinect_v2_csv",
        ("kinect_v1", "precog", "Seq2_1.csv"): "kinect_v1_csv",
        ("azure_kinect", "pymocapviewer", "azure_positions.csv"): "azure_csv",
        LIFTING + ("2u.csv",): NAME,
    }
    found = 0
    for sub, name in cases.items():
        path = shared_data.joinpath(*sub)
        if path.is_file():
            found += 1
            assert _claiming(path) == [name], path
            assert skeljax.detect_format(path).name == name
    if not found:
        pytest.skip("none of the real CSV files found")


@pytest.fixture
def lifting_dir(shared_data):
    path = shared_data.joinpath(*LIFTING)
    if not path.is_dir():
        pytest.skip(f"Kinect v1 lifting files not found at {path}")
    return path


# Median bone lengths (m) over the 12 real files lie in these ranges (measured: e.g. upper arm
# 0.23-0.29, forearm 0.21-0.25, thigh 0.42-0.55, shank 0.34-0.41, spine 0.33-0.35).
PLAUSIBLE = {
    ("ShoulderLeft", "ElbowLeft"): (0.2, 0.33), ("ShoulderRight", "ElbowRight"): (0.2, 0.33),
    ("ElbowLeft", "WristLeft"): (0.18, 0.3), ("ElbowRight", "WristRight"): (0.18, 0.3),
    ("HipLeft", "KneeLeft"): (0.35, 0.6), ("HipRight", "KneeRight"): (0.35, 0.6),
    ("KneeLeft", "AnkleLeft"): (0.3, 0.45), ("KneeRight", "AnkleRight"): (0.3, 0.45),
    ("Spine", "ShoulderCenter"): (0.28, 0.4), ("ShoulderCenter", "Head"): (0.14, 0.22),
}


@pytest.mark.parametrize("name", ["1l.csv", "2u.csv", "3w.csv"])
def test_real_file(lifting_dir, name):
    path = lifting_dir / name
    if not path.is_file():
        pytest.skip(f"{path} not found")
    assert skeljax.detect_format(path).name == NAME
    (clip,) = skeljax.read(path)
    rows = path.read_text().splitlines()
    assert rows[0].split(",") == HEADER
    assert clip.n_joints == 20 and clip.topology == KINECT_V1
    assert clip.n_frames == len(rows) - 1
    assert (clip.states == 2).all() and np.isfinite(clip.positions).all()  # no gaps in these files
    assert clip.fps == pytest.approx(29.99, abs=0.01)
    ticks = np.array([int(r.rsplit(",", 1)[1]) for r in rows[1:]])
    np.testing.assert_allclose(clip.times, (ticks - ticks[0]) / 1000.0)
    i = KINECT_V1.index
    p = clip.positions
    for (a, b), (lo, hi) in PLAUSIBLE.items():
        length = np.median(np.linalg.norm(p[:, i[b]] - p[:, i[a]], axis=-1))
        assert lo < length < hi, (a, b, length)
    # the person's left at -x, up +y, toes towards the sensor, 2-3.5 m away: as in Kinect v2 data
    assert (p[:, i["ShoulderLeft"], 0] < p[:, i["ShoulderRight"], 0]).mean() > 0.99
    assert np.median(p[:, i["Head"], 1] - p[:, i["HipCenter"], 1]) > 0.4
    assert np.median(p[:, i["FootLeft"], 2] - p[:, i["AnkleLeft"], 2]) < 0
    assert 2.0 < np.median(p[:, i["HipCenter"], 2]) < 3.5
    # the file's X, Y, Z of one joint become z, x, y
    first = [float(v) for v in rows[1].split(",")]
    k = HEADER.index("ElbowRightX")
    np.testing.assert_allclose(p[0, i["ElbowRight"]], [first[k + 1], first[k + 2], first[k]])


def test_real_file_same_handedness_as_kinect_v2(lifting_dir, shared_data):
    """The body's chirality — (left→right shoulder) × up · (ankle→toe) — has the same sign as in
    a real Kinect v2 recording: the mapping is not a mirror."""

    def chirality(clip):
        i = clip.topology.index
        p = clip.positions
        lateral = p[:, i["ShoulderRight"]] - p[:, i["ShoulderLeft"]]
        up = p[:, i["Head"]] - p[:, clip.topology.parents.index(-1)]
        toes = p[:, i["FootLeft"]] - p[:, i["AnkleLeft"]]
        return np.nanmedian(np.sign(np.einsum("fi,fi->f", np.cross(lateral, up), toes)))

    v2 = shared_data / "kinect_v2" / "labanotation" / "Ges01_wavehand.csv"
    if not v2.is_file():
        pytest.skip(f"{v2} not found")
    sign = chirality(skeljax.read(v2)[0])
    assert sign != 0
    assert chirality(skeljax.read(lifting_dir / "3u.csv")[0]) == sign


def test_corruption_gives_a_skeljax_error_or_a_valid_clip(tmp_path):
    from test_properties import CORRUPTIONS, TOKENS, corrupt_bytes

    from skeljax import SkeljaxError

    src = _write(tmp_path / "src.csv", _lines(_body(6), _ticks(6))).read_bytes()
    path = tmp_path / "bad.csv"
    errors = 0
    for kind in CORRUPTIONS:
        for token in TOKENS:
            for where in (0.0, 0.01, 0.5, 0.77, 1.0):
                path.write_bytes(corrupt_bytes(src, kind, where, token))
                try:
                    clips = skeljax.read(path, format=NAME)
                except SkeljaxError as e:
                    assert str(path) in str(e)
                    errors += 1
                    continue
                (clip,) = clips
                assert np.all(np.abs(clip.positions[np.isfinite(clip.positions)]) <= 100.0)
                assert np.isin(clip.states, (0, 2)).all() and clip.fps > 0
    assert errors > 0
