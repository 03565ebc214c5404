"""Fit the built-in bat's right wing to a real Cynopterus marker recording, then learn a GPDM
of the joint angles and map its mean trajectory back to predicted markers.

Needs ../shared/data/bat_brown_aeml_kinematics beside the checkout. With CI set it fits 120
frames and trains briefly (the same code paths as the full run).
"""

import os
import sys
from pathlib import Path

import torch

from capture.files import read_markers_csv
from kinematics.skeletons import bat_wing
from kinematics.trial import fit_trial
from torch_gpdm import GPDM

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "bat_brown_aeml_kinematics"


def main() -> None:
    path = DATA / "BatData_Riskin_Cynopterus_05.csv"
    if not path.is_file():
        sys.exit(f"marker data not found: {path}")
    quick = bool(os.environ.get("CI"))
    trajectory = read_markers_csv(path).rows(0, 120 if quick else None)
    result = fit_trial(bat_wing("R"), trajectory)  # median lengths, then twists and offsets on the whole trial
    report = result.report()
    print(f"{report['frames']} frames, {len(report['markers_used'])} markers: median residual "
          f"{report['median_residual']:.3f} cm, p95 {report['p95_residual']:.3f} cm, {report['seconds']:.1f} s")

    # the wing's joint angles -> GPDM: not the shoulder's translation (where the bat is in the
    # tunnel), nor joints no marker moves (none in this trial)
    tree, fit = result.tree, result.fit
    keep = [j for j, name in enumerate(fit.joint_names)
            if name not in fit.unobserved_joints and bool(tree.is_revolute[tree.frame_index(name)])]
    runs = [run[:, keep] for run in fit.sequences(min_length=20)]
    model, _ = GPDM(runs, latent_dim=3, order=1).fit(rounds=2 if quick else 20)

    # the model's mean joint trajectory -> predicted markers (what a tracker compares with
    # images), with the shoulder held where it was in the last fitted frame
    predicted, _ = model.project(model.mean_trajectory(50))
    angles = runs[-1].new_zeros(50, tree.n_joints) + fit.angles[fit.fitted][-1]
    angles[:, keep] = predicted.detach()
    markers = tree.point_positions(angles, fit.point_names)
    reach = (markers - markers[:, :1]).norm(dim=-1).max()
    low, high = torch.cat(runs).amin(0), torch.cat(runs).amax(0)
    inside = ((predicted >= low - 0.1) & (predicted <= high + 0.1)).float().mean()
    print(f"predicted markers {tuple(markers.shape)}: farthest {reach:.1f} cm from the shoulder; "
          f"{100 * inside:.0f}% of predicted angles within the fitted range")


if __name__ == "__main__":
    main()
