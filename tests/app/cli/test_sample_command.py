"""``torch-gpdm sample``: the files it writes, their contents, and clear errors."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch

from torch_gpdm import GPDM
from torch_gpdm.app.cli.main import main
from torch_gpdm.datasets.synthetic import synthetic_bat_flight

pytestmark = pytest.mark.filterwarnings("ignore:.*constant data columns:UserWarning")


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    data = synthetic_bat_flight(n_frames=60, seed=1)
    model, _ = GPDM(data.sequences, 3, channels=data.channels).fit(rounds=3, iterations=5)
    path = tmp_path_factory.mktemp("model") / "model.pt"
    model.save(path)
    return path


def test_sample_writes_samples_diagnostics_and_figure(checkpoint, tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["sample", str(checkpoint), "--steps", "6", "--samples", "6", "--chains", "2", "--warmup", "10",
            "--leapfrog", "5", "--out", str(out), "--seed", "3"]
    assert main(argv) == 0
    said = capsys.readouterr().out
    assert "sampled 2 chains x 50 draws of 6 steps" in said and "kept 6 evenly spaced draws" in said
    report = json.loads((out / "diagnostics.json").read_text())
    for key in ("acceptance", "ess_min", "rhat_max", "seconds", "divergences", "latent_spread"):
        assert key in report
    assert 0.0 <= report["acceptance"] <= 1.0 and report["seconds"] > 0 and report["samples"] == 6
    arrays = np.load(out / "samples.npz")
    assert arrays["latents"].shape == (6, 6, 3) and arrays["obs_mean"].shape[:2] == (6, 6)
    model = GPDM.load(checkpoint)
    # the CSV's projections are the model's projection of the stored latents
    with open(out / "samples.csv", newline="") as stream:
        rows = list(csv.DictReader(stream))
    assert len(rows) == 36 and rows[0]["sample"] == "0"
    mean, _ = model.project(torch.as_tensor(arrays["latents"][0, 0]))
    first_channel = model.channels[0]
    assert float(rows[0][first_channel]) == pytest.approx(float(mean[0]), rel=1e-9)
    assert (out / "fig2_latent_samples.png").stat().st_size > 10_000
    # same seed, same samples
    again = tmp_path / "again"
    assert main(argv[:-4] + ["--out", str(again), "--seed", "3"]) == 0
    assert np.array_equal(np.load(again / "samples.npz")["latents"], arrays["latents"])
    plain = tmp_path / "plain"
    assert main(argv[:-4] + ["--out", str(plain), "--precondition", "none"]) == 0
    assert json.loads((plain / "diagnostics.json").read_text())["precondition"] == "none"
    innovations = tmp_path / "innovations"
    assert main(argv[:-4] + ["--out", str(innovations), "--precondition", "innovations"]) == 0
    report = json.loads((innovations / "diagnostics.json").read_text())
    assert report["precondition"] == "innovations" and 0.0 < report["acceptance"] <= 1.0
    assert report["leapfrog_gradient"] == "auto"


def test_missing_checkpoint_is_a_clear_error(tmp_path, capsys):
    assert main(["sample", str(tmp_path / "nope.pt"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "torch-gpdm sample: error" in err and "nope.pt" in err
    assert not (tmp_path / "o").exists()


def test_bad_counts_are_rejected_by_the_parser(checkpoint, tmp_path):
    with pytest.raises(SystemExit):
        main(["sample", str(checkpoint), "--samples", "0", "--out", str(tmp_path)])
    with pytest.raises(SystemExit):
        main(["sample", str(checkpoint), "--steps", "-3", "--out", str(tmp_path)])
