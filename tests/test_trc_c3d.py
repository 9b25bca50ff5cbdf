"""TRC (OpenSim markers) and C3D (ezc3d) out and in: round trips, layout, axes, bodies."""

import re
import sys
import warnings

import numpy as np
import pytest

import skeljax
from skeljax import synth
from skeljax._cli import main
from skeljax._errors import InputError
from skeljax._io.trc import R_CAMERA_TO_OPENSIM, body_path, read_trc, write_trc
from skeljax._topology import Topology

# Written out here, independently of the module: x_os = -z_cam, y_os = y_cam, z_os = x_cam.
R = np.array([[0, 0, -1], [0, 1, 0], [1, 0, 0]], dtype=float)


@pytest.fixture(scope="module")
def clip():
    c = synth.place_in_camera(synth.demo_motion(seconds=1), distance=2.5)
    pos = c.positions.copy()
    pos[3, 2] = np.nan  # a missing joint in the middle of a row
    pos[5, -1] = np.nan  # and one at the end of a row
    return c.replace(positions=pos)


def parse_trc(path):
    """A minimal TRC parser written from the format's description, not from skeljax's reader."""
    lines = path.read_text().split("\n")
    head = {
        "line1": lines[0].split("\t"),
        "keys": lines[1].split("\t"),
        "values": lines[2].split("\t"),
        "names": [s for s in lines[3].split("\t")[2:] if s],
        "xyz": lines[4].split("\t"),
        "blank": lines[5],
    }
    rows = [ln.split("\t") for ln in lines[6:] if ln]
    return head, rows


def test_rotation_is_proper_and_matches_the_docstring():
    np.testing.assert_array_equal(R_CAMERA_TO_OPENSIM, R)
    assert np.linalg.det(R_CAMERA_TO_OPENSIM) == pytest.approx(1.0)
    np.testing.assert_allclose(R_CAMERA_TO_OPENSIM @ R_CAMERA_TO_OPENSIM.T, np.eye(3), atol=0)


def test_trc_layout_by_an_independent_parser(clip, tmp_path):
    out = tmp_path / "walk.trc"
    skeljax.write(out, clip)
    head, rows = parse_trc(out)
    assert head["line1"] == ["PathFileType", "4", "(X/Y/Z)", "walk.trc"]
    assert head["keys"] == ["DataRate", "CameraRate", "NumFrames", "NumMarkers", "Units", "OrigDataRate",
                            "OrigDataStartFrame", "OrigNumFrames"]
    n, nj = clip.n_frames, clip.n_joints
    assert head["values"] == ["30", "30", str(n), str(nj), "mm", "30", "1", str(n)]
    assert head["names"] == list(clip.topology.joints)
    assert out.read_text().split("\n")[3] == "Frame#\tTime\t" + "".join(f"{j}\t\t\t" for j in clip.topology.joints)
    assert head["xyz"][:2] == ["", ""] and head["xyz"][2:5] == ["X1", "Y1", "Z1"]
    assert head["xyz"][-4:] == [f"X{nj}", f"Y{nj}", f"Z{nj}", ""]
    assert head["blank"] == ""
    assert len(rows) == n
    for k, row in enumerate(rows):
        assert len(row) == 2 + 3 * nj + 1 and row[-1] == ""  # every field ends with a tab
        assert int(row[0]) == k + 1
        assert float(row[1]) == pytest.approx(k / 30, abs=1e-6)
    # Values: millimetres in OpenSim's axes; missing joints are empty fields.
    j = 2
    assert rows[3][2 + 3 * j: 5 + 3 * j] == ["", "", ""]
    assert rows[5][2 + 3 * (nj - 1): 5 + 3 * (nj - 1)] == ["", "", ""]
    k, j = 7, 4
    got = np.array([float(v) for v in rows[k][2 + 3 * j: 5 + 3 * j]])
    np.testing.assert_allclose(got, 1000 * R @ clip.positions[k, j], atol=1e-5)


