"""Training configuration: everything that shapes a trained model besides the data.

``TrainConfig`` (its checks refuse contradictory settings with a UsageError),
``paper_preset`` (the paper's pipeline as published) and the choices ``rig train`` offers
(``PRESETS``, ``KALMAN_INPUTS``).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from dataset.errors import UsageError, check_choice
from estimators.features import FeatureParams
from estimators.filtering import FILTER_MODES
from estimators.fusion import KALMAN_FITS

#: What the Kalman filter may observe as the force: the spatial stream alone (the paper's), or
#: the spatial model with the temporal stream's integrals stacked in.
KALMAN_INPUTS: tuple[str, ...] = ("spatial", "stacked")


def model_families() -> tuple[str, ...]:
    """The model families a stream's ensemble may search (``candidates``); the colour model's
    estimate is offered to the spatial ensemble by itself, not searched."""
    from estimators.models import candidate_models

    return tuple(k for k in candidate_models() if k != "colour_estimate")


@dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """Everything that shapes a trained model besides the data."""

    # per-frame feature parameters (preprocessing, spatial, temporal)
    features: FeatureParams = field(default_factory=FeatureParams)
    # low-pass filter of features and labels: "zero_phase" (offline) or "causal" (online)
    filter_mode: str = "zero_phase"
    cutoff_hz: float = 3.0
    filter_order: int = 1
    # model families searched for each stream
    candidates: tuple[str, ...] = ("ridge", "knn", "extra_trees", "hist_gb")
    # time-blocked CV folds and guard rows removed around each held-out fold
    n_folds: int = 5
    cv_guard_frames: int = 60
    # spatial lag compensation (not in the paper): append the change of each spatial feature
    # over this many frames (centred for zero_phase, backward for causal); 0 disables
    spatial_delta_frames: int = 10
    # spatial lag compensation, offline only (not in the paper): frame k uses the spatial
    # features of frame k + lead (clamped at the run's end): skin colour lags force
    spatial_lead_frames: int = 18
    # temporal -> spatial stacking (not in the paper): the spatial model also gets leaky
    # integrals of the temporal stream's prediction (out-of-fold on training rows) with these
    # time constants (s); the integral of the force difference carries the force itself,
    # without the colour's lag and saturation. () disables
    spatial_integral_tau_s: tuple[float, ...] = (0.05, 0.1, 0.25, 0.5)
    # ... and the anti-causal integrals too (force now minus force later); zero_phase only
    # (ignored with the causal filter)
    spatial_integral_backward: bool = True
    # fingertip colour map (not in the paper; estimators/colourmap.py): a linear model on the
    # hand-stabilised grid of cell colours around the fingertips; its
    # prediction (out-of-fold on training rows) is one more spatial feature. Used when the
    # features hold a colour map; False: ignored
    colour_map: bool = True
    # also give the colour model the cells' changes over spatial_delta_frames (off: the
    # time-blocked CV of the hand-stabilised map is better without them; docs/results.md)
    colour_deltas: bool = False
    # the colour model's inputs: frame k uses the cells of frame k + lead (offline only, like
    # spatial_lead_frames: the fingertip outline follows force through the tissue's lag). The
    # lead is chosen among colour_lead_candidates by the colour model's time-blocked CV
    # (ignored with the causal filter: 0); colour_lead_frames is the one a fitted model uses
    colour_lead_candidates: tuple[int, ...] = (0, 1, 2)
    colour_lead_frames: int = 0
    # the temporal stream's inputs: frame k uses the flow histograms of frame k + lead
    # (offline only: the soft tissue follows force with a lag, 0.04 s in the synthetic scene,
    # so the flow that shows a force change comes a frame or two after it). Chosen among
    # temporal_lead_candidates by the temporal model's time-blocked CV (0 with the causal
    # filter); temporal_lead_frames is the one a fitted model uses. Off by default: it
    # lowers the temporal CV, but the fused estimate's training-block MSE rises
    # (docs/results.md); (0, 1, 2, 3) searches
    temporal_lead_candidates: tuple[int, ...] = (0,)
    temporal_lead_frames: int = 0
    # the spatial ensemble may also take the colour model's estimate as it is (ensemble
    # selection weighs it against the fitted families by the same CV): trees cannot read
    # above the forces of their leaves, the linear colour model extrapolates further
    spatial_colour_estimate: bool = True
    # where the fingertip ROI has no skin (the HSV features failed) but the colour map has a
    # row (it does not use the skin mask), the spatial estimate is the colour model's alone
    spatial_colour_fallback: bool = True
    # low-pass cut-off of the colour map's cells, Hz (not in the paper; None: cutoff_hz). The
    # cells average tens of pixels each, and the PLS model thousands of cells, so they need
    # less smoothing than the paper's histograms: at 3 Hz (filtfilt, order 1) a 2-3 Hz clench
    # reaches the model at 0.69-0.50 of its size (0.97-0.93 at 10 Hz), while the label is not
    # filtered. Chosen by the colour model's time-blocked CV on the training rows
    # (docs/results.md)
    colour_cutoff_hz: float | None = 10.0
    # model families searched for the colour map (thousands of correlated inputs: PLS)
    colour_candidates: tuple[str, ...] = ("pls8", "pls16", "pls8_sat", "pls16_sat")
    # EM iterations for the Kalman covariances (0: keep the paper's initial values)
    kalman_em_iter: int = 20
    # Kalman Q, R: "em" (the paper), "supervised" (against the labels) or "auto" (the one
    # with the lower training-block MSE)
    kalman_fit: str = "auto"
    # what the Kalman filter observes as force: "spatial" (the spatial stream alone, the
    # paper's fusion: the filter then combines two independent streams, and the fused row
    # shows what the filter and the temporal stream add to the picture) or "stacked" (the
    # spatial model with the temporal integrals, which already holds the temporal stream:
    # the filter would count that evidence twice)
    kalman_input: str = "spatial"
    # label range for scaling the paper's covariances (None: the training label range)
    label_range_N: float | None = None
    seed: int = 0
    n_jobs: int = 2

    @property
    def colour_leads(self) -> tuple[int, ...]:
        """Colour-model leads to choose from (only 0 with the causal filter)."""
        return self._offline_leads(self.colour_lead_candidates)

    @property
    def temporal_leads(self) -> tuple[int, ...]:
        """Temporal-stream leads to choose from (only 0 with the causal filter)."""
        return self._offline_leads(self.temporal_lead_candidates)

    def _offline_leads(self, candidates: tuple[int, ...]) -> tuple[int, ...]:
        """``candidates`` without repeats (only 0 with the causal filter: a lead looks ahead)."""
        if self.filter_mode == "causal":
            return (0,)
        return tuple(dict.fromkeys(candidates)) or (0,)

    def colour_filter(self, fps: float) -> TrainConfig:
        """This configuration with the colour map's cut-off as the filter's (at most 0.4 of
        the frame rate ``fps``, so a slow camera keeps the default usable)."""
        if self.colour_cutoff_hz is None or self.colour_cutoff_hz == self.cutoff_hz:
            return self
        return replace(self, cutoff_hz=min(self.colour_cutoff_hz, 0.4 * fps))

    @property
    def integral_backward(self) -> bool:
        """Anti-causal integrals in use (offline filter only)."""
        return self.spatial_integral_backward and self.filter_mode == "zero_phase"

    def __post_init__(self) -> None:
        if self.spatial_lead_frames and self.filter_mode == "causal":
            raise UsageError("spatial_lead_frames looks into the future; it needs zero_phase")
        check_choice("filter_mode", (self.filter_mode,), FILTER_MODES)
        if self.n_folds < 2:
            raise UsageError(f"n_folds must be >= 2, got {self.n_folds}")
        check_choice("kalman_fit", (self.kalman_fit,), KALMAN_FITS)
        check_choice("kalman_input", (self.kalman_input,), KALMAN_INPUTS)
        check_choice("candidates", self.candidates or ("",), model_families())
        if self.spatial_delta_frames < 0 or self.spatial_lead_frames < 0:
            raise UsageError("spatial_delta_frames and spatial_lead_frames must be >= 0")
        if any(not (t > 0) for t in self.spatial_integral_tau_s):
            raise UsageError("spatial_integral_tau_s must all be > 0 s")
        if "colour_estimate" in self.colour_candidates:
            raise UsageError(
                "colour_estimate is not a model family to search (the spatial stream adds "
                "it when it has a colour map); leave it out of the model lists"
            )
        if any(k < 0 for k in self.colour_lead_candidates) or self.colour_lead_frames < 0:
            raise UsageError("colour_lead_candidates and colour_lead_frames must be >= 0")
        if any(k < 0 for k in self.temporal_lead_candidates) or self.temporal_lead_frames < 0:
            raise UsageError("temporal_lead_candidates and temporal_lead_frames must be >= 0")
        if self.temporal_lead_frames and self.filter_mode == "causal":
            raise UsageError("temporal_lead_frames looks into the future; it needs zero_phase")
        if self.colour_lead_frames and self.filter_mode == "causal":
            raise UsageError("colour_lead_frames looks into the future; it needs zero_phase")
        if self.kalman_em_iter < 0:
            raise UsageError(f"kalman_em_iter must be >= 0, got {self.kalman_em_iter}")
        for name in ("cutoff_hz", "colour_cutoff_hz"):
            v = getattr(self, name)
            if v is not None and not v > 0:
                raise UsageError(f"{name} must be > 0 Hz, got {v}")


#: ``rig train --preset``: "default" (the project's pipeline) or "paper" (:func:`paper_preset`).
PRESETS: tuple[str, ...] = ("default", "paper")


def paper_preset(base: TrainConfig | None = None) -> TrainConfig:
    """The paper's pipeline as published (arXiv 1803.01630), none of the project's additions.

    Fixed-threshold skin segmentation + morphology (no adaptive skin model, no hand check,
    no veto table), the fingertip ROI's relative HSV histograms (60 features) and the
    rectified flow histograms (100), both low-pass filtered at 3 Hz, one ensemble per stream
    (the families of ``base.candidates``, chosen by the same time-blocked CV on training rows),
    and the Kalman filter over (f, df) observing the spatial stream and the temporal stream,
    its Q and R refined by EM from the paper's initial values (scaled to the label range). Off:
    the colour map, the spatial deltas and lead, the temporal integrals (stacking), the
    temporal lead and the colour fallback. ``base`` keeps its filter mode, flow method, model
    families, folds, EM iterations and seed. The flow is DIS (or Farneback), not Ce Liu's."""
    base = base or TrainConfig()
    f = base.features
    features = replace(
        f,
        preprocess=replace(f.preprocess, adaptive_skin=False, hand_check=False,
                           hand_table=False),
        colour=replace(f.colour, enabled=False),
    )
    return replace(
        base,
        features=features,
        spatial_delta_frames=0,
        spatial_lead_frames=0,
        spatial_integral_tau_s=(),
        spatial_integral_backward=False,
        colour_map=False,
        colour_cutoff_hz=None,
        spatial_colour_estimate=False,
        spatial_colour_fallback=False,
        temporal_lead_candidates=(0,),
        temporal_lead_frames=0,
        colour_lead_candidates=(0,),
        colour_lead_frames=0,
        kalman_fit="em",
        kalman_input="spatial",
    )
