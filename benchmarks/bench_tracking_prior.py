"""One-step marker prediction on real bat flights: the GPDM motion prior (in the unscented
tracker, plain and with the iterated update) against random walk, constant velocity, constant acceleration and PCA + linear
dynamics; and (``--gaps``) gap filling against linear and spline interpolation.

Data: the Cynopterus trials of ``../shared/data/bat_brown_aeml_kinematics`` (about 1 kHz,
inferred), every 8th frame (about 120 fps). The right wing (``kinematics.bat_wing("R")``) is
fitted to each trial at the full rate (``fit_trial`` with its smoothness pass), then every 8th
frame is kept; a GPDM (q=3, second order) learns the wing's 17 joint
angles (not the shoulder's place in the tunnel) of the training trials and is the prior on the
others. Every method predicts each held-out frame's markers from the frames before it only (the
tracker from its filtered state; the marker baselines from the raw markers; PCA + linear
dynamics from the joint fits of the frames before, with the shoulder at constant velocity;
their smoothness pass saw the full-rate neighbours, 1/8 of a step ahead). Errors are Euclidean (cm), over the markers seen in the frame and in the three before
it (the constant-acceleration model needs them), so every method is scored on the same set.
Caveat: each held-out trial's skeleton lengths and DH constants are calibrated on that whole
trial (as ``fit_trial`` does), for the tracker and the PCA baseline alike.

Manifold floor: each held-out frame's best fit by the tracker's own measurement model (base pose
and latent state, least squares on the frame's markers, from the best-placed training latent): a
prediction through the prior is a state of the same model and fits no closer (up to the search's
local optima), so ``manifold_floor_over_constant_acceleration > 0.5`` puts the target out of
reach of any filter with this prior (``reachable`` in the target line).

Correspondence: each frame's visible markers, unlabeled, are labelled by the Hungarian
assignment to each method's predictions (same frames for all); the fraction labelled right.
Unlabeled tracking: the held-out trial's markers, shuffled in every frame, tracked with no
labels at all (``track_markers(..., unlabeled=True)``), by the tracker's prediction and with velocity labels
(``TrackerSettings(velocity_labels=True)``); the fraction labelled, and labelled right.

Prints JSON lines: one per (held-out trial, method), a summary per method over the held-out
trials, and the target check (GPDM median <= 0.5 x constant acceleration); ``--in-sample`` adds
rows (``in_sample: true``, not in the summaries) for the training trials themselves.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time
import warnings

import numpy as np
import torch
from scipy.interpolate import CubicSpline
from scipy.optimize import linear_sum_assignment

from capture.files import read_markers_csv
from kinematics import bat_wing, fit_trial
from torch_gpdm import GPDM
from torch_gpdm.app.measurement import SkeletonMeasurement, track_markers
from torch_gpdm.tracking import TrackerSettings
from torch_gpdm.tracking.measurement import fit_rigid

from _common import SHARED_DATA, emit, require

DATA = SHARED_DATA / "bat_brown_aeml_kinematics"
NAME = "tracking_prior"


def load_trial(number: int, step: int):
    """The trial's right-wing fit (at the full rate, where warm starts are close and the
    smoothness pass can act: the joint angles are far steadier than when fitted at 120 fps),
    then every ``step``-th frame: ``(fit, angles (T, J), markers (T, M, 3))``."""
    path = require(DATA / f"BatData_Riskin_Cynopterus_{number:02d}.csv")
    full = read_markers_csv(path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        fitted = fit_trial(bat_wing("R"), full, smoothness=1.0)
    markers = torch.as_tensor(full.select(fitted.fit.marker_names).points[::step])
    return fitted, fitted.fit.angles.detach()[::step], markers


def wrap_near(angles: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """``angles (..., D)`` shifted by whole turns to within half a turn of ``reference (D,)``: joints
    without limits come out of separate fits a turn apart."""
    return angles + 2 * math.pi * torch.round((reference - angles) / (2 * math.pi))


def runs_of(angles: torch.Tensor, min_length: int) -> list[torch.Tensor]:
    """NaN-free runs ``(T_i, D)`` of at least ``min_length`` frames."""
    ok = torch.isfinite(angles).all(-1).tolist() + [False]
    runs, start = [], None
    for t, good in enumerate(ok):
        if good and start is None:
            start = t
        elif not good and start is not None:
            if t - start >= min_length:
                runs.append(angles[start:t])
            start = None
    return runs


def wing_joints(tree) -> list[str]:
    return [n for n, r in zip(tree.joint_names, tree.is_revolute.tolist()) if r]


def marker_baselines(markers: torch.Tensor) -> dict[str, torch.Tensor]:
    """Predictions ``(T, M, 3)`` of frame t from frames t-1, t-2, t-3 (NaN where not defined)."""
    nan = torch.full_like(markers[:3], float("nan"))
    y1, y2, y3 = markers[2:-1], markers[1:-2], markers[:-3]
    return {"random_walk": torch.cat([nan, y1]), "constant_velocity": torch.cat([nan, 2 * y1 - y2]),
            "constant_acceleration": torch.cat([nan, 3 * y1 - 3 * y2 + y3])}


class PCALinear:
    """PCA (q components) of joint angles with a least-squares AR(2) model in the components."""

    def __init__(self, runs: list[torch.Tensor], q: int):
        stacked = torch.cat(runs)
        self.mean = stacked.mean(0)
        _, _, v = torch.linalg.svd(stacked - self.mean, full_matrices=False)
        self.basis = v[:q].T  # (D, q)
        inputs, targets = [], []
        for run in runs:
            z = (run - self.mean) @ self.basis
            inputs.append(torch.cat([z[1:-1], z[:-2], torch.ones_like(z[2:, :1])], 1))
            targets.append(z[2:])
        self.coef = torch.linalg.lstsq(torch.cat(inputs), torch.cat(targets)).solution

    def predict(self, previous: torch.Tensor, before: torch.Tensor) -> torch.Tensor:
        z1, z2 = (previous - self.mean) @ self.basis, (before - self.mean) @ self.basis
        z = torch.cat([z1, z2, torch.ones_like(z1[..., :1])], -1) @ self.coef
        return z @ self.basis.T + self.mean


def pca_prediction(pca: PCALinear, fitted, angles: torch.Tensor, joints: list[str], reference) -> torch.Tensor:
    """Markers ``(T, M, 3)`` of frame t from the joint fits ``angles (T, J)`` of t-1 and t-2."""
    tree, fit = fitted.tree, fitted.fit
    cols = torch.tensor([tree.joint_index(n) for n in joints])
    shoulder = torch.tensor([tree.joint_index(f"shoulder_R_{a}") for a in "xyz"])
    angles = angles.clone()
    angles[:, cols] = wrap_near(angles[:, cols], reference)
    q = angles[1:-1].clone()
    q[:, cols] = pca.predict(angles[1:-1, cols], angles[:-2, cols])
    q[:, shoulder] = 2 * angles[1:-1, shoulder] - angles[:-2, shoulder]
    markers = tree.point_positions(q, fit.point_names)
    nan = torch.full_like(markers[:2], float("nan"))
    return torch.cat([nan, markers])


def errors(predicted: torch.Tensor, markers: torch.Tensor, scored: torch.Tensor) -> np.ndarray:
    return (predicted - markers).norm(dim=-1)[scored].numpy()


def summary(values: np.ndarray) -> dict:
    finite = values[np.isfinite(values)]
    return {"median_cm": float(np.median(finite)), "mean_cm": float(np.mean(finite)),
            "p90_cm": float(np.percentile(finite, 90)), "n": int(finite.size), "failed": int(values.size - finite.size)}


def correspondence_accuracy(predicted: torch.Tensor, markers: torch.Tensor, frames: torch.Tensor) -> dict:
    """Label each frame's visible markers (as unlabeled points) by the Hungarian assignment that
    minimises the summed distance to ``predicted (T, M, 3)``; fraction labelled right."""
    right = total = 0
    for t in frames.nonzero().flatten().tolist():
        seen = torch.isfinite(markers[t]).all(-1) & torch.isfinite(predicted[t]).all(-1)
        if int(seen.sum()) < 2:
            continue
        cost = torch.cdist(predicted[t][seen], markers[t][seen]).numpy()
        rows, cols = linear_sum_assignment(cost)
        right += int((rows == cols).sum())
        total += len(rows)
    return {"correct": right / max(total, 1), "markers": total}


def unlabeled_tracking(model, fitted, markers, settings, generator, velocity_labels: bool = False) -> dict:
    """Track the trial with no labels at all: each frame's markers shuffled (and the empty ones
    dropped) go to ``track_markers(..., unlabeled=True)``, which labels the first frame from the prior's
    poses and each later one by its prediction (gate 0.999: labelling needs one); the fraction of
    visible markers labelled, and of those labelled right (checked against the shuffle)."""
    frames, m, _ = markers.shape
    order = torch.stack([torch.randperm(m, generator=generator) for _ in range(frames)])
    points = torch.stack([markers[t, order[t]] for t in range(frames)])
    first = int(torch.isfinite(points).all(-1).sum(-1).ge(3).nonzero()[0])
    began = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        unlabeled_settings = dataclasses.replace(settings, gate_probability=min(settings.gate_probability, 0.999),
                                                 velocity_labels=velocity_labels)
        result = track_markers(points[first:], model, fitted.tree, fitted.fit.point_names, method="iekf",
                               unlabeled=True, settings=unlabeled_settings)
    point_of = torch.as_tensor(result.extras["point_of"])
    given = point_of >= 0
    truth_row = torch.argsort(order[first:], dim=1)  # the row each marker was shuffled to
    right = int((given & (point_of == truth_row)).sum())
    visible = int(torch.isfinite(markers[first:]).all(-1).sum())
    return {"labelled": int(given.sum()) / max(visible, 1), "right": right / max(int(given.sum()), 1),
            "wrong_of_visible": (int(given.sum()) - right) / max(visible, 1),
            "start_labelled": result.extras["start"].n_labelled, "markers": m,
            "relocated_frames": int(result.extras["relocated"].sum()), "seconds": round(time.perf_counter() - began, 2)}


def manifold_floor(model, fitted, markers: torch.Tensor, rounds: int = 4) -> torch.Tensor:
    """Each frame's best fit by the tracker's measurement model: the base pose (6) and latent
    state (q) that minimise the squared distance to the frame's visible markers, started from the
    training latent that a rigid fit (Kabsch) places best. A prediction of the tracker (a state
    pushed through the same model) comes no closer to a frame's markers in least squares (up to
    the local optima of this search), so these errors bound what the GPDM prior can reach. Returns ``(T, M)``
    Euclidean errors (NaN: not visible, or a frame with fewer than 3 markers)."""
    measurement = SkeletonMeasurement(model, fitted.tree, fitted.fit.point_names)
    latents = model.X.detach()
    shapes = measurement.local(latents)  # (K, M, 3)
    seen = torch.isfinite(markers).all(-1)
    frames = (seen.sum(-1) >= 3).nonzero().flatten()
    rotations, poses, starts = [], [], []
    for t in frames.tolist():
        rotation, translation, rms = fit_rigid(shapes, markers[t], seen[t])
        best = int(torch.argmin(rms))
        rotations.append(rotation[best])
        poses.append(torch.cat([translation[best], translation.new_zeros(3)]))
        starts.append(latents[best])
    measurement.reference_rotation = torch.stack(rotations)  # (B, 3, 3), one per frame
    pose = torch.stack(poses).requires_grad_(True)
    latent = torch.stack(starts).requires_grad_(True)
    target, weight = torch.nan_to_num(markers[frames]), seen[frames].to(markers.dtype)
    optimizer = torch.optim.LBFGS([pose, latent], max_iter=100, line_search_fn="strong_wolfe")

    def closure():
        optimizer.zero_grad()
        # the frames are independent, so the summed loss is minimised frame by frame
        loss = (((measurement(pose, latent, differentiable=True) - target) ** 2).sum(-1) * weight).sum()
        loss.backward()
        return loss

    for _ in range(rounds):
        optimizer.step(closure)
    out = torch.full(seen.shape, float("nan"), dtype=markers.dtype)
    with torch.no_grad():
        distance = (measurement(pose, latent, differentiable=True) - target).norm(dim=-1)
    out[frames] = torch.where(seen[frames], distance, torch.nan)
    return out


def gap_filling(model, fitted, markers, settings, fraction, generator):
    """Hide ``fraction`` of the visible markers (never the first frame's), track, and compare the
    tracker's (``iekf``) filtered markers at the hidden entries with linear and cubic-spline interpolation of
    each marker's remaining samples (errors in cm)."""
    seen = torch.isfinite(markers).all(-1)
    hide = seen & (torch.rand(seen.shape, generator=generator) < fraction)
    hide[0] = False
    observed = markers.clone()
    observed[hide] = float("nan")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        result = track_markers(observed, model, fitted.tree, fitted.fit.point_names, method="iekf", settings=settings)
    out = {"tracker_iekf": errors(result.markers, markers, hide)}
    frames = np.arange(markers.shape[0])
    for kind in ("linear", "spline"):
        filled = observed.numpy().copy()
        for m in range(markers.shape[1]):
            keep = np.isfinite(filled[:, m]).all(-1)
            if keep.sum() < 4:
                continue
            for axis in range(3):
                if kind == "linear":
                    filled[~keep, m, axis] = np.interp(frames[~keep], frames[keep], filled[keep, m, axis],
                                                       left=np.nan, right=np.nan)
                else:
                    spline = CubicSpline(frames[keep], filled[keep, m, axis], extrapolate=False)
                    filled[~keep, m, axis] = spline(frames[~keep])
        out[kind] = errors(torch.as_tensor(filled), markers, hide)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--train", type=int, nargs="+", default=[2, 3, 4])
    parser.add_argument("--test", type=int, nargs="+", default=[1, 5, 6])
    parser.add_argument("--step", type=int, default=8, help="keep every STEP-th frame (8: about 120 fps)")
    parser.add_argument("--latent-dim", type=int, default=3)
    parser.add_argument("--rounds", type=int, default=20)
    parser.add_argument("--marker-noise", type=float, default=0.3, help="cm, measurement + model error")
    parser.add_argument("--base-acceleration", type=float, default=0.3, help="cm / frame^2")
    parser.add_argument("--latent-noise-scale", type=float, default=1.0, help="times the GPDM's one-step variance")
    parser.add_argument("--gate", type=float, default=1.0, help="gate probability (1: no gate; a lost track "
                        "behind a tight gate rejects every marker)")
    parser.add_argument("--in-sample", action="store_true", help="also track the training trials (labelled)")
    parser.add_argument("--gaps", type=float, default=0.2, help="fraction of markers hidden for gap filling (0: off)")
    args = parser.parse_args()
    torch.set_default_dtype(torch.float64)

    started = time.perf_counter()
    train = [load_trial(n, args.step) for n in args.train]
    joints = wing_joints(train[0][0].tree)
    columns = [train[0][0].fit.joint_names.index(n) for n in joints]
    stacked = torch.cat([angles[:, columns] for _, angles, _ in train])
    stacked = stacked[torch.isfinite(stacked).all(-1)]
    reference = torch.atan2(stacked.sin().mean(0), stacked.cos().mean(0))  # circular mean per joint
    runs = []
    for _, angles, _ in train:
        runs += runs_of(wrap_near(angles[:, columns], reference), min_length=10)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        model = GPDM(runs, latent_dim=args.latent_dim, order=2, channels=joints)
        model.fit(rounds=args.rounds, iterations=20, balance="auto")
    pca = PCALinear(runs, args.latent_dim)
    emit(NAME, stage="train", trials=args.train, frames=model.n_frames, joints=len(joints),
         seconds=round(time.perf_counter() - started, 2), contended=True)

    settings = TrackerSettings(marker_noise=args.marker_noise, base_acceleration=args.base_acceleration,
                               rotation_acceleration=0.02, latent_noise_scale=args.latent_noise_scale,
                               gate_probability=args.gate)
    emit(NAME, stage="settings", latent_dim=args.latent_dim, marker_noise=args.marker_noise,
         base_acceleration=args.base_acceleration, latent_noise_scale=args.latent_noise_scale, gate=args.gate)
    pooled: dict[str, list[np.ndarray]] = {}
    gaps: dict[str, list[np.ndarray]] = {}
    generator = torch.Generator().manual_seed(0)
    loaded = dict(zip(args.train, train)) if args.in_sample else {}
    for number in list(args.test) + list(loaded):
        in_sample = number in loaded
        fitted, angles, markers = loaded[number] if in_sample else load_trial(number, args.step)
        results, seconds = {}, {}
        for method in ("ukf", "iekf"):
            began = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)
                results[method] = track_markers(markers, model, fitted.tree, fitted.fit.point_names, method=method,
                                                settings=settings)
            seconds[method] = time.perf_counter() - began
        seen = torch.isfinite(markers).all(-1)
        scored = seen.clone()
        scored[:3] = False
        for lag in (1, 2, 3):
            scored[lag:] &= seen[:-lag]
        predictions = {"gpdm_prior_ukf": results["ukf"].predicted, "gpdm_prior_iekf": results["iekf"].predicted,
                       **marker_baselines(markers),
                       "pca_linear": pca_prediction(pca, fitted, angles, joints, reference)}
        floor = manifold_floor(model, fitted, markers)
        floor_values = floor[scored].numpy()
        if not in_sample:
            pooled.setdefault("manifold_floor", []).append(floor_values)
        emit(NAME, stage="manifold_floor", trial=number, in_sample=in_sample, frames=int(markers.shape[0]),
             **summary(floor_values))
        for method, predicted in predictions.items():
            values = errors(predicted, markers, scored)
            if not in_sample:
                pooled.setdefault(method, []).append(values)
            kind = method.removeprefix("gpdm_prior_")
            extra = {"tracker_seconds": round(seconds[kind], 3), "coasted": int(results[kind].coasted.sum()),
                     "gated_out": int(results[kind].rejected.sum()),
                     "filtered_median_cm": float((results[kind].markers - markers).norm(dim=-1)[seen].median())
                     } if kind in results else {}
            emit(NAME, trial=number, in_sample=in_sample, method=method, frames=int(markers.shape[0]), markers=int(markers.shape[1]),
                 **summary(values), **extra)
        frames = scored.any(-1)
        for method in ("gpdm_prior_ukf", "gpdm_prior_iekf", "constant_velocity", "constant_acceleration"):
            emit(NAME, stage="correspondence", trial=number, in_sample=in_sample, method=method,
                 **correspondence_accuracy(predictions[method], markers, frames))
        for velocity_labels in (False, True):
            emit(NAME, stage="unlabeled_tracking", trial=number, in_sample=in_sample, method="gpdm_prior_iekf",
                 velocity_labels=velocity_labels,
                 **unlabeled_tracking(model, fitted, markers, settings, torch.Generator().manual_seed(number),
                                      velocity_labels))
        if args.gaps > 0 and not in_sample:
            for method, values in gap_filling(model, fitted, markers, settings, args.gaps,
                                              generator).items():
                gaps.setdefault(method, []).append(values)
                emit(NAME, stage="gap_filling", trial=number, method=method, hidden_fraction=args.gaps,
                     **summary(values))

    medians = {}
    for method, parts in pooled.items():
        stats = summary(np.concatenate(parts))
        medians[method] = stats["median_cm"]
        emit(NAME, stage="summary", method=method, trials=args.test, **stats)
    for method, parts in gaps.items():
        emit(NAME, stage="gap_filling_summary", method=method, trials=args.test, hidden_fraction=args.gaps,
             **summary(np.concatenate(parts)))
    ratios = {kind: round(medians[f"gpdm_prior_{kind}"] / medians["constant_acceleration"], 3)
              for kind in ("ukf", "iekf")}
    floor_ratio = round(medians["manifold_floor"] / medians["constant_acceleration"], 3)
    emit(NAME, stage="target", gpdm_over_constant_acceleration=ratios, target=0.5,
         manifold_floor_over_constant_acceleration=floor_ratio, reachable=bool(floor_ratio <= 0.5),
         met=bool(min(ratios.values()) <= 0.5), seconds=round(time.perf_counter() - started, 1), contended=True)


if __name__ == "__main__":
    main()
