"""Differentiable Denavit-Hartenberg kinematics: DH chains and trees, the bat skeleton, and
joint angles fitted to 3-D markers.

* :mod:`kinematics.transforms`: batched SE(3) helpers and the two DH row conventions;
* :mod:`kinematics.dh`: :class:`DHJoint`, :class:`Link`, :class:`KinematicTree` (forward
  kinematics, point and frame Jacobians, Jacobians with respect to the DH constants);
* :mod:`kinematics.skeletons`: the built-in bat, skeleton files (TOML / JSON), DH tables (CSV), URDF;
* :mod:`kinematics.markers`: marker trajectories and marker -> point maps;
* :mod:`kinematics.calibration`: segment lengths from markers, whole-trial bundle adjustment;
* :mod:`kinematics.fitting`: batched Levenberg-Marquardt joint fits (:class:`JointFit`);
* :mod:`kinematics.trial`: the whole pipeline, as ``torch-gpdm kinematics fit`` runs it.

It may use ``torch_gpdm``'s file helpers and loaders; ``torch_gpdm`` never imports it, and it
never imports ``capture``.
"""

from .calibration import calibrate_lengths, refine_constants, segment_lengths
from .dh import DHJoint, KinematicTree, Link, Segment, dh_chain
from .fitting import JointFit, fit_joint_angles
from .markers import MarkerTrajectory, load_marker_map, read_marker_csv, resolve_markers
from .skeletons import (
    AEML_BAT_MARKERS,
    BAT_LENGTHS,
    bat_skeleton,
    bat_wing,
    builtin_skeleton,
    load_skeleton,
    read_dh_csv,
    save_skeleton,
    to_urdf,
    write_dh_csv,
)
from .trial import TrialFit, fit_trial

__all__ = [
    "AEML_BAT_MARKERS",
    "BAT_LENGTHS",
    "DHJoint",
    "JointFit",
    "KinematicTree",
    "Link",
    "MarkerTrajectory",
    "Segment",
    "TrialFit",
    "bat_skeleton",
    "bat_wing",
    "builtin_skeleton",
    "calibrate_lengths",
    "dh_chain",
    "fit_joint_angles",
    "fit_trial",
    "load_marker_map",
    "load_skeleton",
    "read_dh_csv",
    "read_marker_csv",
    "refine_constants",
    "resolve_markers",
    "save_skeleton",
    "segment_lengths",
    "to_urdf",
    "write_dh_csv",
]
