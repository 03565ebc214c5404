"""``torch-gpdm pipeline`` end to end: stages, caching, resuming after a crash, bad input."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from torch_gpdm import GPDM
from torch_gpdm.app.cli.main import main
from torch_gpdm.app.pipeline import stages as pipeline_module
from torch_gpdm.app.pipeline.stages import STAGES, TORSO_DISPLACEMENT, PipelineOptions, run_pipeline
from torch_gpdm.datasets.synthetic import synthetic_bat_flight

SYNTHETIC_FRAMES = 100
OUTPUTS = ["markers.csv", "joints.csv", "joints_full.csv", "joints_report.json", "skeleton.json", "model.pt", "latents.csv",
           "phases.csv", "fig4_flight_phases.png", "fig2_latent_space.png", "fig3_joint_angles.png", "loss.png",
           "report.json"]


def _options(**changes) -> PipelineOptions:
    return PipelineOptions(quick=True, synthetic_frames=SYNTHETIC_FRAMES, **changes)


@pytest.fixture(scope="module")
def synthetic_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("pipeline") / "synthetic"
    return out, run_pipeline("synthetic", out, _options())


def _copy(run, tmp_path):
    target = tmp_path / "copy"
    shutil.copytree(run[0], target)
    return target


def _no_temporaries(folder):
    return [p.name for p in folder.rglob("*.tmp")]


def test_synthetic_flight_runs_every_stage(synthetic_run):
    out, report = synthetic_run
    assert list(report["stages"]) == list(STAGES)
    assert all(stage["status"] == "ran" for stage in report["stages"].values())
    for name in OUTPUTS:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    assert json.loads((out / "report.json").read_text())["stages"]["gpdm"]["status"] == "ran"
    model = GPDM.load(out / "model.pt")
    assert not set(TORSO_DISPLACEMENT) & set(model.channels)
    assert "body_pitch" in model.channels and "elbow_R_flexion" in model.channels
    assert model.latent_dim == 3 and model.X.dtype == torch.float64


def test_the_gpdm_stage_keeps_the_round_whose_rollout_best_follows_the_last_wingbeats(synthetic_run, tmp_path):
    """keep_round="rollout" checks every check_every rounds and keeps the best check: the kept round is
    the checks' argmin, and its score is the kept model's RolloutError on the run's last two wingbeats,
    computed here again; "last" keeps the last round and checks nothing."""
    from torch_gpdm.validation import RolloutError

    out = _copy(synthetic_run, tmp_path)
    report = run_pipeline("synthetic", out, _options(check_every=2))
    gpdm = report["stages"]["gpdm"]
    model = GPDM.load(out / "model.pt")
    checks = dict(model.metadata["fit"]["validation"])
    assert sorted(checks) == [2, 4, 6, 8] and gpdm["kept_round"] == min(checks, key=checks.get)
    runs = torch.split((model.Y + model.mean).detach(), model.lengths.tolist())
    ends = [run[-round(2 * gpdm["wingbeat_frames"]):] for run in runs]
    again = RolloutError(ends, list(range(len(runs))), horizon=3.0)(model)
    assert again == pytest.approx(checks[gpdm["kept_round"]], rel=1e-9)
    last = run_pipeline("synthetic", out, _options(keep_round="last"))
    assert last["stages"]["gpdm"]["kept_round"] == 8 and "validation" not in GPDM.load(out / "model.pt").metadata["fit"]
    with pytest.raises(ValueError, match="keep_round must be one of"):
        run_pipeline("synthetic", out, _options(keep_round="best"))


def test_synthetic_speed_and_phases_match_the_generator(synthetic_run):
    out, report = synthetic_run
    flight = synthetic_bat_flight(n_frames=SYNTHETIC_FRAMES, frame_rate=120.0, seed=0)
    truth = 100.0 * np.asarray(flight.meta["body_speed"])  # m/s -> cm (the skeleton's unit)
    table = np.genfromtxt(out / "phases.csv", delimiter=",", skip_header=1, dtype=str)
    speed = table[:, 1].astype(float)
    # central differences of the fitted base pose against the generator's speed
    assert np.median(np.abs(speed[1:-1] - truth[1:-1]) / truth[1:-1]) < 0.03
    # thrust stops winning where the true speed peaks: that is where acceleration turns to coasting
    phases = report["stages"]["phases"]
    # the wingbeat (from the fitted joint angles) against the generator's mean flapping frequency
    assert phases["wingbeat_frames"] == pytest.approx(120.0 / np.mean(flight.meta["wingbeat_hz"]), abs=1.0)
    assert [s["phase"] for s in phases["segments"]] == ["accelerating", "coasting"]
    assert abs(phases["change_points"][0] - int(np.argmax(truth))) <= 4
    manifold = phases["manifold"]
    assert manifold["phases"]["accelerating"]["points"] + manifold["phases"]["coasting"]["points"] == \
        SYNTHETIC_FRAMES
    assert 0.0 <= manifold["bhattacharyya_coefficient"] <= 1.0 and manifold["centroid_distance"] >= 0


def test_a_rerun_reuses_every_stage(synthetic_run, tmp_path, monkeypatch):
    out = _copy(synthetic_run, tmp_path)
    before = {name: (out / name).stat().st_mtime_ns for name in OUTPUTS if name != "report.json"}

    def refuse(*args, **kwargs):
        raise AssertionError("a cached stage was recomputed")

    monkeypatch.setattr("kinematics.trial.fit_trial", refuse)
    monkeypatch.setattr("torch_gpdm.training.fit", refuse)
    report = run_pipeline("synthetic", out, _options())
    assert [stage["status"] for stage in report["stages"].values()] == ["cached"] * len(STAGES)
    assert {name: (out / name).stat().st_mtime_ns for name in before} == before


def test_changing_an_option_reruns_from_its_stage(synthetic_run, tmp_path):
    out = _copy(synthetic_run, tmp_path)
    report = run_pipeline("synthetic", out, _options(phase_min_length=5))
    assert [report["stages"][s]["status"] for s in STAGES] == ["cached", "cached", "cached", "ran", "ran"]
    report = run_pipeline("synthetic", out, _options(phase_min_length=5, latent_dim=2))
    assert [report["stages"][s]["status"] for s in STAGES] == ["cached", "cached", "ran", "ran", "ran"]
    assert GPDM.load(out / "model.pt").latent_dim == 2
    report = run_pipeline("synthetic", out, _options(phase_min_length=5, latent_dim=2, seed=1))
    assert all(report["stages"][s]["status"] == "ran" for s in STAGES)


def test_a_deleted_or_edited_output_is_redone(synthetic_run, tmp_path):
    out = _copy(synthetic_run, tmp_path)
    (out / "fig4_flight_phases.png").unlink()
    with open(out / "latents.csv", "a") as stream:
        stream.write("999,0,0,0\n")
    report = run_pipeline("synthetic", out, _options())
    assert [report["stages"][s]["status"] for s in STAGES] == ["cached", "cached", "ran", "ran", "ran"]
    assert (out / "fig4_flight_phases.png").is_file()


def test_a_stage_killed_midway_leaves_no_half_written_output(synthetic_run, tmp_path, monkeypatch):
    out = _copy(synthetic_run, tmp_path)
    (out / "model.pt").unlink()
    real_save = torch.save

    def killed(obj, stream, *args, **kwargs):  # dies halfway through writing the checkpoint
        stream.write(b"PK\x03\x04 half a checkpoint")
        raise KeyboardInterrupt

    monkeypatch.setattr(torch, "save", killed)
    with pytest.raises(KeyboardInterrupt):
        run_pipeline("synthetic", out, _options())
    assert not (out / "model.pt").exists()
    assert _no_temporaries(out) == []
    assert not (out / ".manifests" / "gpdm.json").exists()
    monkeypatch.setattr(torch, "save", real_save)

    # killed after the checkpoint but before the latents: the stage is redone as a whole
    def killed_csv(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(pipeline_module, "write_csv", killed_csv)
    with pytest.raises(KeyboardInterrupt):
        run_pipeline("synthetic", out, _options())
    assert (out / "model.pt").exists() and not (out / ".manifests" / "gpdm.json").exists()
    monkeypatch.undo()
    report = run_pipeline("synthetic", out, _options())
    assert [report["stages"][s]["status"] for s in STAGES] == ["cached", "cached", "ran", "ran", "ran"]
    assert GPDM.load(out / "model.pt").n_frames == SYNTHETIC_FRAMES


def test_cli_runs_and_reports(synthetic_run, tmp_path, capsys):
    out = _copy(synthetic_run, tmp_path)
    code = main(["pipeline", "synthetic", "--out", str(out), "--quick", "--synthetic-frames", str(SYNTHETIC_FRAMES)])
    assert code == 0
    printed = capsys.readouterr().out
    assert "markers cached" in printed and "figures cached" in printed


def test_missing_input_is_named(tmp_path, capsys):
    with pytest.raises(FileNotFoundError, match="no_such.csv"):
        run_pipeline(tmp_path / "no_such.csv", tmp_path / "out", _options())
    assert main(["pipeline", str(tmp_path / "no_such.csv"), "--out", str(tmp_path / "out")]) == 2
    assert "no such capture session or marker CSV" in capsys.readouterr().err


def _write_markers(path, names, points):
    header = ",".join(f"{n}_{a}" for n in names for a in "XYZ")
    rows = "\n".join(",".join(repr(float(v)) for v in frame.ravel()) for frame in points)
    path.write_text(header + "\n" + rows + "\n")
    return path


def test_csv_without_torso_markers_is_refused(synthetic_run, tmp_path):
    from capture.files import read_markers_csv

    markers = read_markers_csv(synthetic_run[0] / "markers.csv")
    wing = markers.select(["elbR", "wstR", "t3R", "t4R", "t5R"])
    csv = _write_markers(tmp_path / "wing_only.csv", wing.names, wing.points)
    with pytest.raises(ValueError, match="torso point"):
        run_pipeline(csv, tmp_path / "out", _options())
    assert _no_temporaries(tmp_path / "out") == []
    failed = json.loads((tmp_path / "out" / "report.json").read_text())
    assert failed["failed"]["stage"] == "joints" and "torso point" in failed["failed"]["error"]
    assert failed["stages"]["markers"]["status"] == "ran"
    unknown = _write_markers(tmp_path / "foreign.csv", ["a", "b"], np.zeros((5, 2, 3)))
    with pytest.raises(ValueError, match="maps to a point"):
        run_pipeline(unknown, tmp_path / "out2", _options())
    plain = tmp_path / "plain.csv"
    plain.write_text("a,b\n1,2\n")
    with pytest.raises(ValueError, match="not a marker CSV"):
        run_pipeline(plain, tmp_path / "out3", _options())


def test_real_marker_csv_subset(shared_file, tmp_path):
    path = shared_file("bat_brown_aeml_kinematics/BatData_Riskin_Cynopterus_01.csv")
    out = tmp_path / "real"
    report = run_pipeline(path, out, _options(frames=(0, 96), every=2))
    assert all(stage["status"] == "ran" for stage in report["stages"].values())
    for name in OUTPUTS:
        assert (out / name).is_file(), name
    joints = report["stages"]["joints"]
    assert joints["frames"] == 48
    assert joints["median_residual"] < 0.3  # cm; the data's markers sit within millimetres of the skeleton
    model = GPDM.load(out / "model.pt")
    assert not set(TORSO_DISPLACEMENT) & set(model.channels)
    assert not any(name.endswith("_L_flexion") for name in model.channels)  # the trial has no left wing
    # the paper's joints: the body's rotation and the wing joints the markers determine
    groups = joints["groups"]
    assert set(model.channels) <= set(groups["body_rotation"] + groups["wing_R"])
    assert set(model.channels) <= set(joints["determined_joints"])
    assert {"body_roll", "shoulder_R_flap", "elbow_R_flexion"} <= set(model.channels)
    assert joints["poorly_determined_joints"] and not set(model.channels) & set(joints["poorly_determined_joints"])
    manifold = report["stages"]["gpdm"]["manifold"]
    assert set(manifold["targets_met"]) == {"max_channel_step", "max_channel_range", "return_distance",
                                            "step_ratio", "cycle_survival"}
    assert manifold["max_channel_range"] < 2 * np.pi  # no wrapped angle
    # the body speed from the fitted base pose against the sternum marker's own speed
    from capture.files import read_markers_csv

    sternum = read_markers_csv(path).select(["str"]).points[0:96:2, 0]
    direct = np.linalg.norm(np.gradient(sternum, axis=0), axis=1)
    table = np.genfromtxt(out / "phases.csv", delimiter=",", skip_header=1, dtype=str)
    fitted = table[:, 1].astype(float)
    assert np.median(fitted) == pytest.approx(np.median(direct), rel=0.1)
    assert report["stages"]["phases"]["speed_unit"] == "cm/frame"  # the markers' unit (AEML files: cm)
    rerun = run_pipeline(path, out, _options(frames=(0, 96), every=2))
    assert all(stage["status"] == "cached" for stage in rerun["stages"].values())
