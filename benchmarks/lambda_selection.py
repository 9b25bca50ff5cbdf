"""Choosing the weights without ground truth: how far each criterion's pick lands from the
ground-truth best of the same grid, at every severity.

**Clips** are those of `benchmarks/accuracy.py` (motion capture from `../shared/data/mocap` on the
21-joint Kinect v2 skeleton, 2.5 m from a virtual Kinect; `--quick`: its three 120-frame segments),
corrupted by `synth.corrupt(segment, severity, 1000 · s + i)` for every severity of
`synth.SEVERITIES` (the test seeds of `accuracy.py`).

**Grid**: λ2/λ1 × λ_accel/λ1 at the default λ1 (`--ratios`, `--accel-ratios`), plus the default
configuration's own point. At each point every clip is refined once per set of inputs (the
observations; the observations with single joint-frames hidden; with blocks hidden) and scored by
every candidate criterion in one pass (`search.weight_grid(..., report=...)`):

- `mpjpe`: ground truth (the reference: its best is what the others should find);
- `gcv`, `sure`: generalised cross-validation / Stein's unbiased risk estimate with the influence
  matrix trace from Hutchinson probes through the differentiable solve (forward mode, implicit
  function theorem); `sure` with the noise level estimated from the data (`noise_variance`);
- `holdout`: single hidden joint-frames (the first default), `block_holdout`: hidden blocks of
  `--block` frames of single joints;
- `discrepancy`: Morozov's principle (the fewest degrees of freedom whose residual is within the
  estimated noise level); `bracket` (the default of `skeljax search` without references): λ_accel
  from gcv's and block_holdout's picks by the bracket's level rule, λ2 by block_holdout there;
- from the same solves, without solving again: `VARIANTS` (per-joint noise, other τ), the
  `AXIS_SPLITS` (λ_accel from one criterion, λ2 from another) and `BRACKETS` rows (`bracket`: the
  default level rule; one row per `search.AbstractBracketLevel`, always recomputed from the parts).

`--stride N [--offset K]` keeps every N-th segment from the K-th (a shorter run; the result file
says so in its command); `--which mocap_extra` takes the clips of `../shared/data/mocap_extra`
instead (clips no benchmark was tuned on: a held-out set), `--head N` cuts every segment to its
first N frames (one padded length, one compilation; `--start S`: frames S to S + N).

**Reported** per severity and criterion: the pick, its ground-truth MPJPE, and its ratio to the
ground-truth best of the grid and to the default configuration (the goal: within 2 % of the best,
and never worse than the default). Pooled over the clips of a severity (one pick per severity and
criterion, as `skeljax search` picks one configuration for a dataset).

**Pick rules**: each criterion's minimum, and `search.SignificancePick(alpha)` for every
`--alphas` value, with clips as the units (`clips`) and with time windows of the clips
(`windows`): the default point unless some point is better by a one-sided paired t test at
level alpha, then the criterion's minimum; all from the same solves (`--repick`: again from the saved
`<stem>_units.npz`, without solving).

**Tune** (`--tune STEM --stem OUT`): `search.tune(criterion=Bracket())` on the clips and seeds
of the grid run `STEM.json`, its tuned configuration's ground-truth MPJPE against that run's grid
best, default and bracket pick (`OUT.json`/`.md`).

Run: `python benchmarks/lambda_selection.py [--quick] [--stride 2] [--criteria block_holdout ...] [--alphas 0.05 0.2]
[--severities mild ...] [--probes 2] [--block 10] [--stem NAME] [--out benchmarks/results]`; the
JSON and Markdown are rewritten after every severity, the per-unit statistics go to
`<stem>_units.npz` (for trying other pick rules offline: `--repick [--repick-to NEW]`).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import accuracy  # clip generation and severity presets shared with the accuracy benchmark

from skeljax import RefineConfig, search, synth
from skeljax.search import WINDOWS

CANDIDATES = ("gcv", "sure", "discrepancy", "holdout", "block_holdout", "bracket")
INFLUENCE = ("gcv", "sure", "discrepancy")
# Variants recomputed from the saved statistics of one solve (no solves of their own): row label →
# (the criterion whose statistics they take, the variant). Tuned factors (tau) are marked as such.
VARIANTS = {
    "sure[per joint]": ("sure", search.SURE(per_joint=True)),
    "discrepancy[per joint]": ("sure", search.Discrepancy(per_joint=True)),
    "discrepancy[τ=2]": ("sure", search.Discrepancy(tau=2.0)),
    "discrepancy[τ=4]": ("sure", search.Discrepancy(tau=4.0)),
    "discrepancy[per joint, τ=2]": ("sure", search.Discrepancy(per_joint=True, tau=2.0)),
}
# Picks that take each weight from a different criterion: label → (λ_accel's criterion, λ2's). λ_accel
# is the minimum of its criterion; λ2 is picked by the λ2 criterion within that λ_accel (its minimum,
# and its `SignificancePick` anchored at the default λ2 there).
AXIS_SPLITS = {
    "split[λacc: gcv, λ2: block_holdout]": ("gcv", "block_holdout"),
    "split[λacc: sure[per joint], λ2: block_holdout]": ("sure[per joint]", "block_holdout"),
    "split[λacc: block_holdout, λ2: gcv]": ("block_holdout", "gcv"),
}
# Brackets of two criteria biased in opposite directions on λ_accel (the influence criteria
# under-smooth correlated noise, hidden blocks reward interpolating across gaps): λ_accel by
# `search.bracket_level` of the two criteria's values, then λ2 as in AXIS_SPLITS. Label → (the
# `search.Bracket` whose level rule it is, (under, over), λ2's criterion); `bracket`: the default. The
# `bracket` rows are always recomputed from the parts' values here (not read from a stored
# `bracket` grid), so that a `--repick` of a run solved before a rule change shows today's rule.
BRACKETS = {
    "bracket": (search.Bracket(), ("gcv", "block_holdout"), "block_holdout"),
    "bracket[MidpointLevel: 0.3.0]": (search.Bracket(level=search.MidpointLevel()), ("gcv", "block_holdout"),
                                      "block_holdout"),
    "bracket[StraddleLevel]": (search.Bracket(level=search.StraddleLevel()), ("gcv", "block_holdout"),
                               "block_holdout"),
    "bracket[OverLevel]": (search.Bracket(level=search.OverLevel()), ("gcv", "block_holdout"), "block_holdout"),
    "bracket[OverUnlessStraddledLevel]": (search.Bracket(level=search.OverUnlessStraddledLevel()),
                                          ("gcv", "block_holdout"), "block_holdout"),
}
# Significance levels of the `SignificancePick` rules reported beside every candidate's minimum.
ALPHAS = (0.05, 0.2)


def rules(alphas, windows=(False,)) -> dict:
    """Row label suffix → pick rule."""
    out = {"": search.MinimumPick()}
    for a in alphas:
        for w in windows:
            out[f" [{'windows' if w else 'clips'}, α={a:g}]"] = search.SignificancePick(alpha=a, windows=w)
    return out


def candidates(names, probes: int, block: int) -> list:
    make = {"gcv": lambda: search.GCV(probes_=probes), "sure": lambda: search.SURE(probes_=probes),
            "discrepancy": lambda: search.Discrepancy(probes_=probes), "holdout": search.PointHoldout,
            "block_holdout": lambda: search.BlockHoldout(block=block),
            "bracket": lambda: search.Bracket(under=search.GCV(probes_=probes), over=search.BlockHoldout(block=block))}
    return [make[n]() for n in names]


def load(data: Path, quick: bool, which: str = "mocap", stride: int = 1, head: int | None = None,
         offset: int = 0, start: int = 0) -> list:
    """The benchmark's segments: every `stride`-th from `offset` of `accuracy.load_segments`, with
    `head` each cut to its `head` frames from frame `start` (shorter ones dropped: one padded length)."""
    segments = accuracy.load_segments(data, quick, which)[offset::stride]
    if head:
        segments = [accuracy.Segment(f"{s.name}[{start or ''}:{start + head}]",
                                     s.clean.frames(slice(start, start + head)))
                    for s in segments if s.clean.n_frames >= start + head]
    return segments


def run(data: Path, quick: bool, ratios, accel_ratios, probes: int, blocks, strategy: str,
        names=CANDIDATES, alphas=ALPHAS, severities=None, log=print, partial=None, stride: int = 1,
        which: str = "mocap", head: int | None = None, offset: int = 0, start: int = 0) -> dict:
    t0 = time.perf_counter()
    segments = load(data, quick, which, stride, head, offset, start)
    config = RefineConfig()
    l1 = float(config.lambda1)
    axes = {"lambda2": [r * l1 for r in ratios], "lambda_accel": [a * l1 for a in accel_ratios]}
    blocks = [int(b) for b in blocks]
    report = candidates(names, probes, blocks[0])
    log(f"{len(segments)} segments, {sum(s.clean.n_frames for s in segments)} frames; grid "
        f"{len(ratios)} × {len(accel_ratios)} (+ the default point); criteria {', '.join(names)}")
    out, units = {}, {}
    result = {
        "quick": quick,
        "stride": stride,
        "which": which,
        "head": head,
        "start": start,
        "offset": offset,
        "segments": [{"name": s.name, "frames": s.clean.n_frames} for s in segments],
        "ratios": list(ratios),
        "accel_ratios": list(accel_ratios),
        "lambda1": l1,
        "probes": probes,
        "block": blocks[0],
        "blocks": blocks,
        "criteria": list(names),
        "alphas": list(alphas),
        "strategy": strategy,
        "results": out,
        "versions": accuracy.versions(),
    }
    for s_idx, severity in enumerate(synth.SEVERITIES):
        if severities and severity not in severities:
            continue
        ts = time.perf_counter()
        cors = [synth.corrupt(seg.clean, severity, 1000 * s_idx + i) for i, seg in enumerate(segments)]
        clips = [c.clip for c in cors]
        refs = [seg.clean for seg in segments]
        g = search.weight_grid(clips, axes, "mpjpe", refs, config, report=report, strategy=strategy,
                               bucket_sizes=accuracy.BUCKETS)
        gt = g.all_values["mpjpe"]
        best = float(np.nanmin(gt))
        default = g.at_config["mpjpe"]
        # Further block lengths: a grid of their own (the criterion's name is the same).
        grids = {name: (g, name) for name in names}
        if "block_holdout" in names and len(blocks) > 1:
            grids = {n: v for n, v in grids.items() if n != "block_holdout"}
            grids[f"block_holdout[{blocks[0]}]"] = (g, "block_holdout")
            for b in blocks[1:]:
                gb = search.weight_grid(clips, axes, search.BlockHoldout(block=b), None, config,
                                        strategy=strategy, bucket_sizes=accuracy.BUCKETS)
                grids[f"block_holdout[{b}]"] = (gb, "block_holdout")
        units[f"{severity}/steps"] = g.steps
        for label, (gg, name) in {"mpjpe": (g, "mpjpe"), **grids}.items():
            u = gg.all_units.get(name)
            if u is not None:  # for re-picking offline: [*grid, clips, windows] numerators, denominators
                units[f"{severity}/{label}/num"], units[f"{severity}/{label}/den"] = u
            units[f"{severity}/{label}/values"] = gg.all_values[name]
            units[f"{severity}/{label}/per_clip"] = gg.all_per_clip[name]
            if name in INFLUENCE:  # [*grid, clips, k]: the variants recompute their values from these
                units[f"{severity}/{label}/stats"] = gg.all_statistics[name]
        add_variants(units, severity)
        labels = [n for n in grids if n not in BRACKETS] + [v for v in VARIANTS if f"{severity}/{v}/values" in units]
        rows = table_rows(units, severity, labels, alphas, g.weights, l1, default)
        out[severity] = {
            "raw_mpjpe_mm": 1e3 * g.baseline["mpjpe"],
            "default_mpjpe_mm": 1e3 * default,
            "best_mpjpe_mm": 1e3 * best,
            "mpjpe_grid_mm": (1e3 * gt).tolist(),
            "mpjpe_per_clip_mm": (1e3 * np.moveaxis(g.all_per_clip["mpjpe"], -1, 0)).tolist(),
            "criteria": rows,
            "seconds": time.perf_counter() - ts,
        }
        log(format_table(out[severity], severity))
        result["wall_seconds"] = time.perf_counter() - t0
        if partial is not None:
            partial(result, units)
    result["wall_seconds"] = time.perf_counter() - t0
    return result, units


def run_tune(data: Path, quick: bool, against: dict, probes: int, block: int, steps: int, severities=None,
             stride: int = 1, which: str = "mocap", head: int | None = None, offset: int = 0, start: int = 0,
             log=print) -> dict:
    """`search.tune` with the bracket (its λ_accel level on the coarse grid, λ2 by gradient steps on
    block holdout, the significance guard) on the clips of a grid run (`against`: its result
    JSON, the same clips and seeds), against that run's grid pick of the bracket."""
    t0 = time.perf_counter()
    segments = load(data, quick, which, stride, head, offset, start)
    config = RefineConfig()
    l1 = float(config.lambda1)
    crit = search.Bracket(under=search.GCV(probes_=probes), over=search.BlockHoldout(block=block))
    out = {}
    for s_idx, severity in enumerate(synth.SEVERITIES):
        if (severities and severity not in severities) or severity not in against["results"]:
            continue
        ts = time.perf_counter()
        clips = [synth.corrupt(seg.clean, severity, 1000 * s_idx + i).clip for i, seg in enumerate(segments)]
        refs = [seg.clean for seg in segments]
        t = search.tune(clips, None, init=(), steps=steps, params=("lambda2", "lambda_accel"), criterion=crit,
                        config=config, bucket_sizes=accuracy.BUCKETS)
        g = search.weight_grid(clips, {"lambda2": [t.params["lambda2"]], "lambda_accel": [t.params["lambda_accel"]]},
                               "mpjpe", refs, config, strategy="threads", bucket_sizes=accuracy.BUCKETS)
        r = against["results"][severity]
        grid_pick = r["criteria"][f"bracket [clips, α={against['alphas'][0]:g}]"]
        mm = 1e3 * float(g.values[0, 0])
        out[severity] = {
            "tune": {"lambda2_over_lambda1": t.params["lambda2"] / l1,
                     "lambda_accel_over_lambda1": t.params["lambda_accel"] / l1},
            "tuned_lambda2_before_guard_over_lambda1": min(t.history, key=lambda h: h["value"])["params"]["lambda2"] / l1,
            "history": t.history,
            "mpjpe_mm": mm,
            "ratio_to_best": mm / r["best_mpjpe_mm"],
            "ratio_to_default": mm / r["default_mpjpe_mm"],
            "grid_pick": grid_pick["pick"],
            "grid_pick_mpjpe_mm": grid_pick["mpjpe_mm"],
            "solves": t.solves,
            "seconds": time.perf_counter() - ts,
        }
        log(f"{severity}: tune {out[severity]['tune']} (λ2/λ1 before the guard "
            f"{out[severity]['tuned_lambda2_before_guard_over_lambda1']:.3g}), {mm:.3f} mm = "
            f"{out[severity]['ratio_to_best']:.4f} × best, {out[severity]['ratio_to_default']:.4f} × default; "
            f"grid pick {grid_pick['pick']} {grid_pick['mpjpe_mm']:.3f} mm ({out[severity]['seconds']:.0f} s)")
    return {"against": against.get("command"), "steps": steps, "probes": probes, "block": block,
            "results": out, "wall_seconds": time.perf_counter() - t0, "versions": accuracy.versions()}


