"""Does one arm's tracking failure fool the swap repair's facing pass, and would a stricter
evidence rule keep its real gain?

The facing pass of 0.5.14 summed the elbows' chirality. A hand reported at the hip (`synth`'s
snap) bends that elbow any way, so a sum can point the wrong way while the body faces the camera.
Three rules for the per-frame evidence, swapped in for `skeljax._swaps.elbow_chirality` (as one
column, so that `facing`'s own rule sees nothing to contradict):

- `sum`: 0.5.14's, `c_L + c_R`;
- `agree`: the sum, but 0 where the two elbows contradict each other beyond `facing_margin`
  (a mirror flips both; one failing arm bends one): the default since 0.5.15;
- `both`: `2 · sign · min(|c_L|, |c_R|)` where both have the same sign, else 0 (both elbows must
  show it);
- `agree-hip`: `agree`, and no evidence from an elbow whose wrist is within 0.15 m of its own
  hip (where a tracker puts a hand it lost).

Measured: (a) the motion-capture segment where `kinect_error_model.py`'s `failures` column found
the pass harmful (bandai punch, `synth.FAILURES`, seed 7202: MPJPE over the 12 scored joints), (b)
`demo_motion` (12 s, seed 3) with snaps only (0.4 per second, 40–60 frames; corruption seeds
0–11): frames mirrored whole; (c) the real lifting pairs (`benchmarks/real_gt.py`'s targets):
MPJPE per trial.

Run: `python lab/facing_rules.py [--rules sum agree both]` → `lab/results/facing_rules.md/.json`
(each rule in its own process: the pass is compiled into the refine).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
HERE = Path(__file__).resolve().parent


def _rule(name: str):
    import jax.numpy as jnp

    from skeljax._anatomy import body_layout
    from skeljax._trust import sum_squares

    def chirality(positions, valid, topology, hip_radius=0.0):  # its own rule instead of hip_radius
        lay = body_layout(topology)
        if lay.shoulders is None:
            return jnp.zeros((positions.shape[0], 1), positions.dtype)
        left, right = lay.shoulders
        r = positions[:, right] - positions[:, left]
        cs = []
        for (p, j, d, _), side in zip(lay.hinges, lay.hinge_side):
            if side < 0:
                continue
            u, f = positions[:, j] - positions[:, p], positions[:, d] - positions[:, j]
            norm = jnp.sqrt(sum_squares(u) * sum_squares(f) * sum_squares(r) + 1e-18)
            ok = valid[:, p] & valid[:, j] & valid[:, d] & valid[:, left] & valid[:, right]
            if name == "agree-hip" and lay.hips is not None:  # a wrist at its hip: where a lost hand is put
                hip = lay.hips[0] if p == left else lay.hips[1]
                ok = ok & (jnp.sqrt(sum_squares(positions[:, d] - positions[:, hip])) > 0.15)
            cs.append(jnp.where(ok, jnp.sum(jnp.cross(u, f) * r, -1) / norm, 0.0))
        a, b = cs
        if name == "sum":
            c = a + b
        elif name in ("agree", "agree-hip"):
            m = 0.25  # ViterbiSwaps().facing_margin
            c = jnp.where((a * b < 0) & (jnp.minimum(jnp.abs(a), jnp.abs(b)) > m), 0.0, a + b)
        elif name == "both":
            c = jnp.where(a * b > 0, 2 * jnp.sign(a) * jnp.minimum(jnp.abs(a), jnp.abs(b)), 0.0)
        else:
            raise ValueError(name)
        return c[:, None]

    return chirality


def measure(rule: str) -> dict:
    sys.path.insert(0, str(HERE.parent / "benchmarks"))
    sys.path.insert(0, str(HERE))
    import numpy as np

    import skeljax._swaps as swaps

    swaps.elbow_chirality = _rule(rule)
    import accuracy
    import equinox as eqx
    import facing_switch
    import jax.numpy as jnp
    import kinect_error_model
    import real_gt

    import skeljax
    from skeljax import synth

    out = {}
    seg = accuracy.load_segments(accuracy.DEFAULT_DATA, False, "mocap")[2]
    clean = kinect_error_model.to_kinect_v1(seg.clean)
    cor = synth.corrupt(clean, "failures", seed=7202)
    r = accuracy.refine_padded(cor.clip, skeljax.RefineConfig())
    e = np.linalg.norm(np.asarray(r.positions) - np.asarray(clean.positions), axis=-1)[:, kinect_error_model.KIDX]
    raw = np.linalg.norm(np.asarray(cor.clip.positions) - np.asarray(clean.positions), axis=-1)[:, kinect_error_model.KIDX]
    out["segment"] = {"name": seg.name, "raw_mm": 1e3 * float(raw.mean()), "mm": 1e3 * float(e.mean())}
    demo = synth.place_in_camera(synth.demo_motion(12.0, seed=3))
    topo = demo.topology
    quiet = synth.NoiseModel(jitter_sigma=0.0, breathing_sigma=0.0, breathing_mean=0.0, outlier_rate=0.0,
                             swap_rate=0.0, occlusion_rate=0.0, snap_rate=0.4, failure_frames=(40, 60))
    body = int(swaps._tables(topo, 3).body)
    run = eqx.filter_jit(lambda d, a, v, m: d(a, v, m, topo))
    mirrored = []
    for seed in range(12):
        y = jnp.asarray(np.asarray(synth.corrupt(demo, quiet, seed=seed).clip.positions, float))
        state = run(swaps.ViterbiSwaps(), y, jnp.ones(y.shape[:2], bool), jnp.ones(len(y), bool)).state
        mirrored.append(int((np.asarray(state) == body).sum()))
    out["snap_mirrored_frames"] = mirrored
    out["real_mm"] = {}
    for t in facing_switch.load([]):
        res = skeljax.refine(t.clip)
        out["real_mm"][t.name] = real_gt._mean_mm(t.errors(np.asarray(res.positions, float)[:, t.kinect_index]))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rules", nargs="*", default=["sum", "agree", "both", "agree-hip"])
    p.add_argument("--one", default=None, help=argparse.SUPPRESS)  # child process: one rule, JSON on stdout
    p.add_argument("--out", type=Path, default=HERE / "results")
    a = p.parse_args(argv)
    sys.path.insert(0, str(HERE.parent / "benchmarks"))
    from accuracy import write_results

    if a.one:
        print(json.dumps(measure(a.one)))
        return 0
    table = {}
    for rule in a.rules:
        # The program store keys programs by skeljax's sources, which the swapped rule leaves as
        # they are: it would serve the default's program. JAX's own cache keys the program itself.
        env = dict(os.environ, SKELJAX_PROGRAM_CACHE="off")
        text = subprocess.run([sys.executable, __file__, "--one", rule], check=True, capture_output=True,
                              text=True, env=env).stdout
        table[rule] = json.loads(text.strip().splitlines()[-1])
        print(rule, table[rule], flush=True)
    trials = list(next(iter(table.values()))["real_mm"])
    seg = next(iter(table.values()))["segment"]
    lines = [f"Segment: {seg['name']} with `synth.FAILURES` (seed 7202), raw {seg['raw_mm']:.1f} mm. "
             "Snaps: frames mirrored whole on `demo_motion` with snaps only, corruption seeds 0–11. "
             "Real: MPJPE (mm) per lifting trial, `benchmarks/real_gt.py`'s targets.", "",
             "| rule | segment mm | snap clips: frames mirrored | " + " | ".join(trials) + " |",
             "|---|---:|---|" + "---:|" * len(trials)]
    for rule, r in table.items():
        lines.append(f"| {rule} | {r['segment']['mm']:.1f} | {', '.join(map(str, r['snap_mirrored_frames']))} | "
                     + " | ".join(f"{r['real_mm'][t]:.1f}" for t in trials) + " |")
    command = f"`python lab/facing_rules.py {' '.join(argv or sys.argv[1:])}`"
    write_results(a.out, "facing_rules", command + "\n\n" + "\n".join(lines) + "\n", table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
