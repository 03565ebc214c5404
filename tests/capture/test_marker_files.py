"""3-D marker output: the AEML bat CSV layout (checked against a real AEML file) and NPZ."""

from __future__ import annotations

import numpy as np
import pytest

from capture.files import MarkerTrajectories, read_markers_csv, write_markers_csv


@pytest.fixture
def trajectories():
    rng = np.random.default_rng(0)
    points = rng.normal(0, 10, (25, 3, 3))
    points[4:6, 1] = np.nan  # a gap in one marker
    return MarkerTrajectories(names=["shdR", "elbR", "wstR"], points=points, frames=np.arange(100, 125),
                              frame_rate=120.0, errors=rng.uniform(0, 1, (25, 3, 4)), cameras=["a", "b", "c", "d"])


def test_csv_layout_is_that_of_the_aeml_files(tmp_path, trajectories, shared_file):
    aeml = shared_file("bat_brown_aeml_kinematics/BatData_Riskin_Cynopterus_06.csv")
    aeml_lines = aeml.read_text().splitlines()
    ours = trajectories.save_csv(tmp_path / "m.csv").read_text().splitlines()
    assert ours[0] == "shdR_X,shdR_Y,shdR_Z,elbR_X,elbR_Y,elbR_Z,wstR_X,wstR_Y,wstR_Z"
    assert aeml_lines[0].startswith("shdR_X,shdR_Y,shdR_Z,elbR_X,elbR_Y,elbR_Z,wstR_X,wstR_Y,wstR_Z")
    # the missing-value token and the absence of a time column are the AEML file's
    assert "NaN" in aeml_lines[1].split(",") and "NaN" in ours[5].split(",")
    assert len(ours) == 26 and len(ours[1].split(",")) == 9


def test_bat_loader_reads_our_csv(tmp_path, trajectories):
    from torch_gpdm.datasets import load_bat_csv

    path = trajectories.save_csv(tmp_path / "m.csv")
    data = load_bat_csv(path, gaps="split", min_length=1)
    assert data.meta["markers"] == trajectories.names
    complete = np.isfinite(trajectories.points).all(axis=(1, 2))
    np.testing.assert_allclose(np.concatenate([np.asarray(s) for s in data.sequences]),
                               trajectories.points[complete].reshape(-1, 9), rtol=1e-9)
    picked = load_bat_csv(path, markers=["wstR"])
    np.testing.assert_allclose(np.asarray(picked.sequences[0]), trajectories.points[:, 2], rtol=1e-9)


def test_reader_round_trips_an_aeml_file(shared_file, tmp_path):
    path = shared_file("bat_brown_aeml_kinematics/BatData_Riskin_Cynopterus_06.csv")
    markers = read_markers_csv(path)
    names, points = markers.names, markers.points
    assert names[:3] == ["shdR", "elbR", "wstR"]
    raw = np.genfromtxt(path, delimiter=",", skip_header=1)
    np.testing.assert_array_equal(points.reshape(len(raw), -1), raw)
    again = read_markers_csv(write_markers_csv(tmp_path / "copy.csv", names, points)).points
    np.testing.assert_allclose(again, points, rtol=1e-9, equal_nan=True)


def test_npz_round_trip(tmp_path, trajectories):
    back = MarkerTrajectories.load_npz(trajectories.save_npz(tmp_path / "m.npz"))
    assert back.names == trajectories.names and back.cameras == trajectories.cameras
    assert back.frame_rate == 120.0 and back.frames.tolist() == list(range(100, 125))
    np.testing.assert_array_equal(back.points, trajectories.points)
    np.testing.assert_array_equal(back.errors, trajectories.errors)


def test_bad_trajectories_are_named(tmp_path):
    with pytest.raises(ValueError, match=r"points must be \(T, M, 3\)"):
        MarkerTrajectories(names=["a"], points=np.zeros((5, 3)))
    with pytest.raises(ValueError, match="2 names for 1 markers"):
        MarkerTrajectories(names=["a", "b"], points=np.zeros((5, 1, 3)))
    (tmp_path / "x.csv").write_text("a,b\n1,2\n")
    with pytest.raises(ValueError, match="<marker>_X"):
        read_markers_csv(tmp_path / "x.csv")
    with pytest.raises(FileNotFoundError, match="nope.csv"):
        read_markers_csv(tmp_path / "nope.csv")


def test_toml_writer_output_parses_back(tmp_path):
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        tomllib = pytest.importorskip("tomli")
    from capture.files import write_toml

    data = {"name": "flight \"01\"", "fps": 120.0, "ok": True, "skip": None, "matrix": np.eye(2),
            "board": {"columns": 4, "nested": {"x": [1, 2]}}, "cameras": [{"name": "a", "offset": -1},
                                                                          {"name": "b", "subframe": 0.25}]}
    parsed = tomllib.loads(write_toml(tmp_path / "s.toml", data).read_text())
    assert parsed == {"name": 'flight "01"', "fps": 120.0, "ok": True, "matrix": [[1.0, 0.0], [0.0, 1.0]],
                      "board": {"columns": 4, "nested": {"x": [1, 2]}},
                      "cameras": [{"name": "a", "offset": -1}, {"name": "b", "subframe": 0.25}]}