def write_tune_markdown(result: dict, path: Path, command: str) -> None:
    v = result["versions"]
    lines = ["# `search.tune` with the bracket against the grid's bracket pick", "",
             f"Command: `{command}`  ",
             (f"Wall time: {result['wall_seconds']:.0f} s on {v['cpu_count']} shared CPU cores; jax {v['jax']}, "
             f"optimistix {v['optimistix']}, float64."), "",
             (f"Clips, seeds and ratios of the grid run `{result['against']}`. `tune(criterion=Bracket())`: "
             f"λ_accel by the bracket on the coarse grid 0.25…4 × the start, λ2 by {result['steps']} Adam steps on "
             "block holdout at that level, the tuned λ2 kept only where block holdout's significance pick finds "
             "it better than the start. MPJPE of the tuned configuration against ground truth, / the grid's "
             "ground-truth best and / the default configuration."), "",
             ("| severity | tune λ2/λ1 | tune λacc/λ1 | λ2/λ1 before the guard | MPJPE mm | / GT best | / default "
             "| grid pick λ2/λ1, λacc/λ1 | grid pick MPJPE mm | s |"),
             "|---|---:|---:|---:|---:|---:|---:|---|---:|---:|"]
    for sev, r in result["results"].items():
        gp = r["grid_pick"]
        lines.append(f"| {sev} | {r['tune']['lambda2_over_lambda1']:.3g} | {r['tune']['lambda_accel_over_lambda1']:.3g} | "
                     f"{r['tuned_lambda2_before_guard_over_lambda1']:.3g} | {r['mpjpe_mm']:.3f} | "
                     f"{r['ratio_to_best']:.4f} | {r['ratio_to_default']:.4f} | "
                     f"{gp['lambda2_over_lambda1']:.3g}, {gp['lambda_accel_over_lambda1']:.3g} | "
                     f"{r['grid_pick_mpjpe_mm']:.3f} | {r['seconds']:.0f} |")
    path.write_text("\n".join(lines) + "\n")


