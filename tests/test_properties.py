"""Property-based tests (hypothesis): every writer/reader round-trips random valid clips, every
reader turns random corruption into a `SkeljaxError` naming the file (never another exception),
and `refine` of random valid clips never produces non-finite positions or unmarked inventions.

Examples are derandomised (the same on every run) and few per property, so the file stays fast.
"""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
from helpers import clean_motion
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import skeljax
from skeljax import SkeljaxError

SETTINGS = settings(
    max_examples=20, deadline=None, derandomize=True, database=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)

# Writable formats: (topology they take, timestamps kept to (s), positions kept to (m), what else they keep)
WRITABLE = {
    "npz": ("kinect_v2", 0.0, 0.0),
    "csv": ("kinect_v2", 5.1e-7, 5.1e-7),
    "mcap": ("kinect_v2", 1e-9, 0.0),
    "kinect_v2_csv": ("kinect_v2", 1e-7, 0.0),
    "azure_csv": ("azure_kinect", 1e-6, 1e-12),
    "nuitrack_csv": ("nuitrack", 1e-6, 1e-12),
}
_EXT = {"npz": ".npz", "mcap": ".mcap"}


def random_clip(topology: str, seed: int, n_frames: int, missing: float, fps: float = 30.0) -> skeljax.Clip:
    """A valid random clip: metres, ~2.5 m in front; random states; `missing` share of NaN joints."""
    rng = np.random.default_rng(seed)
    topo = skeljax.get_topology(topology)
    pos = rng.normal(scale=0.4, size=(n_frames, topo.n_joints, 3)) + np.array([0.1, 0.2, 2.5])
    states = rng.integers(1, 3, size=(n_frames, topo.n_joints)).astype(np.int8)
    gone = rng.random((n_frames, topo.n_joints)) < missing
    gone[0] = False  # at least one observed frame
    pos[gone] = np.nan
    times = np.cumsum(rng.integers(1, 3, n_frames)) / fps  # some frames dropped
    return skeljax.Clip(pos, states, topology=topo, fps=fps, timestamps=times - times[0])


@pytest.mark.parametrize("fmt", sorted(WRITABLE))
@settings(SETTINGS, max_examples=12)
@given(seed=st.integers(0, 2**31 - 1), n_frames=st.integers(1, 12), missing=st.sampled_from([0.0, 0.1, 0.5]),
       bodies=st.integers(1, 2))
def test_writers_round_trip_random_clips(tmp_path, fmt, seed, n_frames, missing, bodies):
    topology, t_tol, x_tol = WRITABLE[fmt]
    if fmt == "kinect_v2_csv":
        bodies = 1  # one body per file
    clips = [random_clip(topology, seed + k, n_frames, missing).replace(body_id=str(k)) for k in range(bodies)]
    path = skeljax.write(tmp_path / f"{fmt}-{seed}{_EXT.get(fmt, '.csv')}", clips, format=fmt)
    back = skeljax.read(path)
    assert len(back) == bodies
    for a, b in zip(clips, back, strict=True):
        assert b.topology == a.topology
        if fmt in ("azure_csv", "nuitrack_csv") and bodies > 1:
            # These formats put every body on the file's grid of distinct timestamps: the other
            # body's frames appear as not-tracked ones.
            at = np.abs(b.times[None, :] - a.times[:, None]).argmin(axis=1)
            others = np.setdiff1d(np.arange(b.n_frames), at)
            assert (b.states[others] == skeljax.NOT_TRACKED).all()
            b = b.frames(slice(None)).replace(positions=b.positions[at], states=b.states[at],
                                              timestamps=b.times[at], confidence=None)
        assert b.n_frames == a.n_frames
        np.testing.assert_array_equal(np.isnan(b.positions), np.isnan(a.positions))
        np.testing.assert_allclose(b.positions, a.positions, rtol=0, atol=x_tol + 1e-15 * 3)
        np.testing.assert_allclose(b.times - b.times[0], a.times - a.times[0], atol=t_tol + 1e-12)
        observed = ~np.isnan(a.positions[..., 0])
        if fmt not in ("nuitrack_csv",):  # NuiTrack's CSV has no tracking states
            np.testing.assert_array_equal(b.states[observed], a.states[observed])
        assert (b.states[~observed] == skeljax.NOT_TRACKED).all()


# -- corruption -----------------------------------------------------------------------------

def _samples(tmp_path, shared) -> dict[str, object]:
    out = {}
    for fmt, (topology, _, _) in WRITABLE.items():
        clip = random_clip(topology, 7, 10, 0.1)
        out[fmt] = skeljax.write(tmp_path / f"sample-{fmt}{_EXT.get(fmt, '.csv')}", clip, format=fmt)
    rng = np.random.default_rng(3)
    frames = [{"timestamp_usec": 200000 + 33333 * f, "frame_id": f, "num_bodies": 1,
               "bodies": [{"body_id": 1, "joint_positions": (rng.normal(0, 300, (32, 3)) + [0, 0, 2500]).tolist()}]}
              for f in range(6)]
    doc = {"k4abt_sdk_version": "1.1.2", "joint_names": list(skeljax.get_topology("azure_kinect").joints),
           "frames": frames}
    out["azure_json"] = tmp_path / "sample-azure.json"
    out["azure_json"].write_text(json.dumps(doc, indent=1))
    if shared is not None:
        real = {
            "ntu": shared / "kinect_v2" / "ntu" / "S001C003P008R002A058.skeleton",
            "kinect_v1_csv": shared / "kinect_v1" / "precog" / "Seq1_1.csv",
            "bvh": min(sorted((shared / "mocap").rglob("*.bvh")), key=lambda p: p.stat().st_size, default=None),
        }
        out.update({k: v for k, v in real.items() if v is not None and v.exists()})
    return out


