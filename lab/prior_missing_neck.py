"""The learned prior on a clip that lacks one of its joints (the Kinect v1 case: no Neck).

Infill error of the packaged model (network only, no solve) on hidden joint-frames of the held-out
Bandai Namco clips (`../shared/data/mocap_extra`, every fourth segment, clean Kinect v2 positions,
`failure_mask` with 4 events, 3 masks per segment, seed 0; the Neck itself never hidden nor scored),
with the Neck trusted, absent from every frame (mask 0: how a Kinect v1 clip would go in), or
replaced by the midpoint of SpineShoulder and Head (trusted where both are: `_prior.proxy_joints`).
Run: `python lab/prior_missing_neck.py` (about a minute on 2 cores). Numbers: docs/learned_prior.md.
"""
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from accuracy import DEFAULT_DATA, load_segments
from skeljax._prior import get_motion_prior, infill, failure_mask, stretch_lengths
prior = get_motion_prior()
J = prior.joints; neck, ss, head = J.index("Neck"), J.index("SpineShoulder"), J.index("Head")
segs = load_segments(DEFAULT_DATA, False, "mocap_extra")[::4]
run = jax.jit(lambda x, m: infill(prior, x, m))
# the Neck's fraction along SpineShoulder->Head in the clean data
fr = []
for seg in segs:
    x = np.asarray(seg.clean.positions)
    d = x[:, head] - x[:, ss]; fr.append(np.sum((x[:, neck] - x[:, ss]) * d, -1) / np.sum(d * d, -1))
out = [f"Neck fraction along SpineShoulder->Head (clean data): {np.mean(np.concatenate(fr)):.3f}", ""]
rng = np.random.default_rng(0)
keys = ("trusted", "absent", "proxy0.5")
acc = {k: [0.0, 0] for k in keys}; acc45 = {k: [0.0, 0] for k in keys}
for seg in segs:
    x = np.asarray(seg.clean.positions)[:, :21]
    for rep in range(3):
        hidden, *_ = failure_mask(rng, x.shape[0], J, events=4.0)
        hidden[:, neck] = False
        L = np.asarray(stretch_lengths(jnp.asarray(~hidden)))
        sel = hidden.copy()
        no_neck = (~hidden) & (np.arange(21) != neck)[None]
        xp = x.copy(); xp[:, neck] = 0.5 * (x[:, ss] + x[:, head])
        proxy_m = no_neck.copy(); proxy_m[:, neck] = (~hidden[:, ss]) & (~hidden[:, head])
        for k, xx, m in (("trusted", x, ~hidden), ("absent", x, no_neck), ("proxy0.5", xp, proxy_m)):
            q, _ = run(jnp.asarray(xx), jnp.asarray(m))
            e = np.linalg.norm(np.asarray(q) - x, axis=-1)
            acc[k][0] += e[sel].sum(); acc[k][1] += sel.sum()
            s45 = sel & (L >= 45); acc45[k][0] += e[s45].sum(); acc45[k][1] += s45.sum()
out += ["| Neck input | hidden joint-frames mm | in stretches >= 45 frames mm |", "|---|---:|---:|"]
for k in keys:
    out.append(f"| {k} | {1e3*acc[k][0]/acc[k][1]:.1f} (n = {acc[k][1]}) | {1e3*acc45[k][0]/max(acc45[k][1],1):.1f} (n = {acc45[k][1]}) |")
text = "# The learned prior without the Neck\n\n`python lab/prior_missing_neck.py`\n\n" + "\n".join(out) + "\n"
print(text)
(Path(__file__).resolve().parent / "results" / "prior_missing_neck.md").write_text(text)
