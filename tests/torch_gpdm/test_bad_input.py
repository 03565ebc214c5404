"""Validation at the boundary: bad data, shapes, settings and arrays give ``ValueError``/``TypeError``
(or a ``UserWarning``) that name what is wrong, never an ``assert`` or a silent wrong model."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from torch_gpdm import GPDM, resolve_balance
from torch_gpdm.datasets import MotionData

RNG = np.random.default_rng(0)
Y = RNG.standard_normal((20, 5))
X2 = RNG.standard_normal((20, 2))
WANG = dict(theta=[1.0, 1.0, 10.0], thetad=[0.9, 1.0, 0.1, 10.0], w=np.ones(5), segments=[1])


def from_wang(Y=Y, X=X2, model_type=(0, 1, 5), **kw):
    args = {**WANG, **kw}
    return GPDM.from_wang(Y, X, args["theta"], args["thetad"], args["w"], args["segments"], model_type)


# -------------------------------------------------------------------------- the data
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("kind", ["numpy", "torch", "list", "from_wang"])
def test_missing_values_name_nan_and_gap_policy(bad, kind):
    y = Y.copy()
    y[7, 3] = bad
    build = {
        "numpy": lambda: GPDM(y, 2),
        "torch": lambda: GPDM(torch.tensor(y), 2),
        "list": lambda: GPDM([Y, y], 2),
        "from_wang": lambda: from_wang(Y=y),
    }[kind]
    with pytest.raises(ValueError, match=r"NaN.*\[7\].*gaps='split' or 'interpolate'"):
        build()


@pytest.mark.parametrize(
    "data, shape",
    [(Y[:, 0], "(20,)"), (Y.reshape(4, 5, 5), "(4, 5, 5)"), (np.zeros((0, 5)), "(0, 5)"), (np.zeros((5, 0)), "(5, 0)")],
    ids=["1-D", "3-D", "no rows", "no columns"],
)
def test_wrong_shapes(data, shape):
    with pytest.raises(ValueError, match=rf"\(T, D\).*{shape.replace('(', '[(]').replace(')', '[)]')}"):
        GPDM(data, 1)
    with pytest.raises(ValueError, match=rf"\(T, D\).*{shape.replace('(', '[(]').replace(')', '[)]')}"):
        GPDM(torch.as_tensor(data), 1)


def test_from_wang_wrong_shape():
    with pytest.raises(ValueError, match=r"\(N, D\).*\(20,\)"):
        from_wang(Y=Y[:, 0])


def test_no_data_and_mismatched_columns():
    with pytest.raises(ValueError, match="no data"):
        GPDM([], 2)
    with pytest.raises(ValueError, match=r"same number of columns.*\[4, 5\]"):
        GPDM([Y, Y[:, :4]], 2)


def test_non_numeric_data():
    with pytest.raises((TypeError, ValueError)):
        GPDM(np.array([["a", "b", "c"]] * 5), 1)


@pytest.mark.parametrize(
    "order, lengths, frames",
    [(2, [20, 2], 2), (2, [2], 2), (1, [1], 1), (1, [20, 1, 10], 1)],
)
def test_sequences_too_short_for_order(order, lengths, frames):
    sequences = [RNG.standard_normal((n, 5)) for n in lengths]
    with pytest.raises(ValueError, match=rf"{frames} frames is too short for order-{order}.*at least {order + 1}"):
        GPDM(sequences, 2, order=order)


def test_shortest_allowed_sequences_work():
    for order in (1, 2):
        value = GPDM([RNG.standard_normal((order + 1, 5)), Y], 2, order=order).neg_log_posterior()
        assert torch.isfinite(value)


def test_from_wang_segment_too_short():
    with pytest.raises(ValueError, match="too short for order-2"):
        from_wang(segments=[1, 19])  # the last sequence has two frames
    with pytest.raises(ValueError, match="too short for order-1"):
        from_wang(segments=[1, 20], model_type=(2, 0, 5))


@pytest.mark.parametrize("segments", [[2], [1, 10, 5], [1, 21], [1, 1], []])
def test_from_wang_bad_segments(segments):
    with pytest.raises(ValueError, match="segments"):
        from_wang(segments=segments)


@pytest.mark.parametrize("q", [5, 6, 0, -1])
def test_latent_dimension_out_of_range(q):
    with pytest.raises(ValueError, match=rf"latent dimension.*D=5.*got {q}"):
        GPDM(Y, q)


def test_latent_dimension_from_X_out_of_range():
    with pytest.raises(ValueError, match="latent dimension"):
        GPDM(Y, X=RNG.standard_normal((20, 5)))


def test_non_integer_latent_dimension():
    with pytest.raises((TypeError, ValueError), match="latent"):
        GPDM(Y, 2.5)


def test_constant_columns_warn_by_index_and_name():
    y = Y.copy()
    y[:, 1] = 3.0
    y[:, 4] = 0.0
    with pytest.warns(UserWarning, match=r"2 constant data columns.*\[1, 4\]"):
        GPDM(y, 2)
    with pytest.warns(UserWarning, match=r"constant.*\['b', 'e'\]"):
        GPDM(y, 2, channels=list("abcde"))
    with pytest.warns(UserWarning, match=r"constant.*\[1, 4\]"):
        GPDM(y - y.mean(0), 2, center=False)
    big = Y.copy()
    big[:, 2] = 1e6  # constant at a large value, across sequences
    with pytest.warns(UserWarning, match=r"constant.*\[2\]"):
        GPDM([big[:10], big[10:]], 2)


def test_varying_columns_do_not_warn():
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        GPDM(Y, 2)
        GPDM(1e-3 * Y + 1e3, 2)  # small spread around a large mean is not constant


def test_motion_data_is_accepted():
    data = MotionData(sequences=[Y[:12], Y[12:]], channels=list("abcde"), source="test")
    model = GPDM(data, 2)
    assert model.lengths.tolist() == [12, 8]


# ------------------------------------------------------------------------- settings
def test_unknown_kernel_name():
    with pytest.raises(ValueError, match=r"unknown dynamics kernel 'matern'.*linear\+rbf"):
        GPDM(Y, 2, kernel="matern")


def test_non_string_kernel():
    with pytest.raises((TypeError, ValueError), match="kernel"):
        GPDM(Y, 2, kernel=5)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"order": 3}, "order must be 1 or 2"),
        ({"output": "acceleration"}, "output must be one of"),
        ({"inputs": "sum"}, "inputs must be one of"),
        ({"order": 1, "inputs": "difference"}, "needs order 2"),
    ],
)
def test_bad_dynamics_settings(kwargs, message):
    with pytest.raises(ValueError, match=message):
        GPDM(Y, 2, **kwargs)


@pytest.mark.parametrize("balance", ["foo", -1, 0, -0.5, float("nan"), float("inf")])
def test_bad_balance(balance):
    model = GPDM(Y, 2)
    with pytest.raises(ValueError, match="balance"):
        model.neg_log_posterior(balance)
    with pytest.raises(ValueError, match="balance"):
        resolve_balance(balance, 5, 2)
    with pytest.raises(ValueError, match="balance"):
        model.fit(balance=balance, rounds=1, iterations=1)


def test_good_balance_values():
    assert resolve_balance("auto", 50, 3) == pytest.approx(50 / 3)
    assert resolve_balance("AUTO", 50, 3) == pytest.approx(50 / 3)
    assert resolve_balance(2.5, 50, 3) == 2.5
    assert resolve_balance(np.float32(2.0), 50, 3) == 2.0


@pytest.mark.parametrize("code", [(3, 1, 5), (0, 2, 5), (0, 1, 3), (0, 1, 4), (-1, 1, 5)])
def test_unsupported_model_type(code):
    with pytest.raises(ValueError, match=rf"unsupported model_type \({code[0]}, {code[1]}, {code[2]}\)"):
        from_wang(model_type=code)


@pytest.mark.parametrize("code", [(0, 1), (0, 1, 5, 0), ()])
def test_model_type_not_a_triple(code):
    with pytest.raises(ValueError, match="triple"):
        from_wang(model_type=code)


# ------------------------------------------------------------------ hyperparameters
@pytest.mark.parametrize(
    "where, value, message",
    [
        ("theta", [1.0, 1.0], r"RBFKernel takes 3 parameters.*got 2"),
        ("theta", [1.0, 1.0, 1.0, 1.0], r"RBFKernel takes 3 parameters.*got 4"),
        ("thetad", [1.0, 1.0, 1.0], r"LinearRBFKernel takes 4 parameters.*got 3"),
        ("w", [1.0, 1.0], r"w must have D=5 entries, got 2"),
    ],
)
def test_wrong_length_hyperparameters(where, value, message):
    with pytest.raises(ValueError, match=message):
        from_wang(**{where: value})
    with pytest.raises(ValueError, match=message):
        GPDM(Y, 2, **{where: value})


def test_wrong_length_thetad_per_kernel():
    with pytest.raises(ValueError, match=r"LinearKernel takes 2"):
        GPDM(Y, 2, kernel="linear", thetad=[0.9, 1.0, 0.1, 2.0])
    with pytest.raises(ValueError, match=r"RBFKernel takes 3"):
        from_wang(model_type=(0, 1, 1))  # WANG's thetad has the 4 linear+RBF entries
    GPDM(Y, 2, kernel="rbf", thetad=[1.0, 1.0, 2.0])


@pytest.mark.parametrize("value", [[1.0, -1.0, 1.0], [1.0, 0.0, 1.0], [1.0, np.nan, 1.0], [np.inf, 1.0, 1.0]])
def test_non_positive_or_non_finite_hyperparameters(value):
    with pytest.raises(ValueError, match="finite and > 0"):
        GPDM(Y, 2, theta=value)


@pytest.mark.parametrize("w", [[1, 1, 0, 1, 1], [1, 1, -2, 1, 1], [1, 1, np.nan, 1, 1]])
def test_bad_weights(w):
    with pytest.raises(ValueError, match="w must be finite and > 0"):
        GPDM(Y, 2, w=w)


def test_bad_initial_latents():
    with pytest.raises(ValueError, match=r"X must have shape \(N, q\) = \(20, 2\), got \(19, 2\)"):
        GPDM(Y, 2, X=np.zeros((19, 2)))
    with pytest.raises(ValueError, match="NaN or inf"):
        GPDM(Y, 2, X=np.full((20, 2), np.nan))
    with pytest.raises(ValueError, match=r"X must have shape"):
        from_wang(X=X2[:-1])


def test_bad_channels_and_mean():
    with pytest.raises(ValueError, match="1 channel names for D=5"):
        GPDM(Y, 2, channels=["a"])
    with pytest.raises(ValueError, match="mean must have D=5 entries, got 2"):
        GPDM(Y, 2, mean=[0.0, 0.0])


# ------------------------------------------------------------------- prediction inputs
def test_bad_prediction_inputs():
    model = GPDM(Y, 2)
    with pytest.raises(ValueError, match="steps"):
        model.mean_trajectory(0)
    with pytest.raises(ValueError, match="start"):
        model.mean_trajectory(3, start=np.zeros((1, 2)))  # second order needs two states
    with pytest.raises(ValueError, match="q=2"):
        model.mean_trajectory(3, start=np.zeros((2, 3)))
    with pytest.raises(ValueError, match="NaN"):
        model.mean_trajectory(3, start=np.full((2, 2), np.nan))
    with pytest.raises(ValueError, match="q=2"):
        model.project(np.zeros((4, 3)))
    with pytest.raises(ValueError, match="NaN"):
        model.project(np.full((4, 2), np.inf))


@pytest.mark.parametrize("code", [(0.4, 1, 5), (0, 1), (0, 1, 5, 1)])
def test_non_integer_or_wrong_length_model_type(code):
    reference = GPDM(Y, 2)
    arrays = reference.to_wang()
    arrays["model_type"] = code
    with pytest.raises(ValueError, match="model_type"):
        GPDM.from_wang(**arrays)


@pytest.mark.parametrize("balance", [None, True, [1.0]])
def test_balance_of_the_wrong_type(balance):
    with pytest.raises(ValueError, match="balance"):
        GPDM(Y, 2).neg_log_posterior(balance)
