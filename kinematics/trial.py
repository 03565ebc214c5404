"""A whole marker recording to joint angles: choose markers, calibrate the skeleton, fit.

This is what ``torch-gpdm kinematics fit`` runs: markers are paired with skeleton points
(:func:`~kinematics.markers.resolve_markers`), the link lengths are set to the recording's median
segment lengths, the joint angles are fitted frame by frame, and (by default) the DH twists and
marker offsets are calibrated on the whole trial and the angles fitted again with them.
"""

from __future__ import annotations

import logging
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from capture.files import MarkerTrajectories

from .calibration import SegmentLength, calibrate_lengths, refine_constants, wing_constants
from .dh import KinematicTree
from .fitting import JointFit, fit_joint_angles
from .markers import resolve_markers

__all__ = ["CALIBRATIONS", "PROPORTION_RANGE", "TrialFit", "fit_trial", "suspect_segments"]

log = logging.getLogger(__name__)

#: ``none``: the skeleton as given; ``lengths``: median segment lengths; ``constants``: lengths,
#: then DH twists and marker offsets calibrated on the whole trial
CALIBRATIONS = ("none", "lengths", "constants")


@dataclass
class TrialFit:
    """The fitted trial: the joint fit, the calibrated skeleton and what calibration did."""

    fit: JointFit
    tree: KinematicTree
    lengths: dict[str, SegmentLength]
    calibration: str
    calibration_cost: list[float]
    seconds: float
    suspects: dict[str, dict] = field(default_factory=dict)

    def report(self) -> dict:
        """The fit's summary plus the calibration (segment lengths measured or scaled)."""
        out = self.fit.summary()
        out["seconds"] = float(self.seconds)
        out["skeleton"] = self.tree.name
        out["calibration"] = self.calibration
        out["suspect_segments"] = dict(self.suspects)
        if self.calibration != "none":  # lengths came from the markers: the residuals are in their unit
            out["units"] = None
        out["segment_lengths"] = {name: {"length": s.length, "measured": s.measured, "frames": s.frames,
                                         "std": s.std if s.measured else None}
                                  for name, s in self.lengths.items()}
        return out


def fit_trial(tree: KinematicTree, trajectory: MarkerTrajectories, *, markers: Sequence[str] | None = None,
              mapping: Mapping[str, str] | None = None, calibration: str = "constants", smoothness: float = 0.0,
              progress: bool = False, **fit_options) -> TrialFit:
    """Fit ``tree`` to a recording (see the module docstring).

    Args:
        tree: the skeleton (not changed; a calibrated copy is returned).
        trajectory: the markers.
        markers, mapping: which markers and how they map to points (see ``resolve_markers``).
        calibration: one of :data:`CALIBRATIONS`.
        smoothness: weight of the temporal smoothness pass of the final fit.
        fit_options: passed to :func:`~kinematics.fitting.fit_joint_angles`.
    """
    if calibration not in CALIBRATIONS:
        raise ValueError(f"calibration must be one of {CALIBRATIONS}, got {calibration!r}")
    started = time.perf_counter()
    names, points = resolve_markers(tree, trajectory.names, markers=markers, mapping=mapping)
    chosen = trajectory.select(names)
    point_marker = dict(zip(points, names))
    lengths: dict[str, SegmentLength] = {}
    if calibration == "none":
        tree = tree.copy()
    else:
        tree, lengths = calibrate_lengths(tree, chosen, point_marker)
    positions = torch.as_tensor(chosen.points, dtype=tree.theta.dtype, device=tree.theta.device)
    options = {"marker_names": names, "frame_index": chosen.frames, "progress": progress, **fit_options}
    history: list[float] = []
    first = fit_joint_angles(tree, positions, points, smoothness=smoothness, **options)
    fit = first
    if calibration == "constants":
        refined, history = refine_constants(tree, first.angles, positions, points, wing_constants(tree))
        # the first fit was repaired already: a polish from the calibrated angles is enough
        fit = fit_joint_angles(tree, positions, points, smoothness=smoothness, start=refined, repair=False,
                               **options)
    seconds = time.perf_counter() - started
    log.info("%s: fitted %d frames in %.2f s", trajectory.source, fit.angles.shape[0], seconds)
    suspects = suspect_segments(tree, lengths, point_marker)
    if suspects:
        shown = "; ".join(f"{name} ({' - '.join(info['markers'])}) is {info['proportion']:.2f} times its share of "
                          "the skeleton" for name, info in suspects.items())
        warnings.warn(f"{trajectory.source}: {shown}: a likely swapped or misplaced marker label (a whole-trial "
                      "swap fits as well as the truth, but not with the body's proportions); check those markers, "
                      "or leave them out with markers=", UserWarning, stacklevel=2)
    return TrialFit(fit, tree, lengths, calibration, history, seconds, suspects)


#: a measured segment this far from its share of the skeleton (after the skeleton's overall scale) is suspect
PROPORTION_RANGE = (0.6, 1.6)


def suspect_segments(tree: KinematicTree, lengths: Mapping[str, SegmentLength],
                     point_marker: Mapping[str, str]) -> dict[str, dict]:
    """Segments whose measured length is out of proportion: ``length / default`` divided by the
    median of that ratio over the measured segments, outside :data:`PROPORTION_RANGE`. Marker
    labels swapped over a whole trial keep every distance constant, so the fit's residuals do not
    show them; the skeleton's proportions do (a humerus ending at the wrist is twice as long).
    ``{segment: {"proportion", "markers"}}``."""
    ratios = {k: s.length / s.default for k, s in lengths.items() if s.measured and s.default > 0}
    if len(ratios) < 3:
        return {}
    scale = float(np.median(list(ratios.values())))
    ends = {segment.name: segment.between for segment in tree.segments}
    low, high = PROPORTION_RANGE
    return {name: {"proportion": ratio / scale, "markers": [point_marker.get(p, p) for p in ends.get(name, ())]}
            for name, ratio in ratios.items() if not low <= ratio / scale <= high}
