"""skeljax: differentiable, batched JAX refinement of depth-camera skeletons.

Implements Li, Si, Weinmann, Klein, "Constraint-Based Optimized Human Skeleton Extraction from
Single-Depth Camera", Sensors 2019. See README.md for the equations mapped to functions.
"""

from typing import TYPE_CHECKING

if TYPE_CHECKING:  # what static tools see; at run time each name is imported on first use (below)
    from ._anatomy import BodyLayout as BodyLayout
    from ._anatomy import JointLimitTerm as JointLimitTerm
    from ._anatomy import PosePrior as PosePrior
    from ._anatomy import PosePriorTerm as PosePriorTerm
    from ._anatomy import TorsoTerm as TorsoTerm
    from ._anatomy import body_frame as body_frame
    from ._anatomy import body_layout as body_layout
    from ._anatomy import fit_pose_prior as fit_pose_prior
    from ._anatomy import pose_features as pose_features
    from ._batch import BatchFailure as BatchFailure
    from ._batch import BucketPlan as BucketPlan
    from ._batch import refine_batch as refine_batch
    from ._clip import INFERRED as INFERRED
    from ._clip import NOT_TRACKED as NOT_TRACKED
    from ._clip import TRACKED as TRACKED
    from ._clip import Clip as Clip
    from ._config import SOLVERS as SOLVERS
    from ._config import ReferenceLengthOptions as ReferenceLengthOptions
    from ._config import RefineConfig as RefineConfig
    from ._config import TrustOptions as TrustOptions
    from ._config import default_terms as default_terms
    from ._config import paper_terms as paper_terms
    from ._energy import AbstractBoneLengthTerm as AbstractBoneLengthTerm
    from ._energy import AbstractRobust as AbstractRobust
    from ._energy import AbstractTerm as AbstractTerm
    from ._energy import AccelerationTerm as AccelerationTerm
    from ._energy import Cauchy as Cauchy
    from ._energy import DampingTerm as DampingTerm
    from ._energy import DepthAwareObservationTerm as DepthAwareObservationTerm
    from ._energy import EnergyArgs as EnergyArgs
    from ._energy import GemanMcClure as GemanMcClure
    from ._energy import Huber as Huber
    from ._energy import KnownBoneLengthTerm as KnownBoneLengthTerm
    from ._energy import ObservationTerm as ObservationTerm
    from ._energy import PerBoneLengthTerm as PerBoneLengthTerm
    from ._energy import PredictionTerm as PredictionTerm
    from ._energy import SymmetricBoneLengthTerm as SymmetricBoneLengthTerm
    from ._prior import LearnedPriorTerm as LearnedPriorTerm
    from ._prior import MotionPrior as MotionPrior
    from ._prior import load_motion_prior as load_motion_prior
    from ._prior import train_motion_prior as train_motion_prior
    from ._energy import VelocityTerm as VelocityTerm
    from ._energy import energy as energy
    from ._energy import energy_terms as energy_terms
    from ._errors import ClusterError as ClusterError
    from ._errors import FormatError as FormatError
    from ._errors import InputError as InputError
    from ._errors import SkeljaxError as SkeljaxError
    from ._io import FORMATS as FORMATS
    from ._io import detect_format as detect_format
    from ._io import read as read
    from ._io import write as write
    from ._io.bvh import read_bvh as read_bvh
    from ._io.mcap import read_mcap as read_mcap
    from ._io.mcap import write_mcap as write_mcap
    from ._metrics import acceleration_error as acceleration_error
    from ._metrics import bone_length_cv as bone_length_cv
    from ._metrics import bone_lengths as bone_lengths
    from ._metrics import clip_summary as clip_summary
    from ._metrics import joint_error_percentile as joint_error_percentile
    from ._metrics import joint_errors as joint_errors
    from ._metrics import limb_bone_cv as limb_bone_cv
    from ._metrics import lr_asymmetry as lr_asymmetry
    from ._metrics import mean_joint_error as mean_joint_error
    from ._refine import ClipArrays as ClipArrays
    from ._refine import Prepared as Prepared
    from ._refine import Refined as Refined
    from ._refine import pad_clips as pad_clips
    from ._refine import prepare as prepare
    from ._refine import refine as refine
    from ._refine import refine_arrays as refine_arrays
    from ._repetition import AbstractFill as AbstractFill
    from ._repetition import FillResult as FillResult
    from ._repetition import RepetitionFill as RepetitionFill
    from ._solve import AbstractStructuredSolver as AbstractStructuredSolver
    from ._solve import GaussNewtonCG as GaussNewtonCG
    from ._solve import ResidualProblem as ResidualProblem
    from ._solve import ResolvedArmijo as ResolvedArmijo
    from ._solve import ResolvedLBFGS as ResolvedLBFGS
    from ._solve import Solution as Solution
    from ._solve import TreePreconditioner as TreePreconditioner
    from ._solve import initial_unknowns as initial_unknowns
    from ._solve import solve as solve
    from ._swaps import AbstractSwapRepair as AbstractSwapRepair
    from ._swaps import SwapResult as SwapResult
    from ._swaps import ViterbiSwaps as ViterbiSwaps
    from ._swaps import swap_counts as swap_counts
    from ._swaps import swap_groups as swap_groups
    from ._timegrid import TimeGrid as TimeGrid
    from ._timegrid import TimestampWarning as TimestampWarning
    from ._timegrid import grid_period as grid_period
    from ._timegrid import to_time_grid as to_time_grid
    from ._topology import PRESETS as PRESETS
    from ._topology import Topology as Topology
    from ._topology import get_topology as get_topology
    from ._topology import load_topology as load_topology
    from ._trust import angle_weights as angle_weights
    from ._trust import bone_deviation_flags as bone_deviation_flags
    from ._trust import bone_tracking_factor as bone_tracking_factor
    from ._trust import combined_prediction as combined_prediction
    from ._trust import consecutive_count as consecutive_count
    from ._trust import prediction_weights as prediction_weights
    from ._trust import reference_bone_lengths as reference_bone_lengths
    from ._trust import second_order_predictions as second_order_predictions
    from ._weighting import AbstractWeighting as AbstractWeighting
    from ._weighting import Evidence as Evidence
    from ._weighting import PaperWeighting as PaperWeighting
    from ._weighting import TrustedWeighting as TrustedWeighting
    from ._weighting import Weights as Weights

