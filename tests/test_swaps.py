"""Left/right swap detection and repair (skeljax._swaps) on planted swaps, every preset topology."""

import dataclasses

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import skeljax
from skeljax import synth
from skeljax._swaps import ViterbiSwaps, _tables, elbow_chirality, swap_counts, swap_groups, viterbi, viterbi_push

PRESETS = sorted(skeljax.PRESETS)


def _motion(topology: skeljax.Topology, n_frames: int = 90, seed: int = 0) -> np.ndarray:
    """A smooth motion with constant bone lengths on any topology, `[frames, joints, 3]` metres:
    every bone turns about its parent joint by smooth angles; left joints sit at +x, right at −x."""
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames) / 30.0
    side = {}
    for a, b in topology.symmetric:
        side[topology.index[a]], side[topology.index[b]] = 1.0, -1.0
    x = np.zeros((n_frames, topology.n_joints, 3))
    x[:, topology.parents.index(-1)] = [0.0, 0.9, 2.5] + 0.05 * np.stack([np.sin(t), 0 * t, np.cos(0.7 * t)], -1)
    for j in topology.tree_order():
        p = topology.parents[j]
        if p < 0:
            continue
        s = side.get(j, 0.0)
        name = topology.joints[j].lower()
        down = -1.0 if any(k in name for k in ("hip", "knee", "ankle", "foot", "elbow", "wrist", "hand", "thumb")) else 1.0
        offset = np.array([0.12 * s, 0.2 * down, 0.03])  # left and right bones alike, as in a body
        a = 0.5 * np.sin(2 * np.pi * rng.uniform(0.3, 0.8) * t + rng.uniform(0, 6))
        b = 0.3 * np.sin(2 * np.pi * rng.uniform(0.3, 0.8) * t + rng.uniform(0, 6))
        ca, sa, cb, sb = np.cos(a), np.sin(a), np.cos(b), np.sin(b)
        # rotate about z by a, then about x by b: a rotation, so the bone keeps its length
        v = np.stack([ca * offset[0] - sa * offset[1], sa * offset[0] + ca * offset[1], np.full_like(a, offset[2])], -1)
        v = np.stack([v[:, 0], cb * v[:, 1] - sb * v[:, 2], sb * v[:, 1] + cb * v[:, 2]], -1)
        x[:, j] = x[:, p] + v
    return x


def _plant(x: np.ndarray, topology, events) -> tuple[np.ndarray, np.ndarray]:
    """Exchange the pairs of `events` (`(kind, start, stop)`; kind "arms"/"legs": a whole group,
    "arms_distal": from the group's second level down, "body": every pair)."""
    y, truth = x.copy(), np.zeros(x.shape[:2], bool)
    groups = {g.name: g for g in swap_groups(topology)}
    for kind, start, stop in events:
        if kind == "body":
            pairs = [(topology.index[a], topology.index[b]) for a, b in topology.symmetric]
        else:
            g = groups[kind.split("_")[0]]
            first = 1 if kind.endswith("distal") else 0
            pairs = [g.pairs[i] for i in g.below[first]]
        for a, b in pairs:
            y[start:stop, a], y[start:stop, b] = y[start:stop, b].copy(), y[start:stop, a].copy()
            truth[start:stop, [a, b]] ^= True
    return y, truth


@eqx.filter_jit
def _run(det, a, v, m, topology):
    return det(a, v, m, topology)


def _detect(y: np.ndarray, topology, valid=None, det=None) -> np.ndarray:
    # `_motion`'s elbows bend either way (it is no body), so the facing pass, which reads their
    # anatomy, is off here; `test_facing_*` test it on a body.
    det = ViterbiSwaps(facing_weight=0.0) if det is None else det
    valid = np.ones(y.shape[:2], bool) if valid is None else valid
    out = _run(det, jnp.asarray(np.where(valid[..., None], y, 0.0)), jnp.asarray(valid), jnp.ones(len(y), bool), topology)
    return np.asarray(out.swapped)