def test_trc_round_trip_mm_and_m(clip, tmp_path):
    for units in ("mm", "m"):
        out = tmp_path / f"{units}.trc"
        skeljax.write(out, clip, units=units)
        assert parse_trc(out)[0]["values"][4] == units
        back = skeljax.read(out)
        assert len(back) == 1
        b = back[0]
        assert b.topology == clip.topology and b.fps == 30.0 and b.timestamps is None
        np.testing.assert_array_equal(np.isnan(b.positions), np.isnan(clip.positions))
        np.testing.assert_allclose(b.positions, clip.positions, atol=1e-8, equal_nan=True)
        assert (b.states[3, 2], b.states[5, -1]) == (0, 0)


def test_trc_axes_up_stays_up_and_the_person_faces_forward(clip, tmp_path):
    out = tmp_path / "axes.trc"
    skeljax.write(out, clip, units="m")
    _, rows = parse_trc(out)
    t = clip.topology
    pos = np.array([[float(v) if v else np.nan for v in row[2:-1]] for row in rows]).reshape(clip.n_frames, -1, 3)
    # up stays up: y unchanged; the head above the spine base in both frames
    np.testing.assert_allclose(pos[..., 1], clip.positions[..., 1], atol=1e-9, equal_nan=True)
    i = t.index
    assert np.all(pos[:, i["Head"], 1] > pos[:, i["SpineBase"], 1])
    right = np.nanmean(pos[:, i["HipRight"]] - pos[:, i["HipLeft"]], axis=0)
    up = np.nanmean(pos[:, i["SpineShoulder"]] - pos[:, i["SpineBase"]], axis=0)
    forward = np.cross(up, right)  # OpenSim: x = y × z
    assert right[2] > 0.8 * np.linalg.norm(right)  # the person's right is +z
    assert forward[0] > 0.8 * np.linalg.norm(forward)  # facing +x, the sensor
    assert np.nanmean(pos[:, i["SpineBase"], 0]) == pytest.approx(-2.5, abs=0.3)  # sensor at x = 0


def test_trc_camera_frame_keeps_axes(clip, tmp_path):
    out = tmp_path / "cam.trc"
    write_trc(out, clip, frame="camera", units="m")
    head, rows = parse_trc(out)
    assert head["line1"] == ["PathFileType", "4", "(X/Y/Z)", "cam.trc", "skeljax:frame=camera"]
    np.testing.assert_allclose([float(v) for v in rows[0][2:5]], clip.positions[0, 0], atol=1e-9)
    b = read_trc(out)[0]  # the tag on line 1: no rotation back
    np.testing.assert_allclose(b.positions, clip.positions, atol=1e-8, equal_nan=True)
    rotated = read_trc(out, frame="opensim")[0]
    np.testing.assert_allclose(rotated.positions[0, 0], R.T @ clip.positions[0, 0], atol=1e-8)


def test_trc_one_file_per_body(clip, tmp_path):
    bodies = [clip, clip.replace(positions=clip.positions + 0.1), clip.replace(positions=clip.positions - 0.2)]
    out = tmp_path / "multi.trc"
    skeljax.write(out, bodies)
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["multi.trc", "multi_body1.trc", "multi_body2.trc"]  # no temporary files left
    assert body_path(out, 2) == tmp_path / "multi_body2.trc"
    for k, c in enumerate(bodies):
        p = body_path(out, k)
        assert parse_trc(p)[0]["line1"][3] == p.name
        np.testing.assert_allclose(skeljax.read(p)[0].positions, c.positions, atol=1e-8, equal_nan=True)
    # the module function writes the same names
    paths = write_trc(tmp_path / "direct" / "d.trc", bodies[:2])
    assert [p.name for p in paths] == ["d.trc", "d_body1.trc"]


