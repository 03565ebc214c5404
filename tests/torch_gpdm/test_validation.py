"""Early stopping on held-out data (``torch_gpdm.validation``) inside ``fit``.

The scores in the stopping tests are scripted (ours, not the model's), so which round must be kept
and when the fit must stop are known in advance; the kept parameters are compared with a copy taken
by the fit's own callback at that round."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch

from torch_gpdm import GPDM, EarlyStopping, GPDMNumericalError, ReconstructionError, RolloutError, validation
from torch_gpdm.datasets import synthetic_bat_flight
from torch_gpdm.reconstruct import reconstruct_missing
from torch_gpdm.validation import alternate_channels_check, distance_to_polyline, hide_channels, split_tails


def _model() -> GPDM:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        return GPDM(synthetic_bat_flight(120, seed=3).sequences, 2)


class _Scripted:
    """Returns the given scores in turn, one per check."""

    def __init__(self, scores):
        self.scores, self.calls = list(scores), 0

    def __call__(self, model):
        self.calls += 1
        return self.scores[self.calls - 1]


def _fit_with(scores, rounds=20, every=2, patience=2):
    model = _model()
    copies = {}

    def keep(round_index, objective):
        copies[round_index + 1] = {n: p.detach().clone() for n, p in model.named_parameters()}

    stopper = EarlyStopping(_Scripted(scores), every=every, patience=patience)
    history = model.fit(rounds=rounds, iterations=5, tol=0.0, callback=keep, early_stopping=stopper).history
    return model, history, copies


def test_the_fit_stops_after_patience_checks_without_a_better_score_and_keeps_the_best_round():
    model, history, copies = _fit_with([5.0, 3.0, 4.0, 6.0, 1.0])  # checks at rounds 2, 4, 6, 8
    assert history.stopped_early and history.rounds == 8
    assert history.validation == [(2, 5.0), (4, 3.0), (6, 4.0), (8, 6.0)]
    assert history.best_round == 4
    for name, param in model.named_parameters():
        torch.testing.assert_close(param.detach(), copies[4][name], rtol=0, atol=0)
    with torch.no_grad():
        assert history.final_objective == pytest.approx(float(model.neg_log_posterior()), rel=1e-10)
    assert history.final_objective == history.objective[4] != history.objective[-1]
    assert history.as_dict()["best_round"] == 4


def test_improving_scores_run_every_round_and_keep_the_last():
    model, history, copies = _fit_with([4.0, 3.0, 2.0, 1.0, 0.5], rounds=9, every=2)  # rounds 2, 4, 6, 8 and 9
    assert not history.stopped_early and history.rounds == 9
    assert [r for r, _ in history.validation] == [2, 4, 6, 8, 9]
    assert history.best_round == 9 and history.final_objective == history.objective[-1]
    for name, param in model.named_parameters():
        torch.testing.assert_close(param.detach(), copies[9][name], rtol=0, atol=0)


def test_a_nan_score_never_counts_as_best():
    _, history, _ = _fit_with([2.0, math.nan, math.nan, 1.0])
    assert history.stopped_early and history.rounds == 6 and history.best_round == 2


def test_reconstruction_error_is_the_rms_over_the_hidden_entries_of_all_sequences():
    model = _model()
    model.fit(rounds=5, iterations=5)
    flights = [np.asarray(synthetic_bat_flight(60, seed=s).sequences[0]) for s in (11, 12)]
    observed = [hide_channels(flights[0], [1, 3], 30).numpy(), hide_channels(flights[1], [0], 10).numpy()]
    score = ReconstructionError(observed, flights, rounds=3, iterations=10)(model)
    squared, count = 0.0, 0
    for seen, full in zip(observed, flights):
        filled = reconstruct_missing(model, seen, rounds=3, iterations=10).filled.numpy()
        hidden = np.isnan(seen)
        squared += ((filled[hidden] - full[hidden]) ** 2).sum()
        count += hidden.sum()
    assert count == 2 * 30 + 50
    assert score == pytest.approx(math.sqrt(squared / count), rel=1e-12)


def test_bad_validation_input_is_named():
    flight = np.asarray(synthetic_bat_flight(40, seed=1).sequences[0])
    with pytest.raises(ValueError, match="one truth per held-out sequence"):
        ReconstructionError([flight], [])
    with pytest.raises(ValueError, match="observed .* but truth"):
        ReconstructionError([flight[:, :3]], [flight])
    with pytest.raises(ValueError, match="hide no entry"):
        ReconstructionError([flight], [flight])
    with pytest.raises(ValueError, match="every and patience"):
        EarlyStopping(lambda m: 0.0, every=0)
    with pytest.raises(ValueError, match="start must be a frame"):
        hide_channels(flight, [0], 40)
    with pytest.raises(ValueError, match="channels must be"):
        hide_channels(flight, [99], 0)
    model = _model()
    wrong = np.full((10, model.data_dim + 1), 0.5)
    wrong[5:, 0] = np.nan
    before = model.X.detach().clone()
    with pytest.raises(ValueError, match=r"\(T, D="):  # before any round: the model has not moved
        model.fit(rounds=3, early_stopping=EarlyStopping(ReconstructionError([wrong], [np.ones_like(wrong)])))
    torch.testing.assert_close(model.X.detach(), before, rtol=0, atol=0)


def test_a_check_that_fails_numerically_counts_as_no_improvement_and_is_logged(caplog):
    def score(model, calls=[]):
        calls.append(1)
        if len(calls) == 2:
            raise GPDMNumericalError("the kernel matrix cannot be factored")
        return 1.0 / len(calls)

    model = _model()
    with caplog.at_level("INFO", logger="torch_gpdm.validation"):
        history = model.fit(rounds=6, iterations=3, tol=0.0,
                            early_stopping=EarlyStopping(score, every=2, patience=2)).history
    assert [r for r, _ in history.validation] == [2, 4, 6] and math.isnan(history.validation[1][1])
    assert history.best_round == 6 and "check after round 4 failed" in caplog.text


def test_a_fit_whose_every_check_fails_says_so_and_keeps_its_last_round(caplog):
    def diverging(model):
        raise GPDMNumericalError("the rollout diverged")

    model = _model()
    with caplog.at_level("WARNING", logger="torch_gpdm.training"):
        history = model.fit(rounds=6, iterations=3, tol=0.0,
                            early_stopping=EarlyStopping(diverging, every=2, patience=1)).history
    assert history.best_round is None and history.stopped_early and history.rounds == 2
    assert math.isnan(history.validation[0][1]) and history.final_objective == history.objective[-1]
    assert "every held-out check failed" in caplog.text


def test_a_second_fit_starts_its_checks_afresh():
    model = _model()
    stopper = EarlyStopping(_Scripted([3.0, 2.0, 1.0, 0.5]), every=2, patience=1)
    model.fit(rounds=4, iterations=3, tol=0.0, early_stopping=stopper)
    history = model.fit(rounds=4, iterations=3, tol=0.0, early_stopping=stopper).history
    assert history.validation == [(2, 1.0), (4, 0.5)] and history.best_round == 4


def test_split_tails_holds_out_the_end_of_each_long_enough_sequence():
    sequences = [np.arange(100.0).reshape(50, 2), np.arange(12.0).reshape(6, 2), np.arange(40.0).reshape(20, 2)]
    fitted, held_out = split_tails(sequences, 0.2)
    assert [len(s) for s in fitted] == [40, 6, 16] and [len(s) for s in held_out] == [10, 4]
    np.testing.assert_array_equal(np.vstack([fitted[0], held_out[0]]), sequences[0])
    with pytest.raises(ValueError, match="no sequence is long enough"):
        split_tails([np.zeros((6, 2))], 0.2)
    with pytest.raises(ValueError, match=r"in \(0, 0.5\]"):
        split_tails(sequences, 0.6)


def test_alternate_channels_check_hides_every_other_channel_over_each_second_half():
    piece = np.arange(40.0).reshape(10, 4)
    check = alternate_channels_check([piece])
    hidden = np.isnan(check.observed[0].numpy())
    expected = np.zeros((10, 4), dtype=bool)
    expected[5:, [1, 3]] = True
    np.testing.assert_array_equal(hidden, expected)


def test_distance_to_polyline_is_the_distance_to_the_nearest_segment():
    line = torch.tensor([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0]])
    points = torch.tensor([[1.0, 1.0], [3.0, 3.0], [-1.0, 0.0], [2.0, 1.0], [1.0, -0.5], [3.0, 1.0]])
    # by hand: to (1, 0) and (2, 1); to the end (2, 2); to the start; on the second segment; below the
    # first; beside the second
    expected = torch.tensor([1.0, math.sqrt(2.0), 1.0, 0.0, 0.5, 1.0])
    torch.testing.assert_close(distance_to_polyline(points, line), expected)
    repeated = torch.tensor([[0.0, 0.0], [0.0, 0.0], [2.0, 0.0]])  # a repeated frame is a point, not a NaN
    torch.testing.assert_close(distance_to_polyline(points[:1], repeated), torch.tensor([1.0]))
    with pytest.raises(ValueError, match="a line"):
        distance_to_polyline(points, line[:1])


def test_distance_to_polyline_in_blocks_is_the_same(monkeypatch):
    generator = torch.Generator().manual_seed(0)
    points, line = torch.randn(50, 3, generator=generator), torch.randn(20, 3, generator=generator)
    whole = distance_to_polyline(points, line)
    monkeypatch.setattr(validation, "_POLYLINE_BLOCK", 19 * 3 * 4)  # blocks of 4 points
    torch.testing.assert_close(distance_to_polyline(points, line), whole, rtol=0, atol=0)


class _Rollout:
    """Stands in for a GPDM whose mean prediction is a given path (its latents are its observations)."""

    def __init__(self, lengths, path, order=2):
        self.lengths = torch.tensor(lengths)
        self.X = torch.arange(float(sum(lengths))).unsqueeze(1).repeat(1, path.shape[1])
        self.spec = type("Spec", (), {"order": order})()
        self.data_dim, self.path, self.starts = path.shape[1], path, []

    def mean_trajectory(self, steps, start):
        self.starts.append(start.clone())
        return self.path[:steps]

    def project(self, latents, with_variance):
        return latents, None


def test_rollout_error_is_phase_free_and_penalises_leaving_or_stopping():
    frames = torch.linspace(0.0, 1.0, 11, dtype=torch.float64)
    piece = torch.stack([frames, torch.zeros(11, dtype=torch.float64)], 1)  # a straight stroke along x, in 2 channels

    def score(path):
        return RolloutError([piece], [0], horizon=1.0)(_Rollout([20], path))

    assert score(piece) == 0.0
    assert score(piece.flip(0)) == pytest.approx(0.0, abs=1e-12)  # the same path the other way
    # 0.3 beside the stroke: every frame 0.3 from the other path, both ways; per channel / sqrt(2)
    beside = piece + torch.tensor([0.0, 0.3], dtype=torch.float64)
    assert score(beside) == pytest.approx(0.3 / math.sqrt(2.0), rel=1e-12)
    # stopped at the stroke's start: on the path (0), but the stroke's frames are mean(x) = 0.5 from it
    assert score(torch.zeros(11, 2, dtype=torch.float64)) == pytest.approx(0.5 * 0.5 / math.sqrt(2.0), rel=1e-12)


def test_rollout_error_starts_from_the_end_of_the_sequence_each_piece_continues():
    path = torch.zeros(30, 1)
    model = _Rollout([5, 7, 4], path)
    check = RolloutError([torch.zeros(6, 1), torch.ones(4, 1)], [1, 2], horizon=2.5)
    check.check(model)
    # weighted by frames: the 6 zeros lie on the path (0); the 4 ones are 1 from it, and it from them
    assert check(model) == pytest.approx((6 * 0.0 + 4 * 1.0) / 10, rel=1e-12)
    torch.testing.assert_close(model.starts[0], model.X[10:12])  # the last two states of sequence 1
    torch.testing.assert_close(model.starts[1], model.X[14:16])  # and of sequence 2
    with pytest.raises(ValueError, match="continues sequence 3"):
        RolloutError([torch.zeros(6, 1)], [3]).check(model)
    with pytest.raises(ValueError, match="D=1"):
        RolloutError([torch.zeros(6, 2)], [0]).check(model)
    with pytest.raises(ValueError, match="NaN"):
        RolloutError([torch.full((6, 1), math.nan)], [0])
    with pytest.raises(ValueError, match="one fitted sequence index per held-out piece"):
        RolloutError([torch.zeros(6, 1)], [0, 1])
    with pytest.raises(ValueError, match="horizon"):
        RolloutError([torch.zeros(6, 1)], [0], horizon=0.5)


def test_split_tails_with_index_names_the_sequence_each_piece_continues():
    sequences = [np.zeros((50, 2)), np.zeros((6, 2)), np.zeros((20, 2))]
    fitted, held_out, owners = split_tails(sequences, 0.2, with_index=True)
    assert owners == [0, 2] and [len(p) for p in held_out] == [10, 4]


def test_a_fit_stops_on_its_rollout_and_a_diverging_rollout_never_wins():
    """On a real fit: the rollout check scores the model's continuation of its own flight far better
    than a motion of twice the amplitude, and ``EarlyStopping`` runs it inside ``fit``."""
    data = synthetic_bat_flight(160, seed=3)
    fitted, pieces, owners = split_tails(data.sequences, 0.25, with_index=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        model = GPDM(fitted, 2)
        stopper = EarlyStopping(RolloutError(pieces, owners), every=5, patience=1)
        history = model.fit(rounds=15, early_stopping=stopper).history
    assert history.best_round in (5, 10, 15) and len(history.validation) >= 2
    mean = torch.as_tensor(pieces[0]).mean(0)
    doubled = mean + 2.0 * (torch.as_tensor(pieces[0]) - mean)
    own, wrong = RolloutError(pieces, owners)(model), RolloutError([doubled], owners)(model)
    assert own == pytest.approx(dict(history.validation)[history.best_round], rel=1e-9)
    assert 3.0 * own < wrong
