"""Loaders and synthetic data. Expected values come from the files' text, PROVENANCE.md tables,
an independent file (cmu35WalkJog.mat) or numpy.genfromtxt, never from the code under test."""

from __future__ import annotations

import re

import numpy as np
import pytest

from torch_gpdm.datasets import MotionData, load_amc, load_array, load_bat_csv, load_csv, load_motion
from torch_gpdm.datasets.synthetic import synthetic_bat_flight

CMU = "cmu_mocap_walk"
BAT = "bat_brown_aeml_kinematics"
CORE = ["shdR", "elbR", "wstR"]
# frame counts from bat_brown_aeml_kinematics/PROVENANCE.md
CYNOPTERUS_FRAMES = {1: 611, 2: 478, 3: 443, 4: 451, 5: 540, 6: 656}


def cyn(i: int) -> str:
    return f"{BAT}/BatData_Riskin_Cynopterus_{i:02d}.csv"


# ------------------------------------------------------------------------------------------
# MotionData
# ------------------------------------------------------------------------------------------
def test_motiondata_convenience():
    a, b = np.zeros((3, 2)), np.ones((5, 2))
    d = MotionData([a, b], ["x", "y"], "test", 10.0, [np.arange(3), np.arange(10, 15)], {})
    assert d.n_frames == 8 and d.dim == 2 and d.segments == [0, 3]
    np.testing.assert_array_equal(d.stacked(), np.vstack([a, b]))


@pytest.mark.parametrize(
    "seqs, channels, match",
    [
        ([np.array([[0.0, np.nan]])], ["x", "y"], "NaN"),
        ([np.zeros((3, 2))], ["x"], r"shape \(3, 2\)"),
        ([np.zeros(3)], ["x"], r"shape \(3,\)"),
        ([], ["x"], "at least one"),
    ],
)
def test_motiondata_rejects_bad_sequences(seqs, channels, match):
    with pytest.raises(ValueError, match=match):
        MotionData(seqs, channels, "test", None, None, {})


# ------------------------------------------------------------------------------------------
# CMU AMC
# ------------------------------------------------------------------------------------------
def test_amc_07_01_shape_and_values_from_file_text(shared_file):
    d = load_amc(shared_file(f"{CMU}/07_01-walk.amc"), asf=shared_file(f"{CMU}/07-walk.asf"))
    assert len(d.sequences) == 1 and d.sequences[0].shape == (316, 62)
    assert d.frame_rate == 120.0
    np.testing.assert_array_equal(d.frame_index[0], np.arange(316))
    assert d.channels[:8] == ["root_tx", "root_ty", "root_tz", "root_rx", "root_ry", "root_rz",
                              "lowerback_rx", "lowerback_ry"]
    y = d.sequences[0]
    col = {c: j for j, c in enumerate(d.channels)}
    # literal numbers from the file: frame 1 and frame 316
    np.testing.assert_array_equal(y[0, :6], [8.87208, 15.7511, -31.7081, 5.5217, 4.9122, 3.70117])
    np.testing.assert_array_equal(y[0, [col["rclavicle_ry"], col["rclavicle_rz"]]],
                                  [-2.43511e-015, -1.90833e-014])
    assert y[0, col["rradius_rx"]] == 18.5852 and y[0, col["ltibia_rx"]] == -1.90833e-014
    np.testing.assert_array_equal(y[315, :6],
                                  [9.52838, 17.2035, 31.7462, 7.21976, -7.25307, -7.69534])
    assert d.channels[-1] == "ltoes_rx" and y[315, -1] == -11.395


def test_amc_35_01_without_asf(shared_file):
    d = load_amc(shared_file(f"{CMU}/35_01.amc"))  # CRLF file
    y = d.sequences[0]
    assert y.shape == (358, 62)
    assert d.channels[:7] == ["root_0", "root_1", "root_2", "root_3", "root_4", "root_5",
                              "lowerback_0"]
    np.testing.assert_array_equal(y[0, :6],
                                  [4.40047, 17.8934, -21.0986, -0.943965, -8.37963, -7.42612])
    j = d.channels.index("lthumb_0")
    assert d.channels[j + 1] == "lthumb_1"
    np.testing.assert_array_equal(y[0, j:j + 2], [1.91219, 59.6009])  # lthumb, frame 1
    np.testing.assert_array_equal(y[-1, :6],
                                  [3.88699, 17.5779, 46.8227, -1.798, 1.00798, 0.660737])
    assert d.channels[-1] == "ltoes_0" and y[-1, -1] == -23.3886 and y[-2, -1] == -24.3226


