"""Anatomical terms and the learned pose prior: what they penalise and what they leave alone,
finite and correct gradients at degenerate poses, rigid-motion invariance, the prior's fit/save/load,
configuration round trips, and the terms through `refine` and `refine_batch`."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import skeljax
from skeljax import (
    JointLimitTerm,
    PosePrior,
    PosePriorTerm,
    RefineConfig,
    TorsoTerm,
    synth,
)
from skeljax._anatomy import _layout, body_frame, body_layout, pose_features
from skeljax._config import to_dict
from skeljax._refine import clip_arrays, prepare
from skeljax._topology import KINECT_V2_21, Topology

LAYOUT = body_layout(KINECT_V2_21)
J = KINECT_V2_21.index


@pytest.fixture(scope="module")
def demo() -> skeljax.Clip:
    """Two seconds of the built-in walking/waving demo on the 21-joint skeleton (clean)."""
    return synth.demo_motion(seconds=2.0, fps=30.0, seed=0)


@pytest.fixture(scope="module")
def data(demo):
    return eqx.filter_jit(prepare)(clip_arrays(demo), RefineConfig(), demo.topology).data


def _bend(pos: np.ndarray, shoulder: str, elbow: str, wrist: str, degrees: float) -> np.ndarray:
    """Frame-wise: put the wrist at the forearm's length from the elbow, flexed by |degrees|
    towards the body's front (degrees > 0) or its back (< 0) from the straight upper arm."""
    pos = pos.copy()
    _, axes = body_frame(jnp.asarray(pos), LAYOUT)
    fwd = np.asarray(axes[:, 2])
    s, e, w = J[shoulder], J[elbow], J[wrist]
    u = pos[:, e] - pos[:, s]
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    perp = fwd - np.sum(fwd * u, -1, keepdims=True) * u
    perp /= np.linalg.norm(perp, axis=-1, keepdims=True)
    length = np.linalg.norm(pos[:, w] - pos[:, e], axis=-1, keepdims=True)
    a = np.radians(abs(degrees))
    direction = np.cos(a) * u + np.sign(degrees) * np.sin(a) * perp
    offset = pos[:, e] + length * direction - pos[:, w]
    for j in (w, J[wrist.replace("Wrist", "Hand")]):
        pos[:, j] += offset
    return pos


def _energy(term, x, data):
    return float(term.energy((jnp.asarray(x), data.reference_lengths), data))


def test_layouts_of_the_presets():
    for name in ("kinect_v2", "kinect_v2_21", "kinect_v1", "azure_kinect", "nuitrack"):
        lay = body_layout(name)
        topo = skeljax.get_topology(name)
        assert lay.has_frame and len(lay.hinges) == 4
        assert sorted(topo.joints[h[1]].lower().replace("_", "") for h in lay.hinges) == sorted(
            n.lower().replace("_", "") for n in topo.joints if any(k in n.lower() for k in ("elbow", "knee")))
        assert all(topo.parents[h[1]] == h[0] and topo.parents[h[2]] == h[1] for h in lay.hinges)
        assert "shoulder" in topo.joints[lay.shoulders[0]].lower() and "hip" in topo.joints[lay.hips[0]].lower()
    # A topology whose joints have no elbow or knee: no hinges, no frame, zero-size residuals.
    blob = Topology("blob", ("a", "b", "c", "d"), (-1, 0, 0, 1), symmetric=(("b", "c"),))
    assert not body_layout(blob).hinges and not body_layout(blob).has_frame


def test_clean_motion_is_not_penalised(demo, data):
    x = jnp.asarray(demo.positions)
    assert _energy(JointLimitTerm(), x, data) == 0.0
    assert _energy(TorsoTerm(), x, data) == 0.0