def test_trc_timestamps_kept(clip, tmp_path):
    t = np.arange(clip.n_frames) / 30 + 12.5 + 0.003 * np.sin(np.arange(clip.n_frames))
    out = tmp_path / "ts.trc"
    skeljax.write(out, clip.replace(timestamps=t))
    np.testing.assert_allclose(skeljax.read(out)[0].timestamps, t, atol=1e-6)


def test_trc_topology_by_name_and_errors(clip, tmp_path):
    out = tmp_path / "sub.trc"
    skeljax.write(out, clip)
    sub = clip.topology.subset(clip.topology.joints[:8], name="upper8")
    b = read_trc(out, sub)[0]
    np.testing.assert_allclose(b.positions, clip.positions[:, :8], atol=1e-8, equal_nan=True)
    bad = Topology(name="bad", joints=("root", ""), parents=(-1, 0))
    clip2 = skeljax.Clip(positions=np.zeros((2, 2, 3)), topology=bad)
    with pytest.raises(InputError, match="cannot be a TRC marker name"):
        skeljax.write(tmp_path / "bad.trc", clip2)
    with pytest.raises(InputError, match="units"):
        skeljax.write(tmp_path / "u.trc", clip, units="cm")
    assert not list(tmp_path.glob("bad*")) and not list(tmp_path.glob(".*"))


def test_cli_convert_npz_to_trc(tmp_path):
    src = tmp_path / "in.npz"
    c = synth.place_in_camera(synth.demo_motion(seconds=1))
    skeljax.write(src, c)
    out = tmp_path / "out.trc"
    assert main(["convert", str(src), str(out)]) == 0
    head, rows = parse_trc(out)
    assert head["values"][4] == "mm" and len(rows) == c.n_frames
    np.testing.assert_allclose(skeljax.read(out)[0].positions, skeljax.read(src)[0].positions, atol=1e-8)


