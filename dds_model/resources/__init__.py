"""The real data and the presets that ship inside the package (docs/data.md), read via ``importlib.resources``.

One folder per data set, each with a ``NOTICE.md`` (what it is, origin, licence, citation) and, where its licence asks
for it, the licence text that travels with the files:

- ``kinect_pattern/``: the real Kinect V1 projector pattern (BSD 3-clause, ``LICENSE-KinectSimulator.txt``);
- ``kinect_depth_levels/``: the depth values a real Kinect V1 emits (MIT);
- ``real_kinect_frames/``: one real raw Kinect V1 frame of NYU Depth V2 (MIT repository; cite the dataset);
- ``middlebury/``: four Middlebury stereo pairs with ground truth (cite Scharstein and Szeliski);
- ``configs/``: the sensor presets and scenes of the repository's ``configs/`` folder (in a checkout a link to it;
  copied into a built wheel), so that ``--sensor kinect_v1`` and the commands' default scene work from an install.

The licence of DDS (``LICENSE``) does not cover the data sets: their own terms are in their folders.

Everything here is a plain file read through a real path (OpenCV, numpy and the config loader open paths), so
``path`` returns one: the package's own file where the package lies on disk (a checkout or an installed wheel), else
(a zipped install) a temporary copy that lives until the process exits.
"""

from __future__ import annotations

import atexit
import contextlib
from importlib.resources import as_file, files
from pathlib import Path

__all__ = [
    "KINECT_PATTERN",
    "LATTICE_FILE",
    "MIDDLEBURY",
    "NYU_FRAME",
    "PRESETS",
    "SCENES",
    "SENSOR_PRESETS",
    "path",
    "sensor_preset",
]

# Paths inside the package, relative to this folder.
KINECT_PATTERN = "kinect_pattern/kinect_v1_pattern_3x3.png"  # the real projector's spots, 633 x 495
LATTICE_FILE = "kinect_depth_levels/depth_lattice_values.json"  # the real Kinect's 266 depth values
NYU_FRAME = "real_kinect_frames/NYU_depth.pgm"  # the real raw Kinect frame (dds_model.data.nyu_frame reads it)
MIDDLEBURY = "middlebury"  # tsukuba/, venus/, teddy/, cones/ (dds_model.studies.stereo_eval.PAIRS)
PRESETS = "configs"  # sensors/*.yaml and scenes/*.yaml (with scenes/meshes/)
SENSOR_PRESETS = ("kinect_v1", "kinect_v1_paper", "matterport_pro2")  # configs/sensors/NAME.yaml
SCENES = "configs/scenes"

_copies = contextlib.ExitStack()  # the temporary copies of a zipped install, removed at exit
atexit.register(_copies.close)


def path(relative: str) -> Path:
    """A real file system path of the packaged file or folder ``relative`` (e.g. ``resources.NYU_FRAME``).

    Raises:
        FileNotFoundError: nothing of that name ships with the package.
    """
    ref = files(__name__).joinpath(*relative.split("/"))
    if isinstance(ref, Path):  # on disk: the file itself, no copy
        if not ref.exists():
            raise FileNotFoundError(2, "not in the package's data", str(ref))
        return ref
    if not ref.is_file() and not ref.is_dir():
        raise FileNotFoundError(2, "not in the package's data", f"{__name__}/{relative}")
    return _copies.enter_context(as_file(ref))


def sensor_preset(name: str) -> Path:
    """The packaged sensor file of the preset ``name`` (one of ``SENSOR_PRESETS``)."""
    if name not in SENSOR_PRESETS:
        raise ValueError(f"no sensor preset {name!r} (presets: {', '.join(SENSOR_PRESETS)})")
    return path(f"{PRESETS}/sensors/{name}.yaml")