@pytest.mark.parametrize("name", PRESETS)
def test_groups_of_every_preset(name):
    topo = skeljax.get_topology(name)
    groups = {g.name: g for g in swap_groups(topo)}
    assert {"arms", "legs"} <= set(groups)
    paired = {j for g in groups.values() for pair in g.pairs for j in pair}
    assert paired == {topo.index[n] for pair in topo.symmetric for n in pair}  # every pair in one group
    for g in groups.values():
        assert g.depth[0] == 0 and g.below[0] == tuple(range(len(g.pairs)))  # the top carries the whole group
    if name == "azure_kinect":
        assert {"EYE", "EAR"} <= set(groups)


@pytest.mark.parametrize("name", PRESETS)
def test_planted_swaps_of_each_kind_are_found_exactly(name):
    topo = skeljax.get_topology(name)
    rng = np.random.default_rng(1)
    x = _motion(topo)
    events = [
        ("arms", 0, 6),  # at the clip's first frame
        ("legs", 15, 22),
        ("arms_distal", 30, 36),
        ("body", 40, 62),
        ("legs", 62, 70),  # back to back with the flip
        ("body", 80, 90),  # to the clip's last frame
    ]
    y, truth = _plant(x, topo, events)
    y = y + rng.normal(0, 0.004, y.shape)
    found = _detect(y, topo)
    assert truth.sum() > 0
    np.testing.assert_array_equal(found, truth)


@pytest.mark.parametrize("name", PRESETS)
def test_swap_free_motion_is_left_alone(name):
    topo = skeljax.get_topology(name)
    x = _motion(topo, seed=3) + np.random.default_rng(2).normal(0, 0.01, (90, topo.n_joints, 3))
    assert not _detect(x, topo).any()


def test_missing_joints_do_not_make_a_swap_cheaper():
    """A limb that the tracker lost (invalid on one side) is not exchanged with its partner."""
    topo = skeljax.get_topology("kinect_v2_21")
    x = _motion(topo, seed=4)
    valid = np.ones(x.shape[:2], bool)
    valid[20:60, [topo.index["WristLeft"], topo.index["HandLeft"]]] = False
    assert not _detect(x, topo, valid).any()


@pytest.mark.parametrize("name", PRESETS)
def test_costs_are_each_state_read_through_its_permutation(name):
    # The costs spread per-bone and per-group terms to the product states by one-hot products;
    # here each state's bone and continuity costs are recomputed by reading the joints through
    # its permutation, one state at a time.
    topology = skeljax.get_topology(name)
    rng = np.random.default_rng(1)
    x = _motion(topology, 6) + 0.03 * rng.normal(size=(6, topology.n_joints, 3))
    valid = rng.random(x.shape[:2]) > 0.15
    lengths = np.linalg.norm(x[0, [c for _, c in topology.bones]] - x[0, [p for p, _ in topology.bones]], axis=-1)
    det = ViterbiSwaps(chirality_weight=0.0, swap_cost=0.0, bone_cap=9.0)  # the geometry cost on (off by default)
    costs = det.costs(jnp.asarray(x), jnp.asarray(valid), jnp.ones(6, bool), topology, jnp.asarray(lengths))
    tab = _tables(topology, det.max_depth)
    mirror = np.arange(topology.n_joints)
    for a, b in topology.symmetric:
        mirror[topology.index[a]], mirror[topology.index[b]] = topology.index[b], topology.index[a]
    xv = np.where(valid[..., None], x, 0.0)
    for s in rng.choice(len(tab.perm), size=min(6, len(tab.perm)), replace=False):
        perm = tab.perm[s]
        bone = np.zeros(6)
        for k, (p, c) in enumerate(topology.bones):
            if perm[p] == p and perm[c] == c and not (tab.perm[:, [p, c]] != [p, c]).any():
                continue  # a bone no state moves carries no cost
            length = np.linalg.norm(xv[:, perm[c]] - xv[:, perm[p]], axis=-1)
            ok = valid[:, p] & valid[:, c] & valid[:, mirror[p]] & valid[:, mirror[c]]
            z2 = np.minimum(((length - lengths[k]) / max(0.1 * lengths[k], 0.02)) ** 2, 9.0)
            bone += np.where(ok, z2, 0.0)
        np.testing.assert_allclose(np.asarray(costs.emission)[:, s], bone, rtol=1e-9, atol=1e-9)
    # Continuity into frame t from state s' (previous) to s: the moved joints' squared steps.
    t = 3
    trans = np.asarray(costs.transition(t))
    for s_prev, s in rng.integers(0, len(tab.perm), size=(6, 2)):
        expected = det.switch_cost * float(tab.changed[s_prev, s])
        for grp in swap_groups(topology):
            for a, b in grp.pairs:
                if not (valid[t, a] & valid[t, b] & valid[t - 1, a] & valid[t - 1, b]):
                    continue
                for j in (a, b):
                    step = xv[t, tab.perm[s][j]] - xv[t - 1, tab.perm[s_prev][j]]
                    expected += min(float(step @ step), 0.3**2) / 0.05**2
        np.testing.assert_allclose(trans[s_prev, s], expected, rtol=1e-9)


