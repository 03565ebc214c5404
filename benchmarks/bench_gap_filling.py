"""Long marker gaps on held-out real flights: the GPDM prior (``torch-gpdm track``'s filling) and
the body-frame GPDM's offline filling against linear and spline interpolation and PCA gap filling
(Gløersen & Federolf 2016).

Leave-one-out over Cynopterus 01-06 (``--trials``): each trial runs through the pipeline
(``--every 8``, about 120 fps; its joint fit cached in ``--out``, one folder per file), and the prior for trial k is a
GPDM (q=3) on the other trials' joint angles (every joint they all observe but the torso
displacement, as a prior that places markers needs). In trial k a wingtip (``t3R``; with
``--tips``, the three wingtips together) is hidden for one and for two wingbeats from the middle
of the trial, and each method fills it from the rest: the prior by tracking the trial (labelled,
:func:`torch_gpdm.app.marker_tracking.track_marker_trajectories`: a causal filter, the frames
before the gap and the other markers during it), interpolation from both sides of the gap, PCA
from the trial's own marker inter-correlations; ``gpdm_body_frame``: the body-frame GPDM of
``bench_tracking_prior.py`` (the other trials' shared limb markers in the torso's frame, with the
frame's motion) filling the whole trial offline
(:meth:`torch_gpdm.tracking.BodyFramePrior.fill`: each frame's latent fitted to its other markers,
the model's coordinates shifted by the trial's own residual interpolated across the gap).
Scored: the median Euclidean error (cm) over the
hidden values that the data has. Caveat: the held-out trial's skeleton is calibrated on that
whole trial (by its own pipeline run), for the prior alone.

    python benchmarks/bench_gap_filling.py [--trials 01 ... 06] [--out runs/] [--tips]
"""

from __future__ import annotations

import argparse
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from capture.files import MarkerTrajectories
from capture.gapfill import interpolate_gaps, pca_fill
from torch_gpdm.app.marker_tracking import track_marker_trajectories

from _common import SHARED_DATA, emit, require
from _flights import load_flight, train_prior
from bench_tracking_prior import body_frame_predictors

NAME = "gap_filling"
DATA = SHARED_DATA / "bat_brown_aeml_kinematics"
EVERY = 8
TIPS = ("t3R", "t4R", "t5R")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", nargs="+", default=["01", "02", "03", "04", "05", "06"])
    parser.add_argument("--out", type=Path, help="keep the pipeline runs here (default: a temporary folder)")
    parser.add_argument("--tips", action="store_true", help="hide the three wingtips together, not t3R alone")
    parser.add_argument("--rounds", type=int, default=50, help="training rounds of each prior")
    parser.add_argument("--no-joint-prior", action="store_true", help="skip the joint-angle prior (its tracking is "
                        "the slow part)")
    args = parser.parse_args()
    root = args.out or Path(tempfile.mkdtemp(prefix="bench_gaps_"))
    flights = {trial: load_flight(require(DATA / f"BatData_Riskin_Cynopterus_{trial}.csv"), root, frame_rate=1000.0,
                                  length_unit="cm") for trial in args.trials}
    hidden_names = list(TIPS) if args.tips else ["t3R"]
    totals: dict[tuple[int, str], list[float]] = {}
    for trial, flight in flights.items():
        started = time.perf_counter()
        others = [f for t, f in flights.items() if t != trial]
        prior = None if args.no_joint_prior else train_prior(others, EVERY, rounds=args.rounds)
        body = body_frame_predictors(others, flight, EVERY, rounds=args.rounds)
        tree, wingbeat = flight.tree, flight.wingbeat_frames / EVERY
        truth = flight.markers.rows(None, None, EVERY)
        columns = [truth.names.index(n) for n in hidden_names]
        for beats in (1, 2):
            length = round(beats * wingbeat)
            start = max(2, truth.points.shape[0] // 2 - length // 2)
            gap = slice(start, start + length)
            gappy = truth.points.copy()
            gappy[gap, columns] = np.nan
            scored = np.isfinite(truth.points[gap][:, columns]).all(-1)
            frequent = [m for m in range(len(truth.names))
                        if m in columns or np.isfinite(gappy[:, m]).all(-1).mean() >= 0.9]
            pca = gappy.copy()
            pca[:, frequent] = pca_fill(gappy[:, frequent])
            fills = {"linear": interpolate_gaps(gappy, method="linear"),
                     "spline": interpolate_gaps(gappy, method="spline"), "pca": pca}
            if prior is not None:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    trajectories = MarkerTrajectories(truth.names, gappy, truth.frames)
                    fills["gpdm_prior"] = track_marker_trajectories(trajectories, prior, tree).points
            if body is not None:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    fills["gpdm_body_frame"] = body.predict("gpdm_body_frame", torch.as_tensor(gappy),
                                                            list(truth.names), fill=True).numpy()
            for method, filled in fills.items():
                error = np.linalg.norm(filled[gap][:, columns] - truth.points[gap][:, columns], axis=-1)[scored]
                totals.setdefault((beats, method), []).extend(error.tolist())
                emit(NAME, trial=trial, wingbeats=beats, gap_frames=length, hidden=hidden_names, method=method,
                     median_cm=round(float(np.median(error)), 3), values=int(error.size))
        emit(NAME, trial=trial, seconds=round(time.perf_counter() - started, 1),
             prior_channels=len(prior.channels) if prior is not None else None)
    for beats in (1, 2):
        medians = {m: float(np.median(v)) for (b, m), v in totals.items() if b == beats}
        emit(NAME, summary="held-out", wingbeats=beats, hidden=hidden_names,
             median_cm={m: round(v, 3) for m, v in medians.items()},
             **({"prior_over_spline": round(medians["gpdm_prior"] / medians["spline"], 2),
                 "prior_over_pca": round(medians["gpdm_prior"] / medians["pca"], 2)}
                if "gpdm_prior" in medians else {}),
             **({"body_frame_over_spline": round(medians["gpdm_body_frame"] / medians["spline"], 2),
                 "body_frame_over_pca": round(medians["gpdm_body_frame"] / medians["pca"], 2)}
                if "gpdm_body_frame" in medians else {}),
             targets={"prior_over_spline": 0.5, "prior_over_pca": 0.8})


if __name__ == "__main__":
    main()
