"""``torch-gpdm body-prior`` then ``torch-gpdm track`` with it, on synthetic flights whose markers
are known: the checkpoint names its markers, a gap is filled better than by interpolation, shuffled
points are labelled back, and the pipeline's ``--prior`` labels with the same code."""

from __future__ import annotations

import json

import numpy as np
import pytest

from capture.files import read_markers_csv, write_markers_csv
from capture.gapfill import interpolate_gaps
from torch_gpdm.app.body_prior import load_body_frame_prior
from torch_gpdm.app.cli import main
from torch_gpdm.app.pipeline.sources import synthetic_markers

HIDDEN = slice(20, 27)  # frames of the gap


def _csv(folder, name: str, seed: int, frames: int = 60):
    truth, _ = synthetic_markers(frames, seed=seed)
    path = folder / name
    write_markers_csv(path, truth.names, truth.points)
    return path


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A body-frame prior on two synthetic flights (seeds 2, 3), with its report."""
    folder = tmp_path_factory.mktemp("body_prior")
    files = [_csv(folder, f"flight{seed}.csv", seed) for seed in (2, 3)]
    out, report = folder / "prior.pt", folder / "prior.json"
    assert main(["body-prior", *map(str, files), "--out", str(out), "--report", str(report), "--rounds", "15"]) == 0
    return out, json.loads(report.read_text())


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    """An unseen synthetic flight (seed 1), at the precision a marker CSV holds."""
    return read_markers_csv(_csv(tmp_path_factory.mktemp("unseen"), "truth.csv", 1, frames=40))


def _track(tmp_path, flight, prior, points, *extra):
    source = tmp_path / "input.csv"
    write_markers_csv(source, flight.names, points)
    out = tmp_path / "tracked"
    code = main(["track", str(source), "--prior", str(prior), "--out", str(out), *extra])
    if code:
        return code, None, None, None
    flags = np.genfromtxt(out / "flags.csv", delimiter=",", dtype=str, skip_header=1)[:, 1:]
    return code, read_markers_csv(out / "markers.csv"), flags, json.loads((out / "report.json").read_text())


def test_the_checkpoint_names_its_torso_limbs_and_rate(trained, flight):
    path, report = trained
    prior, layout, entry = load_body_frame_prior(path)
    assert layout[:3] == ["str", "lmb", "shdR"] and entry["step"] == 1
    assert sorted(layout) == sorted(flight.names)  # every marker both files have
    assert prior.motion and report["limbs"] == layout[3:]
    # the torso's shape is the synthetic skeleton's own: its side lengths as the flight shows them
    torso = flight.select(layout[:3]).points[0]
    sides = [np.linalg.norm(torso[a] - torso[b]) for a, b in ((0, 1), (0, 2), (1, 2))]
    shape = np.asarray(entry["torso_shape"])
    assert np.allclose([np.linalg.norm(shape[a] - shape[b]) for a, b in ((0, 1), (0, 2), (1, 2))], sides, atol=0.05)


def test_a_wingtip_gap_is_filled_better_than_by_interpolation_and_the_rest_kept(tmp_path, trained, flight):
    marker = flight.names.index("t3R")
    points = flight.points.copy()
    points[HIDDEN, marker] = np.nan
    code, tracked, flags, report = _track(tmp_path, flight, trained[0], points)
    assert code == 0 and report["prior_kind"] == "body_frame" and report["mode"] == "labelled"
    seen = np.isfinite(points).all(-1)
    assert np.array_equal(tracked.points[seen], points[seen])  # the input's own values, bit for bit
    assert (flags[seen] == "observed").all() and (flags[HIDDEN, marker] == "filled").all()
    error = np.linalg.norm(tracked.points[HIDDEN, marker] - flight.points[HIDDEN, marker], axis=-1)
    linear = interpolate_gaps(points, method="linear")[HIDDEN, marker]
    assert np.median(error) < 0.5 * np.median(np.linalg.norm(linear - flight.points[HIDDEN, marker], axis=-1))


def test_shuffled_points_are_labelled_back(tmp_path, trained, flight):
    rng = np.random.default_rng(7)
    shuffled = flight.points[:24].copy()
    for t in range(len(shuffled)):
        shuffled[t] = shuffled[t, rng.permutation(shuffled.shape[1])]
    short = type(flight)(flight.names, flight.points[:24])
    code, tracked, flags, report = _track(tmp_path, short, trained[0], shuffled, "--unlabeled")
    assert code == 0 and report["mode"] == "unlabeled"
    truth = flight.points[:24][:, [flight.names.index(name) for name in tracked.names]]
    labelled = (flags == "observed") | (flags == "relabelled")
    right = np.isclose(tracked.points, truth, atol=1e-9).all(-1) & labelled
    assert right.sum() >= 0.9 * truth.shape[0] * truth.shape[1]
    assert (labelled & ~right).sum() <= 0.01 * labelled.sum()  # at most 1 % labelled wrong
    assert (flags == "relabelled").sum() > 0.5 * labelled.sum()  # the shuffle moved most points


def test_the_pipeline_labels_a_sessions_tracks_with_the_body_frame_prior(trained, flight):
    from kinematics import resolve_skeleton
    from torch_gpdm.app.pipeline.labels import label_tracks_with_prior

    rng = np.random.default_rng(3)
    points = flight.points[:16].copy()
    for t in range(len(points)):
        points[t] = points[t, rng.permutation(points.shape[1])]
    names, labelled, summary = label_tracks_with_prior(points, trained[0], resolve_skeleton("bat"))
    assert summary["prior_kind"] == "body_frame" and names[:3] == ["str", "lmb", "shdR"]
    truth = flight.points[:16][:, [flight.names.index(name) for name in names]]
    given = np.isfinite(labelled).all(-1)
    right = (labelled == truth).all(-1)
    assert right.mean() > 0.85 and (given & ~right).sum() <= 0.01 * given.sum()


def test_bad_input_is_named_before_any_work(tmp_path, trained, flight, capsys):
    files = [_csv(tmp_path, "a.csv", 4, frames=20)]
    lacking = tmp_path / "no_torso.csv"
    write_markers_csv(lacking, [n for n in flight.names if n != "lmb"],
                      flight.points[:, [k for k, n in enumerate(flight.names) if n != "lmb"]])
    assert main(["body-prior", str(files[0]), str(lacking), "--out", str(tmp_path / "p.pt")]) == 2
    assert "lacks the torso marker(s) lmb" in capsys.readouterr().err
    assert main(["body-prior", str(files[0]), "--every", "2", "--offsets", "3", "--out", str(tmp_path / "p.pt")]) == 2
    assert "--offsets 3 must be at most --every 2" in capsys.readouterr().err
    assert main(["body-prior", str(files[0]), "--out", str(files[0])]) == 2  # never over an input
    assert "is the input" in capsys.readouterr().err
    out = tmp_path / "tracked"
    assert main(["track", str(lacking), "--prior", str(trained[0]), "--out", str(out)]) == 2
    assert "needs the torso marker(s) lmb" in capsys.readouterr().err and not (out / "report.json").exists()


def test_an_unseen_real_flight_is_labelled_from_scratch_with_few_wrong_labels(tmp_path, shared_file):
    """Cynopterus: a prior on trials 02-05 at every 16th frame (~60 fps) labels all 28 of trial 01's
    markers, shuffled (its membrane markers, which the prior does not model, are distractors); the
    truth is the file's own names. At most 1 % of the modelled markers labelled wrong, and most of
    them labelled right."""
    files = [shared_file(f"bat_brown_aeml_kinematics/BatData_Riskin_Cynopterus_{k:02d}.csv") for k in range(1, 6)]
    prior = tmp_path / "prior.pt"
    assert main(["body-prior", *map(str, files[1:]), "--every", "16", "--rounds", "20", "--out", str(prior)]) == 0
    from capture.files import read_markers

    flight = read_markers(files[0]).rows(0, 320, 16)  # 20 frames
    _, layout, _ = load_body_frame_prior(prior)
    rng = np.random.default_rng(0)
    points = flight.points.copy()
    for t in range(len(points)):
        points[t] = points[t, rng.permutation(points.shape[1])]
    source = tmp_path / "shuffled.csv"
    write_markers_csv(source, flight.names, points)
    out = tmp_path / "tracked"
    assert main(["track", str(source), "--prior", str(prior), "--out", str(out), "--unlabeled", "--every", "1"]) == 0
    tracked = read_markers_csv(out / "markers.csv")
    flags = np.genfromtxt(out / "flags.csv", delimiter=",", dtype=str, skip_header=1)[:, 1:]
    labelled = (flags == "observed") | (flags == "relabelled")
    lacking = [k for k, name in enumerate(tracked.names) if name not in flight.names]  # modelled, not in trial 01
    assert not labelled[:, lacking].any()
    have = [k for k, name in enumerate(tracked.names) if name in flight.names]
    truth = flight.select([tracked.names[k] for k in have]).points
    labelled = labelled[:, have]
    right = labelled & np.isclose(tracked.points[:, have], truth, atol=1e-6).all(-1)
    visible = np.isfinite(truth).all(-1)
    assert (labelled & ~right).sum() <= 0.01 * visible.sum()
    assert right.sum() >= 0.6 * visible.sum()


def test_a_torso_gap_is_filled_by_pca_and_the_limbs_through_it_by_the_prior(tmp_path, trained, flight):
    torso, tip = flight.names.index("lmb"), flight.names.index("t3R")
    points = flight.points.copy()
    points[10:15, torso] = np.nan  # no body frame there until the torso is filled
    points[12:14, tip] = np.nan
    code, tracked, flags, report = _track(tmp_path, flight, trained[0], points)
    assert code == 0 and report["torso_filled_by_pca"] == 5
    assert (flags[10:15, torso] == "filled").all() and (flags[12:14, tip] == "filled").all()
    for marker, rows in ((torso, slice(10, 15)), (tip, slice(12, 14))):
        error = np.linalg.norm(tracked.points[rows, marker] - flight.points[rows, marker], axis=-1)
        held = np.linalg.norm(flight.points[rows.start - 1, marker] - flight.points[rows, marker], axis=-1)
        assert np.median(error) < 0.5 * np.median(held)  # closer than holding the last seen place
