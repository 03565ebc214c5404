"""``torch-gpdm track`` on the built-in synthetic flight, against its known marker positions."""

from __future__ import annotations

import numpy as np
import pytest

from capture.files import read_markers_csv, write_markers_csv
from torch_gpdm.app.cli import main
from torch_gpdm.app.pipeline import PipelineOptions, run_pipeline
from torch_gpdm.app.pipeline.sources import synthetic_markers

HIDDEN = slice(20, 26)  # frames of the gap


@pytest.fixture(scope="module")
def prior(tmp_path_factory):
    """A prior that places every marker (``joints="observed"``), trained on one synthetic flight."""
    out = tmp_path_factory.mktemp("prior")
    run_pipeline("synthetic", out, PipelineOptions(synthetic_frames=100, rounds=20, joints="observed",
                                                   kernel="linear+rbf", balance=1.0))
    return out / "model.pt", out / "skeleton.json"


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    """Another synthetic flight (another seed): the markers the prior has not seen, at the
    precision a marker CSV holds (so that values can be compared bit for bit after a round trip)."""
    truth, _ = synthetic_markers(48, seed=1)
    path = tmp_path_factory.mktemp("flight") / "truth.csv"
    write_markers_csv(path, truth.names, truth.points)
    return read_markers_csv(path)


def _track(tmp_path, flight, prior, points, *extra) -> tuple[int, object, np.ndarray]:
    source = tmp_path / "input.csv"
    write_markers_csv(source, flight.names, points)
    out = tmp_path / "tracked"
    code = main(["track", str(source), "--prior", str(prior[0]), "--skeleton", str(prior[1]), "--out", str(out),
                 *extra])
    flags = np.genfromtxt(out / "flags.csv", delimiter=",", dtype=str, skip_header=1)[:, 1:] if code == 0 else None
    return code, (read_markers_csv(out / "markers.csv") if code == 0 else None), flags


def test_a_gap_is_filled_and_every_observed_value_kept(tmp_path, flight, prior):
    marker = flight.names.index("t3R")  # a wingtip: the marker that moves most
    points = flight.points.copy()
    points[HIDDEN, marker] = np.nan
    code, tracked, flags = _track(tmp_path, flight, prior, points)
    assert code == 0
    seen = np.isfinite(points).all(-1)
    assert np.array_equal(tracked.points[seen], points[seen])  # the input's own values, bit for bit
    assert (flags[seen] == "observed").all() and (flags[HIDDEN, marker] == "filled").all()
    filled = np.linalg.norm(tracked.points[HIDDEN, marker] - flight.points[HIDDEN, marker], axis=-1)
    # an independent yardstick: holding the last seen position over the gap
    held = np.linalg.norm(flight.points[HIDDEN.start - 1, marker] - flight.points[HIDDEN, marker], axis=-1)
    assert np.median(filled) < 0.5 * np.median(held)
    assert (tmp_path / "tracked" / "fig_tracked_markers.png").is_file()
    assert not list((tmp_path / "tracked").glob("*.tmp"))


def test_shuffled_points_are_labelled_back(tmp_path, flight, prior):
    rng = np.random.default_rng(7)
    shuffled = flight.points.copy()
    for t in range(len(shuffled)):
        shuffled[t] = shuffled[t, rng.permutation(shuffled.shape[1])]
    code, tracked, flags = _track(tmp_path, flight, prior, shuffled, "--unlabeled")
    assert code == 0
    column = [flight.names.index(name) for name in tracked.names]
    truth = flight.points[:, column]
    labelled = (flags == "observed") | (flags == "relabelled")
    right = np.isclose(tracked.points, truth, atol=1e-9).all(-1) & labelled
    assert right.sum() >= 0.9 * truth.shape[0] * truth.shape[1]
    assert (flags == "relabelled").sum() > 0.5 * labelled.sum()  # the shuffle moved most points


def test_an_output_that_is_an_input_is_refused_before_any_work(tmp_path, flight, prior, capsys):
    out = tmp_path / "tracked"
    out.mkdir()
    source = out / "markers.csv"
    write_markers_csv(source, flight.names, flight.points)
    before = source.read_bytes()
    code = main(["track", str(source), "--prior", str(prior[0]), "--skeleton", str(prior[1]), "--out", str(out)])
    assert code == 2 and "markers.csv" in capsys.readouterr().err
    assert source.read_bytes() == before and not (out / "report.json").exists()


def test_a_missing_prior_is_named(tmp_path, flight, capsys):
    source = tmp_path / "input.csv"
    write_markers_csv(source, flight.names, flight.points)
    code = main(["track", str(source), "--prior", str(tmp_path / "none.pt"), "--out", str(tmp_path / "o")])
    assert code == 2 and "none.pt" in capsys.readouterr().err


def test_an_out_that_is_a_file_is_named_before_any_work(tmp_path, flight, prior, capsys):
    source = tmp_path / "input.csv"
    write_markers_csv(source, flight.names, flight.points)
    taken = tmp_path / "taken"
    taken.write_text("not a folder")
    code = main(["track", str(source), "--prior", str(prior[0]), "--skeleton", str(prior[1]), "--out", str(taken)])
    assert code == 2 and "is a file, not a folder" in capsys.readouterr().err
    assert taken.read_text() == "not a folder"


def test_a_c3d_file_is_tracked_into_c3d_with_its_rate_and_unit(tmp_path, flight, prior):
    from capture.files import MarkerTrajectories, read_markers

    points = flight.points.astype(np.float32).astype(np.float64)  # C3D stores float32
    points[HIDDEN, flight.names.index("t3R")] = np.nan
    source = tmp_path / "flight.c3d"
    MarkerTrajectories(flight.names, points, frame_rate=1000.0, unit="cm").save_c3d(source)
    out = tmp_path / "tracked"
    assert main(["track", str(source), "--prior", str(prior[0]), "--skeleton", str(prior[1]), "--out", str(out),
                 "--every", "2"]) == 0
    tracked = read_markers(out / "markers.c3d")
    assert (tracked.frame_rate, tracked.unit) == (500.0, "cm")  # every 2nd frame of 1 kHz
    seen = np.isfinite(points[::2]).all(-1)
    assert np.array_equal(tracked.points[seen], points[::2][seen].astype(np.float32))
    assert np.isfinite(tracked.points[HIDDEN.start // 2: HIDDEN.stop // 2, flight.names.index("t3R")]).all()
