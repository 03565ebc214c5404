"""Synthetic end to end: rendered videos -> detections -> 3-D markers -> tracking with a GPDM prior.

Truth: the built-in synthetic flight (:func:`torch_gpdm.datasets.synthetic.synthetic_bat_flight`) drives
the right wing of the bat skeleton (``kinematics.bat_wing("R")``, 12 markers); the wing is held in
place, as in a wind tunnel, and scaled to metres. Seeds ``--train`` make the flights a GPDM
prior (q=3, second order) learns the joint angles of; seed ``--test`` is rendered through a ring
of synthetic cameras (``capture.synthetic_rig``: lossless FFV1 videos, white discs on a textured
background, merged blobs where markers cross), then detected, matched, linked and triangulated
(``torch_gpdm.app.pipeline_sources.detect_and_triangulate``, the pipeline's session stage). The
unnamed tracks are labelled once, at their first frame, by the nearest true marker (a person's
one click per track); the tracker (iterated EKF) with the prior then estimates the joint angles.
Then again with no labels at all: every frame's triangulated points go to the tracker unnamed
(``track_markers(..., unlabeled=True)``), which labels the first frame from the prior's poses and every
frame after by its own prediction; scored by how many labelled points sit on the right marker.

Scores (degrees, over the joints the prior models and the frames tracked): the tracker's joint
angles against the known truth, next to a per-frame kinematic fit of the same triangulated markers
(``kinematics.fit_joint_angles``, no prior); and the 3-D marker error of the triangulation.
"""

from __future__ import annotations

import argparse
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from capture.synthetic_rig import ring_rig, write_session
from kinematics import bat_wing
from kinematics.fitting import fit_joint_angles
from torch_gpdm import GPDM
from torch_gpdm.app.measurement import track_markers
from torch_gpdm.app.pipeline.sources import detect_and_triangulate, wing_joint_values
from torch_gpdm.datasets.synthetic import synthetic_bat_flight
from torch_gpdm.tracking import TrackerSettings

from _common import emit

NAME = "synthetic_end_to_end"


def wing_angles(tree, seed: int, frames: int) -> tuple[torch.Tensor, list[str]]:
    """Joint values ``(T, J)`` of the right wing from synthetic flight ``seed`` and the names of
    the joints the flight moves."""
    return wing_joint_values(tree, synthetic_bat_flight(n_frames=frames, frame_rate=120.0, seed=seed), sides=("R",))


