"""The GPDM as a motion prior for tracking, over any measurement model (ARCHITECTURE.md, rule 3).

It knows the GPDM and a measurement model passed in, never a skeleton or a camera by name: those
live in :mod:`torch_gpdm.app.measurement`.

* :mod:`~torch_gpdm.tracking.tracker`: :func:`track`, the one entry point;
* :mod:`~torch_gpdm.tracking.measurement`: :class:`PosedMeasurement`, the base of measurement
  models (a latent-shaped body placed by a base pose), and rigid fits;
* :mod:`~torch_gpdm.tracking.state`: the state, its propagation, settings and results;
* :mod:`~torch_gpdm.tracking.filters`: the unscented, iterated and particle filters;
* :mod:`~torch_gpdm.tracking.refit`: every frame fitted afresh, then the GPDM's step (the
  one-step predictor that follows real flights where the filters' updates do not);
* :mod:`~torch_gpdm.tracking.body_frame`: a GPDM on the limbs' markers in the torso's frame,
  stepped one frame ahead (the prior that carries over to unseen flights);
* :mod:`~torch_gpdm.tracking.body_labelling`: unlabelled points labelled with a body-frame
  predictor (torso first, limbs in the frame it shows, a shape search to start and recover);
* :mod:`~torch_gpdm.tracking.assignment`: labelling detections by the prediction;
* :mod:`~torch_gpdm.tracking.labelling`: the first frame's labels from the prior's poses.
"""

from .assignment import Assignment, FrameLabels, assign_detections
from .body_frame import (
    MOTION_CHANNELS,
    BodyFramePredictor,
    BodyFramePrior,
    body_coordinates,
    body_frame_channels,
    body_frame_data,
    body_frame_runs,
    body_frames,
    frame_motion,
)
from .body_labelling import BodyFrameLabels, label_body_frame
from .filters import IteratedTracker, ParticleTracker, UnscentedTracker
from .labelling import Located, locate_markers, start_rotations
from .measurement import PosedMeasurement, fit_rigid, rotation_matrix, rotation_vector, weighted_rigid
from .refit import FrameFits, fit_frames, predict_from_fits
from .state import StateLayout, TrackerSettings, TrackResult
from .tracker import METHODS, track

__all__ = [
    "METHODS",
    "MOTION_CHANNELS",
    "Assignment",
    "BodyFrameLabels",
    "BodyFramePredictor",
    "BodyFramePrior",
    "FrameFits",
    "FrameLabels",
    "IteratedTracker",
    "Located",
    "ParticleTracker",
    "PosedMeasurement",
    "StateLayout",
    "TrackResult",
    "TrackerSettings",
    "UnscentedTracker",
    "assign_detections",
    "body_coordinates",
    "body_frame_channels",
    "body_frame_data",
    "body_frame_runs",
    "body_frames",
    "frame_motion",
    "fit_frames",
    "fit_rigid",
    "label_body_frame",
    "locate_markers",
    "predict_from_fits",
    "rotation_matrix",
    "rotation_vector",
    "start_rotations",
    "track",
    "weighted_rigid",
]