@pytest.mark.parametrize("name", PRESETS)
def test_group_factored_step_is_the_step_over_the_whole_transition(name):
    topology = skeljax.get_topology(name)
    rng = np.random.default_rng(3)
    x = _motion(topology, 8) + 0.05 * rng.normal(size=(8, topology.n_joints, 3))
    costs = ViterbiSwaps().costs(jnp.asarray(x), jnp.ones(x.shape[:2], bool), jnp.ones(8, bool), topology)
    n_states = costs.emission.shape[1]
    for t in (1, 4, 7):
        message = jnp.asarray(rng.uniform(0, 30, n_states))
        new, back = costs.push(message, t)
        new_ref, back_ref = viterbi_push(message, costs.transition(t), costs.emission[t])
        np.testing.assert_allclose(new, new_ref, rtol=1e-12, atol=1e-9)
        np.testing.assert_array_equal(back, back_ref)
    # Exact ties go to the lowest previous state, as over the whole matrix.
    flat = eqx.tree_at(lambda c: c.continuity, costs, tuple(jnp.zeros_like(c) for c in costs.continuity))
    flat = eqx.tree_at(lambda c: c.switch_mask, flat, jnp.zeros_like(flat.switch_mask))
    _, back = flat.push(jnp.zeros(n_states), 2)
    np.testing.assert_array_equal(back, viterbi_push(jnp.zeros(n_states), flat.transition(2), flat.emission[2])[1])
    assert int(jnp.max(back)) == 0


def test_swap_counts_and_whole_body_frames():
    topo = skeljax.get_topology("kinect_v2_21")
    _, truth = _plant(_motion(topo), topo, [("arms", 0, 5), ("legs", 10, 13), ("body", 20, 30)])
    assert swap_counts(truth, topo) == {"arms": 5, "legs": 3, "body": 10}


def test_config_part_serialises_and_switches_off(tmp_path):
    config = skeljax.RefineConfig()
    assert isinstance(config.swaps, ViterbiSwaps)
    assert skeljax.RefineConfig.paper().swaps is None
    off = skeljax.RefineConfig(swaps=False)
    assert off.swaps is None and skeljax.RefineConfig.from_dict(off.to_dict()).swaps is None
    tuned = skeljax.RefineConfig(switch_cost=12.0, swap_cost=1.0)
    back = skeljax.RefineConfig.from_json(tuned.to_json())
    assert float(back.swaps.switch_cost) == 12.0 and float(back.swaps.swap_cost) == 1.0
    toml = tmp_path / "c.toml"
    toml.write_text("swaps = false\n")
    assert skeljax.RefineConfig.load(toml).swaps is None
    toml.write_text("[swaps]\nmax_depth = 2\nswitch_cost = 8.0\n")
    loaded = skeljax.RefineConfig.load(toml).swaps
    assert loaded.max_depth == 2 and float(loaded.switch_cost) == 8.0
    with pytest.raises(ValueError, match="swaps"):
        skeljax.RefineConfig.from_dict({"swaps": "yes"})


