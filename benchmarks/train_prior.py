"""Train the packaged learned motion prior (`skeljax/_data/motion_prior_kinect_v2_21.npz`).

`python -m benchmarks.train_prior [--data DIR] [--steps N] [--out PATH]` reproduces the shipped
weights (fixed seeds; about 5 min on 2 shared CPU cores) from the data in docs/learned_prior.md (the
data card): CMU Graphics Lab motion capture, the BVH files of subjects 1, 2, 3, 5, 6 and 7 of
`DragonForgedTheArtist/IClone-CMU-Mocap` at commit 79529f962ade3274163af53cd92179cee2ed9407
(`All_BVH/subjects/<subject>/*.bvh`, copied flat into `DIR`: the 60 files docs/learned_prior.md
lists; `001_01.bvh` is skipped if present: it is the accuracy benchmark's CMU clip). Those
files are retargeted onto Reallusion's CC rig (`CC_Base_*` nodes, centimetres, 60 Hz);
`cc_mapping` puts them onto the Kinect v2 skeleton.

**Split**: by clip, trials whose number is a multiple of 5 are validation (never trained on;
its loss picks the stopping step), the rest training. Writes the weights, and `benchmarks/results/train_prior.json`
(history, validation infill error by stretch length against linear interpolation).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

DEFAULT_DATA = Path("/work/prior_data/iclone")
SOURCE = {"repository": "DragonForgedTheArtist/IClone-CMU-Mocap", "commit": "79529f962ade3274163af53cd92179cee2ed9407",
          "path": "All_BVH/subjects/{001,002,003,005,006,007}/*.bvh (001_01 left out)", "licence": "CMU Graphics Lab Motion Capture Database terms (free for research and commercial use)"}
SEED = 0
STEPS = 4000
CHANNELS = 48
BATCH = 16
WINDOW = 128


def cc_mapping():
    from skeljax._io.bvh import HAND_DISTANCE, Site

    m = {"SpineBase": "CC_Base_Pelvis", "SpineMid": "CC_Base_Spine01", "SpineShoulder": "CC_Base_NeckTwist01",
         "Neck": "CC_Base_NeckTwist02", "Head": Site("CC_Base_NeckTwist02", toward="CC_Base_Head", fraction=2.0)}
    for s, k in (("Left", "L"), ("Right", "R")):
        m.update({f"Shoulder{s}": f"CC_Base_{k}_Upperarm", f"Elbow{s}": f"CC_Base_{k}_Forearm",
                  f"Wrist{s}": f"CC_Base_{k}_Hand",
                  f"Hand{s}": Site(f"CC_Base_{k}_Hand", toward=f"CC_Base_{k}_Mid1", distance=HAND_DISTANCE),
                  f"Hip{s}": f"CC_Base_{k}_Thigh", f"Knee{s}": f"CC_Base_{k}_Calf", f"Ankle{s}": f"CC_Base_{k}_Foot",
                  f"Foot{s}": f"CC_Base_{k}_ToeBase"})
    return m


def load(data: Path):
    from skeljax import synth
    from skeljax._io.bvh import read_bvh

    train, val, names = [], [], {"train": [], "validation": []}
    for path in sorted(data.glob("*.bvh")):
        subject, trial = (int(p) for p in path.stem.split("_"))
        if (subject, trial) == (1, 1):
            continue  # 01_01 is the accuracy benchmark's clip
        clip = synth.resample(read_bvh(path, "kinect_v2_21", mapping=cc_mapping()), 30.0)
        part = "validation" if trial % 5 == 0 else "train"
        (val if part == "validation" else train).append(clip)
        names[part].append(path.stem)
    return train, val, names


def linear_fill(x: np.ndarray, trusted: np.ndarray) -> np.ndarray:
    """Per joint, linear interpolation of the trusted frames (held at the ends)."""
    out = x.copy()
    t = np.arange(x.shape[0])
    for j in range(x.shape[1]):
        ok = trusted[:, j] > 0
        if ok.sum() == 0:
            continue
        for c in range(3):
            out[:, j, c] = np.interp(t, t[ok], x[ok, j, c])
    return out


def evaluate(prior, val, seed: int = 7, batches: int = 8, batch: int = 32) -> dict:
    """Infill error (mm) on hidden joint-frames of validation windows, by stretch length, against
    linear interpolation from the (noisy) trusted neighbours."""
    import jax

    from skeljax import synth
    from skeljax._prior import infill, sample_batch

    rng = np.random.default_rng(seed)
    run = jax.jit(lambda x, m: infill(prior, x, m)[0])
    errs = {"net": [], "linear": [], "length": []}
    for _ in range(batches):
        x, m, y, w = sample_batch(rng, val, batch, prior.joints, mirror=False)
        for b in range(batch):
            hidden = m[b] == 0
            if not hidden.any():
                continue
            pred = np.asarray(run(x[b], m[b]))
            lin = linear_fill(x[b], m[b])
            errs["net"].append(np.linalg.norm(pred - y[b], axis=-1)[hidden])
            errs["linear"].append(np.linalg.norm(lin - y[b], axis=-1)[hidden])
            errs["length"].append(synth.run_lengths(hidden)[hidden])
    net, lin, length = (np.concatenate(errs[k]) for k in ("net", "linear", "length"))
    out = {}
    for label, lo, hi in (("1-4", 1, 4), ("5-15", 5, 15), ("16-60", 16, 60), (">60", 61, 10**9), ("all", 1, 10**9)):
        sel = (length >= lo) & (length <= hi)
        if sel.any():
            out[label] = {"joint_frames": int(sel.sum()), "net_mm": float(1000 * net[sel].mean()),
                          "linear_mm": float(1000 * lin[sel].mean())}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--steps", type=int, default=STEPS)
    ap.add_argument("--channels", type=int, default=CHANNELS)
    ap.add_argument("--batch", type=int, default=BATCH)
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "skeljax/_data/motion_prior_kinect_v2_21.npz")
    ap.add_argument("--results", type=Path, default=Path(__file__).resolve().parent / "results/train_prior.json")
    args = ap.parse_args(argv)

    from skeljax._prior import prepare_training_data, train_motion_prior

    t0 = time.time()
    train, val, names = load(args.data)
    window = WINDOW
    tr = prepare_training_data(train, window, placements=3, seed=SEED)
    va = prepare_training_data(val, window, placements=1, seed=SEED + 100)
    frames = {"train": int(sum(c.n_frames for c in train)), "validation": int(sum(c.n_frames for c in val))}
    print(f"clips train {len(train)} ({frames['train']} frames at 30 Hz), validation {len(val)} "
          f"({frames['validation']} frames); windows {tr.clean.shape[0]} / {va.clean.shape[0]}", flush=True)
    record = {"source": SOURCE, "clips": names, "frames_30hz": frames, "steps": args.steps, "seed": SEED,
              "batch": args.batch, "channels": args.channels}
    prior, history = train_motion_prior(tr, steps=args.steps, batch=args.batch, seed=SEED, window=window,
                                        channels=args.channels, validation=va,
                                        log=lambda s: print(s, flush=True), log_every=250, training=record)
    seconds = time.time() - t0
    prior.save(args.out)
    ev = evaluate(prior, va)
    print(json.dumps(ev, indent=1))
    args.results.write_text(json.dumps({**record, "seconds": seconds, "history": history, "validation_infill": ev,
                                        "command": " ".join(["python -m benchmarks.train_prior", *(argv or sys.argv[1:])])},
                                       indent=1) + "\n")
    print(f"wrote {args.out} ({args.out.stat().st_size / 1e6:.2f} MB) in {seconds:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
