"""The real data shipped in the package (``dds_model.resources``, docs/data.md): every file the project reads,
unchanged, each data set with its note of origin, licence and citation, all of it in the wheel's package data; and no
part of the project refers to a path outside the repository."""

from __future__ import annotations

import fnmatch
import hashlib
import subprocess
import tomllib

import pytest

from dds_model import resources
from tests.conftest import ROOT

# sha256 (first 16 hex digits) of each data file as it came from its source (its NOTICE.md names the commit).
DATA = {
    "kinect_depth_levels/depth_lattice_values.json": "f642abf3e5310551",
    "kinect_pattern/kinect_v1_pattern_3x3.png": "cd166c474a7e8ca0",
    "middlebury/cones/disp2.png": "d082b192d7893ef5",
    "middlebury/cones/im2.png": "e9875cec273b9c7a",
    "middlebury/cones/im6.png": "a3795d564445b1e0",
    "middlebury/teddy/disp2.png": "695e92dd08819e82",
    "middlebury/teddy/im2.png": "092142723fd63f1f",
    "middlebury/teddy/im6.png": "b13366171eaa15cb",
    "middlebury/tsukuba/disp3.pgm": "3192e1b8a1ad50fa",
    "middlebury/tsukuba/im3.png": "808b3a6f1a6da4c9",
    "middlebury/tsukuba/im4.png": "9738f012f13eed37",
    "middlebury/venus/disp2.pgm": "7d7b78ba89b1a8b8",
    "middlebury/venus/im2.png": "43401e27807248c5",
    "middlebury/venus/im6.png": "1ae0edaa993aae36",
    "real_kinect_frames/NYU_depth.pgm": "da8fa137043ca8a5",
}
# The licence texts that must travel with their files (BSD 3-clause and MIT ask for the notice in every copy).
LICENCES = {
    "kinect_pattern": ("LICENSE-KinectSimulator.txt", "Redistribution and use in source and binary", "Michael Landau"),
    "kinect_depth_levels": ("LICENSE-kinect-v1-depth-levels.txt", "MIT License", "Hashirama1337s"),
    "real_kinect_frames": ("LICENSE-Open3D.txt", "MIT License", "www.open3d.org"),
}
# Each note names its source and what to cite.
CITES = {
    "kinect_pattern": ("michael0113/KinectSimulator", "Landau"),
    "kinect_depth_levels": ("Hashirama1337s/kinect-v1-depth-levels", "Moki&Julio"),
    "real_kinect_frames": ("isl-org/Open3D", "Silberman"),
    "middlebury": ("r09921135/acv", "Scharstein"),
}


@pytest.mark.parametrize("name", sorted(DATA))
def test_the_packaged_data_is_the_sources_bytes(name):
    assert hashlib.sha256(resources.path(name).read_bytes()).hexdigest()[:16] == DATA[name]


def test_the_module_s_names_are_files_of_the_package():
    for name in (resources.KINECT_PATTERN, resources.LATTICE_FILE, resources.NYU_FRAME):
        assert resources.path(name).is_file() and name in DATA
    assert sorted(p.name for p in resources.path(resources.MIDDLEBURY).iterdir() if p.is_dir()) == [
        "cones", "teddy", "tsukuba", "venus"]  # fmt: skip
    with pytest.raises(FileNotFoundError):
        resources.path("kinect_pattern/missing.png")
    with pytest.raises(ValueError, match="no sensor preset"):
        resources.sensor_preset("kinect_v2")


@pytest.mark.parametrize("folder", sorted(CITES))
def test_each_data_set_has_its_notice_and_licence(folder):
    notice = resources.path(f"{folder}/NOTICE.md").read_text()
    source, cite = CITES[folder]
    assert source in notice and cite in notice and "Licen" in notice
    if folder in LICENCES:
        file, kind, holder = LICENCES[folder]
        text = resources.path(f"{folder}/{file}").read_text()
        assert kind in text and holder in text and file in notice


def test_package_data_covers_every_shipped_file():
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    globs = config["dds_model.resources"]
    root = resources.path(".")
    shipped = [p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file() and "__pycache__" not in p.parts]
    for path in (ROOT / "configs").rglob("*"):  # the presets folder is a link to configs/ in a checkout
        if path.is_file() and path.suffix in (".yaml", ".ply"):
            shipped.append("configs/" + path.relative_to(ROOT / "configs").as_posix())
    missing = [p for p in shipped if p != "__init__.py" and not any(fnmatch.fnmatch(p, g) for g in globs)]
    assert not missing, f"not in pyproject's package-data: {missing}"


def test_nothing_in_the_project_refers_outside_the_repository():
    tracked = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    needles = ("../shared", "shared/data", 'parent / "shared"')
    found = []
    for name in tracked:
        path = ROOT / name
        if path.is_file() and not path.is_symlink() and path.suffix in (".py", ".md", ".yaml", ".toml", ".txt", ""):
            text = path.read_text(errors="replace")
            found += [f"{name}: {n}" for n in needles if n in text and name != "tests/test_resources.py"]
    assert not found, found