def _asf_bone_dof_counts(text: str) -> list[tuple[str, int]]:
    """(bone, number of dof) in :bonedata order, read with plain regexes (test-only parser)."""
    bonedata = text.split(":bonedata")[1].split(":hierarchy")[0]
    out = []
    for block in re.findall(r"begin(.*?)\bend\b", bonedata, re.DOTALL):
        name = re.search(r"name\s+(\S+)", block).group(1)
        dof = re.search(r"dof\s+([^\r\n]+)", block)
        out.append((name, len(dof.group(1).split()) if dof else 0))
    return out


def _amc_first_frame_layout(text: str) -> list[tuple[str, int]]:
    """(bone, number of values) of frame 1, in file order (test-only parser)."""
    lines = [ln.strip() for ln in text.splitlines()]
    start = lines.index("1") + 1
    stop = lines.index("2")
    return [(ln.split()[0], len(ln.split()) - 1) for ln in lines[start:stop]]


def test_amc_matches_independent_cmu35walkjog_mat(shared_file):
    sio = pytest.importorskip("scipy.io")
    amc_path, asf_path = shared_file(f"{CMU}/35_01.amc"), shared_file(f"{CMU}/35.asf")
    mat = sio.loadmat(shared_file(f"{CMU}/cmu35WalkJog.mat"))
    seq1 = mat["Y"][mat["lbls"][:, 0] == 1]  # (90, 62), 35_01 at every 4th frame, ASF order

    layout = _amc_first_frame_layout(amc_path.read_text())
    offset, start = {}, 0
    for bone, n in layout:
        offset[bone] = (start, n)
        start += n
    order = ["root"] + [b for b, n in _asf_bone_dof_counts(asf_path.read_text()) if n > 0]
    perm = [offset[b][0] + k for b in order for k in range(offset[b][1])]
    assert sorted(perm) == list(range(62))

    y = load_amc(amc_path).sequences[0]
    assert seq1.shape == (90, 62)
    np.testing.assert_array_equal(y[::4][:, perm], seq1)
    # the ASF names follow the same permutation
    named = load_amc(amc_path, asf=asf_path).channels
    assert [named[j] for j in perm][6:10] == ["lfemur_rx", "lfemur_ry", "lfemur_rz", "ltibia_rx"]


def test_amc_bad_bones_and_numbering_gaps(tmp_path):
    good = "1\nroot 0 0 0 0 0 0\nlfemur 1 2 3\n2\nroot 1 1 1 1 1 1\nlfemur 4 5 6\n"
    p = tmp_path / "ok.amc"
    p.write_text(":FULLY-SPECIFIED\n:DEGREES\n" + good + "5\nroot 2 2 2 2 2 2\nlfemur 7 8 9\n")
    d = load_amc(p)
    assert [s.shape for s in d.sequences] == [(2, 9), (1, 9)]
    np.testing.assert_array_equal(d.frame_index[1], [4])
    bad = tmp_path / "bad.amc"
    bad.write_text(good + "3\nroot 2 2 2 2 2 2\n")
    with pytest.raises(ValueError, match="frame 3"):
        load_amc(bad)
    wrong = tmp_path / "wrong.amc"
    wrong.write_text("1\nroot 0 0 0 0 0 0\nlfemur 1 2\n")  # ASF says lfemur has 3 dof
    asf = tmp_path / "tiny.asf"
    asf.write_text(":root\n  order TX TY TZ RX RY RZ\n:bonedata\n  begin\n    name lfemur\n"
                   "    dof rx ry rz\n  end\n:hierarchy\n  begin\n    root lfemur\n  end\n")
    assert load_amc(p, asf=asf).channels[5:] == ["root_rz", "lfemur_rx", "lfemur_ry", "lfemur_rz"]
    with pytest.raises(ValueError, match="lfemur"):
        load_amc(wrong, asf=asf)


# ------------------------------------------------------------------------------------------
# bat CSV
# ------------------------------------------------------------------------------------------
def _genfromtxt_cols(path, markers):
    header = path.read_text().splitlines()[0].split(",")
    cols = [header.index(f"{m}_{ax}") for m in markers for ax in "XYZ"]
    return np.genfromtxt(path, delimiter=",", skip_header=1)[:, cols]