def test_synth_whole_body_flips_keep_bone_lengths_and_other_streams():
    clean = synth.place_in_camera(synth.demo_motion(seconds=6, seed=2))
    base = dataclasses.replace(synth.SEVERITIES["moderate"], occlusion_rate=0.0)
    plain = synth.corrupt(clean, base, seed=7)
    flips = synth.corrupt(clean, dataclasses.replace(base, body_swap_rate=0.5, limb_swap_rate=0.5), seed=7)
    np.testing.assert_array_equal(plain.outlier, flips.outlier)  # the new streams leave the old ones alone
    np.testing.assert_array_equal(plain.jitter, flips.jitter)
    assert (flips.swap_kind == 3).any() and set(np.unique(flips.swap_kind)) <= {0, 1, 2, 3}
    assert ((flips.swap_kind > 0) == flips.swapped).all()
    flipped = flips.swap_kind[:, clean.topology.index["HipLeft"]] == 3
    undisturbed = flipped & ~flips.outlier.any(1)
    noisy_free = synth.corrupt(clean, dataclasses.replace(base, outlier_rate=0.0), seed=7)
    clean_flips = synth.corrupt(clean, dataclasses.replace(base, outlier_rate=0.0, body_swap_rate=0.5, limb_swap_rate=0.5), seed=7)
    np.testing.assert_allclose(  # a whole-limb or whole-body swap keeps every bone length
        np.sort(clean_flips.clip.bone_length_series(), axis=1), np.sort(noisy_free.clip.bone_length_series(), axis=1),
        atol=0.25,
    )
    assert undisturbed.any()


def test_refine_repairs_a_flip_and_reports_it(tmp_path):
    clean = synth.place_in_camera(synth.demo_motion(seconds=3, seed=5))
    topo = clean.topology
    y, truth = _plant(clean.positions, topo, [("body", 30, 55), ("arms", 70, 78)])
    y = y + np.random.default_rng(0).normal(0, 0.005, y.shape)
    noisy = clean.replace(positions=y)
    r = skeljax.refine(noisy)
    np.testing.assert_array_equal(r.swapped, truth)
    assert r.swap_counts == {"arms": 8, "legs": 0, "body": 25}
    err = np.linalg.norm(r.positions - clean.positions, axis=-1)
    assert err[truth].mean() < 0.02 and err[truth].mean() < 2 * err[~truth].mean()
    # Reported in every output: NPZ key, CSV column, MCAP field and scene colour.
    for ext in ("npz", "csv", "mcap"):
        path = tmp_path / f"out.{ext}"
        skeljax.write(path, [r.clip])
        (back,) = skeljax.read(path)
        np.testing.assert_array_equal(back.swapped, truth, err_msg=ext)
    with np.load(tmp_path / "out.npz") as z:
        assert z["swapped"].dtype == bool
    from skeljax._io.mcap import SWAPPED_COLOR, _scene_json

    scene = _scene_json(0, [("0", r.clip, 40)], raw=False)
    colours = [s["color"] for s in scene["entities"][0]["spheres"]]
    assert colours.count(SWAPPED_COLOR) == int(truth[40].sum())


@pytest.mark.parametrize("return_cost", [0.0, 1.0, 2.5])
def test_online_form_is_the_exact_viterbi_path_of_the_prefix(return_cost):
    # The stream's fixed-lag Viterbi (one forward step per frame, backtrack over the window) gives
    # the window the offline Viterbi path of everything seen so far (same bone lengths), with the
    # switch back home charged at its last frame (`online_return_cost`; 0: the plain prefix path).
    topo = skeljax.get_topology("kinect_v2")
    x = _motion(topo, n_frames=60)
    y, _ = _plant(x, topo, [("arms", 10, 16), ("body", 30, 45), ("legs", 50, 60)])
    y = y + np.random.default_rng(2).normal(0, 0.004, y.shape)
    det, window = ViterbiSwaps(online_return_cost=return_cost), 12
    home = return_cost * float(det.switch_cost) * _tables(topo, det.max_depth).changed[:, 0]
    parents = [p for p, _ in topo.bones]
    children = [c for _, c in topo.bones]
    lengths = jnp.asarray(np.linalg.norm(x[0, children] - x[0, parents], axis=-1))
    valid = np.ones(y.shape[:2], bool)
    carry = det.online_init(topo, window, jnp.float64)
    step = eqx.filter_jit(det.online_step)
    # Offline on the prefix: the whole clip with the frames after it masked (they cost nothing).
    def prefix_costs(m, t):
        c = det.costs(jnp.asarray(y), jnp.asarray(valid), m, topo, lengths)
        return eqx.tree_at(lambda c: c.emission, c, c.emission.at[t].add(jnp.asarray(home)))

    prefix_path = eqx.filter_jit(lambda m, t: viterbi(prefix_costs(m, t)))
    pos, val, mask = np.zeros((window, *y.shape[1:])), np.zeros((window, y.shape[1]), bool), np.zeros(window, bool)
    for t in range(len(y)):
        pos, val, mask = (np.concatenate([a[1:], b[None]]) for a, b in ((pos, y[t]), (val, valid[t]), (mask, np.asarray(True))))
        carry, online = step(carry, jnp.asarray(pos), jnp.asarray(val), jnp.asarray(mask), topo, lengths)
        if t in (5, 20, 37, 59):
            offline = np.asarray(prefix_path(jnp.arange(len(y)) <= t, t))[: t + 1]
            np.testing.assert_array_equal(np.asarray(online.state)[mask], offline[-mask.sum():])
    assert np.asarray(online.swapped)[-10:].any()  # the leg swap at the end is being repaired