def add_variants(units: dict, severity: str) -> None:
    """The `VARIANTS`' values and per-clip values, from their source criterion's statistics."""
    for label, (source, crit) in VARIANTS.items():
        st = units.get(f"{severity}/{source}/stats")
        if st is None:
            continue
        units[f"{severity}/{label}/values"] = crit.value(st.sum(axis=-2))
        units[f"{severity}/{label}/per_clip"] = crit.value(st)


def _argmin(v: np.ndarray) -> tuple[int, ...]:
    return np.unravel_index(int(np.argmin(np.where(np.isfinite(v), v, np.inf))), v.shape)


def slice_rows(units: dict, severity: str, weights: dict, l1: float, default: float, alphas) -> dict:
    """Rows of the `AXIS_SPLITS` and `BRACKETS` picks (grids `[λ2, λ_accel]`)."""
    gt = units[f"{severity}/mpjpe/values"]
    best = float(np.nanmin(gt))
    steps = units[f"{severity}/steps"]
    accel = weights["lambda_accel"][0] / l1
    j_default = int(np.argmin(np.abs(np.log(accel))))  # the default's λ_accel/λ1 = 1
    choices = {}
    for label, (accel_from, lam2_from) in AXIS_SPLITS.items():
        if f"{severity}/{accel_from}/values" in units:
            choices[label] = (int(_argmin(units[f"{severity}/{accel_from}/values"])[1]), lam2_from)
    for label, (bracket, sources, lam2_from) in BRACKETS.items():
        if all(f"{severity}/{c}/values" in units for c in sources):
            under, over = (units[f"{severity}/{c}/values"] for c in sources)
            choices[label] = (search.bracket_level(under, over, 1, j_default, bracket.level), lam2_from)
    rows = {}
    for label, (j, lam2_from) in choices.items():
        if f"{severity}/{lam2_from}/values" not in units:
            continue
        v = units[f"{severity}/{lam2_from}/values"]
        inside = np.zeros(v.shape, bool)
        inside[:, j] = True
        vs = np.where(inside, v, np.nan)
        pc = np.where(inside[..., None], units[f"{severity}/{lam2_from}/per_clip"], np.nan)
        u = ((units[f"{severity}/{lam2_from}/num"], units[f"{severity}/{lam2_from}/den"])
             if f"{severity}/{lam2_from}/num" in units else None)
        st = np.where(inside, steps, 1e9)  # the anchor: the default λ2 within the slice
        for suffix, rule in rules(alphas, (False,)).items():
            idx = search._pick(rule, vs, pc, u, st)
            rows[label + suffix] = pick_row(label, rule, idx, gt, best, default, weights, l1)
    return rows


