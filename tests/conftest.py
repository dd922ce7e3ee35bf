"""Shared fixtures. Real data is read from the package's own copy (``dds_model.resources``, docs/data.md)."""

from __future__ import annotations

import socket
from pathlib import Path

import pytest
import torch
import yaml

from dds_model import resources
from dds_model.config import load_sensor, parse_scene
from dds_model.config.rescale import scaled_sensor

ROOT = Path(__file__).resolve().parents[1]
NYU_FRAME = resources.path(resources.NYU_FRAME)  # the real Kinect frame (dds_model.data.nyu_frame)
LATTICE_FILE = resources.path(resources.LATTICE_FILE)  # the real Kinect's depth values
REAL_PATTERN = resources.path(resources.KINECT_PATTERN)
MIDDLEBURY = resources.path(resources.MIDDLEBURY)  # the four stereo pairs with ground truth
KINECT = ROOT / "configs" / "sensors" / "kinect_v1.yaml"
KINECT_PAPER = ROOT / "configs" / "sensors" / "kinect_v1_paper.yaml"  # the paper's A.3 values, no device effects
PRO2 = ROOT / "configs" / "sensors" / "matterport_pro2.yaml"


# Tests that time what they check (frame rates, gaps, timeouts of a node, a subscriber, a Ray cluster) or that own a
# network transport or a fixed port: `make test` runs them alone, with torch's default threads, after the others ran
# on two workers of one thread each (pytest-xdist, OMP_NUM_THREADS=1: two workers of two threads each on 2 cores
# spent the serial suite's whole CPU time on a fifth of the tests). The marker follows the path.
SERIAL_PATHS = ("tests/node/", "tests/dataset/", "tests/test_robust.py", "tests/test_robust_dds.py",
                "tests/test_robust_errors.py", "tests/test_robust_ray.py", "tests/export/test_chain.py")  # fmt: skip
# tests/test_readme.py marks its own: the examples that start a node or a Ray cluster.


def pytest_collection_modifyitems(config, items):
    for item in items:
        if Path(item.path).resolve().relative_to(ROOT).as_posix().startswith(SERIAL_PATHS):
            item.add_marker(pytest.mark.serial)


@pytest.fixture(scope="session")
def kinect():
    return load_sensor(KINECT)


@pytest.fixture(scope="session")
def small_sensor(tmp_path_factory):
    """A sensor file: the Kinect preset at 160 x 120, for CLI tests that run commands on it quickly."""
    import yaml

    data = yaml.safe_load(KINECT.read_text())
    data["image"] = {"width_px": 160, "height_px": 120}
    data["intrinsics"] = {"fx_px": 143.1, "fy_px": 143.1, "cx_px": 79.5, "cy_px": 59.5}
    data["pattern"]["focal_px"] = 115.0
    path = tmp_path_factory.mktemp("sensor") / "small.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.fixture(scope="session")
def kinect_paper():
    """The paper's Kinect (A.3): for tests of mechanisms (fitting, kernels) that the device's noise would only blur."""
    return load_sensor(KINECT_PAPER)


@pytest.fixture(scope="session")
def kinect_real_pattern(kinect):
    assert REAL_PATTERN.is_file(), f"real pattern missing: {REAL_PATTERN}"
    return kinect.replace(pattern=kinect.pattern.__class__(source="image", path=str(REAL_PATTERN), focal_px=460.0))


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now (the OS's pick)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def small_kinect(cfg, scale: int = 4, **changes):
    """The Kinect preset at 1/scale resolution (same fields of view; f and disparities scale by 1/scale; a disparity
    lattice keeps its depth values: scale times the steps per pixel, its offset / scale)."""
    return scaled_sensor(cfg, scale, scale_lattice=True, **changes)


def crop(cfg, width: int = 224, height: int = 168):
    """The central width x height pixels of the sensor, the same rays (only the principal point moves)."""
    return cfg.replace(
        width_px=width,
        height_px=height,
        cx_px=cfg.cx_px - (cfg.width_px - width) / 2,
        cy_px=cfg.cy_px - (cfg.height_px - height) / 2,
    )


def wall_scene(z: float, rpy=(0.0, 0.0, 0.0), size=(20.0, 20.0)):
    return parse_scene(
        {"objects": [{"name": "wall", "primitive": "plane", "size": list(size),
                      "pose": {"translation": [0.0, 0.0, z], "rotation_rpy_deg": list(rpy)}}]},
        "test-wall",
    )  # fmt: skip


def box_scene(z_wall: float = 1.5, z_front: float = 1.0, half: float = 0.15, depth: float = 0.1):
    """A box (front face at z_front, 2*half wide) centred on the optical axis in front of a wall."""
    return parse_scene(
        {"objects": [
            {"name": "wall", "primitive": "plane", "size": [20.0, 20.0], "pose": {"translation": [0.0, 0.0, z_wall]}},
            {"name": "box", "primitive": "box", "size": [2 * half, 2 * half, depth],
             "pose": {"translation": [0.0, 0.0, z_front + depth / 2]}},
        ]},
        "test-box",
    )  # fmt: skip


@pytest.fixture
def eye():
    return torch.eye(3), torch.zeros(3)


def write_small_kinect(folder) -> Path:
    """The Kinect preset at 80 x 60 (focal and the pattern's focal scaled) written to FOLDER/s80.yaml: the dataset
    tests' cheap sensor. Returns the file."""
    data = yaml.safe_load(KINECT.read_text())
    data["image"] = {"width_px": 80, "height_px": 60}
    data["intrinsics"] = {"fx_px": 71.55, "fy_px": 71.55, "cx_px": 39.5, "cy_px": 29.5}
    data["pattern"]["focal_px"] = 57.5
    path = Path(folder) / "s80.yaml"
    path.write_text(yaml.safe_dump(data))
    return path
