"""The CMU-35 missing-data benchmark (Lawrence's GP-LVM / Taylor et al.'s set; ``../shared/docs/
cmu35-missing-data.md`` defines it): the data in its representation, the hidden columns, the
published errors and the nearest-neighbour baselines.

Representation (GPmat ``lvmLoadData('cmu35gplvm')``): from the 62 AMC channels (degrees, 30 Hz), per
sequence with its first frame dropped, 59 columns: 50 joint angles ``asin(sin(angle))`` (radians),
root x and z as differences (previous minus current) and root y, ``sin`` of root rx and rz and the
difference of ``sin`` ry, ``cos`` of rx and rz and the difference of ``cos`` ry. Training: the 31
sequences of ``Y`` (2613 rows); test: the second test sequence (124 rows), whose rows 63-124 have the
leg or the body columns hidden.

Errors of the reconstructed hidden entries (``e``, degrees): ``RA = sqrt(mean(e^2))`` and
``SC = sum((e * s_d)^2) / |hidden|`` with Taylor's scale ``s_d = scale[d + 9]``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .paths import existing_file

__all__ = ["CMU35", "FIRST_HIDDEN_ROW", "HIDDEN", "NEAREST_NEIGHBOUR_DIGITS", "PUBLISHED", "angle_errors", "load_cmu35",
           "nearest_neighbour"]

#: 0-based columns hidden in the test rows: the right leg (7) and the upper body (30)
HIDDEN = {"leg": np.arange(7, 14), "body": np.arange(20, 50)}
#: the first hidden test row (0-based; rows before it are the observed context)
FIRST_HIDDEN_ROW = 62
#: published (SC, RA) per method and part (the benchmark definition's table)
PUBLISHED = {
    "nearest neighbour, standardised space": {"leg": (13.5, 4.44), "body": (20.8, 2.62)},
    "nearest neighbour, angle space": {"leg": (14.0, 4.11), "body": (30.9, 3.20)},
    "GP-LVM q=3 (FITC, back-constraints, GP dynamics)": {"leg": (11.4, 3.40), "body": (16.9, 2.49)},
    "GP-LVM q=4": {"leg": (9.7, 3.38), "body": (20.7, 2.72)},
    "VGPDS, RBF dynamics": {"leg": (8.19, 3.57), "body": (10.73, 1.90)},
    "VGPDS, Matern 3/2 dynamics": {"leg": (6.99, 2.88), "body": (14.22, 2.23)},
}
#: the nearest-neighbour rows to the digits GPMat's fgplvm README prints (SC, RA): the protocol check
NEAREST_NEIGHBOUR_DIGITS = {"standardised": {"leg": (13.498, 4.444), "body": (20.856, 2.622)},
                            "angle": {"leg": (14.010, 4.112), "body": (30.888, 3.198)}}
_GENERAL = np.r_[7:39, 41:48, 49:51, 53:60, 61:63] - 1  # 1-based AMC channels -> 0-based


@dataclass
class CMU35:
    """The benchmark's data: ``train`` the 31 sequences ``(T_i, 59)``, ``test`` ``(124, 59)``, and
    Taylor's ``scale (59,)`` (indexed ``d + 9``: its first 9 entries are not ours); ``mean`` / ``sd``
    the training standardisation (sd with N-1)."""

    train: list[np.ndarray]
    test: np.ndarray
    scale: np.ndarray

    @property
    def stacked(self) -> np.ndarray:
        return np.vstack(self.train)

    @property
    def mean(self) -> np.ndarray:
        return self.stacked.mean(0)

    @property
    def sd(self) -> np.ndarray:
        return self.stacked.std(0, ddof=1)


def _representation(raw: np.ndarray) -> np.ndarray:
    """One sequence's ``(T, 62)`` AMC channels -> ``(T - 1, 59)`` (see the module docstring)."""
    previous, current = raw[:-1], raw[1:]

    def radians(values):
        return np.pi * values / 180

    angles = np.arcsin(np.sin(radians(current[:, _GENERAL])))
    root = np.column_stack([previous[:, 0] - current[:, 0], previous[:, 2] - current[:, 2], current[:, 1]])
    rx, ry, rz = radians(current[:, 3]), radians(current[:, 4]), radians(current[:, 5])
    ry_before = radians(previous[:, 4])
    trig = np.column_stack([np.sin(rx), np.sin(rz), np.sin(ry_before) - np.sin(ry), np.cos(rx), np.cos(rz),
                            np.cos(ry_before) - np.cos(ry)])
    return np.column_stack([angles, root, trig])


def load_cmu35(folder) -> CMU35:
    """The benchmark from ``cmu35WalkJog.mat`` and ``cmu35TaylorScaleBias.mat`` in ``folder``."""
    from scipy.io import loadmat

    folder = Path(folder)
    data = loadmat(existing_file(folder / "cmu35WalkJog.mat"))
    scale = loadmat(existing_file(folder / "cmu35TaylorScaleBias.mat"))["scale"].ravel().astype(np.float64)
    labels = data["lbls"]
    train = [_representation(data["Y"][np.flatnonzero(labels[:, k])]) for k in range(labels.shape[1])
             if labels[:, k].any()]
    test = _representation(data["Ytest"][np.flatnonzero(data["lblstest"][:, 1])])
    return CMU35(train, test, scale)


def angle_errors(truth: np.ndarray, predicted: np.ndarray, hidden: np.ndarray, scale: np.ndarray) -> dict:
    """``{"SC", "RA"}`` of predicted hidden entries ``(F, |hidden|)`` (radians) against the truth."""
    error = (np.asarray(truth) - np.asarray(predicted)) * 180 / np.pi
    return {"SC": float(((error * scale[hidden + 9]) ** 2).sum() / len(hidden)),
            "RA": float(np.sqrt((error**2).mean()))}


def nearest_neighbour(benchmark: CMU35, part: str, space: str = "standardised") -> np.ndarray:
    """The hidden entries ``(62, |hidden|)`` of each hidden test row from its nearest training row
    over the observed columns, in the standardised space or the angle space (centred only)."""
    hidden = HIDDEN[part]
    present = np.setdiff1d(np.arange(benchmark.test.shape[1]), hidden)
    train, mean = benchmark.stacked, benchmark.mean
    divisor = benchmark.sd if space == "standardised" else 1.0
    if space not in ("standardised", "angle"):
        raise ValueError(f"space must be 'standardised' or 'angle', got {space!r}")
    reference = ((train - mean) / divisor)[:, present]
    query = ((benchmark.test[FIRST_HIDDEN_ROW:] - mean) / divisor)[:, present]
    distances = ((query[:, None, :] - reference[None]) ** 2).sum(-1)
    return train[distances.argmin(1)][:, hidden]
