"""skeljax: differentiable, batched JAX refinement of depth-camera skeletons.

Implements Li, Si, Weinmann, Klein, "Constraint-Based Optimized Human Skeleton Extraction from
Single-Depth Camera", Sensors 2019. See README.md for the equations mapped to functions.
"""

from ._anatomy import (
    BodyLayout as BodyLayout,
    JointLimitTerm as JointLimitTerm,
    PosePrior as PosePrior,
    PosePriorTerm as PosePriorTerm,
    TorsoTerm as TorsoTerm,
    body_frame as body_frame,
    body_layout as body_layout,
    fit_pose_prior as fit_pose_prior,
    pose_features as pose_features,
)
from ._batch import BatchFailure as BatchFailure, refine_batch as refine_batch
from ._clip import INFERRED as INFERRED, NOT_TRACKED as NOT_TRACKED, TRACKED as TRACKED, Clip as Clip
from ._errors import (
    ClusterError as ClusterError,
    FormatError as FormatError,
    InputError as InputError,
    SkeljaxError as SkeljaxError,
)
from ._io import FORMATS as FORMATS, detect_format as detect_format, read as read, write as write
from ._io.bvh import read_bvh as read_bvh
from ._io.mcap import read_mcap as read_mcap, write_mcap as write_mcap
from ._metrics import (
    acceleration_error as acceleration_error,
    bone_length_cv as bone_length_cv,
    bone_lengths as bone_lengths,
    clip_summary as clip_summary,
    joint_error_percentile as joint_error_percentile,
    joint_errors as joint_errors,
    limb_bone_cv as limb_bone_cv,
    lr_asymmetry as lr_asymmetry,
    mean_joint_error as mean_joint_error,
)
from ._config import (
    SOLVERS as SOLVERS,
    RefineConfig as RefineConfig,
    ReferenceLengthOptions as ReferenceLengthOptions,
    TrustOptions as TrustOptions,
    default_terms as default_terms,
    paper_terms as paper_terms,
)
from ._energy import (
    AbstractBoneLengthTerm as AbstractBoneLengthTerm,
    AbstractRobust as AbstractRobust,
    AbstractTerm as AbstractTerm,
    AccelerationTerm as AccelerationTerm,
    Cauchy as Cauchy,
    DampingTerm as DampingTerm,
    DepthAwareObservationTerm as DepthAwareObservationTerm,
    EnergyArgs as EnergyArgs,
    GemanMcClure as GemanMcClure,
    Huber as Huber,
    KnownBoneLengthTerm as KnownBoneLengthTerm,
    ObservationTerm as ObservationTerm,
    PerBoneLengthTerm as PerBoneLengthTerm,
    PredictionTerm as PredictionTerm,
    SymmetricBoneLengthTerm as SymmetricBoneLengthTerm,
    VelocityTerm as VelocityTerm,
    energy as energy,
    energy_terms as energy_terms,
)
from ._refine import (
    ClipArrays as ClipArrays,
    Prepared as Prepared,
    Refined as Refined,
    pad_clips as pad_clips,
    prepare as prepare,
    refine as refine,
    refine_arrays as refine_arrays,
)
from ._timegrid import (
    TimeGrid as TimeGrid,
    TimestampWarning as TimestampWarning,
    grid_period as grid_period,
    to_time_grid as to_time_grid,
)
from ._solve import (
    AbstractStructuredSolver as AbstractStructuredSolver,
    GaussNewtonCG as GaussNewtonCG,
    ResidualProblem as ResidualProblem,
    Solution as Solution,
    TreePreconditioner as TreePreconditioner,
    initial_unknowns as initial_unknowns,
    solve as solve,
)
from ._repetition import (
    AbstractFill as AbstractFill,
    FillResult as FillResult,
    RepetitionFill as RepetitionFill,
)
from ._swaps import (
    AbstractSwapRepair as AbstractSwapRepair,
    SwapResult as SwapResult,
    ViterbiSwaps as ViterbiSwaps,
    swap_counts as swap_counts,
    swap_groups as swap_groups,
)
from ._weighting import (
    AbstractWeighting as AbstractWeighting,
    Evidence as Evidence,
    PaperWeighting as PaperWeighting,
    TrustedWeighting as TrustedWeighting,
    Weights as Weights,
)
from ._trust import (
    angle_weights as angle_weights,
    bone_deviation_flags as bone_deviation_flags,
    bone_tracking_factor as bone_tracking_factor,
    combined_prediction as combined_prediction,
    consecutive_count as consecutive_count,
    prediction_weights as prediction_weights,
    reference_bone_lengths as reference_bone_lengths,
    second_order_predictions as second_order_predictions,
)
from ._topology import (
    PRESETS as PRESETS,
    Topology as Topology,
    get_topology as get_topology,
    load_topology as load_topology,
)

__version__ = "0.3.0"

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


def __getattr__(name: str):
    if name not in _LAZY:
        raise AttributeError(f"module 'skeljax' has no attribute {name!r}")
    import importlib

    module, attr = _LAZY[name]
    value = importlib.import_module(module)
    value = value if attr is None else getattr(value, attr)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_LAZY})
