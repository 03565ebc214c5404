"""Real flights for the motion-prior benchmarks: each marker file through the pipeline (its joint
fit cached in a run folder), and a GPDM prior on the joint angles of other flights' runs."""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from capture.files import MarkerTrajectories, read_markers_csv
from kinematics import load_skeleton
from torch_gpdm import GPDM, fit
from torch_gpdm.app.pipeline.stages import TORSO_DISPLACEMENT, PipelineOptions, run_pipeline

from _common import SHARED_DATA

CYNOPTERUS = [SHARED_DATA / "bat_brown_aeml_kinematics" / f"BatData_Riskin_Cynopterus_{n:02d}.csv"
              for n in range(1, 7)]


@dataclass
class Flight:
    """One flight's pipeline run: ``markers`` (full rate, skeleton units), the joint fit at the
    full rate (``joint_names (J,)``, ``joints (T, J)``, NaN: not fitted), the ``tree`` and the
    wingbeat in full-rate frames."""

    name: str
    run: Path
    tree: object
    markers: MarkerTrajectories
    joint_names: list[str]
    joints: np.ndarray
    wingbeat_frames: float


def load_flight(source: Path, root: Path, *, frame_rate: float, length_unit: str) -> Flight:
    """``source`` through the pipeline into ``root / source.stem`` (a current run there is reused)."""
    run = root / source.stem
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        report = run_pipeline(source, run, PipelineOptions(every=8, frame_rate=frame_rate, length_unit=length_unit))
    with open(run / "joints_full.csv") as stream:
        names = stream.readline().strip().split(",")[1:]
    joints = np.genfromtxt(run / "joints_full.csv", delimiter=",", skip_header=1, ndmin=2)[:, 1:]
    markers = read_markers_csv(run / "markers.csv")
    return Flight(source.stem, run, load_skeleton(run / "skeleton.json"), markers, names, joints,
                  8 * float(report["stages"]["gpdm"]["wingbeat_frames"]))


def prior_channels(flights: list[Flight]) -> list[str]:
    """The joints every flight's fit moves, but the torso displacement (the tracker's base pose)."""

    def moves(flight: Flight, name: str) -> bool:
        if name not in flight.joint_names:
            return False
        column = flight.joints[:, flight.joint_names.index(name)]
        column = column[np.isfinite(column)]
        return column.size > 0 and float(np.ptp(column)) > 1e-6

    return [n for n in flights[0].joint_names if n not in TORSO_DISPLACEMENT and all(moves(f, n) for f in flights)]


def joint_runs(flight: Flight, channels: list[str], step: int, min_length: int = 5) -> list[torch.Tensor]:
    """NaN-free runs ``(T_i, D)`` of the flight's ``channels`` at every ``step``-th frame."""
    block = flight.joints[::step][:, [flight.joint_names.index(n) for n in channels]]
    good = np.isfinite(block).all(1)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], good.astype(int), [0]])))
    return [torch.as_tensor(block[a:b]) for a, b in zip(edges[::2], edges[1::2]) if b - a >= min_length]


def train_prior(flights: list[Flight], step: int, *, latent_dim: int = 3, balance: float = 1.0,
                rounds: int = 50) -> GPDM:
    """A GPDM (second order, linear + RBF dynamics) on the flights' joint angles at every
    ``step``-th frame: the prior ``torch-gpdm track`` uses to place markers."""
    channels = prior_channels(flights)
    sequences = [run for flight in flights for run in joint_runs(flight, channels, step)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = GPDM(sequences, latent_dim=latent_dim, order=2, kernel="linear+rbf", channels=channels)
        return fit(model, balance=balance, rounds=rounds, iterations=10).model
