"""Missing entries of a new sequence filled through a trained GPDM (``reconstruct_missing``).

Truth made independently: a loop in 2-D pushed through a fixed random map into 6 channels, the
training sequence and a new one (other phase, other noise). Yardsticks that do not use the GPDM:
the training mean of each hidden column, and the nearest training frame over the observed columns."""

from __future__ import annotations

import copy
import math
import warnings

import numpy as np
import pytest
import torch

from torch_gpdm import GPDM
from torch_gpdm.reconstruct import reconstruct_missing


def _loop(frames, phase, seed, mix):
    rng = np.random.default_rng(seed)
    t = phase + np.linspace(0, 4 * math.pi, frames)
    return np.tanh(np.stack([np.cos(t), np.sin(t)], 1) @ mix) + 0.01 * rng.standard_normal((frames, mix.shape[1]))


@pytest.fixture(scope="module")
def setting():
    mix = np.random.default_rng(0).standard_normal((2, 6))
    train, new = _loop(80, 0.0, 1, mix), _loop(40, 0.7, 2, mix)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        model = GPDM([train], latent_dim=2, order=2)
        model.fit(rounds=15, iterations=20)
    return model, train, new


def test_hidden_columns_come_back_far_better_than_simple_fills(setting):
    model, train, new = setting
    hidden = [1, 4]
    observed = new.copy()
    observed[20:, hidden] = np.nan
    result = reconstruct_missing(model, observed)
    error = np.abs(result.filled.numpy()[20:, hidden] - new[20:, hidden]).mean()
    column_mean = np.abs(train[:, hidden].mean(0) - new[20:, hidden]).mean()
    present = [d for d in range(6) if d not in hidden]
    nearest = train[((new[20:, None, present] - train[None, :, present]) ** 2).sum(-1).argmin(1)][:, hidden]
    assert error < 0.2 * column_mean
    assert error < np.abs(nearest - new[20:, hidden]).mean()
    np.testing.assert_array_equal(result.filled.numpy()[:20], new[:20])  # observed entries are kept


def test_the_dynamics_carry_a_wholly_missing_frame(setting):
    model, _, new = setting
    observed = new.copy()
    observed[25] = np.nan
    result = reconstruct_missing(model, observed)
    assert torch.isfinite(result.filled).all()
    neighbours = np.abs(new[24] - new[25]).mean()
    assert np.abs(result.filled.numpy()[25] - new[25]).mean() < neighbours
    with pytest.raises(ValueError, match="no observed entry"):
        reconstruct_missing(model, observed, dynamics=False)


def test_bad_input_is_named(setting):
    model, _, new = setting
    with pytest.raises(ValueError, match=r"\(T, D=6\)"):
        reconstruct_missing(model, new[:, :4])
    with pytest.raises(ValueError, match="no entry"):
        reconstruct_missing(model, np.full((5, 6), np.nan))
    with pytest.raises(ValueError, match="start must be"):
        reconstruct_missing(model, new, start=np.zeros((3, 2)))


def test_each_frame_fits_its_observed_entries_better_than_its_start(setting):
    """The observation mean is differentiable in the latents: fitting moves each frame off its
    nearest training latent towards its own observed entries (a frozen mean could not)."""
    model, train, new = setting
    observed = new.copy()
    observed[:, [1, 4]] = np.nan
    seen = np.isfinite(observed)
    start = reconstruct_missing(model, observed, dynamics=False, rounds=1, iterations=1)
    fitted = reconstruct_missing(model, observed, dynamics=False, start=start.latents)
    def misfit(result):
        return float(np.abs(result.mean.numpy()[seen] - new[seen]).mean())
    assert misfit(fitted) < 0.9 * misfit(start)
    assert fitted.objective < start.objective


def test_a_shifted_sequence_gets_its_shift_back(setting):
    """A new sequence off the training manifold by a constant per channel (the shift is ours, so the
    truth is known): its fully observed first half shows the shift, and the hidden entries with the
    offset are far closer than without it."""
    model, _, new = setting
    shift = np.array([0.0, 0.3, 0.0, 0.0, -0.25, 0.1])
    moved = new + shift
    hidden = [1, 4]
    observed = moved.copy()
    observed[20:, hidden] = np.nan
    plain = reconstruct_missing(model, observed, dynamics=False)
    shifted = reconstruct_missing(model, observed, dynamics=False, offset=True)
    assert torch.count_nonzero(plain.offset) == 0
    # most of it: the latents of the fully observed frames take up part of the shift (about a fifth here)
    np.testing.assert_allclose(shifted.offset.numpy()[hidden], shift[hidden], atol=0.1)
    error = np.abs(shifted.filled.numpy()[20:, hidden] - moved[20:, hidden]).mean()
    before = np.abs(plain.filled.numpy()[20:, hidden] - moved[20:, hidden]).mean()
    assert error < 0.5 * before
    np.testing.assert_array_equal(shifted.filled.numpy()[:20], moved[:20])
    np.testing.assert_array_equal(shifted.latents.numpy(), plain.latents.numpy())  # the latents do not move


