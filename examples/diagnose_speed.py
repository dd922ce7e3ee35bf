"""How long ``dds diagnose`` takes on a real-size capture: 640 x 480, 8 frames, an effect applied with numpy.

    OMP_NUM_THREADS=2 .venv/bin/python examples/diagnose_speed.py [--scale 1] [--frames 8] [--effect E] [--out D]
        [--sensor S]

Uses ``--sensor`` (default the paper's Kinect V1, configs/sensors/kinect_v1_paper.yaml) at 1/scale resolution and
the room of the diagnosis scenarios, with a hidden effect applied by numpy to the depth PNGs
(``dds_model.studies.diagnose_speed``). Prints the simulation time, the diagnosis time, the cause and its
parameters, the torch thread count (the target is on 2 cores) and the load average before and after (the machine is
shared). ``--nuisance`` adds the nuisance fit. A benchmark, not a test: the time depends on the machine and on what
else runs on it.

Measured (the shared 2-core machine, OMP_NUM_THREADS=2, 640 x 480, 8 frames, no nuisance), under load 1.7 .. 3.5:
the lattice 79 s, the time ramp 173 s, the radial field 275 s; with the machine nearly idle (load 0.3 .. 1.6): 43 s,
53 s, 53 s. The same answers both times, each right: steps 8, offset 0.0497 px; 0.0201 / min; corner knots 1.018,
centre 0.999 (of 1.02 / 1.0).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dds_model import resources
from dds_model.studies.diagnose_speed import SPEED_HIDDEN, diagnose_speed

ROOT = Path(__file__).resolve().parents[1]
PRESET = resources.sensor_preset("kinect_v1_paper")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scale", type=int, default=1, help="1/scale of the 640 x 480 sensor (default 1)")
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--effect", choices=sorted(SPEED_HIDDEN), default="depth_scale", help="the hidden effect")
    ap.add_argument("--out", default=str(ROOT / "out" / "diagnose_speed"))
    ap.add_argument("--nuisance", action="store_true", help="fit the IR noise level first")
    ap.add_argument("--sensor", default=str(PRESET), help="the sensor file (default: the paper's Kinect V1)")
    args = ap.parse_args(argv)
    print(diagnose_speed(Path(args.out), Path(args.sensor), args.scale, args.frames, args.effect, args.nuisance))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