def test_real_squats_are_not_swapped(shared_data):
    """On a real Kinect v1 lifting trial (squats, legs close together and mistracked, no swap
    against the markers: `benchmarks/real_gt.py`) the default repair leaves the legs alone; the
    bone-geometry cost it had up to 0.5.10 (`bone_cap = 9`) swapped them for seconds."""
    path = shared_data / "real_gt" / "lifting_kinect_v1" / "kinect" / "3w.csv"
    if not path.exists():
        pytest.skip(f"{path} not found")
    clip = skeljax.read(path)[0]
    x = np.asarray(clip.positions, float)
    default = _detect(x, clip.topology)
    geometry = _detect(x, clip.topology, det=ViterbiSwaps(bone_cap=9.0))
    assert default.mean() < 0.002
    assert geometry.mean() > 0.02  # (8.7 %) the test tells the two apart


def _mirror(topology) -> np.ndarray:
    m = np.arange(topology.n_joints)
    for a, b in topology.symmetric:
        m[topology.index[a]], m[topology.index[b]] = topology.index[b], topology.index[a]
    return m


def test_facing_mirrors_a_turned_away_stretch_whole_and_only_it():
    """A tracker reading a person turned away mirrors the whole body for seconds without a jump
    (docs/swaps.md, "Turned away"): here the labels of frames 100–189 of a body's motion are
    exchanged and the stretch's edges made continuous by fading the motion through the mirror
    reading (so continuity alone sees nothing). The facing pass finds the stretch from the
    elbows' chirality; in a left-handed coordinate system (x negated) just the same; and a clip
    that is not mirrored is left alone."""
    clip = synth.demo_motion(10.0)
    topo = clip.topology
    x = np.asarray(clip.positions, float)
    y = x.copy()
    y[100:190] = x[100:190][:, _mirror(topo)]
    # fade into and out of the mirror reading over 8 frames at each edge: no jump to see
    for k, w in enumerate(np.linspace(0, 1, 10)[1:-1]):
        y[92 + k] = (1 - w) * x[92 + k] + w * x[92 + k][_mirror(topo)]
        y[197 - k] = (1 - w) * x[197 - k] + w * x[197 - k][_mirror(topo)]
    truth = np.zeros(len(y), bool)
    truth[100:190] = True
    body = _tables(topo, 3).body
    for sign in (1.0, -1.0):
        z = y * np.array([sign, 1.0, 1.0])
        out = _run(ViterbiSwaps(), jnp.asarray(z), jnp.ones(z.shape[:2], bool), jnp.ones(len(z), bool), topo)
        state = np.asarray(out.state)
        mirrored = state == body
        # the fades are half-mirrored: either reading is fine there, nowhere else
        core = np.r_[0:92, 100:190, 198:len(y)]
        np.testing.assert_array_equal(mirrored[core], truth[core])
        off = _run(ViterbiSwaps(facing_weight=0.0), jnp.asarray(z), jnp.ones(z.shape[:2], bool), jnp.ones(len(z), bool), topo)
        assert not np.asarray(off.swapped)[core][truth[core]].any()  # continuity alone does not see it
        clean = _run(ViterbiSwaps(), jnp.asarray(x * np.array([sign, 1.0, 1.0])), jnp.ones(x.shape[:2], bool),
                     jnp.ones(len(x), bool), topo)
        assert not np.asarray(clean.swapped).any()


