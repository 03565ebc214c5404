"""``capture detect | calibrate | triangulate | offsets`` against careless and hostile input: no
output may land on a session's own files, broken manifests and calibrations are named, and the
offsets go into the manifest that was named."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from capture.synthetic_rig import ring_rig, write_session

from cli_helpers import digest, links_to


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """A 3-camera session of two markers on known paths (videos, calibration.toml, session.toml)."""
    t = np.linspace(0, 1, 8)[:, None]
    truth = np.stack([np.hstack([0.2 * t - 0.1, 0 * t, 0 * t + 0.05]), np.hstack([0 * t, 0.2 * t - 0.1, 0 * t])], 1)
    write_session(tmp_path_factory.mktemp("session"), ring_rig(3), truth)
    return tmp_path_factory.getbasetemp() / "session0"


@pytest.fixture
def session(rendered, tmp_path):
    """A fresh copy of the rendered session (tests may break it)."""
    return shutil.copytree(rendered, tmp_path / "session")


def _files(folder):
    return {p.name: digest(p) for p in folder.iterdir() if p.is_file()}


@pytest.mark.parametrize("command", [["detect"], ["triangulate"], ["calibrate"]])
@pytest.mark.parametrize("victim", ["session.toml", "cam01.mkv", "calibration.toml"])
def test_no_output_lands_on_a_session_file(cli, session, command, victim):
    if command == ["calibrate"] and victim == "calibration.toml":
        pytest.skip("writing the session's calibration is what calibrate is for")
    before = _files(session)
    ran = cli("capture", *command, session, "--out", session / victim)
    assert ran.refused("--out", "is the input"), ran.err
    assert _files(session) == before


@pytest.mark.parametrize("alias", ["symlink", "hardlink"])
def test_links_to_a_session_file_are_seen_through(cli, session, tmp_path, alias):
    before = _files(session)
    target = links_to(session / "cam01.mkv", tmp_path)[alias]
    assert cli("capture", "detect", session, "--out", target).refused("is the input")
    assert _files(session) == before


def test_the_report_beside_an_output_is_checked_too(cli, session, tmp_path):
    (tmp_path / "out.report.json").mkdir()
    assert cli("capture", "detect", session, "--out", tmp_path / "out.csv").refused("--report", "is a folder")


@pytest.mark.parametrize("manifest, words", [
    ('name = "s"\n[[cameras]]\nname = "cam0"\nfiles = 42\n', ["session.toml", "'files'", "42"]),
    ('name = "s"\nfps = "fast"\n[[cameras]]\nname = "cam0"\nfiles = ["cam0.mkv"]\n', ["session.toml", "fps", "fast"]),
    ('name = "s"\n[[cameras]]\nname = "cam01"\nfiles = ["cam01.mkv"]\noffset = 100000\n', ["cam01", "offset"]),
    ('name = "s"\n[[cameras\n', ["session.toml"]),
    ('name = "s"\ncalibration = 7\n[[cameras]]\nname = "cam0"\nfiles = ["cam0.mkv"]\n', ["calibration"]),
])
def test_broken_manifests_are_named(cli, session, tmp_path, manifest, words):
    (session / "session.toml").write_text(manifest)
    ran = cli("capture", "detect", session, "--out", tmp_path / "d.csv")
    assert ran.refused(*words), ran.err
    assert not (tmp_path / "d.csv").exists()


def test_a_non_utf8_manifest_is_named(cli, session, tmp_path):
    (session / "session.toml").write_bytes(b'name = "\xff\xfe"\n')
    assert cli("capture", "detect", session, "--out", tmp_path / "d.csv").refused("session.toml", "UTF-8")


@pytest.mark.parametrize("edit, words", [("nan", ["cam02", "distortions", "NaN"]),
                                         ("missing", ["calibration.toml", "cam03"])])
def test_a_broken_calibration_is_named_not_used(cli, session, tmp_path, edit, words):
    text = (session / "calibration.toml").read_text()
    if edit == "nan":
        head, _, rest = text.partition("[cam_1]")
        rest = rest.replace("distortions = [", "distortions = [nan, ", 1)
        text = head + "[cam_1]" + rest.replace("nan, ", "", 0)
        # keep five coefficients: drop the last one of that camera's list
        lines = text.splitlines()
        k = next(i for i, line in enumerate(lines) if line.startswith("distortions = [nan"))
        values = lines[k].split("[", 1)[1].rstrip("]").split(",")
        lines[k] = "distortions = [" + ",".join(values[:5]) + "]"
        text = "\n".join(lines) + "\n"
    else:
        head, _, rest = text.partition("[cam_2]")
        text = head
    (session / "calibration.toml").write_text(text)
    ran = cli("capture", "triangulate", session, "--out", tmp_path / "m.csv")
    assert ran.refused(*words), ran.err
    assert not (tmp_path / "m.csv").exists()


@pytest.fixture
def known_offsets(monkeypatch):
    """The offsets the flash search would find, without a flash (the writing is what is tested)."""
    import capture.offsets

    monkeypatch.setattr(capture.offsets, "offsets_from_flash",
                        lambda session, **kw: {name: 1.25 * k for k, name in enumerate(session.names)})


def test_offsets_write_goes_into_the_named_manifest(cli, session, known_offsets):
    other = (session / "session.toml").read_text()
    (session / "b.toml").write_text(other.replace('name = "', 'name = "b-', 1) if 'name = "' in other else other)
    before = digest(session / "session.toml")
    ran = cli("capture", "offsets", session / "b.toml", "--write")
    assert ran.code == 0, ran.err
    assert digest(session / "session.toml") == before  # another session's manifest is left alone
    assert "offset = 1" in (session / "b.toml").read_text()


def test_offsets_write_keeps_a_json_manifest_json(cli, session, known_offsets):
    from capture.files import load_manifest_file, write_json
    from capture.session import Session

    manifest = session / "manifest.json"
    write_json(manifest, Session.load(session / "session.toml").to_dict())
    (session / "session.toml").unlink()
    assert cli("capture", "offsets", manifest, "--write").code == 0
    assert not (session / "session.toml").exists()
    assert [c["offset"] + c["subframe"] for c in load_manifest_file(manifest)["cameras"]] == [0.0, 1.25, 2.5]


@pytest.mark.parametrize("option", [["--every", "0"], ["--background-frames", "0"], ["--sigma", "nan"]])
def test_bad_detect_options_are_usage_errors(cli, session, tmp_path, option):
    ran = cli("capture", "detect", session, "--out", tmp_path / "d.csv", *option)
    assert ran.code == 2 and "Traceback" not in ran.err and option[0] in ran.err, ran.err


@pytest.mark.parametrize("seconds", ["inf", "nan", "-1", "1e300"])
def test_sync_seconds_are_checked_before_the_port_is_opened(cli, tmp_path, seconds):
    ran = cli("capture", "sync", "--dry-run", "--seconds", seconds, "--log", tmp_path / "log.json")
    assert ran.code == 2 and "Traceback" not in ran.err and "--seconds" in ran.err, ran.err
    assert not (tmp_path / "log.json").exists()