@pytest.mark.parametrize("trial", sorted(CYNOPTERUS_FRAMES))
def test_bat_split_matches_genfromtxt(trial, shared_file):
    path = shared_file(cyn(trial))
    raw = _genfromtxt_cols(path, CORE)
    assert raw.shape[0] == CYNOPTERUS_FRAMES[trial]
    d = load_bat_csv(path, markers=CORE, gaps="split")
    assert d.channels == [f"{m}_{ax}" for m in CORE for ax in "XYZ"]
    assert d.meta["n_file_frames"] == CYNOPTERUS_FRAMES[trial] and d.frame_rate is None
    complete = np.isfinite(raw).all(axis=1)
    covered = np.zeros(len(raw), bool)
    for seq, fi in zip(d.sequences, d.frame_index):
        assert len(seq) >= 20 and np.isfinite(seq).all()
        np.testing.assert_array_equal(np.diff(fi), 1)
        np.testing.assert_array_equal(seq, raw[fi])
        covered[fi] = True
    assert not (covered & ~complete).any()
    # every complete frame left out belongs to a complete run shorter than min_length=20
    for i in np.flatnonzero(complete & ~covered):
        a, b = i, i
        while a > 0 and complete[a - 1]:
            a -= 1
        while b + 1 < len(raw) and complete[b + 1]:
            b += 1
        assert b - a + 1 < 20


def test_bat_core_joints_of_trial_05_are_complete(shared_file):
    path = shared_file(cyn(5))
    d = load_motion(path, markers=CORE + ["mcp3R", "t3R"])
    assert len(d.sequences) == 1 and d.sequences[0].shape == (540, 15)
    np.testing.assert_array_equal(d.frame_index[0], np.arange(540))
    raw = _genfromtxt_cols(path, CORE)
    for frames in [(100, 200), slice(100, 200)]:
        part = load_bat_csv(path, markers=CORE, frames=frames)
        np.testing.assert_array_equal(part.frame_index[0], np.arange(100, 200))
        np.testing.assert_array_equal(part.sequences[0], raw[100:200])


def test_bat_gaps_raise_names_columns(shared_file):
    # elbR of trial 01 has 36 NaN frames (counted with genfromtxt)
    path = shared_file(cyn(1))
    assert np.isnan(_genfromtxt_cols(path, ["elbR"])).any(axis=1).sum() == 36
    with pytest.raises(ValueError, match=r"36 of 611 frames.*elbR_X \(36\).*gaps='split'"):
        load_bat_csv(path, markers=["elbR"])
    with pytest.raises(ValueError, match=r"available markers: .*shdR"):
        load_bat_csv(path, markers=["shdR", "nose"])


def _write_marker_csv(path, cols: dict[str, list]):
    names = list(cols)
    rows = zip(*cols.values())
    text = ",".join(names) + "\n"
    text += "\n".join(",".join("" if v is None else str(v) for v in r) for r in rows) + "\n"
    path.write_text(text)


def test_interpolate_fills_a_known_linear_gap(tmp_path):
    t = np.arange(60.0)
    ax, ay = list(2 * t + 1), list(-0.5 * t + 3)
    az = [7.0] * 60
    bx, by, bz = list(t**2 / 100), list(t**2 / 100), [1.0] * 60
    for i in range(10, 14):
        ax[i] = "NaN"       # 4-frame gap on a line: filled exactly
    ax[15] = "inf"          # inf counts as missing
    ay[20] = None           # empty field counts as missing
    for i in range(30, 33):
        by[i] = "NaN"       # 3-frame gap on a parabola: filled with the chord
    for i in range(40, 52):
        bx[i] = "NaN"       # 12 frames > max_gap: stays, data split there
    az[0] = az[1] = "NaN"   # leading gap: never extrapolated
    path = tmp_path / "synthetic_markers.csv"
    _write_marker_csv(path, {"a_X": ax, "a_Y": ay, "a_Z": az, "b_X": bx, "b_Y": by, "b_Z": bz})

    d = load_motion(path, gaps="interpolate", max_gap=10, min_length=5)
    assert d.meta["markers"] == ["a", "b"]
    assert [list(f[[0, -1]]) for f in d.frame_index] == [[2, 39], [52, 59]]
    first = d.sequences[0]                      # rows 2..39
    np.testing.assert_allclose(first[:, 0], 2 * t[2:40] + 1, rtol=0, atol=1e-12)
    np.testing.assert_allclose(first[:, 1], -0.5 * t[2:40] + 3, rtol=0, atol=1e-12)
    chord = 29**2 / 100 + (33**2 - 29**2) / 100 * (t[30:33] - 29) / 4
    np.testing.assert_allclose(first[28:31, 4], chord, rtol=0, atol=1e-12)
    assert d.meta["n_interpolated"] == 4 + 1 + 1 + 3

    # with max_gap=3 the 4-frame gap is not filled, so the data is cut there too
    d3 = load_bat_csv(path, gaps="interpolate", max_gap=3, min_length=5)
    assert [list(f[[0, -1]]) for f in d3.frame_index] == [[2, 9], [14, 39], [52, 59]]
    ds = load_bat_csv(path, gaps="split", min_length=5)
    assert all(np.isfinite(s).all() for s in ds.sequences)
    assert [list(f[[0, -1]]) for f in ds.frame_index] == [[2, 9], [21, 29], [33, 39], [52, 59]]
    assert (16, 20) in ds.meta["dropped_runs"]  # rows 16..19: shorter than 5
    with pytest.raises(ValueError, match="min_length=100"):
        load_bat_csv(path, gaps="split", min_length=100)


