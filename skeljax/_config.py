"""`RefineConfig`: every choice of the refinement as one immutable object, and its one serialiser.

A configuration composes energy terms (`skeljax._energy`), a weighting (`skeljax._weighting`),
the options of the reference lengths (eq. 1–5) and of trust detection (Sec. 4.3), and an
optimistix minimiser. It round-trips through plain dictionaries (`to_dict` / `from_dict`), which
is the JSON stored in refined NPZ files and, as TOML, what `--config` reads:

```toml
preset = "default"          # or "paper": the base the rest changes
lambda2 = 4.0               # a weight by name (lambda1, lambda2, lambda_accel, damping, or a term's name)

[[terms]]                   # or list the terms outright
type = "Huber"              # a class name (skeljax's, optimistix's) or "package.module:Class"
scale = 0.03
term = { type = "ObservationTerm", weight = 0.2 }
```
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import inspect
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float

from . import _anatomy as A
from . import _energy as E
from . import _prior as P
from ._energy import AbstractTerm, _scalar, length_term
from ._solve import GaussNewtonCG, ResolvedLBFGS
from ._repetition import AbstractFill, RepetitionFill
from ._swaps import AbstractSwapRepair, ViterbiSwaps
from ._tables import build
from ._weighting import AbstractWeighting, PaperWeighting, TrustedWeighting


class ReferenceLengthOptions(eqx.Module):
    """How the reference bone lengths are estimated (eq. 1–5).

    **Fields:**

    - `init_frames`: N, the frames used (the first N); `None` = the whole clip (offline default).
    - `half_tracked`: T for a bone with one tracked joint (paper: 0.8).
    - `max_deviation`: eq. 4's cut-off, as a fraction of l_ref (paper: 0.5).
    - `literal_eq4`: eq. 4 as printed (`1 − d/(l_ref/0.5)`) instead of the continuous ramp.
    - `tracking_in_eq1`, `angle_in_eq3`: also weight eq. 1 by T, and eq. 3 by the angle weight.
    """

    init_frames: int | None = eqx.field(default=None, static=True)
    half_tracked: Float[Array, ""] = eqx.field(default=0.8, converter=_scalar)
    max_deviation: Float[Array, ""] = eqx.field(default=0.5, converter=_scalar)
    literal_eq4: bool = eqx.field(default=False, static=True)
    tracking_in_eq1: bool = eqx.field(default=True, static=True)
    angle_in_eq3: bool = eqx.field(default=True, static=True)

    def __check_init__(self):
        if self.init_frames is not None and self.init_frames < 1:
            raise ValueError(f"init_frames must be ≥ 1 or None, got {self.init_frames}")


class TrustOptions(eqx.Module):
    """The three tests of trust detection (Sec. 4.3).

    **Fields:**

    - `inferred_is_tracked`: whether Kinect's "inferred" state counts as tracked (default False).
    - `bone_tolerance`: θ as a fraction of the reference length (the paper's θ = 10 read as 10 %).
    - `bone_tolerance_min`: floor of that tolerance, metres (0 in the paper preset).
    - `prediction_tolerance`: θ_p, metres (the paper's θ_p = 8 read as 8 cm).
    - `speed_scale`: factor on the topology's per-joint speed limits (m/s); a joint farther than
      `limit / fps` from its prediction is unreliable.
    """

    inferred_is_tracked: bool = eqx.field(default=False, static=True)
    bone_tolerance: Float[Array, ""] = eqx.field(default=0.2, converter=_scalar)
    bone_tolerance_min: Float[Array, ""] = eqx.field(default=0.03, converter=_scalar)
    prediction_tolerance: Float[Array, ""] = eqx.field(default=0.08, converter=_scalar)
    speed_scale: Float[Array, ""] = eqx.field(default=1.0, converter=_scalar)


# Solver names the CLI's `--solver` takes (a boundary convenience; configs hold the objects).
SOLVERS = {"lbfgs": ResolvedLBFGS, "bfgs": optx.BFGS, "nonlinear_cg": optx.NonlinearCG, "gauss_newton": GaussNewtonCG}
DEFAULT_TOLERANCE = 1e-6

# Weight names shared by several terms or naming a built-in term to add when absent.
WEIGHT_ALIASES: dict[str, tuple[str, ...]] = {
    "lambda1": ("observation", "prediction"),
    "lambda2": ("bone_lengths",),
    "lambda_accel": ("acceleration",),
    "lambda_vel": ("velocity",),
}
_ADDABLE = {"acceleration": E.AccelerationTerm, "velocity": E.VelocityTerm, "damping": E.DampingTerm,
            "joint_limits": A.JointLimitTerm, "torso": A.TorsoTerm, "learned_prior": P.LearnedPriorTerm}


def default_terms(
    lambda1=0.2, lambda2=1.0, lambda_accel=0.2, damping=1e-6, observation_scale: float | None = 0.03
) -> tuple[AbstractTerm, ...]:
    """The default composition: eq. 10–11 with a Huber loss (δ = `observation_scale`, metres) on
    the observation part, plus an acceleration penalty and damping; `observation_scale=None` gives
    the plain sum of squares (the default of skeljax 0.1). λ2 = 1, λ_accel = 0.2 and the Huber
    loss were measured best against ground truth (benchmarks/results/accuracy*.md)."""
    observation = E.ObservationTerm(lambda1)
    if observation_scale is not None:
        observation = E.Huber(observation, scale=observation_scale)
    return (
        observation,
        E.PredictionTerm(lambda1),
        E.SymmetricBoneLengthTerm(lambda2),
        E.AccelerationTerm(lambda_accel),
        E.DampingTerm(damping),
    )


def paper_terms(lambda1=0.2, lambda2=8.25, damping=1e-6) -> tuple[AbstractTerm, ...]:
    """The paper's eq. 9: `λ1 E1 + λ2 E2` (λ = 0.2, 8.25), plus the negligible damping."""
    return (E.ObservationTerm(lambda1), E.PredictionTerm(lambda1), E.SymmetricBoneLengthTerm(lambda2), E.DampingTerm(damping))


class RefineConfig(eqx.Module):
    """Every choice of the refinement, as one immutable object.

    **Fields:**

    - `terms`: the energy, a tuple of `AbstractTerm`s (default `default_terms()`: observation
      (Huber, δ = 3 cm) and prediction at λ1 = 0.2, symmetric bone lengths at λ2 = 1,
      acceleration at 0.2, damping).
    - `weighting`: an `AbstractWeighting` (default `TrustedWeighting()`; `PaperWeighting()`).
    - `reference`: `ReferenceLengthOptions` (eq. 1–5); `trust`: `TrustOptions` (Sec. 4.3).
    - `solver`: an optimistix minimiser (default `ResolvedLBFGS(rtol=1e-6, atol=1e-6)`, `optx.LBFGS`
      with a line search that stops at the energy's rounding, finished by a truncated Newton step;
      tolerances on the preconditioned problem, `solve`).
    - `max_steps`: the solver's step cap (never raises: `Refined.converged` says).
    - `time_grid`: place frames with timestamps on their regular time grid before refining
      (`to_time_grid`: dropped frames become not-tracked slots; results are returned at the
      input's frames). Default `True`; `False` treats rows as evenly spaced, as the paper does.
    - `swaps`: the left/right swap repair run before trust detection (`skeljax._swaps`; default
      `ViterbiSwaps()`, measured in benchmarks/results/swaps.md), or `None` for none (the paper).
    - `fill`: a stage filling unreliable limb stretches before the solve (`skeljax._repetition`:
      default `RepetitionFill()`, from the best-matching reliable cycle of the same clip, gated by
      evidence; measured in lab/results/history/accuracy_fill_gated_*.md), or `None` (the paper).

    Flat keywords change the parts by name: `RefineConfig(lambda2=4.0, sigma=2.0, rtol=1e-8)`;
    see `replace`. Continuous parameters are array leaves, so a grid of them can be `vmap`-ed.
    """

    terms: tuple[AbstractTerm, ...]
    weighting: AbstractWeighting
    reference: ReferenceLengthOptions
    trust: TrustOptions
    solver: optx.AbstractMinimiser
    max_steps: int = eqx.field(static=True)
    time_grid: bool = eqx.field(static=True)
    swaps: AbstractSwapRepair | None
    fill: AbstractFill | None

    def __init__(
        self,
        terms: tuple[AbstractTerm, ...] | None = None,
        weighting: AbstractWeighting | None = None,
        reference: ReferenceLengthOptions | None = None,
        trust: TrustOptions | None = None,
        solver: optx.AbstractMinimiser | str | None = None,
        max_steps: int = 3000,
        time_grid: bool = True,
        swaps: AbstractSwapRepair | None | bool = True,
        fill: AbstractFill | None | bool = True,
        **changes,
    ):
        if isinstance(solver, str):  # a name, as `replace` takes it
            changes = {"solver": solver, **changes}
            solver = None
        self.terms = default_terms() if terms is None else tuple(terms)
        self.weighting = TrustedWeighting() if weighting is None else weighting
        self.reference = ReferenceLengthOptions() if reference is None else reference
        self.trust = TrustOptions() if trust is None else trust
        self.solver = ResolvedLBFGS(rtol=DEFAULT_TOLERANCE, atol=DEFAULT_TOLERANCE) if solver is None else solver
        self.max_steps = int(max_steps)
        self.time_grid = bool(time_grid)
        self.swaps = _swaps_part(swaps)
        self.fill = _fill_part(fill)
        if changes:
            changed = _replace(self, changes)
            for f in dataclasses.fields(self):
                setattr(self, f.name, getattr(changed, f.name))

    def __check_init__(self):
        for t in self.terms:
            if not isinstance(t, AbstractTerm):
                raise ValueError(f"terms must be AbstractTerm instances, got {type(t).__name__}")
        names = [t.name for t in self.terms]
        duplicated = sorted({n for n in names if names.count(n) > 1})
        if duplicated:
            raise ValueError(f"term names must be unique (they address weights and values); repeated: {duplicated}")
        length_term(self.terms)
        if not isinstance(self.weighting, AbstractWeighting):
            raise ValueError(f"weighting must be an AbstractWeighting, got {type(self.weighting).__name__}")
        if not isinstance(self.solver, optx.AbstractMinimiser):
            raise ValueError(f"solver must be an optimistix minimiser, got {type(self.solver).__name__}")
        if self.max_steps < 1:
            raise ValueError(f"max_steps must be ≥ 1, got {self.max_steps}")
        if self.swaps is not None and not isinstance(self.swaps, AbstractSwapRepair):
            raise ValueError(f"swaps must be an AbstractSwapRepair or None, got {type(self.swaps).__name__}")
        if self.fill is not None and not isinstance(self.fill, AbstractFill):
            raise ValueError(f"fill must be an AbstractFill or None, got {type(self.fill).__name__}")

    # -- presets ---------------------------------------------------------------------
    @classmethod
    def paper(cls, **changes) -> RefineConfig:
        """The paper's choices, read literally: λ = 0.2 / 8.25, no acceleration penalty,
        `PaperWeighting` (eq. 12–13 as printed), eq. 4 as printed, the angle weight only in eq. 1
        and T only in eq. 3, N = 30 frames (one second at 30 Hz; the paper leaves N open),
        θ = 10 % with no floor, no swap repair."""
        base = cls(
            terms=paper_terms(),
            weighting=PaperWeighting(),
            reference=ReferenceLengthOptions(init_frames=30, literal_eq4=True, tracking_in_eq1=False, angle_in_eq3=False),
            trust=TrustOptions(bone_tolerance=0.10, bone_tolerance_min=0.0),
            swaps=None,
            fill=None,
        )
        return _replace(base, changes) if changes else base

    # -- weights by name -------------------------------------------------------------
    def term(self, name: str) -> AbstractTerm:
        """The term called `name`."""
        for t in self.terms:
            if t.name == name:
                return t
        raise ValueError(f"no term named {name!r}; the terms are {[t.name for t in self.terms]}")

    def weight(self, name: str, default: float | None = None) -> Any:
        """The weight called `name`: a term's name, or an alias (`lambda1`: observation and
        prediction, `lambda2`: bone lengths, `lambda_accel`: acceleration). `default` when no
        such term exists (else `ValueError`)."""
        for n in WEIGHT_ALIASES.get(name, (name,)):
            for t in self.terms:
                if t.name == n:
                    return t.weight
        if default is not None:
            return _scalar(default)
        raise ValueError(f"no weight named {name!r}; the terms are {[t.name for t in self.terms]}")

    @property
    def lambda1(self) -> Any:
        return self.weight("lambda1")

    @property
    def lambda2(self) -> Any:
        return self.weight("lambda2")

    @property
    def lambda_accel(self) -> Any:
        return self.weight("lambda_accel", 0.0)

    def weight_names(self) -> list[str]:
        """The names `weight`, `replace` and the searches take."""
        aliases = [a for a, names in WEIGHT_ALIASES.items() if any(t.name in names for t in self.terms)]
        return aliases + [t.name for t in self.terms]

    def with_weight(self, name: str, value) -> RefineConfig:
        """A copy with the weight called `name` set to `value` (any batch shape: lanes of a grid).
        A missing acceleration, velocity or damping term is added."""
        targets = WEIGHT_ALIASES.get(name, (name,))
        hit = [i for i, t in enumerate(self.terms) if t.name in targets]
        if not hit:
            missing = next((n for n in targets if n in _ADDABLE), None)
            if missing is None:
                raise ValueError(
                    f"no weight named {name!r}; weights: {self.weight_names()} (and {sorted(_ADDABLE)}, added on demand)"
                )
            terms = (*self.terms, _ADDABLE[missing]())
            return dataclasses.replace(self, terms=terms).with_weight(name, value)
        terms = list(self.terms)
        for i in hit:
            terms[i] = terms[i].with_weight(value)
        # tree_at keeps the structure (and skips __init__), so batched values pass through.
        return eqx.tree_at(lambda c: c.terms, self, tuple(terms))

    def replace(self, **changes) -> RefineConfig:
        """A copy with parts changed. Keywords: any field (`terms`, `weighting`, `reference`,
        `trust`, `solver`, `max_steps`); a weight by name (`lambda1`, `lambda2`, `lambda_accel`,
        `damping`, or a term's name); a field of the weighting (`sigma`, `unreliable_weight`, …),
        of `reference` (`init_frames`, …) or of `trust` (`bone_tolerance`, …); `rtol`, `atol`
        (the solver's); `solver` also as a name (`"lbfgs"`, `"bfgs"`, `"nonlinear_cg"`, `"gauss_newton"`)."""
        return _replace(self, changes)

    # -- serialisation ---------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Plain data (JSON/TOML-able): every part with its `type` and fields."""
        return {
            "terms": [to_dict(t) for t in self.terms],
            "weighting": to_dict(self.weighting),
            "reference": to_dict(self.reference),
            "trust": to_dict(self.trust),
            "solver": to_dict(self.solver),
            "max_steps": self.max_steps,
            "time_grid": self.time_grid,
            "swaps": to_dict(self.swaps) if self.swaps is not None else False,
            "fill": to_dict(self.fill) if self.fill is not None else False,
        }

    def to_json(self) -> str:
        return json.dumps(self.summary(), sort_keys=True)

    def summary(self) -> dict[str, Any]:
        """`to_dict` plus the flat names scripts read (`lambda1`, `lambda2`, `lambda_accel`,
        `rtol`, `atol`); `from_dict` reads it back to the same configuration."""
        out = self.to_dict()
        for name in ("lambda1", "lambda2", "lambda_accel"):
            value = self.weight(name, 0.0)
            if np.ndim(value) == 0:
                out[name] = float(value)
        for name in ("rtol", "atol"):
            if isinstance(getattr(self.solver, name, None), (int, float)):
                out[name] = float(getattr(self.solver, name))
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> RefineConfig:
        """The inverse of `to_dict`; also takes `preset` ("default" or "paper") as the base and
        flat keywords as in `replace`. Raises `ValueError` naming an unknown field."""
        data = dict(data)
        preset = data.pop("preset", "default")
        if preset not in ("default", "paper"):
            raise ValueError(f"preset must be 'default' or 'paper', got {preset!r}")
        base = cls.paper() if preset == "paper" else cls()
        parts: dict[str, Any] = {}
        if "terms" in data:
            terms = data.pop("terms")
            if not isinstance(terms, list):
                raise ValueError("terms must be a list of tables, each with a 'type'")
            parts["terms"] = tuple(from_dict(t, "terms") for t in terms)
        if "weighting" in data:
            w = data.pop("weighting")
            parts["weighting"] = {"paper": PaperWeighting(), "trusted": TrustedWeighting()}[w] if w in ("paper", "trusted") else from_dict(w, "weighting")
        for key, kind in (("reference", ReferenceLengthOptions), ("trust", TrustOptions)):
            if key in data:
                value = data.pop(key)
                if not isinstance(value, Mapping):
                    raise ValueError(f"{key} must be a table of fields")
                parts[key] = from_dict({"type": kind.__name__, **value}, key)
        if "swaps" in data:
            value = data.pop("swaps")
            if isinstance(value, Mapping):
                value = from_dict({"type": "ViterbiSwaps", **value}, "swaps")
            elif value is not None and not isinstance(value, bool):
                raise ValueError(f"swaps must be true, false or a table of fields, got {value!r}")
            parts["swaps"] = _swaps_part(value)
        if "fill" in data:
            value = data.pop("fill")
            if isinstance(value, Mapping):
                value = from_dict({"type": "RepetitionFill", **value}, "fill")
            elif value is not None and not isinstance(value, bool):
                raise ValueError(f"fill must be true, false or a table of fields, got {value!r}")
            parts["fill"] = _fill_part(value)
        if isinstance(data.get("solver"), Mapping):
            parts["solver"] = from_dict(data.pop("solver"), "solver")
        if parts:
            base = dataclasses.replace(base, **parts)
        return _replace(base, data) if data else base

    @classmethod
    def from_json(cls, text: str) -> RefineConfig:
        return cls.from_dict(json.loads(text))

    @classmethod
    def load(cls, path: str | Path) -> RefineConfig:
        """Read a TOML (`.toml`) or JSON configuration file. Raises `ValueError`/`OSError`."""
        path = Path(path)
        text = path.read_text()
        if path.suffix.lower() == ".toml":
            import tomllib

            return cls.from_dict(tomllib.loads(text))
        return cls.from_dict(json.loads(text))


def _swaps_part(value) -> AbstractSwapRepair | None:
    """`swaps=` as given: a detector, `None`/`False` (off) or `True` (the default `ViterbiSwaps()`)."""
    if value is True:
        return ViterbiSwaps()
    if value is False or value is None:
        return None
    return value


def _fill_part(value) -> AbstractFill | None:
    """`fill=` as given: a fill stage, `None`/`False` (off) or `True` (`RepetitionFill()`)."""
    if value is True:
        return RepetitionFill()
    if value is False or value is None:
        return None
    return value


def _field_names(obj) -> list[str]:
    return [f.name for f in dataclasses.fields(obj)]


def _replace(config: RefineConfig, changes: Mapping[str, Any]) -> RefineConfig:
    changes = dict(changes)
    direct = {k: changes.pop(k) for k in ("terms", "weighting", "reference", "trust", "max_steps", "time_grid") if k in changes}
    if "swaps" in changes:
        direct["swaps"] = _swaps_part(changes.pop("swaps"))
    if "fill" in changes:
        direct["fill"] = _fill_part(changes.pop("fill"))
    if isinstance(changes.get("solver"), optx.AbstractMinimiser):
        direct["solver"] = changes.pop("solver")
    if "terms" in direct:
        direct["terms"] = tuple(direct["terms"])
    out = dataclasses.replace(config, **direct) if direct else config
    solver_name = changes.pop("solver", None)
    rtol, atol = changes.pop("rtol", None), changes.pop("atol", None)
    if solver_name is not None:
        if solver_name not in SOLVERS:
            raise ValueError(f"unknown solver {solver_name!r}; expected one of {sorted(SOLVERS)}")
        old = out.solver
        out = dataclasses.replace(out, solver=SOLVERS[solver_name](
            rtol=getattr(old, "rtol", DEFAULT_TOLERANCE), atol=getattr(old, "atol", DEFAULT_TOLERANCE)))
    if rtol is not None or atol is not None:
        s = out.solver
        try:
            s = eqx.tree_at(lambda x: x.rtol, s, float(rtol)) if rtol is not None else s
            s = eqx.tree_at(lambda x: x.atol, s, float(atol)) if atol is not None else s
        except AttributeError:
            raise ValueError(f"solver {type(s).__name__} has no rtol/atol") from None
        out = dataclasses.replace(out, solver=s)
    sub = {"weighting": {}, "reference": {}, "trust": {}, "swaps": {}}
    swap_fields = _field_names(out.swaps) if out.swaps is not None else []
    weights = {}
    unknown = []
    for key, value in changes.items():
        if key in _field_names(out.weighting):
            sub["weighting"][key] = value
        elif key in _field_names(out.reference):
            sub["reference"][key] = value
        elif key in _field_names(out.trust):
            sub["trust"][key] = value
        elif key in swap_fields:
            sub["swaps"][key] = value
        elif key in WEIGHT_ALIASES or key in _ADDABLE or any(t.name == key for t in out.terms):
            weights[key] = value
        else:
            unknown.append(key)
    if unknown:
        valid = sorted(
            set(_field_names(out.weighting) + _field_names(out.reference) + _field_names(out.trust) + out.weight_names())
            | set(WEIGHT_ALIASES) | set(_ADDABLE) | {"terms", "weighting", "reference", "trust", "solver", "max_steps", "time_grid", "rtol", "atol"}
            | set(swap_fields) | set(WEIGHT_ALIASES) | set(_ADDABLE)
            | {"terms", "weighting", "reference", "trust", "solver", "max_steps", "rtol", "atol", "swaps", "fill"}
        )
        raise ValueError(
            f"unknown configuration field(s) {sorted(unknown)} for {type(out.weighting).__name__}; valid: {', '.join(valid)}"
        )
    parts = {}
    for key, fields in sub.items():
        if fields:
            part = getattr(out, key)
            # Rebuild through __init__ so that converters and checks run on the new values.
            current = {n: getattr(part, n) for n in _field_names(part)}
            parts[key] = type(part)(**{**current, **fields})
    if parts:
        out = dataclasses.replace(out, **parts)
    for name, value in weights.items():
        if value is None:
            continue
        if float(np.max(np.asarray(value))) == 0.0 and not any(t.name in WEIGHT_ALIASES.get(name, (name,)) for t in out.terms):
            continue  # a zero weight on an absent term: nothing to add
        out = out.with_weight(name, _scalar(value))
    return out


# ---------------------------------------------------------------------------------------
# Generic (de)serialisation of the parts


@functools.cache
def _builtin_classes() -> dict[str, type]:
    from . import _repetition as R
    from . import _swaps as S
    from . import _weighting as W

    classes: dict[str, type] = {}
    for module in (E, W, S, R, A, P):
        for name, obj in vars(module).items():
            if isinstance(obj, type) and issubclass(obj, eqx.Module) and not name.startswith("_"):
                classes[name] = obj
    classes["GaussNewtonCG"] = GaussNewtonCG
    classes["ResolvedLBFGS"] = ResolvedLBFGS
    classes["ReferenceLengthOptions"] = ReferenceLengthOptions
    classes["TrustOptions"] = TrustOptions
    return classes


def _type_name(cls: type) -> str:
    builtin = _builtin_classes()
    if builtin.get(cls.__name__) is cls or getattr(optx, cls.__name__, None) is cls:
        return cls.__name__
    return f"{cls.__module__}:{cls.__qualname__}"


def _resolve(name: str, where: str) -> type:
    builtin = _builtin_classes()
    if name in builtin:
        return builtin[name]
    if ":" not in name and isinstance(getattr(optx, name, None), type):
        return getattr(optx, name)
    module, _, qual = name.partition(":") if ":" in name else name.rpartition(".")
    if not module:
        raise ValueError(f"{where}: unknown type {name!r}; built in: {', '.join(sorted(builtin))} "
                         "(or an optimistix solver, or 'package.module:Class')")
    try:
        obj: Any = importlib.import_module(module)
        for part in qual.split("."):
            obj = getattr(obj, part)
    except (ImportError, AttributeError) as e:
        raise ValueError(f"{where}: cannot import {name!r}: {e}") from None
    if not isinstance(obj, type):
        raise ValueError(f"{where}: {name!r} is not a class")
    return obj


def _plain(value):
    if isinstance(value, eqx.Module):
        return to_dict(value)
    if isinstance(value, (jax.Array, np.ndarray, np.generic)):
        a = np.asarray(value)
        return a.item() if a.ndim == 0 else a.tolist()
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    return value


def to_dict(obj: eqx.Module) -> dict[str, Any]:
    """`{"type": ..., field: value, ...}` for a term, weighting, options object or solver."""
    out: dict[str, Any] = {"type": _type_name(type(obj))}
    if isinstance(obj, optx.AbstractMinimiser):
        # Solvers: the plain constructor arguments (functions and sub-solvers keep their defaults).
        for p in inspect.signature(type(obj)).parameters.values():
            v = getattr(obj, p.name, None)
            if isinstance(v, (bool, int, float, str)):
                out[p.name] = v
        return out
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if v is not None:
            out[f.name] = _plain(v)
    return out


def from_dict(data: Any, where: str = "config") -> Any:
    """The object `to_dict` described: nested tables with a `type` are built recursively."""
    if not isinstance(data, Mapping) or "type" not in data:
        raise ValueError(f"{where}: expected a table with a 'type', got {data!r}")
    data = dict(data)
    cls = _resolve(str(data.pop("type")), where)
    kwargs = {}
    for key, value in data.items():
        if isinstance(value, Mapping) and "type" in value:
            value = from_dict(value, f"{where}.{key}")
        elif isinstance(value, list) and value and all(isinstance(v, Mapping) for v in value):
            value = tuple(from_dict(v, f"{where}.{key}") for v in value)
        kwargs[key] = value
    return build(cls, kwargs, where)