def pick_row(label: str, rule, idx: tuple, gt: np.ndarray, best: float, default: float, weights: dict,
             l1: float) -> dict:
    """One pick's row: the grid point `idx`, its ground-truth MPJPE and the ratios to the grid's
    best and to the default configuration."""
    return {
        "criterion": label,
        "rule": repr(rule),
        "pick": {"lambda2_over_lambda1": float(weights["lambda2"][idx]) / l1,
                 "lambda_accel_over_lambda1": float(weights["lambda_accel"][idx]) / l1},
        "mpjpe_mm": 1e3 * float(gt[idx]),
        "ratio_to_best": float(gt[idx]) / best,
        "ratio_to_default": float(gt[idx]) / default,
        "on_edge": any(i in (0, n - 1) for i, n in zip(idx, gt.shape)),
    }


def table_rows(units: dict, severity: str, labels, alphas, weights: dict, l1: float, default: float,
               windows=(False,)) -> dict:
    """One row per (criterion, pick rule), from the per-clip and per-unit arrays of `units`."""
    gt = units[f"{severity}/mpjpe/values"]
    best = float(np.nanmin(gt))
    steps = units[f"{severity}/steps"]
    rows = {}
    picks = [("mpjpe", "", search.MinimumPick())] + [(n, sfx, r) for n in labels for sfx, r in rules(alphas, windows).items()]
    for label, suffix, rule in picks:
        v = units[f"{severity}/{label}/values"]
        u = (units[f"{severity}/{label}/num"], units[f"{severity}/{label}/den"]) \
            if f"{severity}/{label}/num" in units else None
        st = np.where(np.isfinite(v), steps, np.inf)  # as weight_grid: undefined points are never the anchor
        idx = search._pick(rule, v, units[f"{severity}/{label}/per_clip"], u, st)
        rows[label + suffix] = {
            **pick_row(label, rule, idx, gt, best, default, weights, l1),
            "values": [[None if not np.isfinite(x) else float(x) for x in row] for row in v],
        }
    rows.update(slice_rows(units, severity, weights, l1, default, alphas))
    return rows


