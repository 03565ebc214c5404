"""The torch-gpdm command line: fit, simulate, demo, and clear errors."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys

import numpy as np
import pytest
import torch

from torch_gpdm import GPDM
from torch_gpdm.app.cli.main import main


def _cycle(frames: int = 80, dims: int = 6, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 6 * np.pi, frames)
    latent = np.stack([np.cos(t), np.sin(t)], axis=1)
    return np.tanh(latent @ rng.standard_normal((2, dims))) + 0.01 * rng.standard_normal((frames, dims)) + 5.0


def test_fit_writes_checkpoint_and_report(tmp_path):
    data = tmp_path / "walk.npy"
    np.save(data, _cycle())
    out, report = tmp_path / "model.pt", tmp_path / "fit.json"
    code = main(["fit", str(data), "--latent-dim", "2", "--balance", "auto", "--rounds", "3",
                 "--out", str(out), "--report", str(report)])
    assert code == 0
    fields = json.loads(report.read_text())
    for key in ("final_objective", "iterations", "seconds", "frames", "dims"):
        assert key in fields
    assert fields["frames"] == 80 and fields["dims"] == 6 and fields["latent_dim"] == 2
    assert fields["balance"] == pytest.approx(6 / 2)
    model = GPDM.load(out)
    # The report's objective is the reloaded model's objective at the balance used.
    assert model.neg_log_posterior("auto").item() == pytest.approx(fields["final_objective"], rel=1e-12)
    assert (model.spec.order, model.spec.output, model.kernel_name) == (2, "velocity", "linear+rbf")
    assert model.metadata["source"] == str(data)


@pytest.mark.parametrize("weights", ["lbfgs", "both"])
def test_fit_learns_w_by_lbfgs_when_asked(tmp_path, weights):
    data = tmp_path / "walk.npy"
    np.save(data, _cycle())
    reports = {}
    for mode in ("closed-form", weights):
        out, report = tmp_path / f"{mode}.pt", tmp_path / f"{mode}.json"
        assert main(["fit", str(data), "--latent-dim", "2", "--rounds", "3", "--weights", mode,
                     "--out", str(out), "--report", str(report)]) == 0
        reports[mode] = json.loads(report.read_text())
        assert reports[mode]["weights"] == mode
        # The report's objective is the reloaded model's, with the w the fit ended at.
        assert GPDM.load(out).neg_log_posterior().item() == pytest.approx(reports[mode]["final_objective"], rel=1e-12)
    assert reports[weights]["final_objective"] != reports["closed-form"]["final_objective"]


def test_fit_stops_early_on_the_held_out_ends_of_its_sequences(tmp_path):
    """--early-stopping holds out the last --hold-out of each sequence: the model is fitted on the rest
    (80 frames, 20 held out), the checkpoint is the kept round's model (its objective, reloaded, is the
    report's) and the checks are the held-out ends' reconstruction errors, computed here again."""
    from torch_gpdm.validation import alternate_channels_check

    data = tmp_path / "walk.npy"
    values = _cycle(frames=100)
    np.save(data, values)
    out, report = tmp_path / "m.pt", tmp_path / "fit.json"
    assert main(["fit", str(data), "--latent-dim", "2", "--rounds", "6", "--tol", "0", "--early-stopping", "2", "1",
                 "--out", str(out), "--report", str(report)]) == 0
    fields = json.loads(report.read_text())
    assert fields["frames"] == 80 and fields["held_out_frames"] == 20
    assert [r for r, _ in fields["validation"]][:1] == [2] and fields["best_round"] in (2, 4, 6)
    model = GPDM.load(out)
    assert model.neg_log_posterior().item() == pytest.approx(fields["final_objective"], rel=1e-12)
    kept = dict(fields["validation"])[fields["best_round"]]
    assert alternate_channels_check([values[80:]])(model) == pytest.approx(kept, rel=1e-9)
    assert kept == min(v for _, v in fields["validation"])


def test_fit_can_stop_on_its_rollout_of_the_held_out_ends(tmp_path):
    """--check rollout scores the mean prediction from the end of each fitted part against the held-out
    end: the kept round's check is the reloaded model's RolloutError, computed here again."""
    from torch_gpdm.validation import RolloutError

    data = tmp_path / "walk.npy"
    values = _cycle(frames=100)
    np.save(data, values)
    out, report = tmp_path / "m.pt", tmp_path / "fit.json"
    assert main(["fit", str(data), "--latent-dim", "2", "--rounds", "6", "--tol", "0", "--early-stopping", "2", "1",
                 "--check", "rollout", "--out", str(out), "--report", str(report)]) == 0
    fields = json.loads(report.read_text())
    assert fields["frames"] == 80 and fields["held_out_frames"] == 20
    kept = dict(fields["validation"])[fields["best_round"]]
    assert RolloutError([values[80:]], [0])(GPDM.load(out)) == pytest.approx(kept, rel=1e-9)


@pytest.mark.parametrize("options, message", [
    (["--hold-out", "0.2"], "give --early-stopping"),
    (["--check", "rollout"], "give --early-stopping"),
    (["--early-stopping", "2", "1", "--check", "forecast"], "--check"),
    (["--early-stopping", "2", "1", "--hold-out", "0.6"], "at most 0.5"),
    (["--early-stopping", "0", "1"], "--early-stopping"),
])
def test_bad_early_stopping_options_are_named(tmp_path, capsys, options, message):
    data = tmp_path / "walk.npy"
    np.save(data, _cycle())
    try:  # a usage error exits from argparse, a bad combination returns the error code
        code = main(["fit", str(data), "--out", str(tmp_path / "m.pt"), *options])
    except SystemExit as stop:
        code = stop.code
    assert code not in (0, None)
    assert message in capsys.readouterr().err
    assert not (tmp_path / "m.pt").exists()


def test_fit_first_order_position_rbf_from_csv(tmp_path):
    data = tmp_path / "plain.csv"
    values = _cycle(dims=4)
    data.write_text("a,b,c,d\n" + "\n".join(",".join(f"{v:.6f}" for v in row) for row in values) + "\n")
    out = tmp_path / "m.pt"
    assert main(["fit", str(data), "--latent-dim", "2", "--order", "1", "--output", "position",
                 "--kernel", "rbf", "--rounds", "2", "--out", str(out)]) == 0
    model = GPDM.load(out)
    assert model.wang_model_type == (2, 0, 1)
    assert model.channels == ["a", "b", "c", "d"]


def test_simulate_writes_data_units(tmp_path):
    data = tmp_path / "walk.npy"
    raw = _cycle()
    np.save(data, raw)
    out = tmp_path / "model.pt"
    assert main(["fit", str(data), "--latent-dim", "2", "--rounds", "3", "--out", str(out)]) == 0
    traj = tmp_path / "traj.csv"
    assert main(["simulate", str(out), "--steps", "25", "--out", str(traj)]) == 0
    rows = list(csv.DictReader(traj.open()))
    assert len(rows) == 25
    header = list(rows[0])
    assert header[:3] == ["step", "x1", "x2"] and len(header) == 3 + 2 * 6
    first_channel = [float(r[header[3]]) for r in rows]
    # Simulated observations live in the data's units (around +5 here), not centred ones.
    assert raw[:, 0].min() - 1 < np.mean(first_channel) < raw[:, 0].max() + 1
    samples = tmp_path / "samples.csv"
    assert main(["simulate", str(out), "--steps", "10", "--samples", "3", "--seed", "1", "--out", str(samples)]) == 0
    rows = list(csv.DictReader(samples.open()))
    assert len(rows) == 30 and {r["sample"] for r in rows} == {"0", "1", "2"}
    sd_column = list(rows[0])[-1]
    assert sd_column.endswith("_sd")
    assert all(math.isfinite(float(r[sd_column])) and float(r[sd_column]) > 0 for r in rows)


def test_errors_are_clear_and_leave_nothing(tmp_path, capsys):
    out = tmp_path / "model.pt"
    assert main(["fit", str(tmp_path / "missing.npy"), "--out", str(out)]) == 2
    assert "missing.npy" in capsys.readouterr().err
    bad = tmp_path / "nan.npy"
    values = _cycle()
    values[10, 2] = np.nan
    np.save(bad, values)
    assert main(["fit", str(bad), "--out", str(out)]) == 2
    assert "NaN" in capsys.readouterr().err
    assert main(["fit", str(bad), "--latent-dim", "9", "--gaps", "interpolate", "--out", str(out)]) == 2
    assert "latent dimension" in capsys.readouterr().err
    assert not out.exists() and list(tmp_path.iterdir()) == [bad]
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"not a checkpoint")
    assert main(["simulate", str(corrupt), "--out", str(tmp_path / "t.csv")]) == 2
    assert "corrupt.pt" in capsys.readouterr().err


def test_demo_runs_end_to_end(tmp_path, monkeypatch):
    monkeypatch.setenv("CI", "1")
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--rounds", "3"]) == 0
    for name in ("model.pt", "report.json", "simulated.csv", "fig2_latent_space.png",
                 "fig3_joint_angles.png", "loss.png"):
        assert (out / name).stat().st_size > 0, name
    report = json.loads((out / "report.json").read_text())
    assert report["final_objective"] < report["initial_objective"]
    model = GPDM.load(out / "model.pt")
    assert model.channels and model.n_frames == report["frames"]
    assert report["frames"] + report["held_out_frames"] == 240 and report["best_round"] == 3


def test_the_demo_extrapolation_continues_the_coasting_wingbeat(tmp_path, monkeypatch):
    """The demo's figure: its mean prediction, 266 frames past the fitted 320, stays on the coasting
    wingbeat. The truth is the generator's flight: each predicted frame's distance from the path of its
    noise-free coasting frames, per channel, must stay within 3 sd of the data's noise (0.5 degrees).
    A fit of the whole flight run out to 100 rounds fails this (2026-12-24, four fit paths: the largest
    distance 4.19-4.44 per channel, the median 1.12-1.58); the demo keeps the round whose mean prediction
    best continues its held-out frames (0.36 and 0.22 that day)."""
    from torch_gpdm.datasets.synthetic import synthetic_bat_flight
    from torch_gpdm.validation import distance_to_polyline

    monkeypatch.delenv("CI", raising=False)
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out)]) == 0
    model = GPDM.load(out / "model.pt")
    predicted, _ = model.project(model.mean_trajectory(266), with_variance=False)
    clean = synthetic_bat_flight(n_frames=400, seed=0, noise=0.0).sequences[0]
    coasting = torch.as_tensor(clean[250:], dtype=torch.float64)
    distance = distance_to_polyline(predicted.to(torch.float64), coasting) / math.sqrt(coasting.shape[1])
    assert float(distance.max()) < 1.5


def test_console_script_entry_point():
    result = subprocess.run([sys.executable, "-m", "torch_gpdm.app", "--version"], capture_output=True, text=True)
    assert result.returncode == 0 and "torch-gpdm" in result.stdout


def test_fit_sparse_then_sample_and_simulate(tmp_path, cli):
    data = tmp_path / "walk.npy"
    np.save(data, _cycle(120))
    out, report = tmp_path / "sparse.pt", tmp_path / "fit.json"
    ran = cli("fit", data, "--latent-dim", "2", "--rounds", "3", "--inducing", "16", "--out", out, "--report", report)
    assert ran.code == 0, ran.err
    assert json.loads(report.read_text())["inducing"] == 16
    model = GPDM.load(out)
    assert model.inducing == 16 and model.Z_obs.shape == (16, 2)
    assert cli("simulate", out, "--steps", "20", "--out", tmp_path / "sim.csv").code == 0
    ran = cli("sample", out, "--steps", "10", "--samples", "4", "--out", tmp_path / "samples")
    assert ran.code == 0, ran.err
    # options checked before work: a count that is no count, a device this machine lacks
    for option in (["--inducing", "0"], ["--inducing", "many"], ["--device", "gpu7"]):
        ran = cli("fit", data, *option, "--out", tmp_path / "x.pt")
        assert ran.code == 2 and "Traceback" not in ran.err and option[0] in ran.err, ran.err
    if not __import__("torch").cuda.is_available():
        ran = cli("fit", data, "--device", "cuda", "--out", tmp_path / "x.pt")
        assert ran.code == 2 and "no CUDA GPU" in ran.err, ran.err
    assert not (tmp_path / "x.pt").exists()