def label_tracks(tracks: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """``(T, M, 3)`` markers from unnamed ``tracks (T, K, 3)``: each track gets the label of the
    true marker nearest to it at its first frame; frames where two tracks claim a label keep the
    first."""
    labelled = np.full(truth.shape, np.nan)
    for k in range(tracks.shape[1]):
        seen = np.isfinite(tracks[:, k]).all(-1)
        if not seen.any():
            continue
        first = int(np.argmax(seen))
        label = int(np.nanargmin(np.linalg.norm(truth[first] - tracks[first, k], axis=-1)))
        free = seen & ~np.isfinite(labelled[:, label]).all(-1)
        labelled[free, label] = tracks[free, k]
    return labelled


def angle_error_deg(estimate: torch.Tensor, truth: torch.Tensor, columns: list[int]) -> dict:
    """RMS and median absolute joint-angle error (degrees) over ``columns`` and finite frames."""
    diff = torch.remainder(estimate[:, columns] - truth[:, columns] + torch.pi, 2 * torch.pi) - torch.pi
    diff = torch.rad2deg(diff)  # wrapped: a joint a whole turn off is the same pose
    diff = diff[torch.isfinite(diff).all(-1)]
    return {"rms_deg": float(diff.pow(2).mean().sqrt()), "median_abs_deg": float(diff.abs().median()),
            "frames": int(diff.shape[0])}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--train", type=int, nargs="+", default=[1, 2], help="seeds of the prior's flights")
    parser.add_argument("--test", type=int, default=3, help="seed of the rendered flight")
    parser.add_argument("--frames", type=int, default=120, help="frames per flight (120 fps)")
    parser.add_argument("--cameras", type=int, default=6)
    parser.add_argument("--radius", type=float, default=0.35, help="camera ring radius (m)")
    parser.add_argument("--out", type=Path, default=None, help="keep the rendered session here")
    args = parser.parse_args()
    torch.set_default_dtype(torch.float64)
    started = time.perf_counter()

    tree = bat_wing("R")
    runs, joints = [], None
    for seed in args.train:
        q, joints = wing_angles(tree, seed, args.frames)
        runs.append(q[:, [tree.joint_index(n) for n in joints]])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        model = GPDM(runs, latent_dim=3, order=2, channels=joints)
        model.fit(rounds=10, iterations=20, balance="auto")
    emit(NAME, stage="prior", flights=args.train, frames=model.n_frames, joints=len(joints),
         seconds=round(time.perf_counter() - started, 2))

    truth_q, _ = wing_angles(tree, args.test, args.frames)
    with torch.no_grad():
        truth_cm = tree.point_positions(truth_q)  # (T, 12, 3), cm
    centre = truth_cm.reshape(-1, 3).mean(0)
    truth_m = ((truth_cm - centre) / 100.0).numpy()
    rig = ring_rig(args.cameras, radius=args.radius, height=0.7 * args.radius)
    with tempfile.TemporaryDirectory() as scratch:
        folder = args.out or Path(scratch) / "session"
        began = time.perf_counter()
        manifest = write_session(folder, rig, truth_m, fps=120.0, marker_radius=0.003)
        rendered = time.perf_counter() - began
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            tracks, report = detect_and_triangulate(manifest)
    markers_m = label_tracks(tracks.points, truth_m)
    seen = np.isfinite(markers_m).all(-1)
    error_mm = 1000.0 * np.linalg.norm(markers_m - truth_m, axis=-1)[seen]
    emit(NAME, stage="capture", cameras=args.cameras, frames=args.frames, render_seconds=round(rendered, 2),
         capture_seconds=round(report["seconds"], 2), tracks=len(tracks.names), markers_seen=float(seen.mean()),
         triangulated_median_mm=float(np.median(error_mm)), triangulated_rms_mm=float(np.sqrt(np.mean(error_mm**2))),
         triangulated_max_mm=float(error_mm.max()), mislabelled=float((error_mm > 10.0).mean()))

    markers_cm = torch.as_tensor(markers_m * 100.0) + centre  # the tracker and the fit work in the skeleton's cm
    columns = [tree.joint_index(n) for n in joints]
    began = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        settings = TrackerSettings(marker_noise=0.1, base_acceleration=0.05, rotation_acceleration=0.01)
        result = track_markers(markers_cm, model, tree, tree.point_names, method="iekf", settings=settings)
    tracked = time.perf_counter() - began
    emit(NAME, stage="tracking", method="iekf_gpdm_prior", labels="one_click_per_track", seconds=round(tracked, 2),
         coasted=int(result.coasted.sum()), **angle_error_deg(result.angles, truth_q, columns))

    # no labels at all: every frame's triangulated points, unnamed, labelled by the tracker itself
    # (by its prediction; and with each marker's own velocity, checked by the prior's shapes)
    points_cm = torch.as_tensor(tracks.points * 100.0)
    # the ceiling: marker-frames with some triangulated point within 10 mm
    nearest_mm = 1000.0 * np.nanmin(np.linalg.norm(truth_m[:, :, None] - tracks.points[:, None], axis=-1), axis=-1)
    for velocity_labels in (False, True):
        began = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            automatic = track_markers(points_cm, model, tree, tree.point_names, method="iekf", unlabeled=True,
                                      settings=TrackerSettings(marker_noise=0.1, base_acceleration=0.05,
                                                       rotation_acceleration=0.01, velocity_labels=velocity_labels))
        tracked = time.perf_counter() - began
        labelled_m = automatic.labelled(points_cm).numpy() / 100.0
        given = np.isfinite(labelled_m).all(-1)
        label_error_mm = 1000.0 * np.linalg.norm(labelled_m - truth_m, axis=-1)[given]
        labels = "automatic_velocity" if velocity_labels else "automatic"
        emit(NAME, stage="labels", method="iekf_gpdm_prior_unlabeled", velocity_labels=velocity_labels,
             start_labelled=automatic.extras["start"].n_labelled,
             triangulated_within_10mm=float((nearest_mm <= 10.0).mean()), labelled=float(given.mean()),
             wrong=float((label_error_mm > 10.0).mean()), labelled_median_mm=float(np.median(label_error_mm)),
             ambiguous_frames=int((automatic.extras["ambiguous_markers"] > 0).sum()),
             relocated_frames=int(automatic.extras["relocated"].sum()))
        emit(NAME, stage="tracking", method="iekf_gpdm_prior", labels=labels, seconds=round(tracked, 2),
             coasted=int(automatic.coasted.sum()), **angle_error_deg(automatic.angles, truth_q, columns))
    began = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        fit = fit_joint_angles(tree, markers_cm, tree.point_names)
    emit(NAME, stage="tracking", method="per_frame_kinematic_fit", seconds=round(time.perf_counter() - began, 2),
         **angle_error_deg(fit.angles.detach(), truth_q, columns))
    emit(NAME, stage="done", seconds=round(time.perf_counter() - started, 1))


if __name__ == "__main__":
    main()
