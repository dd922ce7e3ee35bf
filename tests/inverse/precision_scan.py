"""pose-for-precision against a scan over tilts: the task from 40 deg (the default 60 steps), then the L1 of the wall
tilted by 0 .. 40 deg every 2 deg on the same noise draws (seed 0 and 1), at 160 x 120.

``python -m tests.inverse.precision_scan kinect_v1`` (or ``kinect_v1_paper``) prints one JSON line: the scan (mm),
its lowest value and tilt, the final L1 and facing angle, and their ratio (the criterion: at most 1.05). Slow (the
60 steps and 21 tilts of the full simulation): a script, not a test.
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

import torch
import yaml

from dds_model.config import load_sensor, save_sensor
from dds_model.config.rescale import scaled_sensor
from dds_model.inverse.optimize import _frozen_pipeline, _motion, load_problem, precision_loss, run_optimize
from dds_model.sim.scene import MitsubaScene

START_DEG = 40.0
TILTS_DEG = range(0, 41, 2)


def main(preset: str) -> dict:
    root = Path(__file__).resolve().parents[2]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        save_sensor(scaled_sensor(load_sensor(root / "configs" / "sensors" / f"{preset}.yaml"), 4, scale_lattice=True),
                    tmp / "sensor.yaml")  # fmt: skip
        wall = {"name": "wall", "primitive": "plane", "size": [20.0, 20.0],
                "pose": {"translation": [0.0, 0.0, 1.5], "rotation_rpy_deg": [0.0, START_DEG, 0.0]}}  # fmt: skip
        (tmp / "plane.yaml").write_text(yaml.safe_dump({"objects": [wall]}))
        problem = load_problem("pose-for-precision", tmp / "sensor.yaml", tmp / "plane.yaml")
        result = run_optimize(problem, "pose-for-precision", tmp / "out")
        pipe, ms = _frozen_pipeline(problem.sensor), MitsubaScene(problem.scene)
        scan = {}
        with torch.no_grad():
            for tilt in TILTS_DEG:
                motion = _motion(ms.num_objects, 0, torch.tensor([0.0, tilt - START_DEG, 0.0]))
                scan[tilt] = float(precision_loss(pipe, ms, problem, motion, 0)[0]) * 1000.0
    lowest = min(scan, key=scan.get)
    return {"preset": preset, "scan_mm": scan, "lowest_mm": scan[lowest], "lowest_tilt_deg": lowest,
            "final_mm": result["loss_after"] * 1000.0, "facing_after_deg": result["facing_angle_after_deg"],
            "ratio": result["loss_after"] * 1000.0 / scan[lowest]}  # fmt: skip


if __name__ == "__main__":
    print(json.dumps(main(sys.argv[1] if len(sys.argv) > 1 else "kinect_v1")))