@pytest.mark.parametrize("degrees", [40.0, 90.0, 140.0])
def test_a_hyperextended_elbow_is_penalised_and_a_normal_one_is_not(demo, data, degrees):
    pos = np.asarray(demo.positions)
    normal = _bend(pos, "ShoulderLeft", "ElbowLeft", "WristLeft", degrees)
    hyper = _bend(pos, "ShoulderLeft", "ElbowLeft", "WristLeft", -degrees)
    term = JointLimitTerm()
    assert _energy(term, normal, data) == 0.0
    assert _energy(term, hyper, data) > 0.0
    r = np.asarray(term.residuals((jnp.asarray(hyper), data.reference_lengths), data))
    assert (r[:, 0, 1] > 0).mean() > 0.9  # the left elbow's wrong-way residual, nearly every frame
    assert np.all(r[:, 1:] == 0)  # nothing else
    # Flexed beyond the range (170° > 160°) is penalised too, on the range residual.
    folded = np.asarray(term.residuals((jnp.asarray(_bend(pos, "ShoulderLeft", "ElbowLeft", "WristLeft", 170.0)),
                                        data.reference_lengths), data))
    assert np.all(folded[:, 0, 0] > 0)


def test_a_hand_inside_the_torso_is_penalised(demo, data):
    pos = np.asarray(demo.positions).copy()
    centre = 0.5 * (pos[:, J["SpineMid"]] + pos[:, J["SpineBase"]])
    inside = pos.copy()
    inside[:, J["HandRight"]] = centre
    r = np.asarray(TorsoTerm().residuals((jnp.asarray(inside), data.reference_lengths), data))
    assert np.all(r.max(axis=(1, 2)) > 0.03)  # several centimetres deep, every frame
    # The same hand a forearm's length in front of the body is outside.
    _, axes = body_frame(jnp.asarray(pos), LAYOUT)
    front = pos.copy()
    front[:, J["HandRight"]] = centre + 0.3 * np.asarray(axes[:, 2])
    assert _energy(TorsoTerm(), front, data) == 0.0


def _degenerate_poses(demo) -> list[np.ndarray]:
    pos = np.asarray(demo.positions[:4])
    collapsed = np.zeros_like(pos)
    coincident = pos.copy()
    coincident[:, J["ElbowLeft"]] = coincident[:, J["ShoulderLeft"]]
    coincident[:, J["WristRight"]] = coincident[:, J["ElbowRight"]]
    coincident[:, J["ShoulderLeft"]] = coincident[:, J["ShoulderRight"]]
    straight = pos.copy()
    straight[:, J["WristLeft"]] = 2 * straight[:, J["ElbowLeft"]] - straight[:, J["ShoulderLeft"]]
    return [collapsed, coincident, straight]


@pytest.fixture(scope="module")
def prior(demo) -> PosePrior:
    return skeljax.fit_pose_prior([demo], n_components=6)


def _terms(prior):
    return [JointLimitTerm(2.0), TorsoTerm(2.0), PosePriorTerm(prior, weight=1e-3)]


def test_gradients_are_finite_at_degenerate_poses(demo, prior):
    data = eqx.filter_jit(prepare)(clip_arrays(demo.frames(slice(0, 4))), RefineConfig(), demo.topology).data
    for term in _terms(prior):
        grad = jax.jit(jax.grad(lambda x, term=term: term.energy((x, data.reference_lengths), data)))
        curvature = jax.jit(lambda x, term=term: term.curvature((x, data.reference_lengths), data))
        for x in _degenerate_poses(demo):
            assert np.isfinite(np.asarray(grad(jnp.asarray(x)))).all(), type(term).__name__
            assert np.isfinite(np.asarray(curvature(jnp.asarray(x)))).all(), type(term).__name__


def test_gradients_match_finite_differences(demo, data, prior):
    # A pose where every term is active: hyperextended left elbow, right hand inside the torso.
    pos = _bend(np.asarray(demo.positions), "ShoulderLeft", "ElbowLeft", "WristLeft", -60.0)
    pos[:, J["HandRight"]] = 0.5 * (pos[:, J["SpineMid"]] + pos[:, J["SpineBase"]]) + 0.01
    rng = np.random.default_rng(0)
    y = jnp.asarray(pos + 0.003 * rng.normal(size=pos.shape))
    for term in _terms(prior):
        f = jax.jit(lambda x, term=term: term.energy((x, data.reference_lengths), data))
        assert float(f(y)) > 0
        g = jax.grad(f)(y)
        for _ in range(2):
            v = jnp.asarray(rng.normal(size=pos.shape))
            h = 1e-6
            fd = (f(y + h * v) - f(y - h * v)) / (2 * h)
            np.testing.assert_allclose(float(jnp.vdot(g, v)), float(fd), rtol=1e-5, atol=1e-12)
        # The preconditioner hint: finite, non-negative, non-zero where the term is active.
        hint = np.asarray(term.curvature((y, data.reference_lengths), data))
        assert np.isfinite(hint).all() and (hint >= 0).all() and hint.max() > 0


