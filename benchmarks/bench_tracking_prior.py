"""One-step marker prediction and labelling on real flights the prior has not seen: the GPDM
motion prior (iterated EKF, ``torch-gpdm track``'s tracker) against random walk, constant
velocity, constant acceleration, PCA + AR(2) and the manifold floor.

Flights: marker files run through the pipeline (the joint fit at the full rate, cached in
``--runs``). Default: leave-one-out over Cynopterus 01-06 (about 1 kHz), each trial tested with a
prior trained on the other five; ``--test FILE...`` tests other flights against a prior on
``--train FILE...`` (default: the six Cynopterus trials, less the tested file). For each ``--step``
(default 8, 16, 32: about 120, 60 and 30 fps) the prior is a GPDM (q=3, second order, linear +
RBF dynamics) on the training flights' joint angles at every ``step``-th frame (every joint they
all move but the torso displacement), and the held-out flight's markers are taken at the same
step.

Every method predicts frame t's markers from the frames before it only: the tracker from its
filtered state (``gpdm_prior``); ``gpdm_prior_refit`` from each earlier frame's own best state
(:func:`torch_gpdm.tracking.fit_frames`: the manifold's best-placed shape, then least squares on that
frame's markers), the latent stepped by the GPDM's mean and the base pose at constant velocity;
random walk / constant velocity / constant acceleration from the raw markers of
t-1, t-2, t-3; PCA + AR(2) (q components of the training joints, least-squares AR(2) in them)
from the held-out flight's own joint fit at t-1 and t-2, the torso at constant velocity, posed
by the skeleton. Scored: Euclidean errors (cm, skeleton units) of the markers seen in t and in
the three frames before it, the same set for every method. Caveat: the held-out flight's
skeleton and joint fit come from its own pipeline run (its lengths calibrated on the whole
flight), for the tracker, PCA and the floor alike.

Body-frame prior (``gpdm_body_frame``, :class:`torch_gpdm.tracking.BodyFramePrior`, trained by
:func:`torch_gpdm.app.body_prior.train_body_frame_prior` as ``torch-gpdm body-prior`` does): a GPDM
(q=3, second order, linear + RBF dynamics, B-GPDM balance) on the skeleton's limb markers every
training flight has, in the frame of the torso markers ``str``, ``lmb``, ``shdR``, with the frame's
own motion between frames as six more channels; trained at the tested step from ``step // 8``
starting frames per flight, each flight's gaps filled in the body frame by PCA first. It predicts
frame t from a causal 5-frame window ending at t-1 (latents by MAP under its dynamics), its
predicted change added to frame t-1's own coordinates and motion. ``pca_ar2_body_frame`` is PCA +
AR(2) on the same data in the same steps (a simple model in the same representation). These
predict only the markers they model (torso + shared limbs), so every method is also scored on that
set (``"markers": "body_frame"`` lines, with their own target line; the body-frame PCA joins the
simple models there). The labelling test adds ``torch-gpdm track --unlabeled``'s body-frame
labeller (:func:`torch_gpdm.tracking.label_body_frame`: torso first, the limbs in the frame the
torso shows, a shape search to start and recover; gate half the median spacing between
neighbouring points, or between the training markers where that is smaller) with each body-frame
predictor. It starts from scratch (no frame's labels given), labels only the markers it models
and leaves the other points unlabelled; it is scored over every visible marker and over the
markers it models (``modelled_markers``, against the constant-acceleration labeller on the same
markers).

Manifold floor: each frame's best fit by the tracker's own measurement model (the same
``fit_frames`` search on the frame's own markers): a prediction through the prior comes no closer
(up to the search's local optima), so a floor above the target puts the target out of reach of
any predictor with this prior.

Labelling (``--label-step``, default 16: about 60 fps): each frame's visible markers shuffled, no
names; the GPDM labeller (``torch-gpdm track --unlabeled``: starts from the prior's poses) against
a constant-acceleration + Hungarian labeller given the first three frames' true labels (it cannot
start otherwise): each later frame's points are assigned one-to-one to its markers' predictions
from their own labelled history (constant acceleration, else velocity, else last place), a pair
farther than the median spacing between neighbouring markers left unlabelled (also reported with
no gate: every point labelled). Scored: the share of
visible markers labelled wrong, and left unlabelled.

``--adapt-wingbeats N`` adds the tested flight's first N wingbeats to the training (a prior adapted
on the flight as a lab would, from its first wingbeats) and scores only the frames after them, for
every method alike. ``--in-sample`` trains every prior on the tested flight too: what each predictor reaches when the
prior knows the motion, against which the held-out numbers show how much of the error is the
dynamics not carrying over to an unseen flight.

Prints JSON lines: one per (flight, step, method), one per (flight, labeller), a summary per
(step, method) over the held-out flights, and the target lines (one-step: <= 1.0x constant
acceleration at step 8, <= 0.7x the best simple model at 16 and 32; labelling: at most half the
wrong labels of the constant-acceleration labeller, no more unlabelled).

    python benchmarks/bench_tracking_prior.py [--step 8 16 32] [--runs DIR] [--test F... --train F...]
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from kinematics import resolve_markers
from torch_gpdm.app.body_prior import METADATA_KEY, train_body_frame_prior, training_runs
from torch_gpdm.app.body_tracking import label_points_body_frame, limb_templates
from torch_gpdm.app.marker_tracking import label_points, skeleton_markers
from torch_gpdm.app.measurement import SkeletonMeasurement, track_markers
from torch_gpdm.tracking import (
    BodyFramePredictor,
    BodyFramePrior,
    TrackerSettings,
    fit_frames,
    predict_from_fits,
)

from _common import emit, require
from _flights import CYNOPTERUS, Flight, joint_runs, load_flight, prior_channels, train_prior

NAME = "tracking_prior"
SIMPLE = ("random_walk", "constant_velocity", "constant_acceleration", "pca_ar2")
GPDM_METHODS = ("gpdm_prior", "gpdm_prior_refit")
#: the body-frame prior's torso markers (the bat layout's sternum, lumbar and right shoulder)
TORSO = ("str", "lmb", "shdR")
BODY_SIMPLE = SIMPLE + ("pca_ar2_body_frame",)
BODY_GPDM = ("gpdm_body_frame",)


def marker_baselines(markers: torch.Tensor) -> dict[str, torch.Tensor]:
    """Predictions ``(T, M, 3)`` of frame t from frames t-1, t-2, t-3 (NaN where not defined)."""
    nan = torch.full_like(markers[:3], float("nan"))
    y1, y2, y3 = markers[2:-1], markers[1:-2], markers[:-3]
    return {"random_walk": torch.cat([nan, y1]), "constant_velocity": torch.cat([nan, 2 * y1 - y2]),
            "constant_acceleration": torch.cat([nan, 3 * y1 - 3 * y2 + y3])}


def wrap_near(angles: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """``angles (..., D)`` shifted by whole turns to within half a turn of ``reference (D,)``."""
    return angles + 2 * math.pi * torch.round((reference - angles) / (2 * math.pi))


def fit_pca_ar2(runs: list[torch.Tensor], q: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """PCA of the runs ``(T_i, D)`` and a least-squares AR(2) in its ``q`` components: ``(mean (D,),
    basis (D, q), coef (2q + 1, q))``, ``z_t = [z_{t-1}, z_{t-2}, 1] @ coef``."""
    stacked = torch.cat(runs)
    mean = stacked.mean(0)
    _, _, v = torch.linalg.svd(stacked - mean, full_matrices=False)
    basis = v[:q].T
    inputs, targets = [], []
    for run in runs:
        z = (run - mean) @ basis
        inputs.append(torch.cat([z[1:-1], z[:-2], torch.ones_like(z[2:, :1])], 1))
        targets.append(z[2:])
    return mean, basis, torch.linalg.lstsq(torch.cat(inputs), torch.cat(targets)).solution


class PCAAR2:
    """PCA (q components) of joint angles with a least-squares AR(2) model in the components."""

    def __init__(self, runs: list[torch.Tensor], q: int):
        stacked = torch.cat(runs)
        self.reference = torch.atan2(stacked.sin().mean(0), stacked.cos().mean(0))
        self.mean, self.basis, self.coef = fit_pca_ar2([wrap_near(r, self.reference) for r in runs], q)

    def predict(self, previous: torch.Tensor, before: torch.Tensor) -> torch.Tensor:
        previous, before = wrap_near(previous, self.reference), wrap_near(before, self.reference)
        z1, z2 = (previous - self.mean) @ self.basis, (before - self.mean) @ self.basis
        z = torch.cat([z1, z2, torch.ones_like(z1[..., :1])], -1) @ self.coef
        return z @ self.basis.T + self.mean


class BodyFramePCA(BodyFramePredictor):
    """PCA + AR(2) on the limbs' body-frame coordinates, in the body-frame predictor's steps (the
    same frame, torso and change-on-last-frame treatment as the GPDM's, so the two differ only in
    the model of the limbs)."""

    def __init__(self, runs: list[torch.Tensor], q: int, torso, limbs, *, motion: bool = False):
        super().__init__(torso, limbs, motion=motion)
        self.mean, self.basis, self.coef = fit_pca_ar2(runs, q)

    def components(self, coordinates: torch.Tensor) -> torch.Tensor:
        """Least-squares components ``(R, q)`` of rows with missing (NaN) coordinates."""
        seen = torch.isfinite(coordinates).to(coordinates.dtype)
        centred = torch.nan_to_num(coordinates - self.mean)
        gram = torch.einsum("rd,dq,dp->rqp", seen, self.basis, self.basis)
        return torch.linalg.solve(gram + 1e-9 * torch.eye(gram.shape[-1]), (centred * seen) @ self.basis)

    def step(self, data, rows):
        z1, z2 = self.components(data[rows - 1]), self.components(data[rows - 2])
        stepped = torch.cat([z1, z2, torch.ones_like(z1[:, :1])], 1) @ self.coef
        return stepped @ self.basis.T + self.mean, z1 @ self.basis.T + self.mean


def body_frame_names(flights: list[Flight]) -> list[str] | None:
    """The limb markers every flight has on its skeleton (the body-frame prior's columns), or
    None when a flight lacks a torso marker."""
    shared = None
    for flight in flights:
        used, _ = resolve_markers(flight.tree, flight.markers.names)
        shared = [n for n in used if n in shared] if shared is not None else list(used)
    if shared is None or any(t not in shared for t in TORSO):
        return None
    return [n for n in shared if n not in TORSO]


@dataclasses.dataclass
class BodyFrameMethods:
    """The body-frame predictors by method name, all on the markers ``TORSO + limbs`` in that
    order (torso indices 0-2, limbs from 3)."""

    predictors: dict[str, BodyFramePredictor]
    limbs: list[str]
    #: the GPDM's ``metadata["body_frame"]`` (torso shape and marker spacing, for the labeller)
    entry: dict

    def predict(self, method: str, markers: torch.Tensor, names: list[str], *, fill: bool = False) -> torch.Tensor:
        """``method``'s one-step markers ``(T, M, 3)`` for a flight's markers named ``names``
        (NaN for those it does not model); ``fill``: its offline filling of their gaps instead."""
        layout = list(TORSO) + self.limbs
        ours = torch.full((markers.shape[0], len(layout), 3), float("nan"), dtype=markers.dtype)
        present = [(k, names.index(n)) for k, n in enumerate(layout) if n in names]
        columns, theirs = [k for k, _ in present], [m for _, m in present]
        ours[:, columns] = markers[:, theirs]
        predictor = self.predictors[method]
        result = predictor.fill(ours) if fill else predictor.predict(ours)
        out = markers.clone() if fill else torch.full_like(markers, float("nan"))
        out[:, theirs] = result[:, columns]
        return out


def body_frame_predictors(training: list[Flight], flight: Flight, step: int, *, latent_dim: int = 3,
                          balance="auto", rounds: int = 50) -> BodyFrameMethods | None:
    """The body-frame GPDM (:func:`torch_gpdm.app.body_prior.train_body_frame_prior`, as
    ``torch-gpdm body-prior`` trains it) and PCA + AR(2) on the same runs, on the training flights'
    skeleton markers at every ``step``-th frame (``None`` when a flight lacks a torso marker)."""
    if body_frame_names(training + [flight]) is None:
        return None
    limbs = body_frame_names(training)
    markers = [f.markers for f in training]
    runs = training_runs(markers, step, torso=TORSO, limbs=limbs)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = train_body_frame_prior(markers, step, torso=TORSO, limbs=limbs, latent_dim=latent_dim,
                                       balance=balance, rounds=rounds)
    indices = ([0, 1, 2], range(3, 3 + len(limbs)))
    return BodyFrameMethods({"gpdm_body_frame": BodyFramePrior(model, *indices),
                             "pca_ar2_body_frame": BodyFramePCA(runs, latent_dim, *indices, motion=True)}, limbs,
                            model.metadata[METADATA_KEY])


def pca_prediction(pca: PCAAR2, flight: Flight, channels: list[str], step: int, points: list[str]) -> torch.Tensor:
    """Markers ``(T, M, 3)`` of frame t from the flight's joint fit at t-1 and t-2 (every joint
    of the tree: the prior's channels by PCA + AR(2), the rest at constant velocity)."""
    tree = flight.tree
    table = torch.as_tensor(flight.joints[::step])
    angles = torch.zeros(table.shape[0], len(tree.joint_names), dtype=table.dtype)
    for k, name in enumerate(tree.joint_names):
        if name in flight.joint_names:
            angles[:, k] = table[:, flight.joint_names.index(name)]
    cols = torch.tensor([tree.joint_index(n) for n in channels])
    q = 2 * angles[1:-1] - angles[:-2]
    q[:, cols] = pca.predict(angles[1:-1, cols], angles[:-2, cols])
    markers = tree.point_positions(q, points)
    return torch.cat([torch.full_like(markers[:2], float("nan")), markers])


def summary(values: np.ndarray) -> dict:
    finite = values[np.isfinite(values)]
    return {"median_cm": round(float(np.median(finite)), 3), "mean_cm": round(float(np.mean(finite)), 3),
            "p90_cm": round(float(np.percentile(finite, 90)), 3), "n": int(finite.size),
            "failed": int(values.size - finite.size)}


def shuffled(markers: torch.Tensor, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Each frame's markers in a random order: ``(points (T, M, 3), order (T, M))``, point k of
    frame t being marker ``order[t, k]``."""
    order = torch.stack([torch.randperm(markers.shape[1], generator=generator) for _ in range(markers.shape[0])])
    return torch.stack([markers[t, order[t]] for t in range(markers.shape[0])]), order


def label_scores(marker_of_point: np.ndarray, order: np.ndarray, visible: np.ndarray) -> dict:
    """``marker_of_point (T, K)`` (-1: unlabelled) against the truth ``order (T, K)`` over the
    ``visible (T, K)`` points: shares labelled wrong and left unlabelled."""
    given = (marker_of_point >= 0) & visible
    wrong = given & (marker_of_point != order)
    total = max(int(visible.sum()), 1)
    return {"wrong": round(int(wrong.sum()) / total, 4), "unlabelled": round(int((visible & ~given).sum()) / total, 4),
            "visible": int(visible.sum())}


def constant_acceleration_labeller(points: np.ndarray, order: np.ndarray, spacing: float) -> np.ndarray:
    """Label ``points (T, K, 3)`` frame by frame: the first three frames from the truth, then each
    frame's points one-to-one (Hungarian) to the markers' predictions from their own labelled
    history (constant acceleration, else velocity, else the last place), pairs beyond ``spacing``
    left unlabelled. ``(T, K)`` marker of each point (-1: none)."""
    frames, count, _ = points.shape
    placed = np.full((frames, count, 3), np.nan)  # marker -> its labelled point, per frame
    out = np.full((frames, count), -1)
    for t in range(min(3, frames)):
        out[t] = np.where(np.isfinite(points[t]).all(-1), order[t], -1)
        placed[t, order[t]] = points[t]
    for t in range(3, frames):
        y1, y2, y3 = placed[t - 1], placed[t - 2], placed[t - 3]
        prediction = np.where(np.isfinite(y3).all(-1, keepdims=True), 3 * y1 - 3 * y2 + y3,
                              np.where(np.isfinite(y2).all(-1, keepdims=True), 2 * y1 - y2, y1))
        # a marker lost for a frame is predicted from its last place
        last = np.full((count, 3), np.nan)
        for back in range(t - 1, -1, -1):
            hole = ~np.isfinite(last).all(-1)
            if not hole.any():
                break
            last[hole] = placed[back][hole]
        prediction = np.where(np.isfinite(prediction).all(-1, keepdims=True), prediction, last)
        have = np.flatnonzero(np.isfinite(prediction).all(-1))
        seen = np.flatnonzero(np.isfinite(points[t]).all(-1))
        if have.size == 0 or seen.size == 0:
            continue
        cost = np.linalg.norm(prediction[have][:, None] - points[t][seen][None], axis=-1)
        rows, cols = linear_sum_assignment(np.minimum(cost, spacing) if math.isfinite(spacing) else cost)
        keep = cost[rows, cols] < spacing
        out[t, seen[cols[keep]]] = have[rows[keep]]
        placed[t, have[rows[keep]]] = points[t, seen[cols[keep]]]
    return out


def labelling(model, flight: Flight, step: int, generator: torch.Generator,
              body: BodyFrameMethods | None = None) -> dict[str, dict]:
    """The labellers on the flight's skeleton markers at every ``step``-th frame, shuffled (with
    ``body``, also each body-frame predictor's history labeller)."""
    skeleton_points, names = skeleton_markers(flight.tree)
    have = [k for k, n in enumerate(names) if n in flight.markers.names]
    names, skeleton_points = [names[k] for k in have], [skeleton_points[k] for k in have]
    markers = torch.as_tensor(flight.markers.select(names).points[::step])
    seen_rows = torch.isfinite(markers).all(-1).sum(-1) >= 3
    markers = markers[int(seen_rows.nonzero()[0]):]
    points, order = shuffled(markers, generator)
    visible = torch.isfinite(points).all(-1).numpy()
    order = order.numpy()
    began = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result, _, first = label_points(points, model, flight.tree, skeleton_points)
    point_of = np.full((points.shape[0], len(names)), -1)
    point_of[first:] = np.asarray(result.extras["point_of"])  # (T, M): each marker's point
    gpdm = np.full(order.shape, -1)
    for t, m in zip(*np.nonzero(point_of >= 0)):
        gpdm[t, point_of[t, m]] = m
    gpdm_seconds = time.perf_counter() - began
    first_frame = markers[0].numpy()
    gaps = np.linalg.norm(first_frame[:, None] - first_frame[None], axis=-1)
    np.fill_diagonal(gaps, np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # markers the first frame does not see
        spacing = float(np.nanmedian(np.nanmin(gaps, 1)))
    constant = constant_acceleration_labeller(points.numpy(), order, spacing)
    ungated = constant_acceleration_labeller(points.numpy(), order, math.inf)
    scored = visible.copy()
    scored[:3] = False  # the history labellers were given these
    out = {"gpdm_prior": {**label_scores(gpdm, order, scored), "seconds": round(gpdm_seconds, 1)},
           "constant_acceleration_hungarian": {**label_scores(constant, order, scored), "gate_cm": round(spacing, 2)},
           "constant_acceleration_hungarian_ungated": label_scores(ungated, order, scored)}
    if body is not None:
        layout = list(TORSO) + body.limbs
        modelled = np.isin(order, [names.index(n) for n in layout if n in names])
        constant_modelled = label_scores(constant, order, scored & modelled)
        out["constant_acceleration_hungarian"]["modelled_markers"] = constant_modelled
        templates = limb_templates(body.predictors["gpdm_body_frame"].model, len(body.limbs))
        for method, predictor in body.predictors.items():
            began = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                labels, _, gate = label_points_body_frame(points.numpy(), predictor, body.entry, templates=templates)
            # the labeller's markers as the flight's (a marker the flight lacks: never the truth)
            of_flight = np.array([names.index(n) if n in names else -2 for n in layout])
            ours = np.where(labels.marker_of_point >= 0, of_flight[labels.marker_of_point], -1)
            out[f"{method}_labeller"] = {**label_scores(ours, order, scored),
                                         "modelled_markers": label_scores(ours, order, scored & modelled),
                                         "searched_frames": int(labels.searched.sum()), "gate_cm": round(gate, 2),
                                         "seconds": round(time.perf_counter() - began, 1)}
    return out


def one_step(model, flight: Flight, step: int, pca: PCAAR2, channels: list[str], marker_noise: float,
             first_scored: int = 0, body: BodyFrameMethods | None = None) -> tuple[dict, dict]:
    """Every method's one-step errors ``(n,)`` on the flight at every ``step``-th frame (scored from
    full-rate frame ``first_scored`` on): over every scored marker, and over the markers the
    body-frame predictors (``body``) cover."""
    used, points = resolve_markers(flight.tree, flight.markers.names)
    markers = torch.as_tensor(flight.markers.select(used).points[::step])
    settings = TrackerSettings(marker_noise=marker_noise, base_acceleration=marker_noise, rotation_acceleration=0.02,
                               gate_probability=1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tracked = track_markers(markers, model, flight.tree, points, method="iekf", settings=settings)
    seen = torch.isfinite(markers).all(-1)
    scored = seen.clone()
    scored[:max(3, -(-first_scored // step))] = False
    for lag in (1, 2, 3):
        scored[lag:] &= seen[:-lag]
    measurement = SkeletonMeasurement(model, flight.tree, points)
    fits = fit_frames(markers, measurement, model.X.detach())
    floor = torch.where(seen, (fits.markers - markers).norm(dim=-1), torch.nan)
    predictions = {"gpdm_prior": tracked.predicted,
                   "gpdm_prior_refit": predict_from_fits(fits, measurement, model.motion_prior()),
                   **marker_baselines(markers), "pca_ar2": pca_prediction(pca, flight, channels, step, points),
                   "manifold_floor": floor}
    covered = torch.zeros_like(scored)
    if body is not None:
        for method in body.predictors:
            predictions[method] = body.predict(method, markers, list(used))
        covered[:, [k for k, n in enumerate(used) if n in body.limbs or n in TORSO]] = True
    out, shared = {}, {}
    for method, predicted in predictions.items():
        error = predicted if method == "manifold_floor" else (predicted - markers).norm(dim=-1)
        if method not in BODY_SIMPLE[len(SIMPLE):] + BODY_GPDM:
            out[method] = error[scored].numpy()
        if body is not None:
            shared[method] = error[scored & covered].numpy()
    return out, shared


def balance_value(text: str):
    """``--body-balance``: ``auto`` or a positive number."""
    if text == "auto":
        return text
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be 'auto' or a positive number, got {text!r}")
    return value


def experiments(args) -> list[tuple[Path, list[Path]]]:
    """(tested file, training files) pairs."""
    if args.test is None:
        return [(test, [f for f in CYNOPTERUS if f != test or args.in_sample]) for test in CYNOPTERUS]
    train = args.train or CYNOPTERUS
    return [(test, [f for f in train if f.resolve() != test.resolve() or args.in_sample]) for test in args.test]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--train", type=Path, nargs="+", help="training marker files (default: Cynopterus 01-06)")
    parser.add_argument("--test", type=Path, nargs="+", help="tested marker files (default: leave-one-out)")
    parser.add_argument("--step", type=int, nargs="+", default=[8, 16, 32], help="keep every STEP-th frame")
    parser.add_argument("--label-step", type=int, default=16, help="the step of the labelling test (0: off)")
    parser.add_argument("--runs", type=Path, help="pipeline runs are kept (and reused) here (default: temporary)")
    parser.add_argument("--frame-rate", type=float, default=1000.0, help="the files' frame rate (Hz)")
    parser.add_argument("--length-unit", default="cm", help="the files' length unit")
    parser.add_argument("--latent-dim", type=int, default=3)
    parser.add_argument("--balance", type=float, default=1.0)
    parser.add_argument("--rounds", type=int, default=50)
    parser.add_argument("--marker-noise", type=float, default=0.3, help="cm: measurement + model error")
    parser.add_argument("--adapt-wingbeats", type=float, default=0.0, help="train on the tested flight's first N "
                        "wingbeats too and score only the frames after them (0: off)")
    parser.add_argument("--no-body-frame", action="store_true", help="skip the body-frame GPDM and PCA")
    parser.add_argument("--body-balance", default="auto", type=balance_value,
                        help="the body-frame GPDM's balance (default: B-GPDM's D/q, 'auto')")
    parser.add_argument("--in-sample", action="store_true", help="train on the tested flight too (a yardstick: "
                        "what the predictors reach when the prior has seen the motion)")
    args = parser.parse_args()
    if any(s < 1 for s in args.step) or args.label_step < 0:
        parser.error("--step and --label-step must be positive")
    torch.set_default_dtype(torch.float64)
    root = args.runs or Path(tempfile.mkdtemp(prefix="bench_tracking_"))
    started = time.perf_counter()
    cache: dict[Path, Flight] = {}

    def flight_of(path: Path) -> Flight:
        if path not in cache:
            cache[path] = load_flight(require(path), root, frame_rate=args.frame_rate, length_unit=args.length_unit)
        return cache[path]

    pooled: dict[tuple[int, str], list[np.ndarray]] = {}
    pooled_shared: dict[tuple[int, str], list[np.ndarray]] = {}
    labels: dict[str, list[dict]] = {}
    steps = sorted(set(args.step) | ({args.label_step} if args.label_step else set()))
    for test, train in experiments(args):
        flight, training = flight_of(test), [flight_of(f) for f in train]
        first_scored = 0
        if args.adapt_wingbeats:  # the tested flight's first wingbeats join the training, the rest is scored
            first_scored = round(args.adapt_wingbeats * flight.wingbeat_frames)
            training = training + [dataclasses.replace(flight, joints=flight.joints[:first_scored])]
        channels = prior_channels(training)
        for step in steps:
            began = time.perf_counter()
            model = train_prior(training, step, latent_dim=args.latent_dim, balance=args.balance, rounds=args.rounds)
            pca = PCAAR2([r for f in training for r in joint_runs(f, channels, step)], args.latent_dim)
            body = None if args.no_body_frame else body_frame_predictors(
                training, flight, step, latent_dim=args.latent_dim, balance=args.body_balance, rounds=args.rounds)
            trained = time.perf_counter() - began
            if step in args.step:
                errors, shared = one_step(model, flight, step, pca, channels, args.marker_noise, first_scored,
                                          body)
                for method, values in errors.items():
                    pooled.setdefault((step, method), []).append(values)
                    emit(NAME, flight=flight.name, step=step, method=method, **summary(values))
                for method, values in shared.items():
                    pooled_shared.setdefault((step, method), []).append(values)
                    emit(NAME, markers="body_frame", flight=flight.name, step=step, method=method, **summary(values))
            if step == args.label_step:
                for labeller, scores in labelling(model, flight, step, torch.Generator().manual_seed(0), body).items():
                    labels.setdefault(labeller, []).append(scores)
                    emit(NAME, stage="labelling", flight=flight.name, step=step, labeller=labeller, **scores)
            emit(NAME, stage="flight", flight=flight.name, step=step, trained_on=[f.name for f in training],
                 prior_frames=model.n_frames, channels=len(channels), train_seconds=round(trained, 1),
                 seconds=round(time.perf_counter() - began, 1))

    for step in args.step:
        medians = {}
        for (s, method), parts in pooled.items():
            if s == step:
                stats = summary(np.concatenate(parts))
                medians[method] = stats["median_cm"]
                emit(NAME, stage="summary", step=step, method=method, **stats)
        best = min(SIMPLE, key=medians.__getitem__)
        against, limit = ("constant_acceleration", 1.0) if step <= 8 else (best, 0.7)
        ratios = {m: round(medians[m] / medians[against], 3) for m in GPDM_METHODS}
        emit(NAME, stage="target", step=step, gpdm_over=against, ratio=ratios, target=limit,
             met=bool(min(ratios.values()) <= limit),
             floor_ratio=round(medians["manifold_floor"] / medians[against], 3),
             best_simple=best)
        shared = {m: summary(np.concatenate(p)) for (s, m), p in pooled_shared.items() if s == step}
        if shared:
            for method, stats in shared.items():
                emit(NAME, stage="summary", markers="body_frame", step=step, method=method, **stats)
            medians = {m: stats["median_cm"] for m, stats in shared.items()}
            # against the simple models, and with the body-frame PCA among them (stricter)
            for simple in (SIMPLE, BODY_SIMPLE):
                best = min(simple, key=medians.__getitem__)
                against, limit = ("constant_acceleration", 1.0) if step <= 8 else (best, 0.7)
                ratios = {m: round(medians[m] / medians[against], 3) for m in GPDM_METHODS + BODY_GPDM}
                emit(NAME, stage="target", markers="body_frame", step=step, simple_models=list(simple),
                     gpdm_over=against, ratio=ratios, target=limit, met=bool(min(ratios.values()) <= limit),
                     best_simple=best)
    if labels:
        def pooled_scores(values: list[dict]) -> dict:
            return {m: round(float(np.average([v[m] for v in values], weights=[v["visible"] for v in values])), 4)
                    for m in ("wrong", "unlabelled")}

        def met_against(totals: dict) -> dict:
            constant = totals["constant_acceleration_hungarian"]
            return {k: bool(v["wrong"] <= 0.5 * constant["wrong"] and v["unlabelled"] <= constant["unlabelled"])
                    for k, v in totals.items() if k.startswith(("gpdm", "pca_ar2"))}

        totals = {k: pooled_scores(values) for k, values in labels.items()}
        emit(NAME, stage="labelling_target", step=args.label_step, markers="all", **totals, met=met_against(totals))
        modelled = {k: pooled_scores([v["modelled_markers"] for v in values]) for k, values in labels.items()
                    if all("modelled_markers" in v for v in values)}
        if modelled:
            emit(NAME, stage="labelling_target", step=args.label_step, markers="body_frame", **modelled,
                 met=met_against(modelled))
    emit(NAME, stage="done", seconds=round(time.perf_counter() - started, 1), contended=True)


if __name__ == "__main__":
    main()
