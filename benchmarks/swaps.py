"""Left/right swaps and whole-body flips: detection, repair and its cost on swap-free clips.

**Ground truth.** Every `.bvh` clip under `../shared/data/<set>` (`mocap`: the 8 clips the other
benchmarks use, the development set of the swap repair; `mocap_extra`: 40 more Bandai Namco clips,
held out — the detector's parameters were not tuned on them) on the 21-joint Kinect v2 skeleton,
30 Hz, placed 2.5 m in front of a virtual Kinect (yaw cycling 0°, +30°, −30°), cut into segments of
at most 300 frames (at least 60).

**Corruption.** `synth.corrupt` with the moderate Kinect-like noise plus swaps, all reported
tracked (`SWAPPY`): arms or legs from the elbow/knee down (`swap_rate` 0.05/s, 2–8 frames), whole
arms or legs from the shoulder/hip down (`limb_swap_rate` 0.15/s, 3–10 frames, bone lengths kept),
whole-body flips (`body_swap_rate` 0.05/s, 10–40 frames). Swap-free clips: the mild, moderate and
severe presets with every swap rate 0. Seeds `10 000 · set + 100 · kind + segment`.

**Methods.** `RefineConfig()` (swap repair on, the default) and `RefineConfig(swaps=None)` (off),
on the same corrupted clips.

**Metrics** (pooled over segments; joint-frames of joints with a mirror partner):

- detection precision and recall per kind (arm, leg, whole body) at the joint-frame level:
  `Refined.swapped` against `Corrupted.swapped`; a flagged joint-frame that is not swapped counts
  against the kind of its group (arm or leg joints), or against "body" where every group top was
  flagged in that frame;
- repaired: share of the swapped joint-frames whose refined position is closer to the true joint
  than to the true mirror partner (the ground-truth mirror test); per kind;
- false flips: share of the other (swap-free) joint-frames that end closer to the mirror partner;
- error (mm) on swapped joint-frames and on clean ones (no gross error), and their ratio;
- swap-free clips: mean per-joint error with the repair on / off (ratio; goal ≤ 1 % change).

Run: `python benchmarks/swaps.py [--quick] [--sets mocap mocap_extra] [--data ../shared/data]
[--out benchmarks/results]`; writes `swaps.json` and `swaps.md`.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import dataclasses
import json
import platform
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np

import skeljax
from skeljax import ClipArrays, RefineConfig, refine_arrays, synth
from skeljax._io.bvh import read_bvh
from skeljax._refine import unpack
from skeljax._swaps import swap_groups

FPS = 30.0
MAX_SEGMENT, MIN_SEGMENT = 300, 60
BUCKETS = (128, 300)
DEFAULT_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
SWAPPY = dataclasses.replace(synth.SEVERITIES["moderate"], swap_rate=0.05, limb_swap_rate=0.15, body_swap_rate=0.05)
SWAP_FREE = {name: dataclasses.replace(m, swap_rate=0.0) for name, m in synth.SEVERITIES.items()}
KINDS = ("arm", "leg", "body")


def load_segments(data: Path, which: str, quick: bool) -> list[tuple[str, skeljax.Clip]]:
    paths = sorted((data / which).rglob("*.bvh"))
    if not paths:
        raise SystemExit(f"no .bvh files under {data / which}")
    out = []
    for i, path in enumerate(paths):
        clip = synth.place_in_camera(synth.resample(read_bvh(path, "kinect_v2_21"), FPS), distance=2.5, height=0.9,
                                     yaw=(0.0, 30.0, -30.0)[i % 3])
        for k in range(0, clip.n_frames, MAX_SEGMENT):
            seg = clip.frames(slice(k, min(k + MAX_SEGMENT, clip.n_frames)))
            if seg.n_frames >= MIN_SEGMENT:
                out.append((f"{which}/{path.stem}[{k}:{k + seg.n_frames}]", seg))
    return out[:3] if quick else out


def refine_padded(clip: skeljax.Clip, config: RefineConfig) -> skeljax.Refined:
    length = next(b for b in BUCKETS if b >= clip.n_frames)
    out = jax.block_until_ready(refine_arrays(ClipArrays.from_clip(clip, length), config, clip.topology))
    return unpack(clip, out, n_frames=clip.n_frames)


def mirror_index(topology: skeljax.Topology) -> np.ndarray:
    m = np.arange(topology.n_joints)
    for a, b in topology.symmetric:
        m[topology.index[a]], m[topology.index[b]] = topology.index[b], topology.index[a]
    return m


class Tally:
    """Counts over joint-frames, pooled over segments."""

    def __init__(self):
        self.c: dict[str, float] = {}

    def add(self, key: str, value: float):
        self.c[key] = self.c.get(key, 0.0) + float(value)

    def ratio(self, num: str, den: str) -> float | None:
        d = self.c.get(den, 0.0)
        return None if d == 0 else self.c.get(num, 0.0) / d


def score(t: Tally, tag: str, clean: skeljax.Clip, cor: synth.Corrupted, r: skeljax.Refined):
    topo = clean.topology
    mirror = mirror_index(topo)
    paired = mirror != np.arange(topo.n_joints)
    truth, est = clean.positions, r.positions
    own = np.linalg.norm(est - truth, axis=-1)
    other = np.linalg.norm(est - truth[:, mirror], axis=-1)
    repaired = own < other
    sw = cor.swapped & paired
    kind = cor.swap_kind
    clean_jf = paired & ~cor.gross
    t.add(f"{tag} swapped", sw.sum())
    t.add(f"{tag} repaired", (repaired & sw).sum())
    t.add(f"{tag} err_swapped", own[sw].sum())
    t.add(f"{tag} clean", clean_jf.sum())
    t.add(f"{tag} err_clean", own[clean_jf].sum())
    nonswapped = paired & ~cor.swapped
    t.add(f"{tag} nonswapped", nonswapped.sum())
    t.add(f"{tag} false_flip", (~repaired & nonswapped).sum())
    for k, name in ((1, "arm"), (2, "leg"), (3, "body")):
        hit = sw & (kind == k)
        t.add(f"{tag} {name} swapped", hit.sum())
        t.add(f"{tag} {name} repaired", (repaired & hit).sum())
    if tag != "on":
        return
    flagged = r.swapped & paired
    groups = swap_groups(topo)
    body = np.stack([r.swapped[:, g.pairs[0][0]] for g in groups], -1).all(-1)
    group_kind = np.zeros(topo.n_joints, int)
    for g in groups:
        for a, b in g.pairs:
            group_kind[[a, b]] = 1 if g.name == "arms" else 2 if g.name == "legs" else 0
    fp = flagged & ~cor.swapped
    for k, name in ((1, "arm"), (2, "leg"), (3, "body")):
        hit = sw & (kind == k)
        t.add(f"det {name} tp", (flagged & hit).sum())
        t.add(f"det {name} true", hit.sum())
        fp_k = fp & body[:, None] if k == 3 else fp & ~body[:, None] & (group_kind == k)[None, :]
        t.add(f"det {name} fp", fp_k.sum())
    t.add("det tp", (flagged & sw).sum())
    t.add("det flagged", flagged.sum())
    t.add("det true", sw.sum())


def summarise(t: Tally) -> dict:
    out = {}
    for tag in ("on", "off"):
        err_sw = t.ratio(f"{tag} err_swapped", f"{tag} swapped")
        err_cl = t.ratio(f"{tag} err_clean", f"{tag} clean")
        out[tag] = {
            "repaired": t.ratio(f"{tag} repaired", f"{tag} swapped"),
            **{f"repaired_{k}": t.ratio(f"{tag} {k} repaired", f"{tag} {k} swapped") for k in KINDS},
            "false_flip": t.ratio(f"{tag} false_flip", f"{tag} nonswapped"),
            "err_swapped_mm": None if err_sw is None else 1e3 * err_sw,
            "err_clean_mm": None if err_cl is None else 1e3 * err_cl,
            "swapped_over_clean": None if err_sw is None or not err_cl else err_sw / err_cl,
        }
    tp = {k: t.c.get(f"det {k} tp", 0.0) for k in KINDS}
    out["detection"] = {
        "precision": t.ratio("det tp", "det flagged"),
        "recall": t.ratio("det tp", "det true"),
        **{f"precision_{k}": (tp[k] / (tp[k] + t.c.get(f"det {k} fp", 0.0)) if tp[k] + t.c.get(f"det {k} fp", 0.0) else None)
           for k in KINDS},
        **{f"recall_{k}": t.ratio(f"det {k} tp", f"det {k} true") for k in KINDS},
        "swapped_joint_frames": t.c.get("det true", 0.0),
        **{f"swapped_joint_frames_{k}": t.c.get(f"det {k} true", 0.0) for k in KINDS},
    }
    return out


def run(data: Path, sets: list[str], quick: bool, log=print) -> dict:
    on, off = RefineConfig(), RefineConfig(swaps=None)
    result = {"sets": {}}
    for s_idx, which in enumerate(sets):
        t0 = time.perf_counter()
        segments = load_segments(data, which, quick)
        log(f"{which}: {len(segments)} segments, {sum(c.n_frames for _, c in segments)} frames")
        tally = Tally()
        free: dict[str, dict[str, float]] = {}
        for i, (_, clean) in enumerate(segments):
            cor = synth.corrupt(clean, SWAPPY, seed=10_000 * s_idx + i)
            score(tally, "on", clean, cor, refine_padded(cor.clip, on))
            score(tally, "off", clean, cor, refine_padded(cor.clip, off))
            for j, (name, model) in enumerate(SWAP_FREE.items()):
                c2 = synth.corrupt(clean, model, seed=10_000 * s_idx + 100 * (j + 1) + i)
                r_on, r_off = refine_padded(c2.clip, on), refine_padded(c2.clip, off)
                f = free.setdefault(name, {"on": 0.0, "off": 0.0, "n": 0.0, "flagged": 0.0, "jf": 0.0})
                for tag, r in (("on", r_on), ("off", r_off)):
                    f[tag] += float(np.linalg.norm(r.positions - clean.positions, axis=-1).sum())
                f["n"] += clean.n_frames * clean.n_joints
                f["flagged"] += float(r_on.swapped.sum())
                f["jf"] += clean.n_frames * clean.n_joints
        summary = summarise(tally)
        summary["swap_free"] = {
            name: {"mpjpe_on_mm": 1e3 * f["on"] / f["n"], "mpjpe_off_mm": 1e3 * f["off"] / f["n"],
                   "ratio": f["on"] / f["off"], "flagged_share": f["flagged"] / f["jf"]}
            for name, f in free.items()
        }
        summary["segments"] = len(segments)
        summary["frames"] = sum(c.n_frames for _, c in segments)
        summary["seconds"] = time.perf_counter() - t0
        result["sets"][which] = summary
        log(f"  {which}: {json.dumps(summary, default=float)[:400]}")
    result["corruption"] = dataclasses.asdict(SWAPPY)
    result["config"] = RefineConfig().to_dict()["swaps"]
    result["platform"] = {"python": sys.version.split()[0], "jax": jax.__version__, "machine": platform.machine(),
                          "skeljax": skeljax.__version__}
    return result


def _pct(v) -> str:
    return "–" if v is None else f"{100 * v:.1f} %"


def _mm(v) -> str:
    return "–" if v is None else f"{v:.1f}"


def markdown(result: dict, quick: bool) -> str:
    lines = [
        "# Left/right swaps: detection, repair, cost on swap-free clips" + (" (quick)" if quick else ""),
        "",
        "`python benchmarks/swaps.py` (see its docstring). 21-joint Kinect v2 skeleton from motion capture, moderate "
        "Kinect-like noise plus swaps reported tracked: elbow/knee-down swaps 0.05/s (2–8 frames), whole-limb swaps "
        "0.15/s (3–10 frames), whole-body flips 0.05/s (10–40 frames). `mocap` is the development set, "
        "`mocap_extra` held out. *on*: `RefineConfig()` (swap repair, the default); *off*: `swaps=None`. "
        "Repaired: ground-truth mirror test on the refined output.",
        "",
        "| set | frames | detection precision / recall | recall arm / leg / body | precision arm / leg / body | "
        "repaired on (off) | arm / leg / body on | false flips on (off) | err swapped / clean on, mm | off, mm |",
        "|---|---:|---|---|---|---|---|---|---|---|",
    ]
    for which, s in result["sets"].items():
        d, on, off = s["detection"], s["on"], s["off"]
        lines.append(
            f"| {which} | {s['frames']} | {_pct(d['precision'])} / {_pct(d['recall'])} | "
            f"{' / '.join(_pct(d[f'recall_{k}']) for k in KINDS)} | {' / '.join(_pct(d[f'precision_{k}']) for k in KINDS)} | "
            f"{_pct(on['repaired'])} ({_pct(off['repaired'])}) | {' / '.join(_pct(on[f'repaired_{k}']) for k in KINDS)} | "
            f"{_pct(on['false_flip'])} ({_pct(off['false_flip'])}) | "
            f"{_mm(on['err_swapped_mm'])} / {_mm(on['err_clean_mm'])} ({on['swapped_over_clean']:.2f}×) | "
            f"{_mm(off['err_swapped_mm'])} / {_mm(off['err_clean_mm'])} ({off['swapped_over_clean']:.2f}×) |"
        )
    lines += ["", "Swap-free clips (every swap rate 0): mean per-joint error with the repair on / off.", "",
              "| set | severity | on, mm | off, mm | on / off | joint-frames flagged |", "|---|---|---:|---:|---:|---:|"]
    for which, s in result["sets"].items():
        for name, f in s["swap_free"].items():
            lines.append(f"| {which} | {name} | {f['mpjpe_on_mm']:.2f} | {f['mpjpe_off_mm']:.2f} | {f['ratio']:.4f} | "
                         f"{100 * f['flagged_share']:.2f} % |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="three segments per set")
    p.add_argument("--sets", nargs="+", default=["mocap", "mocap_extra"])
    p.add_argument("--data", type=Path, default=DEFAULT_DATA)
    p.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results")
    args = p.parse_args(argv)
    result = run(args.data, args.sets, args.quick)
    args.out.mkdir(parents=True, exist_ok=True)
    stem = "swaps_quick" if args.quick else "swaps"
    (args.out / f"{stem}.json").write_text(json.dumps(result, indent=1, default=float))
    md = markdown(result, args.quick)
    (args.out / f"{stem}.md").write_text(md)
    print(md)


if __name__ == "__main__":
    main()