def test_invariant_under_rigid_motion(demo, data, prior):
    pos = _bend(np.asarray(demo.positions), "ShoulderRight", "ElbowRight", "WristRight", -70.0)
    pos[:, J["HandLeft"]] = 0.5 * (pos[:, J["SpineMid"]] + pos[:, J["SpineShoulder"]])
    a, b = np.radians(50.0), np.radians(-20.0)
    rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
    moved = pos @ (rx @ rz).T + np.array([0.7, -0.2, 1.5])
    for term in _terms(prior):
        e0, e1 = _energy(term, pos, data), _energy(term, moved, data)
        assert e0 > 0
        assert e1 == pytest.approx(e0, rel=1e-9)
    np.testing.assert_allclose(pose_features(jnp.asarray(moved), LAYOUT, prior.bones),
                               pose_features(jnp.asarray(pos), LAYOUT, prior.bones), atol=1e-10)


def test_prior_fit_save_load_round_trip(tmp_path, demo, data, prior):
    assert prior.components.shape == (6, 3 * KINECT_V2_21.n_bones) and prior.frames == 2 * demo.n_frames
    np.testing.assert_allclose(prior.components @ prior.components.T, np.eye(6), atol=1e-10)
    path = tmp_path / "prior.npz"
    prior.save(path)
    back = PosePrior.load(path)
    for f in ("mean", "components", "scales", "residual_scale"):
        np.testing.assert_array_equal(np.asarray(getattr(back, f)), np.asarray(getattr(prior, f)))
    assert (back.joints, back.parents, back.symmetric) == (prior.joints, prior.parents, prior.symmetric)
    # The prior prefers the motion it was fitted on to the same motion with a bent-back elbow.
    term = PosePriorTerm(back, weight=1.0)
    hyper = _bend(np.asarray(demo.positions), "ShoulderLeft", "ElbowLeft", "WristLeft", -60.0)
    assert _energy(term, hyper, data) > 3 * _energy(term, demo.positions, data)
    bad = tmp_path / "bad.npz"
    np.savez(bad, mean=np.zeros(3))
    with pytest.raises(skeljax.InputError, match="bad.npz.*not a pose prior"):
        PosePrior.load(bad)
    with pytest.raises(skeljax.InputError, match="missing.npz"):
        PosePrior.load(tmp_path / "missing.npz")


def test_a_prior_given_as_a_table_of_its_fields(prior):
    """`PosePriorTerm(prior=…)` also takes a table: its fields, or what `to_dict` wrote (with its `type`)."""
    fields = {k: v for k, v in to_dict(prior).items() if k != "type"}
    for table in (fields, to_dict(prior)):
        back = PosePriorTerm(prior=table).prior
        assert isinstance(back, PosePrior) and (back.joints, back.frames) == (prior.joints, prior.frames)
        np.testing.assert_array_equal(np.asarray(back.components), np.asarray(prior.components))
    with pytest.raises(ValueError, match=r"prior: PosePrior has no field\(s\) \['colour'\]"):
        PosePriorTerm(prior={**fields, "colour": "red"})
    with pytest.raises(ValueError, match="prior: cannot build PosePrior"):
        PosePriorTerm(prior={"mean": fields["mean"]})


def test_prior_refuses_another_topology(prior):
    clip = synth.demo_motion(seconds=1.0).to_topology(KINECT_V2_21.subset(KINECT_V2_21.joints[:20], "cut"))
    with pytest.raises(ValueError, match="pose prior fitted on joints"):
        skeljax.refine(clip, RefineConfig().replace(terms=(*RefineConfig().terms, PosePriorTerm(prior))))