def repick(result: dict, units: dict, alphas, windows=(False, True)) -> dict:
    """`result` with its rows recomputed from `units` (the saved `<stem>_units.npz`) for `alphas`."""
    l1 = result["lambda1"]
    mesh = np.meshgrid(np.asarray(result["ratios"]) * l1, np.asarray(result["accel_ratios"]) * l1, indexing="ij")
    weights = {"lambda2": mesh[0], "lambda_accel": mesh[1]}
    for sev, r in result["results"].items():
        labels = [k.split("/")[1] for k in units if k.startswith(f"{sev}/") and k.endswith("/values")]
        add_variants(units, sev)
        labels = [k for k in labels if k != "mpjpe" and k not in BRACKETS]  # brackets: from their parts
        labels += [v for v in VARIANTS if f"{sev}/{v}/values" in units and v not in labels]
        r["criteria"] = table_rows(units, sev, labels, alphas, weights, l1, r["default_mpjpe_mm"] / 1e3, windows)
    result["alphas"] = list(alphas)
    return result


def format_table(r: dict, severity: str, markdown: bool = False) -> str:
    head = ("criterion", "λ2/λ1", "λacc/λ1", "MPJPE mm", "/ GT best", "/ default", "edge")
    title = (f"### {severity}: raw {r['raw_mpjpe_mm']:.2f} mm, default {r['default_mpjpe_mm']:.3f} mm, "
             f"grid's ground-truth best {r['best_mpjpe_mm']:.3f} mm")
    lines = [title, ""]
    if markdown:
        lines += ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    else:
        lines.append("".join(f"{h:>14}" for h in head))
    for name, row in r["criteria"].items():
        cells = [(name + (" (ground truth)" if name == "mpjpe" else "")), f"{row['pick']['lambda2_over_lambda1']:.3g}",
                 f"{row['pick']['lambda_accel_over_lambda1']:.3g}", f"{row['mpjpe_mm']:.3f}",
                 f"{row['ratio_to_best']:.4f}", f"{row['ratio_to_default']:.4f}", "yes" if row["on_edge"] else ""]
        lines.append("| " + " | ".join(cells) + " |" if markdown else "".join(f"{c:>14}" for c in cells))
    return "\n".join(lines) + "\n"