# ------------------------------------------------------------------------------------------
# plain CSV, numpy arrays, dispatch, bad inputs
# ------------------------------------------------------------------------------------------
def test_plain_csv_with_and_without_header(tmp_path):
    y = np.arange(12.0).reshape(4, 3)
    with_header = tmp_path / "h.csv"
    with_header.write_text("time,x,y\n" + "\n".join(",".join(map(str, r)) for r in y) + "\n")
    d = load_motion(with_header, min_length=1)
    assert d.channels == ["time", "x", "y"] and "markers" not in d.meta
    np.testing.assert_array_equal(d.sequences[0], y)
    np.testing.assert_array_equal(load_csv(with_header, columns=["y", 0]).sequences[0],
                                  y[:, [2, 0]])
    with pytest.raises(ValueError, match="unknown column 'z'"):
        load_csv(with_header, columns=["z"])
    bare = tmp_path / "n.csv"
    bare.write_text("\n".join(",".join(map(str, r)) for r in y) + "\n")
    d = load_csv(bare)
    assert d.channels == ["c0", "c1", "c2"] and d.n_frames == 4
    np.testing.assert_array_equal(d.sequences[0], y)


def test_arrays_npy_npz_and_inf(tmp_path):
    y = np.random.default_rng(0).normal(size=(30, 4))
    np.save(tmp_path / "y.npy", y)
    np.testing.assert_array_equal(load_motion(tmp_path / "y.npy").sequences[0], y)
    np.savez(tmp_path / "one.npz", data=y)
    np.testing.assert_array_equal(load_array(tmp_path / "one.npz").sequences[0], y)
    np.savez(tmp_path / "two.npz", Y=y, X=y[:, :2])
    assert load_array(tmp_path / "two.npz").dim == 4
    assert load_array(tmp_path / "two.npz", key="X").dim == 2
    np.savez(tmp_path / "ambiguous.npz", A=y, B=y)
    with pytest.raises(ValueError, match="key="):
        load_array(tmp_path / "ambiguous.npz")
    with pytest.raises(ValueError, match="no array 'Z'"):
        load_array(tmp_path / "two.npz", key="Z")
    y_inf = y.copy()
    y_inf[12, 1] = np.inf
    np.save(tmp_path / "inf.npy", y_inf)
    with pytest.raises(ValueError, match=r"1 of 30 frames.*c1 \(1\)"):
        load_motion(tmp_path / "inf.npy")
    d = load_motion(tmp_path / "inf.npy", gaps="split", min_length=5)
    assert [list(f[[0, -1]]) for f in d.frame_index] == [[0, 11], [13, 29]]


def test_npz_with_several_arrays_picks_Y(shared_file):
    # PROVENANCE: example_model.npz holds Y (130 x 50) next to X, theta, ... (11 arrays)
    d = load_motion(shared_file("wang_gpdm_reference/example_model.npz"))
    assert d.sequences[0].shape == (130, 50) and d.meta["key"] == "Y"


