"""Where the online result (`skeljax.Stream`, delay 3) loses against the offline one: oracle runs.

On `benchmarks/accuracy.py`'s ground-truth segments, corruption and seeds (float64), beside the
offline default (`refine`, whole segment), each a variant of the online default:

- `nofill`: the offline default without the repetition fill (`RefineConfig.fill`), which a
  stream leaves out (its search needs the whole clip);
- `d3`: the online default; `d10`: delay 10;
- `ref`: the online default given the offline result's reference lengths (the running sums
  replaced by them, so the running estimate stays there: an oracle);
- `prior`: meant as the swap repair's Viterbi started from the unswapped state, but VOID as
  written: the first frame's transition from the (padding) frame before it is free, so the
  minimum over the previous states drops a cost put in the initial message (the runs gave the
  default's numbers to the last digit);
- `priorref`: `prior` and `ref` (so: `ref`);
- `noswap`: the online default without the swap repair (`RefineConfig.swaps=None` in the stream);
- `ret0`: the swap repair's online decision without the return charge
  (`ViterbiSwaps(online_return_cost=0)`: the prefix's plain best path, the default before
  2026-12-17);
- `hist`: `StreamOptions(length_bins=160)` (eq. 1–5 over every frame so far from a running
  length histogram; the default since 2026-12-16); `bins0`: `length_bins=0` (the eq. 3 running
  mean, the default before; the `d3` rows of the runs before that change).

Per variant the mean per-joint error (mm), its ratio to offline, and the same over the first 30
frames of every segment and over the rest.

Per segment, too, the ratio online / offline of each variant (`per-seg`).

Run: `python lab/stream_diagnosis.py [N_SEGMENTS (0: the quick set; 9: nine, evenly spaced)]
[SEVERITIES,...] [VARIANTS,...] [DATA (mocap: the benchmark clips; mocap_extra: held out)]`, e.g.
`python lab/stream_diagnosis.py 9 moderate,severe nofill,d3,ref,d10`.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import dataclasses
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "benchmarks"))  # the benchmarks' shared helpers (lab/ sits beside benchmarks/)

import accuracy as acc  # sets jax_enable_x64
import jax.numpy as jnp
import numpy as np

import skeljax
from skeljax import synth
from skeljax._swaps import _tables


def run_stream(noisy, config, options, reference=None, prior=False) -> np.ndarray:
    """The online result `[frames, joints, 3]`; `reference`: lengths to hold (oracle); `prior`:
    start the swap Viterbi from the unswapped state."""
    stream = skeljax.Stream(noisy.topology, config, options, fps=noisy.fps)
    if prior:
        tab = _tables(noisy.topology, config.swaps.max_depth)
        sw = stream._state.swaps
        start = (config.swaps.switch_cost * jnp.asarray(tab.changed[0])).astype(sw.message.dtype)
        stream._state = dataclasses.replace(stream._state, swaps=dataclasses.replace(sw, message=start))
    frames = []
    for k in range(noisy.n_frames):
        if reference is not None:
            s = stream._state
            ref = jnp.asarray(reference, s.reference.dtype)
            stream._state = dataclasses.replace(
                s, reference=ref, seen=jnp.asarray(10**6, jnp.int32), length_num=ref * 1e12,
                length_den=jnp.full_like(s.length_den, 1e12),
            )
        frames += stream.push(noisy.positions[k], noisy.states[k], noisy.times[k])
    frames += stream.flush()
    return np.stack([f.positions for f in frames])


def main(argv: list[str]) -> None:
    n_segments = int(argv[0]) if argv else 0
    severities = argv[1].split(",") if len(argv) > 1 else ["moderate", "severe"]
    which = argv[2].split(",") if len(argv) > 2 else ["nofill", "d3", "ref", "d10"]
    data = argv[3] if len(argv) > 3 else "mocap"
    segments = acc.load_segments(HERE.parents[1] / "shared" / "data", n_segments == 0, which=data)
    if n_segments > 0:
        segments = segments[:: max(1, len(segments) // n_segments)][:n_segments]
    print(len(segments), data, "segments", sum(s.clean.n_frames for s in segments), "frames", flush=True)
    base = skeljax.RefineConfig()
    nofill = dataclasses.replace(base, fill=None)
    options = skeljax.StreamOptions()
    for severity in severities:
        s_idx = list(synth.SEVERITIES).index(severity)
        rows: dict[str, list[np.ndarray]] = {}
        for i, seg in enumerate(segments):
            cor = synth.corrupt(seg.clean, severity, 1000 * s_idx + i)
            noisy, clean = cor.clip, seg.clean.positions

            def add(label, estimate, rows=rows, clean=clean):
                rows.setdefault(label, []).append(np.linalg.norm(estimate - clean, axis=-1))

            add("raw", noisy.positions)
            offline = acc.refine_padded(noisy, base)
            add("offline", offline.positions)
            ref = np.asarray(offline.reference_lengths)
            if "nofill" in which:
                add("offline nofill", acc.refine_padded(noisy, nofill).positions)
            if "d3" in which:
                add("online d3", run_stream(noisy, base, options))
            if "ref" in which:
                add("online d3 offline-ref", run_stream(noisy, base, options, reference=ref))
            if "prior" in which:
                add("online d3 start prior", run_stream(noisy, base, options, prior=True))
            if "priorref" in which:
                add("online d3 prior+offref", run_stream(noisy, base, options, reference=ref, prior=True))
            if "noswap" in which:
                add("online d3 no swap repair", run_stream(noisy, dataclasses.replace(base, swaps=None), options))
            if "ret0" in which:
                plain = dataclasses.replace(base, swaps=dataclasses.replace(base.swaps, online_return_cost=0.0))
                add("online d3 return cost 0", run_stream(noisy, plain, options))
            if "hist" in which:
                add("online d3 length_bins=160", run_stream(noisy, base, skeljax.StreamOptions(length_bins=160)))
            if "bins0" in which:
                add("online d3 length_bins=0", run_stream(noisy, base, skeljax.StreamOptions(length_bins=0)))
            if "d10" in which:
                add("online d10", run_stream(noisy, base, skeljax.StreamOptions(delay=10)))
        off = np.nanmean(np.concatenate([e.ravel() for e in rows["offline"]]))
        off_late = np.nanmean(np.concatenate([e[30:].ravel() for e in rows["offline"]]))
        for label, errors in rows.items():
            m = np.nanmean(np.concatenate([e.ravel() for e in errors]))
            early = np.nanmean(np.concatenate([e[:30].ravel() for e in errors]))
            late = np.nanmean(np.concatenate([e[30:].ravel() for e in errors]))
            per = " ".join(f"{np.nanmean(e) / np.nanmean(o):.2f}" for e, o in zip(errors, rows["offline"], strict=True))
            print(f"{severity:9s} {label:26s} {1e3 * m:8.2f} mm /off {m / off:.3f} | first30 {1e3 * early:7.2f} "
                  f"| after30 {1e3 * late:7.2f} /off {late / off_late:.3f} | per-seg {per}", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
