"""The pipeline end to end: markers -> joint angles -> GPDM -> flight phases (Fig. 4), twice.

Runs on a real AEML Cynopterus trial when ``../shared/data`` holds it (or a marker CSV given as
the first argument), else on the built-in synthetic flight. The second run finds every stage
cached; the report says how long each stage took and how the phases sit on the manifold.

    python examples/pipeline_demo.py [MARKERS.csv] [--quick]
"""

import json
import os
import sys
import tempfile
import time
from pathlib import Path

from torch_gpdm.app.pipeline.stages import PipelineOptions, run_pipeline

TRIAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "bat_brown_aeml_kinematics" / \
    "BatData_Riskin_Cynopterus_01.csv"


def main() -> None:
    args = [a for a in sys.argv[1:] if a != "--quick"]
    quick = "--quick" in sys.argv or bool(os.environ.get("CI"))
    source = args[0] if args else (TRIAL if TRIAL.is_file() else "synthetic")
    # the AEML trials are recorded at about 1 kHz; every 8th frame is about the paper's camera rate
    is_csv = source != "synthetic"
    options = PipelineOptions(quick=quick, every=8 if is_csv else 1, frame_rate=1000.0 if is_csv else None)
    out = Path(tempfile.mkdtemp(prefix="pipeline_demo_"))
    for attempt in ("first run", "rerun"):
        started = time.perf_counter()
        report = run_pipeline(source, out, options)
        stages = {name: (s["status"], round(s["seconds"], 3)) for name, s in report["stages"].items()}
        print(json.dumps({"run": attempt, "seconds": round(time.perf_counter() - started, 3), "stages": stages}))
    phases = report["stages"]["phases"]
    manifold = phases["manifold"]
    print(json.dumps({"source": str(source), "change_points": phases["change_points"],
                      "phase_frames": phases["frames"], "centroid_distance": manifold["centroid_distance"],
                      "separation": manifold["separation"],
                      "bhattacharyya_coefficient": manifold["bhattacharyya_coefficient"],
                      "spread": {k: v["spread"] for k, v in manifold["phases"].items()}, "out": str(out)}))


if __name__ == "__main__":
    main()
