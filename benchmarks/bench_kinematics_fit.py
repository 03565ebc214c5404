"""Right-wing joint-angle fits of the real Cynopterus trials (AEML data, cm): per trial the
frames, seconds and median / 95th-percentile marker residuals (targets 0.3 / 0.8 cm), and the
500-frame fit time (target <= 10 s on a 2-core machine), through the same ``fit_trial`` as the
``torch-gpdm kinematics fit`` command (median lengths, bundle-adjusted twists and offsets);
and, per trial, a held-out check: constants calibrated on the first half, angles fitted on the
second half with them fixed."""

from __future__ import annotations

import argparse
import time

from capture.files import read_markers_csv
from kinematics.skeletons import bat_wing
from kinematics.trial import fit_trial

from _common import SHARED_DATA, emit, require

DATA = SHARED_DATA / "bat_brown_aeml_kinematics"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--trials", nargs="+", default=["01", "02", "03", "04", "05", "06"])
    parser.add_argument("--calibration", default="constants", choices=("none", "lengths", "constants"))
    parser.add_argument("--frames", type=int, default=500, help="length of the timed fit (from trial 05)")
    args = parser.parse_args()
    require(DATA)
    for trial in args.trials:
        trajectory = read_markers_csv(require(DATA / f"BatData_Riskin_Cynopterus_{trial}.csv"))
        started = time.perf_counter()
        report = fit_trial(bat_wing("R"), trajectory, calibration=args.calibration).report()
        emit("kinematics_fit_right_wing", trial=f"Cynopterus_{trial}", frames=report["frames"],
             frames_fitted=report["frames_fitted"], markers=len(report["markers_used"]),
             median_residual_cm=report["median_residual"], p95_residual_cm=report["p95_residual"],
             max_residual_cm=report["max_residual"], seconds=time.perf_counter() - started,
             calibration=args.calibration, target_median_cm=0.3, target_p95_cm=0.8)
        # held out: calibrate on the first half, fit the second half with those constants fixed
        half = trajectory.n_frames // 2
        calibrated = fit_trial(bat_wing("R"), trajectory.rows(0, half), calibration=args.calibration).tree
        held = fit_trial(calibrated, trajectory.rows(half, None), calibration="none").report()
        emit("kinematics_fit_right_wing_held_out", trial=f"Cynopterus_{trial}", frames=held["frames"],
             median_residual_cm=held["median_residual"], p95_residual_cm=held["p95_residual"],
             calibrated_on="first half", calibration=args.calibration)
    trajectory = read_markers_csv(require(DATA / "BatData_Riskin_Cynopterus_05.csv")).rows(0, args.frames)
    started = time.perf_counter()
    report = fit_trial(bat_wing("R"), trajectory, calibration=args.calibration).report()
    emit("kinematics_fit_500_frames", trial="Cynopterus_05", frames=report["frames"],
         seconds=time.perf_counter() - started, target_seconds=10.0, median_residual_cm=report["median_residual"],
         p95_residual_cm=report["p95_residual"], calibration=args.calibration)


if __name__ == "__main__":
    main()
