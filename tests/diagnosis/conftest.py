"""Captures several diagnosis tests start from, rendered once per session (each test diagnoses its own copy)."""

from __future__ import annotations

import shutil

import pytest

from dds_model.diagnosis import scenarios
from tests.conftest import KINECT_PAPER, REAL_PATTERN

EFFECT_SEED = 5  # the mismatched capture that effects are applied to


@pytest.fixture(scope="session")
def mismatched_effect_capture(tmp_path_factory):
    """``scenarios.make_mismatched`` of seed EFFECT_SEED in the first room, with the real Kinect pattern: a function
    that copies it to a folder and returns that folder (tests change their copy's depth PNGs)."""
    assert REAL_PATTERN.is_file(), f"real pattern missing: {REAL_PATTERN}"
    source = scenarios.make_mismatched(tmp_path_factory.mktemp("mismatched") / "data", REAL_PATTERN, EFFECT_SEED,
                                       preset=KINECT_PAPER)  # fmt: skip

    def copy(folder):
        return shutil.copytree(source, folder)

    return copy
