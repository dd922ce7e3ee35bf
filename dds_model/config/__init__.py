"""Sensor and scene files (docs/formats.md) loaded into typed, validated, frozen dataclasses, and the table of the
parameters a fit moves.

- ``schema``: the field machinery (each field's default, unit, range and doc, once) and the reader ``Fields``;
- ``sensor``: ``SensorConfig`` and its parts, parse / load / save;
- ``extensions``: the sensor file's ``extensions:`` blocks, every model extension's parameters;
- ``scene``: ``SceneConfig``, parse / load;
- ``coordinates``: the log / linear coordinates a fit moves a parameter in;
- ``parameters``: the parameter table (name, module path, file key, unit, coordinate) and write-back.

YAML is read with a bounded ``yaml.SafeLoader`` (``dds_model.base.yaml_reader``); unknown keys are rejected by
name; every error names the file and the field, quoting at most a few dozen characters of a value. Nothing here
imports torch.
"""

from __future__ import annotations

from dds_model.config.scene import (
    OBJECT_NAME,
    PRIMITIVE_SIZE_LEN,
    PRIMITIVES,
    Pose,
    SceneConfig,
    SceneObject,
    load_scene,
    object_name_problem,
    parse_scene,
    scene_to_dict,
)
from dds_model.config.schema import Fields
from dds_model.config.sensor import (
    MAX_ANGLE_DEG,
    MAX_BETA,
    MAX_EXTENT_M,
    MAX_HIDDEN,
    MAX_IMAGE_PIXELS,
    MAX_IMAGE_SIDE_PX,
    MAX_PATTERN_GAP_CELLS,
    MAX_WINDOW_PX,
    PATTERN_SOURCES,
    POSTPROCESS_KINDS,
    ColorConfig,
    MatchingConfig,
    NoiseConfig,
    PatternConfig,
    PostprocessConfig,
    SensorConfig,
    load_sensor,
    parse_sensor,
    save_sensor,
    sensor_key_table,
    sensor_to_dict,
)

__all__ = [
    "MAX_ANGLE_DEG",
    "MAX_BETA",
    "MAX_EXTENT_M",
    "MAX_HIDDEN",
    "MAX_IMAGE_PIXELS",
    "MAX_IMAGE_SIDE_PX",
    "MAX_PATTERN_GAP_CELLS",
    "MAX_WINDOW_PX",
    "OBJECT_NAME",
    "PATTERN_SOURCES",
    "POSTPROCESS_KINDS",
    "PRIMITIVES",
    "PRIMITIVE_SIZE_LEN",
    "Fields",
    "MatchingConfig",
    "NoiseConfig",
    "ColorConfig",
    "PatternConfig",
    "Pose",
    "PostprocessConfig",
    "SceneConfig",
    "SceneObject",
    "SensorConfig",
    "load_scene",
    "load_sensor",
    "object_name_problem",
    "parse_scene",
    "parse_sensor",
    "save_sensor",
    "scene_to_dict",
    "sensor_key_table",
    "sensor_to_dict",
]
