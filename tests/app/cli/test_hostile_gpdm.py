"""``fit``, ``simulate`` and ``demo`` against careless and hostile input: nothing of the user's is
written over, every expected failure is one line naming the problem (exit 2), Ctrl-C exits 130
with nothing half-written, and ``--debug`` shows the traceback."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torch_gpdm import GPDM
from torch_gpdm.app.cli import gpdm as gpdm_commands

from cli_helpers import digest, links_to
from conftest import cycle_data


@pytest.fixture
def data(tmp_path):
    path = tmp_path / "walk.npy"
    np.save(path, cycle_data())
    return path


@pytest.mark.parametrize("alias", ["path", "symlink", "hardlink"])
def test_fit_never_writes_over_its_data(cli, tmp_path, data, alias):
    out = links_to(data, tmp_path)[alias]
    before = digest(data)
    assert cli("fit", data, "--out", out, "--rounds", "1").refused("--out", "is the input")
    assert digest(data) == before


@pytest.mark.parametrize("alias", ["path", "symlink", "hardlink"])
def test_simulate_never_writes_over_its_model(cli, tmp_path, tiny_checkpoint, alias):
    model = tmp_path / "model.pt"
    model.write_bytes(tiny_checkpoint.read_bytes())
    before = digest(model)
    assert cli("simulate", model, "--out", links_to(model, tmp_path)[alias]).refused("is the input")
    assert digest(model) == before


def test_outputs_of_the_wrong_kind_are_refused_before_any_work(cli, tmp_path, data, monkeypatch):
    monkeypatch.setattr(gpdm_commands, "_fit_model", lambda *a, **k: pytest.fail("fitted before checking --out"))
    folder = tmp_path / "folder"
    folder.mkdir()
    assert cli("fit", data, "--out", folder).refused("--out", "is a folder")
    someones = tmp_path / "results.csv"
    someones.write_text("a,b\n1,2\n")
    assert cli("fit", data, "--out", someones).refused("--out", "is not a checkpoint")
    assert someones.read_text() == "a,b\n1,2\n"
    assert cli("fit", data, "--out", tmp_path / "m.pt", "--report", tmp_path / "m.pt").refused("same file")
    a_file = tmp_path / "plain"
    a_file.write_text("x")
    assert cli("demo", "--out", a_file).refused("--out", "is a file")
    assert cli("fit", data, "--out", a_file / "m.pt").refused("is a file, not a folder")


@pytest.mark.parametrize("content, words", [
    (b"a_X,a_Y,a_Z\n\xff\xfe\x00,1,2\n", ["walk.csv", "not UTF-8"]),
    (b"", ["walk.csv", "empty"]),
    (b"a,b\n1,2\n1,nan\n3,4\n", ["walk.csv"]),
    (b"a,b\n1,x\n", ["walk.csv"]),
])
def test_bad_data_files_are_named(cli, tmp_path, content, words):
    path = tmp_path / "walk.csv"
    path.write_bytes(content)
    ran = cli("fit", path, "--out", tmp_path / "m.pt", "--rounds", "1")
    assert ran.refused(*words), ran.err
    assert not (tmp_path / "m.pt").exists()


def test_a_binary_file_named_like_motion_is_named(cli, tmp_path):
    path = tmp_path / "walk.amc"
    path.write_bytes(bytes(range(256)) * 4)
    assert cli("fit", path, "--out", tmp_path / "m.pt").refused("walk.amc")


def test_constant_data_is_named_not_nan(cli, tmp_path):
    path = tmp_path / "flat.npy"
    np.save(path, np.ones((40, 4)))
    ran = cli("fit", path, "--out", tmp_path / "m.pt", "--rounds", "1")
    assert ran.refused() and "NaN" not in ran.err and "constant" in ran.err, ran.err


@pytest.mark.parametrize("option", [["--rounds", "0"], ["--rounds", "-3"], ["--latent-dim", "0"],
                                    ["--every", "0"], ["--iterations", "0"], ["--tol", "nan"]])
def test_bad_options_are_usage_errors(cli, tmp_path, data, option):
    ran = cli("fit", data, "--out", tmp_path / "m.pt", *option)
    assert ran.code == 2 and "Traceback" not in ran.err and option[0] in ran.err, ran.err


@pytest.mark.parametrize("steps", ["0", "-1", "1e300", "inf"])
def test_simulate_steps_are_checked(cli, tmp_path, tiny_checkpoint, steps):
    ran = cli("simulate", tiny_checkpoint, "--steps", steps, "--out", tmp_path / "s.csv")
    assert ran.code == 2 and "Traceback" not in ran.err and "--steps" in ran.err, ran.err


def test_a_checkpoint_with_a_nan_parameter_is_refused(cli, tmp_path, tiny_checkpoint):
    model = GPDM.load(tiny_checkpoint)
    with torch.no_grad():
        next(model.parameters()).fill_(float("nan"))
    with pytest.raises(ValueError, match="NaN"):
        model.save(tmp_path / "nan.pt")  # save refuses it
    assert not (tmp_path / "nan.pt").exists()
    payload = torch.load(tiny_checkpoint, weights_only=True)
    name = next(k for k, v in payload["state"].items() if v.is_floating_point() and k not in ("Y", "mean"))
    payload["state"][name] = torch.full_like(payload["state"][name], float("nan"))
    torch.save(payload, tmp_path / "edited.pt")
    assert cli("simulate", tmp_path / "edited.pt", "--out", tmp_path / "s.csv").refused("edited.pt", name, "NaN")
    assert not (tmp_path / "s.csv").exists()


@pytest.mark.parametrize("edit", ["float16", "lengths", "strided"])
def test_altered_checkpoints_are_named(cli, tmp_path, tiny_checkpoint, edit):
    payload = torch.load(tiny_checkpoint, weights_only=True)
    state = payload["state"]
    if edit == "float16":
        state["X"] = state["X"].half()
    elif edit == "lengths":
        state["lengths"] = state["lengths"] + 1
    else:  # the same values, a transposed layout: still loads, and loads right
        state["X"] = state["X"].T.contiguous().T
    torch.save(payload, tmp_path / "edited.pt")
    ran = cli("simulate", tmp_path / "edited.pt", "--out", tmp_path / "s.csv")
    if edit == "strided":
        assert ran.code == 0, ran.err
    else:
        assert ran.refused("edited.pt"), ran.err


def test_ctrl_c_exits_130_and_leaves_no_partial_file(cli, tmp_path, data, monkeypatch):
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(gpdm_commands, "_fit_model", interrupted)
    ran = cli("fit", data, "--out", tmp_path / "m.pt")
    assert ran.code == 130 and "interrupted" in ran.err and "Traceback" not in ran.err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["walk.npy"]


def test_unexpected_failures_are_one_line_and_debug_shows_the_traceback(cli, tmp_path, data, monkeypatch):
    def broken(*args, **kwargs):
        raise RuntimeError("something inside broke")

    monkeypatch.setattr(gpdm_commands, "_fit_model", broken)
    ran = cli("fit", data, "--out", tmp_path / "m.pt")
    assert ran.code == 1 and "Traceback" not in ran.err and "RuntimeError: something inside broke" in ran.err
    assert "--debug" in ran.err
    with pytest.raises(RuntimeError, match="something inside broke"):
        cli("fit", data, "--out", tmp_path / "m.pt", "--debug")


def test_values_too_large_for_float64_kernels_are_named(cli, tmp_path):
    path = tmp_path / "huge.npy"
    np.save(path, cycle_data() * 1e300)
    ran = cli("fit", path, "--out", tmp_path / "m.pt", "--rounds", "1")
    assert ran.refused("too large", "rescale"), ran.err


def test_markers_on_a_plain_table_is_named(cli, tmp_path):
    path = tmp_path / "plain.csv"
    path.write_text("a,b,c\n" + "\n".join(",".join(f"{v:.4f}" for v in row) for row in cycle_data(dims=3)))
    assert cli("fit", path, "--markers", "a", "--out", tmp_path / "m.pt").refused("--markers", "--columns")