def test_facing_ignores_padding():
    """The facing decision of a clip padded with frames (a batch's bucket) is the unpadded one."""
    clip = synth.demo_motion(6.0)
    topo = clip.topology
    x = np.asarray(clip.positions, float)
    y = x.copy()
    y[60:120] = x[60:120][:, _mirror(topo)]
    for k, w in enumerate(np.linspace(0, 1, 10)[1:-1]):  # no jump at the edges, as in the test above
        y[52 + k] = (1 - w) * x[52 + k] + w * x[52 + k][_mirror(topo)]
        y[127 - k] = (1 - w) * x[127 - k] + w * x[127 - k][_mirror(topo)]
    n = len(y)
    alone = _run(ViterbiSwaps(), jnp.asarray(y), jnp.ones(y.shape[:2], bool), jnp.ones(n, bool), topo)
    pad = np.concatenate([y, np.repeat(y[-1:][:, _mirror(topo)], 70, axis=0)])
    mask = np.arange(len(pad)) < n
    padded = _run(ViterbiSwaps(), jnp.asarray(pad), jnp.asarray(np.broadcast_to(mask[:, None], pad.shape[:2])),
                  jnp.asarray(mask), topo)
    np.testing.assert_array_equal(np.asarray(padded.state)[:n], np.asarray(alone.state))
    assert (np.asarray(alone.state)[60:120] == _tables(topo, 3).body).all()


def test_facing_takes_no_evidence_from_elbows_that_contradict_each_other():
    """One arm's hand reported at the hip (a tracking failure, `synth`'s snap) bends that elbow
    any way. Where the other elbow bends the right way the two contradict each other and carry no
    facing evidence: their sum (the evidence up to 0.5.14) points the wrong way on such frames,
    and none of them is mirrored. Where the other arm is straight, an elbow whose wrist is at its
    own hip carries none (`facing_hip_radius`). A mirror flips both elbows and is still found."""
    clip = synth.place_in_camera(synth.demo_motion(12.0, seed=3))
    topo = clip.topology
    quiet = synth.NoiseModel(jitter_sigma=0.0, breathing_sigma=0.0, breathing_mean=0.0, outlier_rate=0.0,
                             swap_rate=0.0, occlusion_rate=0.0, snap_rate=0.4, failure_frames=(40, 60))
    cor = synth.corrupt(clip, quiet, seed=8)  # 0.5.14 mirrored 49 of its frames (lab/facing_rules.py)
    y = np.asarray(cor.clip.positions, float)
    ones = jnp.ones(y.shape[:2], bool), jnp.ones(len(y), bool)
    c = np.array(elbow_chirality(jnp.asarray(y), ones[0], topo))
    assert c.shape == (len(y), 2)
    c *= np.sign(c.sum())  # the clip's convention
    margin = float(ViterbiSwaps().facing_margin)
    contradicting = (c.max(1) > margin) & (c.min(1) < -margin) & (c.sum(1) < -margin)
    assert contradicting.sum() > 10 and (cor.failure_kind == 2).any(1)[contradicting].all()
    body = _tables(topo, 3).body
    state = np.asarray(_run(ViterbiSwaps(facing_hip_radius=0.0), jnp.asarray(y), *ones, topo).state)
    assert not (state[contradicting] == body).any()
    # With the other arm straight there is nothing to contradict: the hand at the hip gives it away.
    assert (state == body).sum() > 10
    assert not (np.asarray(_run(ViterbiSwaps(), jnp.asarray(y), *ones, topo).state) == body).any()
    mirrored = np.where(np.arange(len(y))[:, None, None] >= 200, y[:, _mirror(topo)], y)
    found = np.asarray(_run(ViterbiSwaps(), jnp.asarray(mirrored), *ones, topo).state) == body
    assert found[200:].mean() > 0.9 and not found[:150].any()