def test_config_toml_round_trip(tmp_path, prior):
    path = tmp_path / "prior.npz"
    prior.save(path)
    toml = tmp_path / "anatomy.toml"
    toml.write_text(f"""
preset = "default"
joint_limits = 0.5          # flat: adds a JointLimitTerm
torso = 2.0
[[terms]]
type = "Huber"
scale = 0.03
term = {{ type = "ObservationTerm", weight = 0.2 }}
[[terms]]
type = "PredictionTerm"
weight = 0.2
[[terms]]
type = "SymmetricBoneLengthTerm"
weight = 1.0
[[terms]]
type = "PosePriorTerm"
prior = "{path}"
weight = 1e-4
""")
    c = RefineConfig.load(toml)
    assert [t.name for t in c.terms] == ["observation", "prediction", "bone_lengths", "pose_prior", "joint_limits", "torso"]
    assert float(c.weight("joint_limits")) == 0.5 and float(c.weight("torso")) == 2.0
    np.testing.assert_array_equal(np.asarray(c.term("pose_prior").prior.mean), np.asarray(prior.mean))
    back = RefineConfig.from_dict(c.to_dict())
    assert back.to_dict() == c.to_dict()
    assert RefineConfig.from_json(c.to_json()).to_dict() == c.to_dict()
    assert c.to_dict()["terms"][3]["prior"]["type"] == "PosePrior"  # the fitted arrays, self-contained
    lim = RefineConfig(joint_limits=1.0).replace(terms=(JointLimitTerm(max_flexion_deg=150.0, hyperextension_deg=5.0),))
    assert RefineConfig.from_dict(lim.to_dict()).term("joint_limits").max_flexion_deg == 150.0


def _bent_elbow(demo, prior):
    """A clean 32-frame clip, the same with a bent-back left elbow for 20 frames (which the
    joint-limit term straightens), the base config and that config with the anatomical terms.
    32 frames = a bucket length: `refine` and the batch loop share one compiled program; the
    fill is not under test here, and under vmap it compiles for minutes on 2 cores."""
    clean = synth.place_in_camera(demo.frames(slice(0, 32)), distance=2.5, height=0.9)
    pos = np.asarray(clean.positions).copy()
    pos[6:26] = _bend(pos[6:26], "ShoulderLeft", "ElbowLeft", "WristLeft", -50.0)
    base = RefineConfig(rtol=1e-8, atol=1e-8, fill=False)
    return clean, clean.replace(positions=pos), base, base.replace(terms=(*base.terms, *_terms(prior)))


@pytest.mark.slow  # heavy (≥ 35 s on 2 cores): `pytest -m slow`
def test_terms_run_through_refine_and_refine_batch(demo, prior):
    clean, clip, base, with_terms = _bent_elbow(demo, prior)
    pos = np.asarray(clip.positions)
    anat = skeljax.refine(clip, with_terms)
    assert anat.converged and {"joint_limits", "torso", "pose_prior"} <= set(anat.term_values)
    limit = JointLimitTerm()
    data = eqx.filter_jit(prepare)(clip_arrays(clip), base, clip.topology).data
    assert _energy(limit, anat.positions, data) < 0.2 * _energy(limit, pos, data)
    looped = skeljax.refine_batch([clip, clean], with_terms, strategy="loop")
    np.testing.assert_allclose(looped[0].positions, anat.positions, atol=1e-6)


@pytest.mark.slow  # vmap of this configuration compiles for ≈ 40 s on 2 cores; the loop runs above
def test_terms_run_through_vmap(demo, prior):
    clean, clip, _, with_terms = _bent_elbow(demo, prior)
    looped = skeljax.refine_batch([clip, clean], with_terms, strategy="loop")
    vmapped = skeljax.refine_batch([clip, clean], with_terms, strategy="vmap")
    for a, b in zip(looped, vmapped):
        np.testing.assert_allclose(a.positions, b.positions, atol=1e-6)


def test_empty_layout_gives_zero_size_residuals(demo):
    blob = Topology("blob", ("a", "b", "c", "d"), (-1, 0, 0, 1), symmetric=(("b", "c"),))
    assert _layout(blob.joints, blob.parents, ((1, 2),)).hinges == ()
    clip = skeljax.Clip(np.asarray(demo.positions[:8, :4]) + np.arange(4)[None, :, None] * 0.1, topology=blob)
    config = RefineConfig(joint_limits=1.0, torso=1.0)
    data = eqx.filter_jit(prepare)(clip_arrays(clip), config, blob).data
    y = (jnp.asarray(clip.positions), data.reference_lengths)
    assert config.term("joint_limits").residuals(y, data).shape == (8, 0, 2)
    assert config.term("torso").residuals(y, data).shape == (8, 0, 1)
    assert float(skeljax.energy(config.terms[-2:], y, data)) == 0.0