def test_the_start_search_in_blocks_finds_each_frames_nearest_training_frame(setting, monkeypatch):
    """The start is searched a block of frames at a time (a long sequence against a large training set
    would need T x N x D at once): one frame per block gives the nearest training reconstruction over
    each frame's observed entries, as numpy finds it, and the same reconstruction as one block."""
    import torch_gpdm.reconstruct as module
    from torch_gpdm.predict import ObservationMap

    model, _, new = setting
    observed = new.copy()
    observed[::3, 1] = np.nan
    observed[10:, 4] = np.nan
    seen = np.isfinite(observed)
    whole = reconstruct_missing(model, observed, rounds=2, iterations=5)
    monkeypatch.setattr(module, "SEARCH_BLOCK", 1)  # one frame per block
    observe = ObservationMap(model)
    start = module._start(model, observe, torch.as_tensor(observed), torch.as_tensor(seen))
    shapes = observe(model.X.detach(), with_variance=False)[0].numpy()
    distance = (np.where(seen[:, None, :], np.nan_to_num(observed)[:, None, :] - shapes[None], 0.0) ** 2).sum(-1)
    np.testing.assert_array_equal(start.numpy(), model.X.detach().numpy()[distance.argmin(1)])
    blocked = reconstruct_missing(model, observed, rounds=2, iterations=5)
    torch.testing.assert_close(blocked.filled, whole.filled, rtol=0, atol=0)


def test_nearest_rows_with_channel_weights_across_blocks(monkeypatch):
    import torch_gpdm.reconstruct as module

    rng = np.random.default_rng(5)
    queries, references, weight = rng.standard_normal((23, 4)), rng.standard_normal((31, 4)), rng.random(4)
    expected = ((queries[:, None, :] - references[None]) ** 2 * weight).sum(-1).argmin(1)
    monkeypatch.setattr(module, "SEARCH_BLOCK", 3 * references.size)  # blocks of 3 queries, the last of 2
    found = module.nearest_rows(torch.as_tensor(queries), torch.as_tensor(references), torch.as_tensor(weight))
    np.testing.assert_array_equal(found.numpy(), expected)


def test_the_excess_noise_is_the_variance_the_entries_show_beyond_the_models():
    """Entries drawn about a known mean with the model's variance plus a known extra one per channel
    (none, 0.09, 1.0): the estimate finds the extra variance; a channel never seen gets none."""
    from torch_gpdm.reconstruct import excess_noise

    generator = torch.Generator().manual_seed(3)
    mean = torch.randn(20000, 4, generator=generator, dtype=torch.float64)
    variance = 0.05 + 0.1 * torch.rand(20000, 4, generator=generator, dtype=torch.float64)
    extra = torch.tensor([0.0, 0.09, 1.0, 0.5], dtype=torch.float64)
    observed = mean + (variance + extra).sqrt() * torch.randn(20000, 4, generator=generator, dtype=torch.float64)
    seen = torch.ones_like(observed, dtype=torch.bool)
    seen[:, 3] = False
    found = excess_noise(observed, seen, mean, variance)
    # one standard error of a mean of 20,000 squares is about 1 % of (v + s^2) * sqrt(2)
    assert float(found[0]) < 0.005
    np.testing.assert_allclose(found[1:3].numpy(), extra[1:3].numpy(), rtol=0.05)
    assert float(found[3]) == 0.0


def test_a_sequence_off_the_manifold_is_placed_on_it_with_its_own_noise(setting):
    """A model whose noise precision is on its bound (1e6) and a new sequence shifted off its
    manifold in three channels (the shift is ours): fitted with the training noise, the frames'
    latents run to where the predictive variance is large, and the map there misses even the
    unshifted channels; with the sequence's own noise it reproduces them to the data's noise
    (0.01), and the noise found is about each channel's squared shift."""
    from torch_gpdm.constraints import LOG_UPPER

    model, _, new = setting
    model = copy.deepcopy(model)
    with torch.no_grad():
        model.obs_kernel.log_params[-1] = LOG_UPPER
    shift = np.array([0.0, 0.3, 0.0, 0.0, -0.25, 0.1])
    unshifted = [0, 2, 3]
    plain = reconstruct_missing(model, new + shift, dynamics=False)
    own = reconstruct_missing(model, new + shift, dynamics=False, sequence_noise=True)
    plain_error = np.abs(plain.mean.numpy()[:, unshifted] - new[:, unshifted]).max(1)
    own_error = np.abs(own.mean.numpy()[:, unshifted] - new[:, unshifted]).max(1)
    assert np.median(plain_error) > 0.2
    assert own_error.max() < 0.06
    np.testing.assert_allclose(own.noise.numpy()[[1, 4]], shift[[1, 4]] ** 2, rtol=0.35)
    assert torch.count_nonzero(plain.noise) == 0
    with pytest.raises(ValueError, match="noise_refits"):
        reconstruct_missing(model, new, sequence_noise=True, noise_refits=-1)