def test_cli_refine_two_bodies_to_trc(tmp_path):
    src = tmp_path / "in.npz"
    c = synth.place_in_camera(synth.demo_motion(seconds=1))
    skeljax.write(src, [c, c.replace(positions=c.positions + [0.5, 0, 0], body_id=3)])
    out = tmp_path / "refined.trc"
    assert main(["refine", str(src), "-o", str(out)]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.npz", "refined.trc", "refined_body1.trc"]
    for k in (0, 1):
        b = skeljax.read(body_path(out, k))[0]
        assert b.n_frames == c.n_frames and np.isfinite(b.positions).all()


# ---- C3D ------------------------------------------------------------------------------------


def test_c3d_round_trip_with_raw(clip, tmp_path):
    ezc3d = pytest.importorskip("ezc3d")
    raw = clip.replace(positions=clip.positions + 0.01)
    out = tmp_path / "out.c3d"
    skeljax.write(out, clip, raw=[raw])
    c = ezc3d.c3d(str(out))
    labels = list(c["parameters"]["POINT"]["LABELS"]["value"])
    joints = list(clip.topology.joints)
    assert labels == joints + ["raw_" + j for j in joints]
    assert c["parameters"]["POINT"]["RATE"]["value"][0] == 30.0
    assert c["parameters"]["POINT"]["UNITS"]["value"][0] == "mm"
    res = c["data"]["meta_points"]["residuals"][0]  # [points, frames]
    assert res[2, 3] == -1 and res[clip.n_joints - 1, 5] == -1 and res[0, 0] >= 0
    np.testing.assert_allclose(c["data"]["points"][:3, 0, 7], 1000 * clip.positions[7, 0], atol=1e-3)
    b = skeljax.read(out)[0]
    assert b.topology == clip.topology and b.fps == 30.0
    np.testing.assert_array_equal(np.isnan(b.positions), np.isnan(clip.positions))
    np.testing.assert_allclose(b.positions, clip.positions, atol=1e-6, equal_nan=True)
    from skeljax._io.c3d import read_c3d, write_c3d

    other = tmp_path / "no_extension"
    other.write_bytes(out.read_bytes())
    np.testing.assert_allclose(skeljax.read(other)[0].positions, b.positions, equal_nan=True)  # by content
    r = read_c3d(out, prefix="raw_")[0]
    np.testing.assert_allclose(r.positions, raw.positions, atol=1e-6, equal_nan=True)
    # module function, two bodies, a mapping onto other labels
    paths = write_c3d(tmp_path / "two.c3d", [clip, raw])
    assert [p.name for p in paths] == ["two.c3d", "two_body1.c3d"]
    renamed = Topology(name="renamed", joints=tuple("J" + j for j in joints), parents=clip.topology.parents)
    m = read_c3d(paths[1], renamed, mapping={"J" + j: j for j in joints})[0]
    np.testing.assert_allclose(m.positions, raw.positions, atol=1e-6, equal_nan=True)


def test_c3d_read_by_the_c3d_package(clip, tmp_path):
    pytest.importorskip("ezc3d")
    c3d = pytest.importorskip("c3d")
    out = tmp_path / "second.c3d"
    skeljax.write(out, clip)
    with open(out, "rb") as fh, warnings.catch_warnings():
        warnings.filterwarnings("ignore", "No analog data", UserWarning)
        reader = c3d.Reader(fh)
        assert [s.strip() for s in reader.point_labels] == list(clip.topology.joints)
        assert reader.point_rate == 30.0
        assert reader.get("POINT:UNITS").string_value.strip() == "mm"
        frames = [points.copy() for _, points, _ in reader.read_frames()]
    assert len(frames) == clip.n_frames
    assert frames[3][2, 3] == -1 and frames[5][clip.n_joints - 1, 3] == -1
    np.testing.assert_allclose(frames[7][:, :3], 1000 * clip.positions[7], atol=1e-3)


def test_c3d_missing_library_names_the_extra(clip, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ezc3d", None)
    with pytest.raises(InputError, match=r"pip install skeljax\[c3d\]"):
        skeljax.write(tmp_path / "x.c3d", clip)
    assert not list(tmp_path.iterdir())


def test_trc_opens_in_opensim(clip, tmp_path):
    osim = pytest.importorskip("opensim")  # the skeljax[opensim] extra; skipped without it
    out = tmp_path / "os.trc"
    skeljax.write(out, clip)
    table = osim.TimeSeriesTableVec3(str(out))
    assert (table.getNumRows(), table.getNumColumns()) == (clip.n_frames, clip.n_joints)
    assert list(table.getColumnLabels()) == list(clip.topology.joints)
    assert table.getTableMetaDataAsString("Units") == "mm"
    np.testing.assert_allclose(list(table.getIndependentColumn()), clip.times, atol=1e-6)
    row = table.getRowAtIndex(7)
    np.testing.assert_allclose([row[4][i] for i in range(3)], 1000 * R @ clip.positions[7, 4], atol=1e-5)
    assert np.isnan(table.getRowAtIndex(3)[2][0]) and np.isnan(table.getRowAtIndex(5)[clip.n_joints - 1][0])


def test_cli_refine_to_c3d_keeps_the_raw_skeleton(tmp_path):
    pytest.importorskip("ezc3d")
    from skeljax._io.c3d import read_c3d

    src = tmp_path / "in.npz"
    c = synth.place_in_camera(synth.demo_motion(seconds=1))
    skeljax.write(src, c)
    out = tmp_path / "refined.c3d"
    assert main(["refine", str(src), "-o", str(out)]) == 0
    refined = read_c3d(out, topology=c.topology)[0]
    raw = read_c3d(out, topology=c.topology, prefix="raw_")[0]
    np.testing.assert_allclose(raw.positions, c.positions, atol=1e-6)  # the input, as it came
    assert np.abs(refined.positions - c.positions).max() > 1e-4  # and the refined one beside it


# ---- --units (TRC output) -------------------------------------------------------------------


def _trc_units_and_positions(path):
    """`Units` of a TRC file and its positions in file units, by the independent parser."""
    head, rows = parse_trc(path)
    nj = len(head["names"])
    pos = np.array([[float(v) if v else np.nan for v in r[2 : 2 + 3 * nj]] for r in rows]).reshape(len(rows), nj, 3)
    return head["values"][4], pos


@pytest.fixture(scope="module")
def units_input(tmp_path_factory):
    src = tmp_path_factory.mktemp("units") / "in.npz"
    c = synth.place_in_camera(synth.demo_motion(seconds=1))
    skeljax.write(src, c)
    return src, c


def test_cli_convert_units_m_and_mm(units_input, tmp_path):
    src, c = units_input
    for units, scale in (("m", 1.0), ("mm", 1000.0)):
        out = tmp_path / f"out_{units}.trc"
        assert main(["convert", str(src), str(out), "--units", units]) == 0
        unit, pos = _trc_units_and_positions(out)
        assert unit == units
        np.testing.assert_allclose(pos, scale * c.positions @ R.T, atol=1e-6 * scale)
        np.testing.assert_allclose(skeljax.read(out)[0].positions, c.positions, atol=1e-8)


def test_cli_refine_batch_stream_write_trc_in_metres(units_input, tmp_path):
    src, c = units_input
    assert main(["refine", str(src), "-o", str(tmp_path / "r.trc"), "--units", "m"]) == 0
    assert main(["batch", str(src), "-o", str(tmp_path / "b"), "--format", "trc", "--units", "m", "-q"]) == 0
    assert main(["stream", str(src), "-o", str(tmp_path / "s.trc"), "--units", "m"]) == 0
    for out in (tmp_path / "r.trc", tmp_path / "b" / "in.trc", tmp_path / "s.trc"):
        unit, pos = _trc_units_and_positions(out)
        assert unit == "m", out
        # metres, not millimetres: within 0.2 m of the raw input (mm would be ~1000x off)
        assert np.nanmax(np.abs(pos - c.positions @ R.T)) < 0.2, out
    # the default stays mm
    assert main(["refine", str(src), "-o", str(tmp_path / "d.trc")]) == 0
    assert _trc_units_and_positions(tmp_path / "d.trc")[0] == "mm"


@pytest.mark.parametrize("command", ["refine", "convert", "stream", "batch"])
def test_cli_units_bad_value_is_one_error_line(command, units_input, tmp_path, capsys):
    src, _ = units_input
    out = tmp_path / ("o" if command == "batch" else "o.trc")
    argv = [command, str(src), *(["-o", str(out)] if command != "convert" else [str(out)]), "--units", "cm"]
    if command == "batch":
        argv += ["--format", "trc"]
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    errors = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("error:")]
    # argparse quotes the choices or not depending on the Python version
    assert len(errors) == 1 and re.fullmatch(r"error: argument --units: invalid choice: 'cm' "
                                             r"\(choose from '?mm'?, '?m'?\)", errors[0]), errors
    assert not out.exists()


@pytest.mark.parametrize("command", ["refine", "convert", "stream", "batch"])
def test_cli_units_for_another_format_is_refused_before_work(command, units_input, tmp_path, capsys):
    src, _ = units_input
    out = tmp_path / ("o" if command == "batch" else "o.npz")
    argv = [command, str(src), *(["-o", str(out)] if command != "convert" else [str(out)]), "--units", "m"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "--units applies to TRC output" in err[0], err
    assert "'npz'" in err[0]
    assert not out.exists()


def test_run_batch_units_checked(units_input, tmp_path):
    from skeljax._cli.batch import run_batch

    src, _ = units_input
    with pytest.raises(InputError, match="--units must be 'mm' or 'm', got 'cm'"):
        run_batch([src], tmp_path / "o", format="trc", units="cm", progress=False)
    assert not (tmp_path / "o").exists()