def write_markdown(result: dict, path: Path, command: str) -> None:
    v = result["versions"]
    block = (f"block_holdout: blocks of {', '.join(map(str, result.get('blocks', [result['block']])))} frames "
             "(`[b]`: b frames), 10 % of the tracked joint-frames"
             if "block_holdout" in result["criteria"] else "")
    probes = f"gcv/sure: {result['probes']} Hutchinson probe(s); " if {"gcv", "sure"} & set(result["criteria"]) else ""
    lines = [
        "# Choosing the weights without ground truth",
        "",
        f"Command: `{command}`  ",
        (f"Wall time: {result['wall_seconds']:.0f} s on {v['cpu_count']} shared CPU cores; jax {v['jax']}, "
         f"optimistix {v['optimistix']}, float64."),
        "",
        (f"{len(result['segments'])} segments of `benchmarks/accuracy.py` (from `{result.get('which', 'mocap')}/`) "
        f"({sum(s['frames'] for s in result['segments'])} frames), each severity with the accuracy benchmark's "
        f"test seeds. Grid: λ2/λ1 ∈ {result['ratios']} × λ_accel/λ1 ∈ {result['accel_ratios']} at "
        f"λ1 = {result['lambda1']:g}, plus the default point (λ2/λ1 = 5, λ_accel/λ1 = 1). One pick per severity "
        f"and criterion (pooled over the clips). Columns: the pick, its ground-truth MPJPE, the ratio to the "
        f"grid's ground-truth best and to the default configuration (goal: ≤ 1.02 and ≤ 1). Rows `[units, α]`: "
        f"the pick of `SignificancePick(alpha=α)`: the default point unless some point is lower by a "
        f"one-sided paired t test at level α over the units (the clips, or {WINDOWS} time windows per clip), "
        f"then the criterion's minimum; without: the minimum. {probes}{block}."),
        "",
    ]
    if len(result["results"]) < 3:
        lines += [f"(partial: severities {', '.join(result['results'])} done)", ""]
    for sev, r in result["results"].items():
        lines.append(format_table(r, sev, markdown=True))
    path.write_text("\n".join(lines) + "\n")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", type=Path, default=accuracy.DEFAULT_DATA)
    p.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results")
    p.add_argument("--quick", action="store_true", help="the accuracy benchmark's three 120-frame segments")
    p.add_argument("--ratios", type=float, nargs="+", default=[1.0, 2.5, 5.0, 12.5, 31.25])
    p.add_argument("--accel-ratios", type=float, nargs="+", default=[0.25, 0.5, 1.0, 2.0, 4.0])
    p.add_argument("--criteria", nargs="+", choices=CANDIDATES, default=list(CANDIDATES),
                   help="the ground-truth-free criteria to run (the ground truth always runs)")
    p.add_argument("--alphas", type=float, nargs="+", default=list(ALPHAS),
                   help="levels of the SignificancePick rules reported per criterion")
    p.add_argument("--clips-only", action="store_true",
                   help="with --repick: only the rules with clips as units (a units file without windows)")
    p.add_argument("--repick", action="store_true",
                   help="recompute the rows of <stem>.json from <stem>_units.npz (no solves)")
    p.add_argument("--repick-to", default=None, metavar="STEM",
                   help="with --repick: write the recomputed rows to STEM.json/.md (the run's own files untouched)")
    p.add_argument("--tune", metavar="STEM", default=None,
                   help="run search.tune with the bracket on the clips of the grid run STEM.json and compare its "
                        "pick with that run's (writes <stem>.json/.md; give --stem)")
    p.add_argument("--tune-steps", type=int, default=4, help="with --tune: Adam steps on λ2")
    p.add_argument("--stride", type=int, default=1, help="every N-th segment only (a shorter run)")
    p.add_argument("--which", default="mocap", choices=("mocap", "mocap_extra"),
                   help="the data folder of the clips (mocap_extra: clips no benchmark tuned on, a held-out set)")
    p.add_argument("--offset", type=int, default=0, help="with --stride: start at this segment")
    p.add_argument("--head", type=int, default=None,
                   help="cut every segment to N frames (shorter ones dropped)")
    p.add_argument("--start", type=int, default=0,
                   help="with --head: the cut's first frame (e.g. 112: the frames after the held-out sets' heads)")
    p.add_argument("--severities", nargs="+", choices=synth.SEVERITIES, default=None)
    p.add_argument("--probes", type=int, default=1)
    p.add_argument("--block", type=int, nargs="+", default=[10],
                   help="block_holdout's block length(s) in frames (more than one: a row each)")
    p.add_argument("--strategy", default="threads", choices=("threads", "loop", "vmap"))
    p.add_argument("--stem", default=None, help="output file stem (default lambda_selection[_quick])")
    p.add_argument("--no-write", action="store_true")
    args = p.parse_args(argv)
    stem = args.stem or ("lambda_selection_quick" if args.quick else "lambda_selection")
    command = "python benchmarks/lambda_selection.py " + " ".join(argv if argv is not None else sys.argv[1:])

    def write(result, units, to=stem):
        if args.no_write:
            return
        args.out.mkdir(parents=True, exist_ok=True)
        result.setdefault("command", command)
        (args.out / f"{to}.json").write_text(json.dumps(result, indent=1))
        if to == stem:  # a --repick-to leaves the solves' statistics where they are
            np.savez_compressed(args.out / f"{to}_units.npz", **units)
        write_markdown(result, args.out / f"{to}.md", command)

    if args.tune:
        against = json.loads((args.out / f"{args.tune}.json").read_text())
        result = run_tune(args.data, against.get("quick", args.quick), against, args.probes, args.block[0],
                          args.tune_steps, args.severities, against.get("stride", 1), against.get("which", "mocap"),
                          against.get("head"), against.get("offset", 0), against.get("start", 0))
        if not args.no_write:
            args.out.mkdir(parents=True, exist_ok=True)
            (args.out / f"{stem}.json").write_text(json.dumps(result, indent=1))
            write_tune_markdown(result, args.out / f"{stem}.md", command)
            print(f"wrote {args.out / (stem + '.md')}, .json ({result['wall_seconds']:.0f} s)")
        return 0
    if args.repick:
        result = json.loads((args.out / f"{stem}.json").read_text())
        with np.load(args.out / f"{stem}_units.npz") as z:
            units = dict(z)
        result = repick(result, units, args.alphas, (False,) if args.clips_only else (False, True))
        for sev, r in result["results"].items():
            print(format_table(r, sev))
        if args.repick_to:
            result["repicked_from"] = stem
        run_command = result.get("command", command).split("; rows recomputed by")[0]  # the run's own
        command = f"{run_command}; rows recomputed by {command}"
        stem_out = args.repick_to or stem
    else:
        stem_out = stem
        result, units = run(args.data, args.quick, args.ratios, args.accel_ratios, args.probes, args.block,
                            args.strategy, args.criteria, args.alphas, args.severities, partial=write,
                            stride=args.stride, which=args.which, head=args.head, offset=args.offset,
                            start=args.start)
    write(result, units, stem_out)
    if not args.no_write:
        print(f"wrote {args.out / (stem_out + '.md')}, .json ({result['wall_seconds']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
