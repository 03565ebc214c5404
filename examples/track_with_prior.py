"""Track a real bat wing with a GPDM motion prior learned on another trial.

Fits the right wing (``kinematics.bat_wing``) to two Cynopterus recordings, trains a GPDM on the
wing's joint angles of one, saves it as a checkpoint, loads it as the prior for the other trial
(every 8th frame, about 120 fps) with a stretch of frames blanked out, and tracks it with the
unscented Kalman filter: one-step prediction error, the coasted frames, and the gate for the frame
after the last; then the same markers shuffled in every frame, named by the tracker itself
(``unlabeled=True``), by its prediction and with velocity labels. Needs ../shared/data/bat_brown_aeml_kinematics
beside the checkout. With CI set
it uses fewer frames and a shorter fit (the same code paths).
"""

import os
import sys
import tempfile
import warnings
from pathlib import Path

import torch

from capture.files import read_markers_csv
from kinematics import bat_wing, fit_trial
from torch_gpdm import GPDM
from torch_gpdm.app.measurement import load_prior, track_markers
from torch_gpdm.tracking import TrackerSettings

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "bat_brown_aeml_kinematics"


def fitted_wing(number: int, frames: int | None):
    path = DATA / f"BatData_Riskin_Cynopterus_{number:02d}.csv"
    if not path.is_file():
        sys.exit(f"marker data not found: {path}")
    full = read_markers_csv(path).rows(0, frames)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        fit = fit_trial(bat_wing("R"), full, smoothness=1.0)
    step = 8
    markers = full.rows(step=step)
    return fit, fit.fit.angles.detach()[::step], torch.as_tensor(markers.select(fit.fit.marker_names).points)


def main() -> None:
    quick = bool(os.environ.get("CI"))
    frames = 200 if quick else None
    train_fit, train_angles, _ = fitted_wing(4, frames)
    joints = [n for n, r in zip(train_fit.tree.joint_names, train_fit.tree.is_revolute.tolist()) if r]
    runs = [train_angles[:, [train_fit.fit.joint_names.index(n) for n in joints]]]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        model = GPDM(runs, latent_dim=3, order=2, channels=joints)  # channels: the joints, kept in the checkpoint
        model.fit(rounds=3 if quick else 20, iterations=20, balance="auto")

    test_fit, _, markers = fitted_wing(2, frames)
    markers[10:13] = float("nan")  # three frames with no detections: the tracker coasts
    with tempfile.TemporaryDirectory() as folder:
        prior = load_prior(model.save(Path(folder) / "wing.pt"), test_fit.tree)
    settings = TrackerSettings(marker_noise=0.3, base_acceleration=0.3, gate_probability=1.0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", UserWarning)
        result = track_markers(markers, prior, test_fit.tree, test_fit.fit.point_names, settings=settings)
    for warning in caught:
        print("warning:", warning.message)
    error = (result.predicted[1:] - markers[1:]).norm(dim=-1)
    constant_velocity = (2 * markers[1:-1] - markers[:-2] - markers[2:]).norm(dim=-1)
    print(f"{markers.shape[0]} frames, {markers.shape[1]} markers; one-step prediction error median "
          f"{error.nanmedian():.2f} cm (constant velocity: {constant_velocity.nanmedian():.2f} cm)")
    print(f"coasted frames: {result.coasted.nonzero().flatten().tolist()}")
    spread = result.next_cov.diagonal(dim1=-2, dim2=-1).sqrt().mean()
    print(f"next frame: {tuple(result.next_markers.shape)} predicted markers, mean std {spread:.2f} cm")

    # the same frames with no labels: each frame's markers shuffled, the tracker names them
    generator = torch.Generator().manual_seed(0)
    order = torch.stack([torch.randperm(markers.shape[1], generator=generator) for _ in range(markers.shape[0])])
    points = torch.stack([frame[rows] for frame, rows in zip(markers, order)])
    first = int(torch.isfinite(points).all(-1).sum(-1).ge(3).nonzero()[0])
    # by the tracker's prediction, then also by each marker's own velocity (a prior from other flights)
    for velocity_labels in (False, True):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            unlabeled = track_markers(points[first:], prior, test_fit.tree, test_fit.fit.point_names, unlabeled=True,
                                      settings=TrackerSettings(marker_noise=0.3, base_acceleration=0.3,
                                                       velocity_labels=velocity_labels))
        point_of = torch.as_tensor(unlabeled.extras["point_of"])
        given = point_of >= 0
        right = (point_of == torch.argsort(order[first:], dim=1)) & given
        print(f"unlabeled{' (velocity labels)' if velocity_labels else ''}: {int(given.sum())} of "
              f"{int(torch.isfinite(markers[first:]).all(-1).sum())} visible markers labelled, "
              f"{int(right.sum()) / max(int(given.sum()), 1):.1%} of them right")


if __name__ == "__main__":
    main()
