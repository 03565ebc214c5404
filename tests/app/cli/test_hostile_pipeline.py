"""``pipeline`` against careless and hostile input: it never cuts or replaces its source, a run
folder is written by one run at a time, and options are checked before the joint fit starts."""

from __future__ import annotations

import os

import numpy as np
import pytest

from capture.files import write_markers_csv
from torch_gpdm.app.cli.outputs import RunLock
from torch_gpdm.app.pipeline import stages

from cli_helpers import digest, links_to


@pytest.fixture
def markers(tmp_path):
    rng = np.random.default_rng(0)
    path = tmp_path / "markers.csv"
    write_markers_csv(path, ["str", "lmb", "shdR"], rng.normal(size=(20, 3, 3)))
    return path


@pytest.fixture
def no_work(monkeypatch):
    monkeypatch.setattr(stages, "run_pipeline", lambda *a, **k: pytest.fail("the pipeline ran before the checks"))


@pytest.mark.parametrize("alias", ["path", "symlink", "hardlink"])
def test_the_source_is_never_cut_or_replaced(cli, tmp_path, markers, alias, no_work):
    (tmp_path / "links").mkdir()
    source = links_to(markers, tmp_path / "links")[alias]
    before = digest(markers)
    # --out the source's own folder: the run would write its markers.csv over the source
    assert cli("pipeline", source, "--out", markers.parent).refused("--out", "markers.csv there", "is the input")
    assert digest(markers) == before


def test_a_prior_or_mapping_in_the_run_folder_is_not_written_over(cli, tmp_path, markers, no_work):
    run = tmp_path / "run"
    run.mkdir()
    (run / "model.pt").write_bytes(b"PK\x03\x04 a prior")
    assert cli("pipeline", markers, "--out", run, "--prior", run / "model.pt").refused("model.pt", "is the input")


def test_an_out_that_is_a_file_is_refused(cli, tmp_path, markers, no_work):
    assert cli("pipeline", markers, "--out", markers).refused("--out", "is a file")


@pytest.mark.parametrize("option", [["--every", "0"], ["--rounds", "0"], ["--latent-dim", "-1"],
                                    ["--balance", "nan"], ["--frame-rate", "inf"], ["--smoothness", "-1"],
                                    ["--keep-round", "best"], ["--check-every", "0"]])
def test_bad_options_are_usage_errors(cli, tmp_path, markers, option, no_work):
    ran = cli("pipeline", markers, "--out", tmp_path / "run", *option)
    assert ran.code == 2 and "Traceback" not in ran.err and option[0] in ran.err, ran.err


def test_a_second_run_on_the_same_folder_is_refused(tmp_path):
    with RunLock(tmp_path / "run"):
        with pytest.raises(ValueError, match="being written by another run"):
            # another process holds it: pretend by writing a live pid that is not ours
            (tmp_path / "run" / ".lock").write_text(str(os.getppid()))
            with RunLock(tmp_path / "run"):
                pass
    (tmp_path / "run" / ".lock").write_text(str(2**22 + 7))  # a killed run's lock: taken over
    with RunLock(tmp_path / "run"):
        assert (tmp_path / "run" / ".lock").read_text() == str(os.getpid())
    assert not (tmp_path / "run" / ".lock").exists()


def test_a_c3d_source_states_its_unit_and_rate(cli, tmp_path):
    from capture.files import MarkerTrajectories, read_markers

    path = tmp_path / "flight.c3d"
    MarkerTrajectories(["a", "b", "c"], np.random.default_rng(1).normal(size=(10, 3, 3)), frame_rate=200.0,
                       unit="mm").save_c3d(path)
    again = read_markers(path)
    assert (again.unit, again.frame_rate) == ("mm", 200.0)
    # a --length-unit that contradicts the file is named
    ran = cli("pipeline", path, "--out", tmp_path / "run", "--length-unit", "cm")
    assert ran.refused("flight.c3d", "mm", "--length-unit"), ran.err
