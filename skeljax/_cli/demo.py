"""`skeljax demo`: the built-in synthetic recording, refined and compared with its ground truth."""

from __future__ import annotations

import time
from pathlib import Path

from ._common import EXIT_OK


def run(args) -> int:
    import numpy as np

    from .. import synth, write
    from .._config import RefineConfig
    from .._metrics import bone_length_cv, mean_joint_error
    from .._provenance import write_refined
    from .._refine import refine

    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    clean, corrupted = synth.kinect_like_demo(seed=args.seed, severity=args.severity, seconds=args.seconds)
    noisy = corrupted.clip
    print(f"demo: {noisy.n_frames} frames of built-in motion at {noisy.fps:g} fps seen by a virtual Kinect, "
          f"{args.severity} Kinect-like corruption (seed {args.seed})")
    default = RefineConfig()
    rows = []
    for name, config in (("skeljax default", default), ("skeljax paper preset", RefineConfig.paper())):
        r = refine(noisy, config)
        rows.append((name, r))
    print(f"\n{'':<22} {'mean joint error':>17} {'bone-length CV':>15} {'steps':>6} {'time':>7}")
    cv = np.nanmean(bone_length_cv(noisy.positions, noisy.topology))
    print(f"{'raw input':<22} {mean_joint_error(noisy.positions, clean.positions) * 1000:>14.1f} mm {cv:>15.2%}")
    for name, r in rows:
        e = mean_joint_error(r.positions, clean.positions) * 1000
        cv = np.nanmean(bone_length_cv(r.positions, noisy.topology))
        print(f"{name:<22} {e:>14.1f} mm {cv:>15.2%} {r.steps:>6} {r.seconds:>6.2f}s")
    refined = rows[0][1]  # the default configuration's; written with its provenance, as `refine`
    write_refined(out / "demo.npz", [refined], default)
    write(out / "demo_raw.npz", noisy)
    write(out / "demo_clean.npz", clean)  # the ground truth: `skeljax search demo_raw.npz --reference demo_clean.npz`
    write_refined(out / "demo.mcap", [refined], default, raw=[noisy])
    try:
        from .. import plot

        plot.demo_figure(clean, noisy, refined, out / "demo.png")
        png = ", demo.png"
    except ImportError:
        png = ""
    print(f"\nwrote {out}/demo.npz, demo_raw.npz, demo_clean.npz (ground truth), demo.mcap (open in Foxglove)"
          f"{png} in {time.perf_counter() - start:.1f} s")
    print(f"try: skeljax search {out}/demo_raw.npz --reference {out}/demo_clean.npz   (and without --reference)")
    return EXIT_OK


def register_parser(sub) -> None:
    p = sub.add_parser("demo", help="refine a built-in synthetic Kinect recording and compare with ground truth")
    p.add_argument("-o", "--output", default="skeljax_demo", help="output folder (default ./skeljax_demo)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--severity", choices=("mild", "moderate", "severe"), default="moderate")
    p.add_argument("--seconds", type=float, default=10.0, help="length of the built-in motion (default 10 s)")
    p.set_defaults(func=run)
