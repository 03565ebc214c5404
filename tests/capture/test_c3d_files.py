"""C3D marker files: the three vendors' real files read as the C3D standard defines them (checked
against a minimal decoder of the standard's float records written here, and the PROVENANCE table),
written back without loss, and atomic writes that clean up after killed ones."""

from __future__ import annotations

import os
import struct

import numpy as np
import pytest

from capture.files import (
    MarkerTrajectories,
    atomic_write,
    read_markers,
    read_markers_c3d,
    remove_stale_temporaries,
    write_markers,
)

from conftest import require_file as shared_file

# PROVENANCE.md of ../shared/data/c3d_samples: points, frames, point rate, units
VENDORS = {"Vicon": (51, 580, 100.0, "mm"), "Qualisys": (55, 340, 200.0, "mm"), "Optotrak": (54, 29, 30.0, "mm")}


def raw_points(path) -> np.ndarray:
    """``(T, M, 3)`` straight from the file's bytes (the C3D standard: 512-byte blocks; header
    word 2 points per frame, word 3 analog samples per frame, word 9 the first data block; a
    negative scale means float records x, y, z, residual/camera word; residual < 0: occluded)."""
    data = path.read_bytes()
    points, analog, _, _, _, scale, start = struct.unpack("<HHHHHfH", data[2:18])
    assert scale < 0, "these files store floats"
    floats = np.frombuffer(data[(start - 1) * 512:], dtype="<f4")
    per_frame = 4 * points + analog
    frames = floats[: floats.size // per_frame * per_frame].reshape(-1, per_frame)[:, : 4 * points]
    records = frames.reshape(-1, points, 4).astype(np.float64)
    xyz = records[..., :3].copy()
    xyz[records[..., 3] < 0] = np.nan
    return xyz


@pytest.mark.parametrize("vendor", sorted(VENDORS))
def test_vendor_files_read_as_the_standard_says(vendor):
    path = shared_file(f"c3d_samples/{vendor}.c3d")
    markers = read_markers(path)
    points, frames, rate, unit = VENDORS[vendor]
    assert markers.points.shape == (frames, points, 3)
    assert markers.frame_rate == rate and markers.unit == unit
    assert len(set(markers.names)) == points and all(markers.names)
    expected = raw_points(path)[:frames]
    np.testing.assert_array_equal(np.isnan(markers.points), np.isnan(expected))
    np.testing.assert_allclose(markers.points, expected, rtol=0, atol=1e-4, equal_nan=True)


@pytest.mark.parametrize("vendor", sorted(VENDORS))
def test_vendor_files_round_trip(vendor, tmp_path):
    markers = read_markers(shared_file(f"c3d_samples/{vendor}.c3d"))
    target = write_markers(tmp_path / "copy.c3d", markers)
    again = read_markers_c3d(target)
    assert again.names == markers.names and again.frame_rate == markers.frame_rate and again.unit == markers.unit
    np.testing.assert_array_equal(again.frames, markers.frames)
    np.testing.assert_array_equal(again.points, markers.points)  # float32 in, float32 out: exact
    # occlusions are written the standard's way, a residual of -1, so any C3D reader sees them
    np.testing.assert_array_equal(np.isnan(raw_points(target)), np.isnan(markers.points))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["copy.c3d"]


def test_csv_markers_convert_to_c3d_and_back(tmp_path):
    rng = np.random.default_rng(0)
    points = rng.normal(size=(12, 3, 3)).astype(np.float32).astype(np.float64)
    points[4, 1] = np.nan
    csv_path = MarkerTrajectories(["a", "b", "c"], points).save_csv(tmp_path / "m.csv")
    markers = read_markers(csv_path, frame_rate=120.0)
    markers.unit = "cm"
    again = read_markers(write_markers(tmp_path / "m.c3d", markers))
    assert (again.frame_rate, again.unit, again.names) == (120.0, "cm", ["a", "b", "c"])
    np.testing.assert_array_equal(again.points, points)


def test_c3d_needs_a_frame_rate_and_a_c3d_file(tmp_path):
    with pytest.raises(ValueError, match="frame rate"):
        MarkerTrajectories(["a"], np.zeros((2, 1, 3))).save_c3d(tmp_path / "m.c3d")
    assert not (tmp_path / "m.c3d").exists()
    fake = tmp_path / "fake.c3d"
    fake.write_text("not a c3d file at all")
    with pytest.raises(ValueError, match="fake.c3d: not a readable C3D file"):
        read_markers(fake)


def test_killed_writes_leave_nothing_that_a_later_write_keeps(tmp_path):
    target = tmp_path / "out.csv"
    dead = 2**22 + 12345  # above the default pid_max: no process has it
    leftover = tmp_path / f".out.csv.{dead}.abcd1234.tmp"
    leftover.write_text("half")
    live = tmp_path / f".out.csv.{os.getpid()}.efgh5678.tmp"
    live.write_text("in progress")
    other = tmp_path / f".other.csv.{dead}.abcd1234.tmp"
    other.write_text("another file's")
    atomic_write(target, lambda stream: stream.write(b"done"))
    assert target.read_bytes() == b"done"
    assert not leftover.exists() and live.exists() and other.exists()
    assert remove_stale_temporaries(tmp_path / "other.csv") == [other]
