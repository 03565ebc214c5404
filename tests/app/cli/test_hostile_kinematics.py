"""``kinematics fit | skeleton`` against careless and hostile input."""

from __future__ import annotations

import re

import numpy as np
import pytest

from capture.files import write_markers_csv
from kinematics import builtin_skeleton, save_skeleton

from cli_helpers import digest, links_to


@pytest.fixture
def markers(tmp_path):
    path = tmp_path / "m.csv"
    write_markers_csv(path, ["str", "lmb", "shdR", "elbR"], np.random.default_rng(0).normal(size=(6, 4, 3)))
    return path


@pytest.mark.parametrize("option", ["--out", "--report", "--residuals", "--save-skeleton"])
@pytest.mark.parametrize("alias", ["path", "symlink", "hardlink"])
def test_no_output_is_the_marker_file(cli, tmp_path, markers, option, alias):
    (tmp_path / "links").mkdir()
    target = links_to(markers, tmp_path / "links")[alias]
    argv = ["kinematics", "fit", markers, "--out", target if option == "--out" else tmp_path / "j.csv"]
    if option != "--out":
        argv += [option, target]
    before = digest(markers)
    assert cli(*argv).refused(option, "is the input")
    assert digest(markers) == before


def test_two_outputs_on_one_file_are_refused(cli, tmp_path, markers):
    assert cli("kinematics", "fit", markers, "--out", tmp_path / "j.csv", "--residuals",
               tmp_path / "j.csv").refused("same file")


def test_a_skeleton_file_with_a_bad_number_is_named(cli, tmp_path, markers):
    save_skeleton(builtin_skeleton("bat"), tmp_path / "bat.toml")
    text = re.sub(r"alpha = [-0-9.e]+", 'alpha = "x"', (tmp_path / "bat.toml").read_text(), count=1)
    (tmp_path / "bat.toml").write_text(text)
    ran = cli("kinematics", "fit", markers, "--skeleton", tmp_path / "bat.toml", "--out", tmp_path / "j.csv")
    assert ran.refused("bat.toml", "alpha", "'x'"), ran.err


def test_a_mapping_of_markers_the_file_lacks_is_refused(cli, tmp_path, markers):
    (tmp_path / "map.json").write_text('{"nosuch": "wrist_R", "elbR": "elbow_R"}')
    ran = cli("kinematics", "fit", markers, "--mapping", tmp_path / "map.json", "--out", tmp_path / "j.csv")
    assert ran.refused("only 1 marker", "at least 3"), ran.err
    assert not (tmp_path / "j.csv").exists()


def test_a_non_utf8_marker_file_is_named(cli, tmp_path):
    path = tmp_path / "bad.csv"
    path.write_bytes(b"a_X,a_Y,a_Z\n\xff,1,2\n")
    assert cli("kinematics", "fit", path, "--out", tmp_path / "j.csv").refused("bad.csv", "UTF-8")


def test_skeleton_never_writes_over_a_data_file(cli, tmp_path):
    data = tmp_path / "flight.c3d"
    data.write_bytes(b"\x02\x50" + bytes(510))
    assert cli("kinematics", "skeleton", "bat", "--out", data).refused("--out", "is not a text file")
