"""What ``torch-gpdm pipeline`` starts from: a marker CSV, a capture session, or ``synthetic``.

* a marker CSV (AEML layout ``<marker>_X,_Y,_Z``) is read as it is;
* a capture session folder (or manifest) is run through marker detection and 3-D reconstruction
  with the functions ``torch-gpdm capture detect`` / ``capture triangulate`` use; its tracks are
  unlabelled (``marker01`` ...), so the kinematics stage needs a marker map for them;
* ``synthetic`` is the built-in synthetic flight (:func:`torch_gpdm.datasets.synthetic.synthetic_bat_flight`)
  put on the bat skeleton: its wing angles drive both wings, the body flies along x at the
  flight's speed and pitches with it, and the markers are the skeleton's points by forward
  kinematics, named like the AEML markers. Its speed and phases are known, which makes it a test
  of the whole chain.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np
import torch

log = logging.getLogger("torch_gpdm.pipeline")

__all__ = ["SYNTHETIC", "detect_and_triangulate", "source_kind", "synthetic_markers", "wing_joint_values"]

SYNTHETIC = "synthetic"

# synthetic wing channel -> bat-skeleton joint (per side); digit 3..5: mcp abduction spreads the
# digit at the carpus, mcp flexion bends it there, the phalanx flexion bends the next joint
_WING_JOINTS = {
    "shoulder_elevation": "shoulder_{s}_flap", "shoulder_protraction": "shoulder_{s}_abduction",
    "shoulder_pronation": "shoulder_{s}_rotation", "elbow_flexion": "elbow_{s}_flexion",
    "wrist_flexion": "wrist_{s}_flexion",
    **{f"d{k}_mcp_abduction": f"cmc{k}_{{s}}_spread" for k in (3, 4, 5)},
    **{f"d{k}_mcp_flexion": f"cmc{k}_{{s}}_flexion" for k in (3, 4, 5)},
    **{f"d{k}_phalanx_flexion": f"mcp{k}_{{s}}_flexion" for k in (3, 4, 5)},
}


def source_kind(source) -> str:
    """``"synthetic"``, ``"session"`` (a folder or a session manifest) or ``"markers"`` (a CSV).

    Raises:
        FileNotFoundError: naming a path that does not exist.
    """
    if str(source) == SYNTHETIC:
        return "synthetic"
    path = Path(source)
    if not path.exists():
        raise FileNotFoundError(f"no such capture session or marker CSV: {path}")
    if path.is_dir() or path.suffix.lower() in (".toml", ".json"):
        return "session"
    return "markers"


def wing_joint_values(tree, flight, sides=("R", "L")) -> tuple[torch.Tensor, list[str]]:
    """The synthetic ``flight``'s wing channels as joint values of ``tree``: ``q (T, J)`` (zero
    for the joints it does not move) and the names of the joints it moves. Each channel is taken
    about its mean (the synthetic means are anatomical, not the skeleton's DH zeros)."""
    angles = np.deg2rad(flight.sequences[0])
    channel = {name: k for k, name in enumerate(flight.channels)}
    q = torch.zeros(angles.shape[0], tree.n_joints, dtype=torch.float64)
    moved = []
    for wing, pattern in _WING_JOINTS.items():
        values = torch.as_tensor(angles[:, channel[wing]] - angles[:, channel[wing]].mean())
        for side in sides:
            q[:, tree.joint_index(pattern.format(s=side))] = values
            moved.append(pattern.format(s=side))
    return q, moved


def synthetic_markers(n_frames: int = 240, *, seed: int = 0, frame_rate: float = 120.0):
    """The synthetic flight as markers: ``(MarkerTrajectories, truth)`` with ``truth`` holding the
    flight's ``body_speed (T,)`` (cm/s), ``transition_frame`` and ``phase (T,)``."""
    from capture.files import MarkerTrajectories
    from kinematics.skeletons import AEML_BAT_MARKERS, bat_skeleton
    from torch_gpdm.datasets.synthetic import synthetic_bat_flight

    flight = synthetic_bat_flight(n_frames=n_frames, frame_rate=frame_rate, seed=seed)
    angles = np.deg2rad(flight.sequences[0])
    channel = {name: k for k, name in enumerate(flight.channels)}
    tree = bat_skeleton()
    q, _ = wing_joint_values(tree, flight)
    speed_cm = 100.0 * np.asarray(flight.meta["body_speed"])
    q[:, tree.joint_index("body_x")] = torch.as_tensor(np.concatenate([[0.0], np.cumsum(speed_cm[1:])]) / frame_rate)
    q[:, tree.joint_index("body_pitch")] = torch.as_tensor(angles[:, channel["body_pitch"]]
                                                           - angles[:, channel["body_pitch"]].mean())
    marker_of = {point: marker for marker, point in AEML_BAT_MARKERS.items()}
    points = [p for p in tree.point_names if p in marker_of]
    with torch.no_grad():
        positions = tree.point_positions(q, points).numpy()
    trajectory = MarkerTrajectories([marker_of[p] for p in points], positions, source="synthetic")
    truth = {"body_speed": speed_cm, "transition_frame": int(flight.meta["transition_frame"]),
             "phase": np.asarray(flight.meta["phase"]), "frame_rate": frame_rate}
    return trajectory, truth


def detect_and_triangulate(session_path, *, every: int = 1, progress: bool = False,
                           background_frames: int = 25):
    """Markers of a capture session: detect in every camera, match, link and triangulate.

    Returns ``(capture.files.MarkerTrajectories, report)``.
    Raises:
        ValueError: the session names no calibration, or no frames.
    """
    from capture.cameras import CameraRig
    from capture.detect import DetectionTable, MarkerDetector, median_background
    from capture.markers3d import reconstruct_markers
    from capture.session import Session

    started = time.perf_counter()
    session = Session.load(session_path)
    try:
        if session.calibration is None:
            raise ValueError(f"session {session_path} names no calibration; run 'torch-gpdm capture calibrate' "
                             "first (the pipeline triangulates with the session's calibration.toml)")
        rig = CameraRig.load(session.calibration).subset(session.names)
        span = session.frame_range
        if span.stop <= span.start:
            raise ValueError(f"session {session_path}: no frames")
        detectors = {}
        for name in session.names:
            source = session.sources[name]
            picks = np.unique(np.linspace(0, len(source) - 1, min(background_frames, len(source))).round().astype(int))
            detectors[name] = MarkerDetector(background=median_background(source.read(int(k)) for k in picks))
        table = DetectionTable(list(session.names))
        frames = session.frame_sets(span.start, span.stop, every, cameras=session.names)
        if progress:
            from tqdm.auto import tqdm

            frames = tqdm(frames, total=len(range(span.start, span.stop, every)), desc="detecting", unit="frame set")
        for index, images in frames:
            for name, image in images.items():
                table.add(name, index, detectors[name].detect(image))
        result, report = reconstruct_markers(rig, table, frame_rate=session.fps, progress=progress,
                                             subframes={spec.name: spec.subframe for spec in session.cameras})
        fps = session.fps
    finally:
        session.close()
    report.update(detections=table.counts(), frame_rate=fps, seconds=time.perf_counter() - started)
    log.info("session %s: %d markers over %d frames", session_path, len(result.names), result.n_frames)
    return result, report
