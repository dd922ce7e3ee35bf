"""A sensor at another image size with the same fields of view (torch-free, like the rest of ``config``)."""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from dds_model.config import SensorConfig


def scaled_sensor(
    sensor: SensorConfig,
    scale: int | None = None,
    *,
    width_px: int | None = None,
    scale_lattice: bool = False,
    **changes,
) -> SensorConfig:
    """``sensor`` at 1/``scale`` resolution, or at ``width_px`` wide, with the same fields of view.

    The focal lengths and the pattern's focal length scale with the image; the principal point is put at the image
    centre, ((W - 1) / 2, (H - 1) / 2); disparities in pixels scale likewise. The colour camera's image and focal
    lengths scale by the same factor, its principal point with its image (it is not at the centre).

    Args:
        sensor: the sensor to rescale.
        scale: integer divisor: W // scale x H // scale, f / scale. Exactly one of ``scale`` and ``width_px``.
        width_px: the new width; the height keeps the aspect ratio (rounded), f x width_px / W.
        scale_lattice: also rescale a ``disparity_quantization`` extension so that it keeps its depth values
            (scale times the steps per pixel, its offset / scale); off, the lattice stays per pixel of the new image.
        changes: further ``SensorConfig`` fields to set (they win over the rescaled ones).
    Returns:
        The rescaled sensor.
    Raises:
        ValueError: neither or both of ``scale`` and ``width_px`` given.
    """
    if (scale is None) == (width_px is None):
        raise ValueError("scaled_sensor: give exactly one of scale and width_px")
    if scale is not None:
        w, h, k = sensor.width_px // scale, sensor.height_px // scale, scale

        def f(v: float) -> float:
            return v / scale
    else:
        s = width_px / sensor.width_px
        w, h, k = width_px, round(sensor.height_px * s), 1.0 / s

        def f(v: float) -> float:
            return v * s

    if scale_lattice:
        extensions = dict(sensor.extensions)
        if "disparity_quantization" in extensions:
            q = extensions["disparity_quantization"]
            extensions["disparity_quantization"] = {**q, "steps_per_px": q["steps_per_px"] * k,
                                                    "offset_px": q["offset_px"] / k}  # fmt: skip
        changes = {"extensions": extensions, **changes}
    extensions = dict(changes.get("extensions", sensor.extensions))
    q = extensions.get("disparity_quantization")
    if q and float(q.get("focal_px", 0.0) or 0.0) > 0:  # the lattice's own focal length scales with the image's
        extensions["disparity_quantization"] = {**q, "focal_px": f(float(q["focal_px"]))}
        changes = {**changes, "extensions": extensions}
    if "unit_distortion" in extensions:  # the same unit: its disparity error in px of the new size
        u = extensions["unit_distortion"]
        extensions["unit_distortion"] = {**u, "sigma_px": u["sigma_px"] / k}
        changes = {**changes, "extensions": extensions}
    c = sensor.color  # the colour camera scales with the IR camera (its own principal point kept in place)
    cw, ch = max(round(c.width_px / k), 1), max(round(c.height_px / k), 1)
    color = dataclasses.replace(c, width_px=cw, height_px=ch, fx_px=f(c.fx_px), fy_px=f(c.fy_px),
                                cx_px=(c.cx_px + 0.5) * cw / c.width_px - 0.5,
                                cy_px=(c.cy_px + 0.5) * ch / c.height_px - 0.5)  # fmt: skip
    return sensor.replace(
        width_px=w,
        height_px=h,
        fx_px=f(sensor.fx_px),
        fy_px=f(sensor.fy_px),
        cx_px=(w - 1) / 2,
        cy_px=(h - 1) / 2,
        pattern=dataclasses.replace(sensor.pattern, focal_px=f(sensor.pattern.focal_px)),
        color=color,
        **changes,
    )
