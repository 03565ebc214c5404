"""``sample`` against careless and hostile input: checked before any sampling starts."""

from __future__ import annotations

import pytest

from torch_gpdm.sampling import trajectories

from cli_helpers import digest, links_to


@pytest.fixture
def no_sampling(monkeypatch):
    monkeypatch.setattr(trajectories, "sample_trajectories", lambda *a, **k: pytest.fail("sampled before checking"))


@pytest.mark.parametrize("alias", ["path", "symlink", "hardlink"])
def test_the_model_is_never_written_over(cli, tmp_path, tiny_checkpoint, alias, no_sampling):
    model = tmp_path / "m" / "samples.npz"  # a model named like an output, in the output folder
    model.parent.mkdir()
    model.write_bytes(tiny_checkpoint.read_bytes())
    (tmp_path / "links").mkdir()
    source = links_to(model, tmp_path / "links")[alias]
    before = digest(model)
    assert cli("sample", source, "--out", model.parent).refused("--out", "samples.npz there", "is the input")
    assert digest(model) == before


@pytest.mark.parametrize("option", [["--samples", "-1"], ["--samples", "0"], ["--steps", "inf"],
                                    ["--steps", "1e300"], ["--chains", "0"], ["--leapfrog", "0"],
                                    ["--step-size", "nan"], ["--warmup", "-5"]])
def test_bad_options_are_usage_errors(cli, tmp_path, tiny_checkpoint, option, no_sampling):
    ran = cli("sample", tiny_checkpoint, "--out", tmp_path / "s", *option)
    assert ran.code == 2 and "Traceback" not in ran.err and option[0] in ran.err, ran.err
    assert not (tmp_path / "s").exists()


def test_an_out_that_is_a_file_is_refused(cli, tmp_path, tiny_checkpoint, no_sampling):
    (tmp_path / "taken").write_text("x")
    assert cli("sample", tiny_checkpoint, "--out", tmp_path / "taken").refused("--out", "is a file")


def test_a_small_run_says_what_it_did_and_keeps_the_samples_asked_for(cli, tmp_path, tiny_checkpoint):
    import numpy as np

    ran = cli("sample", tiny_checkpoint, "--steps", "5", "--samples", "6", "--chains", "2", "--warmup", "5",
              "--out", tmp_path / "s")
    assert ran.code == 0, ran.err
    assert "2 chains x 50 draws" in ran.out and "kept 6" in ran.out
    assert np.load(tmp_path / "s" / "samples.npz")["latents"].shape[0] == 6


def test_a_folder_another_run_is_writing_is_refused(cli, tmp_path, tiny_checkpoint, no_sampling):
    import os

    (tmp_path / "s").mkdir()
    (tmp_path / "s" / ".lock").write_text(str(os.getppid()))  # a live process that is not this one
    assert cli("sample", tiny_checkpoint, "--out", tmp_path / "s").refused("being written by another run")
