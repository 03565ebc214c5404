"""Differentiable Denavit-Hartenberg kinematics: DH chains and trees, the bat skeleton, and
joint angles fitted to 3-D markers.

* :mod:`kinematics.transforms`: batched SE(3) helpers and the two DH row conventions;
* :mod:`kinematics.dh`: :class:`DHJoint`, :class:`Link`, :class:`KinematicTree` (forward
  kinematics, point and frame Jacobians, Jacobians with respect to the DH constants);
* :mod:`kinematics.skeletons`: the built-in bat;
* its files, one module a format: :mod:`kinematics.skeleton_file` (TOML / JSON),
  :mod:`kinematics.dh_table` (CSV), :mod:`kinematics.urdf` (URDF export);
* :mod:`kinematics.markers`: marker -> point maps;
* :mod:`kinematics.calibration`: segment lengths from markers, whole-trial bundle adjustment;
* :mod:`kinematics.fitting`: batched Levenberg-Marquardt joint fits (:class:`JointFit`);
* :mod:`kinematics.trial`: the whole pipeline, as ``torch-gpdm kinematics fit`` runs it.

Downstream of ``capture``, it reads capture's marker-file module (:mod:`capture.files`: the
:class:`MarkerTrajectories` type, re-exported here, its CSV/NPZ formats, atomic writes and TOML)
and nothing else of it; it never imports ``torch_gpdm`` (ARCHITECTURE.md, rule 2).
"""

from capture.files import MarkerTrajectories, read_markers_csv

from .calibration import calibrate_lengths, refine_constants, segment_lengths
from .dh import DHJoint, KinematicTree, Link, Segment, dh_chain
from .dh_table import read_dh_csv, write_dh_csv
from .fitting import JointFit, fit_joint_angles
from .markers import as_tensor, load_marker_map, resolve_markers
from .skeleton_file import load_skeleton, resolve_skeleton, save_skeleton, skeleton_from_dict, skeleton_to_dict
from .skeletons import (
    AEML_BAT_MARKERS,
    BAT_LENGTHS,
    BUILTIN_SKELETONS,
    bat_joint_groups,
    bat_skeleton,
    bat_wing,
    builtin_skeleton,
)
from .trial import TrialFit, fit_trial
from .urdf import to_urdf

__all__ = [
    "AEML_BAT_MARKERS",
    "BAT_LENGTHS",
    "BUILTIN_SKELETONS",
    "DHJoint",
    "JointFit",
    "KinematicTree",
    "Link",
    "MarkerTrajectories",
    "Segment",
    "TrialFit",
    "as_tensor",
    "bat_joint_groups",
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
    "read_markers_csv",
    "refine_constants",
    "resolve_markers",
    "resolve_skeleton",
    "save_skeleton",
    "segment_lengths",
    "skeleton_from_dict",
    "skeleton_to_dict",
    "to_urdf",
    "write_dh_csv",
]
