"""``dds realism`` on the real Kinect frame: how far each preset's simulation of its floor is from the real floor.

The real set is NYU Depth V2's raw frame, its floor rows (``studies.real_frame.make_floor_capture``: the rows below
the last one that is mostly not floor, every pixel off the floor plane set to 0). The simulated set is each
preset's simulation of that floor plane (NYU's intrinsics, the same rows), FRAMES draws, with the real frame's
off-floor pixels set to 0 too, so the mask's holes are the same in both sets and only the sensor's own differ.

    python examples/realism_nyu.py --out out/realism_nyu

First the real frame's left half against its right half (one device against itself, seeds 0, 1, 2), then each preset
with nothing and with BORDER_PX cropped off every side of both sets. It writes the depth PNGs and ``dds realism``'s
reports under OUT and prints a line per comparison. A single real frame: the score trains on alternate stripes of
its columns and is scored on the others.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dds_model import resources  # noqa: E402
from dds_model.config import load_sensor  # noqa: E402
from dds_model.data.io import read_capture  # noqa: E402
from dds_model.sim.pipeline import DDSPipeline  # noqa: E402
from dds_model.sim.scene import MitsubaScene  # noqa: E402
from dds_model.studies.real_frame import make_floor_capture  # noqa: E402
from dds_model.studies.realism import RealismOptions, realism  # noqa: E402

FRAMES = 8
PRESETS = ("kinect_v1", "kinect_v1_paper")
HALVES_SEEDS = (0, 1, 2)
BORDER_PX = 10  # the second comparison crops this off every side: the simulation has no depth at the image border


def write_set(folder: Path, images: list[np.ndarray], border: int) -> Path:
    """The depth PNGs of ``images`` (uint16 mm) in ``folder``/depth, ``border`` px cropped off every side."""
    (folder / "depth").mkdir(parents=True)
    for k, img in enumerate(images):
        crop = img[border : img.shape[0] - border, border : img.shape[1] - border]
        assert cv2.imwrite(str(folder / "depth" / f"{k:06d}.png"), crop)
    return folder


def line(name: str, result: dict) -> str:
    real_s, sim_s = result["statistics"]["real"], result["statistics"]["sim"]
    noise = ", ".join(f"{b['band_m'][0]:.1f}: {b['local_noise_mm']} / "
                      f"{next((c['local_noise_mm'] for c in sim_s['bands'] if c['band_m'] == b['band_m']), None)}"
                      for b in real_s["bands"])  # fmt: skip
    return (f"{name}: accuracy {result['accuracy']:.3f} (95 % {result['interval'][0]:.3f} .. "
            f"{result['interval'][1]:.3f}, {result['patches']['test']} held-out patches); holes real "
            f"{real_s['holes']:.3f} sim {sim_s['holes']:.3f}; local noise per band (real / sim, mm): "
            f"{noise}")  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="out/realism_nyu")
    p.add_argument("--presets", default=",".join(PRESETS))
    args = p.parse_args(argv)
    out = Path(args.out)
    shutil.rmtree(out, ignore_errors=True)
    frame = resources.path(resources.NYU_FRAME)
    cap_dir = make_floor_capture(out / "capture", frame, ROOT / "configs" / "sensors" / "kinect_v1_paper.yaml")
    cap = read_capture(cap_dir)
    real = cv2.imread(str(cap_dir / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED)
    half = real.shape[1] // 2
    left, right = write_set(out / "left", [real[:, :half]], 0), write_set(out / "right", [real[:, half:]], 0)
    for seed in HALVES_SEEDS:  # one device against itself: the real frame's two halves
        print(line(f"the real frame's halves, seed {seed}",
                   realism(RealismOptions(real=left, sim=right, out=out / f"halves_{seed}", seed=seed))))  # fmt: skip
    off_floor = real == 0
    reals = {border: write_set(out / f"real_border{border}", [real], border) for border in (0, BORDER_PX)}
    for preset in args.presets.split(","):
        model = load_sensor(ROOT / "configs" / "sensors" / f"{preset}.yaml")
        s = cap.sensor
        sensor = model.replace(width_px=s.width_px, height_px=s.height_px, fx_px=s.fx_px, fy_px=s.fy_px,
                               cx_px=s.cx_px, cy_px=s.cy_px)  # fmt: skip
        pipe = DDSPipeline(sensor).eval()
        scene = MitsubaScene(cap.scene)
        sims = []
        for k in range(FRAMES):
            with torch.no_grad():
                r = pipe(scene, torch.eye(3), torch.zeros(3), generator=torch.Generator().manual_seed(k))
            z_mm = np.where(r.valid[0, 0].numpy() & ~off_floor, np.rint(r.depth[0, 0].numpy() * 1000.0), 0)
            sims.append(z_mm.astype(np.uint16))
        for border in (0, BORDER_PX):
            tag = f"{preset}_border{border}"
            result = realism(RealismOptions(real=reals[border], sim=write_set(out / f"sim_{tag}", sims, border),
                                            out=out / tag))  # fmt: skip
            print(line(f"{preset}, {border} px cropped off every side", result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