def test_bad_inputs(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere.amc"):
        load_motion(tmp_path / "nowhere.amc")
    with pytest.raises(FileNotFoundError, match="nowhere.csv"):
        load_bat_csv(tmp_path / "nowhere.csv")
    (tmp_path / "motion.xyz").write_text("1 2 3\n")
    with pytest.raises(ValueError, match="unknown motion file extension '.xyz'"):
        load_motion(tmp_path / "motion.xyz")
    np.save(tmp_path / "flat.npy", np.arange(5.0))
    with pytest.raises(ValueError, match=r"shape \(5,\)"):
        load_motion(tmp_path / "flat.npy")
    np.save(tmp_path / "empty.npy", np.zeros((0, 3)))
    with pytest.raises(ValueError, match=r"shape \(0, 3\)"):
        load_motion(tmp_path / "empty.npy")
    np.save(tmp_path / "ok.npy", np.zeros((4, 3)))
    with pytest.raises(ValueError, match="gaps must be one of"):
        load_motion(tmp_path / "ok.npy", gaps="drop")
    with pytest.raises(ValueError, match="selects no frames"):
        load_motion(tmp_path / "ok.npy", frames=(10, 20))
    (tmp_path / "plain.csv").write_text("x,y\n1,2\n")
    with pytest.raises(ValueError, match="not a bat marker CSV"):
        load_bat_csv(tmp_path / "plain.csv")
    (tmp_path / "ragged.csv").write_text("1,2\n3\n")
    with pytest.raises(ValueError, match="line 2 has 1 fields"):
        load_csv(tmp_path / "ragged.csv")


# ------------------------------------------------------------------------------------------
# synthetic bat flight
# ------------------------------------------------------------------------------------------
def _dominant_period(x: np.ndarray) -> float:
    x = x - x.mean()
    spec = np.abs(np.fft.rfft(x * np.hanning(len(x))))
    freqs = np.fft.rfftfreq(len(x))  # cycles per frame
    return 1.0 / freqs[1 + np.argmax(spec[1:])]


def test_synthetic_is_deterministic_and_finite():
    a, b = synthetic_bat_flight(seed=3), synthetic_bat_flight(seed=3)
    np.testing.assert_array_equal(a.sequences[0], b.sequences[0])
    assert not np.array_equal(a.sequences[0], synthetic_bat_flight(seed=4).sequences[0])
    y = a.sequences[0]
    assert y.shape[0] == 400 and 14 <= y.shape[1] <= 18 and len(set(a.channels)) == y.shape[1]
    assert np.isfinite(y).all() and a.source == "synthetic:bat" and a.frame_rate == 120.0
    assert np.abs(y).max() < 180  # degrees
    assert a.meta["body_speed"].shape == (400,) and np.isfinite(a.meta["body_speed"]).all()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_synthetic_phases_period_and_amplitude(seed):
    d = synthetic_bat_flight(seed=seed)
    y, phase = d.sequences[0], np.asarray(d.meta["phase"])
    assert set(phase) == {"accelerating", "coasting"}
    first_coast = int(np.argmax(phase == "coasting"))
    assert first_coast > 0 and (phase[:first_coast] == "accelerating").all()
    assert (phase[first_coast:] == "coasting").all()
    elev = y[:, d.channels.index("shoulder_elevation")]
    assert 10 <= _dominant_period(elev) <= 15
    acc, coast = elev[:first_coast], elev[first_coast:]
    assert 10 <= _dominant_period(acc) <= 15 and 10 <= _dominant_period(coast) <= 15
    # upward mean-crossings: more beats per frame while accelerating
    def beats_per_frame(x):
        s = np.sign(x - x.mean())
        return np.sum((s[:-1] < 0) & (s[1:] > 0)) / len(x)
    assert beats_per_frame(acc[: len(acc) // 2]) > beats_per_frame(coast[len(coast) // 2:])
    assert acc[: len(acc) // 2].std() > 1.3 * coast[len(coast) // 2:].std()
    speed = d.meta["body_speed"]
    assert speed[first_coast] > speed[0] and speed[first_coast] > speed[-1]


def test_synthetic_smooth_and_low_dimensional():
    clean = synthetic_bat_flight(noise=0.0).sequences[0]
    noisy = synthetic_bat_flight(noise=0.5).sequences[0]
    assert abs((noisy - clean).std() - 0.5) < 0.05
    step = np.abs(np.diff(clean, axis=0))
    tc = int(np.argmax(synthetic_bat_flight().meta["phase"] == "coasting"))
    assert step[tc - 5: tc + 5].max() <= step[:tc].max()  # no jump at the change of phase
    centred = clean - clean.mean(axis=0)
    var = np.linalg.svd(centred, compute_uv=False) ** 2
    assert var[:3].sum() / var.sum() > 0.9  # a 3-D latent space can hold it
    with pytest.raises(ValueError, match="n_frames"):
        synthetic_bat_flight(n_frames=1)
    with pytest.raises(ValueError, match="noise"):
        synthetic_bat_flight(noise=-1)
