"""One value-and-gradient of the default energy: the terms as written now beside their earlier form.

On XLA:CPU three patterns of the earlier code cost more than the arithmetic around them:

- **bone vectors by indexing** (`x[:, children] − x[:, parents]`): a gather forward and a
  scatter-add in the gradient. Now a product with the bones' incidence matrix
  (`EnergyArgs.bone_vectors`, `bone_incidence`).
- **sums over the last axis of 3** (`jnp.sum(d * d, axis=-1)`, and the broadcast `r * f[..., None]`
  whose gradient is such a sum): XLA:CPU hands these reductions to a YNNPACK fusion. Now explicit
  additions (`sum_squares`, `scale_last`).
- **the acceleration term's gradient through slicing** (`x[2:] − 2x[1:−1] + x[:−2]`, whose transpose
  is three pads). Now `AccelerationTerm.energy` forms `2·Dᵀ(m·Dx)` by concatenation
  (`masked_acceleration_energy`, a `custom_jvp`, so forward and reverse derivatives of any order
  still work).
- **a robust loss through its square-rooted residual** (`Σ |r_b·sqrt(ρ(s)/s)|²`, a square root,
  a division and their derivatives per block). Now `AbstractRobust.energy` sums `ρ(s)` in closed
  form (`AbstractRobust.loss`); the residual form stays for the structured solvers.

The earlier forms are rebuilt here as subclasses of today's terms (`_Indexed…`), so both run in one
process, on the same prepared clip, alternating (`--rounds`). Each time is the median over
`--repeats` calls of a jitted `fori_loop` of 50 value-and-gradient evaluations, divided by 50:
per term (the bone-length term with its lengths eliminated, as the solver sees it), the whole
default energy, and the solver's objective (`_reduced_energy`: the energy of `x0 + M⁻¹z`, the
preconditioner's recurrences included). Clip: `synth.demo_motion` in camera, moderate corruption,
21 joints, float32 (as the CLI), `--frames` long.

Run: `python lab/energy_speed.py [--frames 300 3000] [--rounds 3]`
→ `lab/results/energy_speed.md/.json`.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
HERE = Path(__file__).resolve().parent
LOOP = 50


def _term_forms():
    """Two maps of a default term to an earlier form of it (subclasses of today's): `earlier`, every
    change listed above undone (before 2026-12-17; the robust loss before 0.5.5), and
    `residual_rho`, only the closed-form robust loss undone."""
    import jax.numpy as jnp

    from skeljax._energy import AbstractTerm, AccelerationTerm, Huber, SymmetricBoneLengthTerm
    from skeljax._trust import LENGTH_EPS

    def norm(d):  # `safe_norm` as it was
        return jnp.sqrt(jnp.sum(d * d, axis=-1) + LENGTH_EPS * LENGTH_EPS)

    class _IndexedBoneLengthTerm(SymmetricBoneLengthTerm):
        def residuals(self, y, data):
            joints, lengths = y
            d = joints[:, jnp.asarray(data.children)] - joints[:, jnp.asarray(data.parents)]
            residual = norm(d) - lengths[jnp.asarray(data.group)][None, :]
            return (jnp.sqrt(data.frame_mask)[:, None] * residual)[..., None]

        def optimal_lengths(self, joints, data):
            import jax

            d = joints[:, jnp.asarray(data.children)] - joints[:, jnp.asarray(data.parents)]
            per_bone = jnp.sum(data.frame_mask[:, None] * norm(d), axis=0) / jnp.maximum(jnp.sum(data.frame_mask), 1.0)
            group = jnp.asarray(data.group)
            num = jax.ops.segment_sum(per_bone, group, num_segments=data.n_groups)
            den = jax.ops.segment_sum(jnp.ones_like(per_bone), group, num_segments=data.n_groups)
            return num / den

    class _ResidualFormHuber(Huber):
        def energy(self, y, data):  # the residuals, squared: the robust energy before 0.5.5
            return AbstractTerm.energy(self, y, data)

    class _IndexedHuber(_ResidualFormHuber):
        def residuals(self, y, data):
            r = self.term.residuals(y, data)
            return r * jnp.sqrt(self.ratio(jnp.sum(r * r, axis=-1, keepdims=True)))

    class _IndexedAcceleration(AccelerationTerm):
        def energy(self, y, data):
            return AbstractTerm.energy(self, y, data)

    def residual_rho(term):
        return _ResidualFormHuber(term=term.term, scale=term.scale) if type(term) is Huber else term

    def earlier(term):
        if type(term) is SymmetricBoneLengthTerm:
            return _IndexedBoneLengthTerm(weight=term.weight, name=term.name)
        if type(term) is Huber:
            return _IndexedHuber(term=term.term, scale=term.scale)
        if type(term) is AccelerationTerm:
            return _IndexedAcceleration(weight=term.weight, name=term.name)
        return term

    return earlier, residual_rho


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, nargs="*", default=[300, 3000])
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--rounds", type=int, default=3, help="alternations of the two forms")
    p.add_argument("--out", type=Path, default=HERE / "results")
    args = p.parse_args(argv)

    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import numpy as np

    import skeljax
    from skeljax import synth
    from skeljax._energy import energy, length_term
    from skeljax._refine import ClipArrays, prepare
    from skeljax._solve import _lengths, _reduced_energy, preconditioner

    earlier, residual_rho = _term_forms()
    config = skeljax.RefineConfig()
    t_start = time.perf_counter()

    def looped(fn):
        vg = jax.value_and_grad(fn)

        @eqx.filter_jit
        def run(x, *a):
            def body(i, c):
                x, total = c
                v, g = vg(x, *a)
                return x + 1e-9 * g, total + v

            return jax.lax.fori_loop(0, LOOP, body, (x, jnp.zeros((), x.dtype)))[1]

        return run

    def timed(run, *a):
        jax.block_until_ready(run(*a))
        ts = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(run(*a))
            ts.append(time.perf_counter() - t0)
        return float(np.median(ts)) / LOOP * 1e3

    rows = []
    for n in args.frames:
        clean = synth.place_in_camera(synth.demo_motion(seconds=n / 30.0, fps=30.0, seed=0), distance=2.5)
        clip = synth.corrupt(clean.frames(slice(0, n)), "moderate", seed=0).clip
        prepared = eqx.filter_jit(prepare)(ClipArrays.from_clip(clip, dtype="float32"), config, clip.topology)
        x0, data, y0 = prepared.y0[0], prepared.data, prepared.y0
        forms = {"now": config.terms, "earlier": tuple(earlier(t) for t in config.terms),
                 "residual rho": tuple(residual_rho(t) for t in config.terms)}
        precond = eqx.filter_jit(preconditioner)(config.terms, y0, data)

        def cases(terms):
            owner = length_term(terms)

            def whole(x, terms, data, y0):
                return energy(terms, (x, _lengths(owner, x, data, y0[1])), data)

            out = {}
            for term in terms:
                def one(x, term, data, y0):
                    return term.energy((x, _lengths(owner, x, data, y0[1])), data)

                out[term.name] = (looped(one), (x0, term, data, y0))
            out["whole energy"] = (looped(whole), (x0, terms, data, y0))
            out["solver objective"] = (looped(_reduced_energy), (jnp.zeros_like(x0), (terms, data, y0, precond)))
            return out

        programs = {form: cases(terms) for form, terms in forms.items()}
        # The two forms agree (value and gradient), so the comparison is of the same function.
        for name, (run_now, a_now) in programs["now"].items():
            for form in ("earlier", "residual rho"):
                run_then, a_then = programs[form][name]
                v_now, v_then = run_now(*a_now), run_then(*a_then)
                if not np.isclose(float(v_now), float(v_then), rtol=1e-4):
                    raise SystemExit(f"{name}: the {form} form disagrees ({float(v_now)} against {float(v_then)})")
        times = {form: {name: [] for name in programs[form]} for form in forms}
        for _ in range(args.rounds):
            for form in forms:
                for name, (run, a) in programs[form].items():
                    times[form][name].append(timed(run, *a))
        for name in programs["now"]:
            now = float(np.median(times["now"][name]))
            then = float(np.median(times["earlier"][name]))
            rho = float(np.median(times["residual rho"][name]))
            rows.append({"frames": n, "case": name, "now_ms": now, "earlier_ms": then, "ratio": now / then,
                         "residual_rho_ms": rho, "ratio_residual_rho": now / rho,
                         "now_rounds_ms": times["now"][name], "earlier_rounds_ms": times["earlier"][name],
                         "residual_rho_rounds_ms": times["residual rho"][name]})
            print(f"{n:6d} {name:18s} now {now:7.3f} ms  earlier {then:7.3f} ms  ratio {now / then:.2f}  "
                  f"residual-form rho {rho:7.3f} ms  ratio {now / rho:.2f}", flush=True)

    wall = time.perf_counter() - t_start
    meta = {
        "command": "python lab/energy_speed.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "wall_s": wall, "jax": jax.__version__, "load_average": os.getloadavg(), "loop": LOOP,
        "repeats": args.repeats, "rounds": args.rounds,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "energy_speed.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    lines = [
        "# One value-and-gradient of the default energy: now beside the earlier form",
        "",
        f"Command: `{meta['command'].strip()}`  ",
        f"Wall time {wall:.0f} s on 2 shared CPU cores (1-minute load average at the end "
        f"{meta['load_average'][0]:.1f}); jax {jax.__version__}, float32. Both forms in one process, "
        f"alternating, {args.rounds} rounds; each entry the median over rounds of the median of {args.repeats} "
        f"calls of a jitted loop of {LOOP} evaluations, per evaluation. See the script's docstring for what "
        "changed.",
        "",
        "`residual ρ`: today's terms with the robust loss's energy formed from its square-rooted residuals "
        "(as before 0.5.5), the closed-form `ρ` alone.",
        "",
        "| frames | value and gradient of | now ms | earlier ms | now / earlier | residual ρ ms | now / residual ρ |",
        "|---:|---|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(f"| {r['frames']} | {r['case']} | {r['now_ms']:.3f} | {r['earlier_ms']:.3f} | {r['ratio']:.2f} "
                     f"| {r['residual_rho_ms']:.3f} | {r['ratio_residual_rho']:.2f} |")
    (args.out / "energy_speed.md").write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
