"""``dds train --unpaired`` on the real Kinect frame: its floor's noise fitted without pairs, against the paired fit.

The real set is NYU Depth V2's raw frame, its floor rows (``studies.real_frame.make_floor_capture``) and the columns
COLUMNS (outside them the raw frame has no depth: its left and right borders), so that every hole in it is the
device's. The paper preset (NYU's intrinsics, the same crop) is fitted two ways, sigma_n alone:

- **paired:** ``dds train`` on that capture folder (the real depth and the floor plane it shows, pixel for pixel);
- **unpaired:** ``dds train --unpaired`` with the real frame's depth PNG as the only real data and the floor plane as
  the only scene (its views: the frame's pose), i.e. the fit never compares a pixel with its twin.

Then FRAMES simulations of the floor with each sensor (the nominal, the paired fit, the unpaired fit), and per 0.5 m
band of depth the local noise ``dds realism`` measures (the median over 32 px patches of the MAD of the patch's plane
residual) beside the real floor's, and ``dds realism``'s accuracy of each set against the real frame.

    python examples/unpaired_nyu.py --out out/unpaired_nyu [--steps 300] [--seed 0]

It writes the capture folder, both fits and the sets under OUT and prints the table (markdown).
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np
import torch
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dds_model import resources  # noqa: E402
from dds_model.cli import main as dds  # noqa: E402
from dds_model.config import load_sensor, save_sensor  # noqa: E402
from dds_model.data.io import read_capture  # noqa: E402
from dds_model.sim.pipeline import DDSPipeline  # noqa: E402
from dds_model.sim.scene import MitsubaScene  # noqa: E402
from dds_model.studies.real_frame import make_floor_capture  # noqa: E402
from dds_model.studies.realism import RealismOptions, realism  # noqa: E402

COLUMNS = (64, 608)  # the raw frame's floor rows have depth in 99 % of these columns, 21 .. 33 % outside them
FRAMES = 8
PRESETS = ROOT / "configs" / "sensors"


def cropped_capture(src: Path, dst: Path) -> Path:
    """``src`` (a capture folder) with only COLUMNS of its depth and its sensor's image (cx moved, rays unchanged)."""
    shutil.copytree(src, dst)
    a, b = COLUMNS
    for sub in ("depth", "gt_depth", "ir"):
        for png in (dst / sub).glob("*.png") if (dst / sub).is_dir() else ():
            img = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
            assert cv2.imwrite(str(png), np.ascontiguousarray(img[:, a:b]))
    s = load_sensor(dst / "sensor.yaml")
    save_sensor(s.replace(width_px=b - a, cx_px=s.cx_px - a), dst / "sensor.yaml")
    return dst


def simulate_set(sensor, cap, folder: Path, seed: int) -> Path:
    """FRAMES simulations of the capture's scene from its pose, as depth PNGs (uint16 mm) in ``folder``."""
    folder.mkdir(parents=True)
    pipe = DDSPipeline(sensor).eval()
    scene = MitsubaScene(cap.scene)
    frame = cap.frames[0]
    rot, trans = torch.from_numpy(frame.rotation).float(), torch.from_numpy(frame.translation).float()
    for k in range(FRAMES):
        with torch.no_grad():
            r = pipe(scene, rot, trans, generator=torch.Generator().manual_seed(1000 * seed + k))
        z_mm = np.where(r.valid[0, 0].numpy(), np.rint(r.depth[0, 0].numpy() * 1000.0), 0).astype(np.uint16)
        assert cv2.imwrite(str(folder / f"{k:06d}.png"), z_mm)
    return folder


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="out/unpaired_nyu")
    p.add_argument("--steps", type=int, default=300, help="steps of the unpaired fit (default 300)")
    p.add_argument("--seed", type=int, default=0, help="seed of both fits and of the simulations (default 0)")
    p.add_argument("--preset", default="kinect_v1", help="the preset fitted (default kinect_v1)")
    args = p.parse_args(argv)
    out = Path(args.out)
    shutil.rmtree(out, ignore_errors=True)
    full = make_floor_capture(out / "floor_full", resources.path(resources.NYU_FRAME), PRESETS / f"{args.preset}.yaml")
    cap_dir = cropped_capture(full, out / "floor")
    cap = read_capture(cap_dir)
    (out / "scenes").mkdir()
    shutil.copy(cap_dir / "scene.yaml", out / "scenes" / "floor.yaml")
    views = out / "views.yaml"
    views.write_text(yaml.safe_dump({"sampler": "poses", "poses_file": str((cap_dir / "frames.csv").resolve())}))
    sensor_file, seed = str(cap_dir / "sensor.yaml"), str(args.seed)
    assert dds(["train", str(cap_dir), "--sensor", sensor_file, "--params", "sigma_n", "--heldout-every", "0",
                "--out", str(out / "paired.pt"), "--seed", seed]) == 0  # fmt: skip
    assert dds(["train", "--unpaired", str(cap_dir / "depth"), "--scenes", str(out / "scenes"), "--views", "1",
                "--views-config", str(views), "--sensor", sensor_file, "--params", "sigma_n",
                "--out", str(out / "unpaired.pt"), "--steps", str(args.steps), "--seed", seed]) == 0  # fmt: skip
    sensors = {"nominal": load_sensor(sensor_file), "paired": load_sensor(out / "paired.sensor.yaml"),
               "unpaired": load_sensor(out / "unpaired.sensor.yaml")}  # fmt: skip
    results = {}
    for name, sensor in sensors.items():
        sim = simulate_set(sensor, cap, out / f"sim_{name}", args.seed)
        results[name] = realism(RealismOptions(real=cap_dir / "depth", sim=sim, out=out / f"realism_{name}"))
    real_bands = results["nominal"]["statistics"]["real"]["bands"]

    def noise(name: str, band) -> float | None:
        rows = results[name]["statistics"]["sim"]["bands"]
        return next((b["local_noise_mm"] for b in rows if b["band_m"] == band), None)

    bands = " | ".join(f"{b['band_m'][0]:.1f} .. {b['band_m'][1]:.1f} m" for b in real_bands)
    print(f"| {args.preset} | sigma_n | dds realism | {bands} |")
    print("|---|---:|---:|" + "---:|" * len(real_bands))
    print("| real floor | | | " + " | ".join(f"{b['local_noise_mm']:.2f} mm" for b in real_bands) + " |")
    for name, sensor in sensors.items():
        cells = []
        for b in real_bands:
            v, ref = noise(name, b["band_m"]), noise("paired", b["band_m"])
            ratio = f" (x{v / ref:.2f} paired)" if name == "unpaired" and v and ref else ""
            cells.append("-" if v is None else f"{v:.2f} mm{ratio}")
        r = results[name]
        print(f"| {name} | {sensor.noise.sigma_n:.4g} | {r['accuracy']:.3f} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