CORRUPTIONS = ("truncate", "flip_byte", "token", "delete_line", "duplicate_line", "garbage_line")
TOKENS = ("nan", "inf", "-inf", "1e300", "abc", "", "3.0.1", "2500000", "-1")


def corrupt_bytes(data: bytes, kind: str, where: float, token: str) -> bytes:
    i = min(int(where * len(data)), max(len(data) - 1, 0))
    lines = data.split(b"\n")
    k = min(int(where * len(lines)), len(lines) - 1)
    if kind == "truncate":
        return data[:i]
    if kind == "flip_byte":
        return data[:i] + bytes([data[i] ^ 0x5A]) + data[i + 1:] if data else data
    if kind == "delete_line":
        return b"\n".join(lines[:k] + lines[k + 1:])
    if kind == "duplicate_line":
        return b"\n".join(lines[: k + 1] + lines[k:])
    if kind == "garbage_line":
        return b"\n".join(lines[:k] + [b"1,2;3 x\t" + token.encode()] + lines[k:])
    # token: replace one numeric-looking field of line k
    fields = lines[k].replace(b";", b",").split(b",") if lines[k] else [b""]
    f = min(int(where * 997) % max(len(fields), 1), len(fields) - 1)
    fields[f] = token.encode()
    sep = b";" if b";" in lines[k] else b","
    lines[k] = sep.join(fields) if sep in lines[k] or len(fields) > 1 else token.encode()
    return b"\n".join(lines)


@pytest.fixture(scope="module")
def samples(tmp_path_factory, request):
    from pathlib import Path

    shared = Path(__file__).resolve().parents[2] / "shared" / "data"
    return _samples(tmp_path_factory.mktemp("samples"), shared if shared.exists() else None)


FORMATS = ("npz", "csv", "mcap", "kinect_v2_csv", "azure_csv", "nuitrack_csv", "ntu", "kinect_v1_csv",
           "azure_json", "bvh")


@pytest.mark.parametrize("fmt", FORMATS)
@SETTINGS
@given(kind=st.sampled_from(CORRUPTIONS), where=st.floats(0.0, 1.0), token=st.sampled_from(TOKENS))
def test_readers_turn_corruption_into_a_skeljax_error(tmp_path, samples, fmt, kind, where, token):
    if fmt not in samples:
        pytest.skip(f"no sample of {fmt} (../shared/data absent)")
    src = samples[fmt]
    path = tmp_path / f"bad-{fmt}{src.suffix}"
    path.write_bytes(corrupt_bytes(src.read_bytes(), kind, where, token))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # readers may warn about what they skipped (MCAP)
        try:
            clips = skeljax.read(path, format=fmt, topology="kinect_v2" if fmt == "bvh" else None)
        except SkeljaxError as e:
            assert str(path) in str(e)
            return
    for clip in clips:  # a corruption the format cannot see (a changed digit) still gives valid clips
        pos = clip.positions[np.isfinite(clip.positions)]
        assert np.all(np.abs(pos) <= 100.0)
        assert np.isin(clip.states, (0, 1, 2)).all()


# -- refine ----------------------------------------------------------------------------------

N_FRAMES = 16  # one shape: every example reuses one compiled program


@settings(SETTINGS, max_examples=8)
@given(seed=st.integers(0, 2**31 - 1), missing=st.sampled_from([0.0, 0.2, 0.6, 0.9]),
       lost_joints=st.integers(0, 4), lost_frames=st.integers(0, 6), noise=st.sampled_from([0.0, 0.01, 0.1]))
def test_refine_of_random_clips_is_finite_and_marks_what_it_invents(seed, missing, lost_joints, lost_frames, noise):
    rng = np.random.default_rng(seed)
    topo = skeljax.get_topology("kinect_v2_21")
    pos = clean_motion(N_FRAMES, topo, seed=seed % 100) + rng.normal(0, noise, (N_FRAMES, topo.n_joints, 3))
    states = rng.integers(0, 3, (N_FRAMES, topo.n_joints)).astype(np.int8)
    gone = rng.random((N_FRAMES, topo.n_joints)) < missing
    gone[:, rng.choice(topo.n_joints, lost_joints, replace=False)] = True  # joints never seen
    gone[rng.choice(N_FRAMES, lost_frames, replace=False)] = True  # whole frames lost
    gone[rng.integers(N_FRAMES), rng.integers(topo.n_joints)] = False  # something to refine
    pos[gone] = np.nan
    clip = skeljax.Clip(pos, states, topology=topo)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no warning noise on any path
        r = skeljax.refine(clip)
    assert np.isfinite(r.positions).all() and np.isfinite(r.bone_lengths).all()
    assert not r.reliable[np.isnan(clip.positions[..., 0])].any()  # nothing invented is called reliable