__version__ = "0.5.15"

# Imported on first use (PEP 562), so that `skeljax refine` does not pay for them at start-up.
_LAZY = {
    "search": ("skeljax.search", None),
    "synth": ("skeljax.synth", None),
    "MultiStream": ("skeljax._stream", "MultiStream"),
    "Stream": ("skeljax._stream", "Stream"),
    "StreamFrame": ("skeljax._stream", "StreamFrame"),
    "StreamOptions": ("skeljax._stream", "StreamOptions"),
    "AbstractWindowSolver": ("skeljax._window", "AbstractWindowSolver"),
    "WindowGaussNewton": ("skeljax._window", "WindowGaussNewton"),
    "WindowGaussNewtonCG": ("skeljax._window", "WindowGaussNewtonCG"),
    "WindowLBFGS": ("skeljax._window", "WindowLBFGS"),
}
# The public names by the private module that defines them, imported on first use as well:
# `import skeljax` (and `python -m skeljax`) costs neither JAX nor equinox nor optimistix until
# something needs them, so a warm `skeljax refine` can run without them (`skeljax._cli._lean`).
# tests/test_cli_lean.py checks that this table and the `TYPE_CHECKING` block name the same things.
_EXPORTS: dict[str, tuple[str, ...]] = {
    "skeljax._anatomy": (
        "BodyLayout", "JointLimitTerm", "PosePrior", "PosePriorTerm", "TorsoTerm", "body_frame", "body_layout",
        "fit_pose_prior", "pose_features"
    ),
    "skeljax._batch": ("BatchFailure", "BucketPlan", "refine_batch"),
    "skeljax._prior": ("LearnedPriorTerm", "MotionPrior", "load_motion_prior", "train_motion_prior"),
    "skeljax._clip": ("INFERRED", "NOT_TRACKED", "TRACKED", "Clip"),
    "skeljax._errors": ("ClusterError", "FormatError", "InputError", "SkeljaxError"),
    "skeljax._io": ("FORMATS", "detect_format", "read", "write"),
    "skeljax._io.bvh": ("read_bvh",),
    "skeljax._io.mcap": ("read_mcap", "write_mcap"),
    "skeljax._metrics": (
        "acceleration_error", "bone_length_cv", "bone_lengths", "clip_summary", "joint_error_percentile",
        "joint_errors", "limb_bone_cv", "lr_asymmetry", "mean_joint_error"
    ),
    "skeljax._config": (
        "SOLVERS", "RefineConfig", "ReferenceLengthOptions", "TrustOptions", "default_terms", "paper_terms"
    ),
    "skeljax._energy": (
        "AbstractBoneLengthTerm", "AbstractRobust", "AbstractTerm", "AccelerationTerm", "Cauchy", "DampingTerm",
        "DepthAwareObservationTerm", "EnergyArgs", "GemanMcClure", "Huber", "KnownBoneLengthTerm",
        "ObservationTerm", "PerBoneLengthTerm", "PredictionTerm", "SymmetricBoneLengthTerm", "VelocityTerm",
        "energy", "energy_terms"
    ),
    "skeljax._refine": ("ClipArrays", "Prepared", "Refined", "pad_clips", "prepare", "refine", "refine_arrays"),
    "skeljax._timegrid": ("TimeGrid", "TimestampWarning", "grid_period", "to_time_grid"),
    "skeljax._solve": (
        "AbstractStructuredSolver", "GaussNewtonCG", "ResidualProblem", "ResolvedArmijo", "ResolvedLBFGS",
        "Solution", "TreePreconditioner", "initial_unknowns", "solve"
    ),
    "skeljax._repetition": ("AbstractFill", "FillResult", "RepetitionFill"),
    "skeljax._swaps": ("AbstractSwapRepair", "SwapResult", "ViterbiSwaps", "swap_counts", "swap_groups"),
    "skeljax._weighting": ("AbstractWeighting", "Evidence", "PaperWeighting", "TrustedWeighting", "Weights"),
    "skeljax._trust": (
        "angle_weights", "bone_deviation_flags", "bone_tracking_factor", "combined_prediction", "consecutive_count",
        "prediction_weights", "reference_bone_lengths", "second_order_predictions"
    ),
    "skeljax._topology": ("PRESETS", "Topology", "get_topology", "load_topology"),
}
_LAZY.update({name: (module, name) for module, names in _EXPORTS.items() for name in names})
__all__ = [name for names in _EXPORTS.values() for name in names]  # what `from skeljax import *` took before


def __getattr__(name: str):
    import importlib.util

    if name not in _LAZY:
        # A submodule reached as an attribute (`skeljax._metrics`), as when every module was
        # imported eagerly.
        if not name.startswith("__") and importlib.util.find_spec(f"skeljax.{name}") is not None:
            return importlib.import_module(f"skeljax.{name}")
        raise AttributeError(f"module 'skeljax' has no attribute {name!r}")

    module, attr = _LAZY[name]
    value = importlib.import_module(module)
    value = value if attr is None else getattr(value, attr)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_LAZY})
