"""Which pipeline parameters ``dds train`` can fit, and the coordinates Adam moves them in.

The parameters are the parameter table's (``dds_model.config.parameters``: name, module path, file key, coordinate;
the extensions' rows are fitted by ``dds diagnose``). Adam's step is about ``lr`` in whatever coordinate it sees, so
each parameter is optimised in the coordinate the table gives it (``dds_model.config.coordinates``): physical scalars
at ``lr_physics``, the pattern image and the conv weights at ``lr``. Gradients reach the coordinates by the chain
rule on the pipeline's own parameters, so the pipeline (and its checkpoint layout) is unchanged.
"""

from __future__ import annotations

import math

import torch

from dds_model.base.errors import ConfigError
from dds_model.config import SensorConfig
from dds_model.config.coordinates import LOG, slope
from dds_model.config.parameters import COORDINATE, PARAMETERS, TRAIN_PARAMETERS, Parameter, with_values

PARAMS: dict[str, Parameter] = TRAIN_PARAMETERS


def parse_params(text: str, allowed: dict[str, Parameter] = PARAMS) -> list[str]:
    """``"xi,beta,sigma_n"`` -> ["xi", "beta", "sigma_n"] in registry order.

    Args:
        text: the comma-separated names; allowed: the rows that may be named (default: ``dds train``'s; the unpaired
            fit also takes the extensions', NAME.KEY).
    Raises:
        ConfigError: on an unknown or repeated name, or an empty list (field ``--params``).
    """
    names = [t.strip() for t in str(text).split(",") if t.strip()]
    shown = ", ".join(n for n in allowed if allowed[n].extension is None) + (
        ", and an extension's NAME.KEY" if any(r.extension for r in allowed.values()) else "")  # fmt: skip
    if not names:
        raise ConfigError("--params", "", f"no parameter given (allowed: {shown})")
    for name in names:
        if name not in allowed:
            raise ConfigError("--params", name, f"unknown parameter (allowed: {shown})")
    if len(set(names)) != len(names):
        raise ConfigError("--params", "", f"a parameter is named twice: {text}")
    return [n for n in allowed if n in names]


class FitParams:
    """The coordinates Adam optimises, tied to a pipeline's parameters.

    ``push()`` writes the values into the pipeline before a forward pass; ``pull_grads()`` turns the pipeline
    parameters' gradients into the coordinates' (chain rule); ``project()`` applies the clamps after a step.
    Every other pipeline parameter is frozen (requires_grad False), so no gradient is spent on it.

    Args:
        pipeline: a DDSPipeline.
        names: parameter names (see PARAMS).
    """

    def __init__(self, pipeline, names: list[str]):
        self.names = list(names)
        self.named = dict(pipeline.named_parameters())
        self.entries: list[tuple[str, str, Parameter, torch.Tensor]] = []  # (name, target, row, coordinate)
        wanted = {t for n in self.names for t in PARAMETERS[n].targets}
        for target, p in self.named.items():
            p.requires_grad_(target in wanted)
        for name in self.names:
            spec = PARAMETERS[name]
            for target in spec.targets:
                p = self.named[target]
                value = p.detach().clone()
                if spec.holds == COORDINATE:  # an extension's tensor holds its coordinate already
                    self.entries.append((name, target, spec, value))
                    continue
                if spec.coordinate == LOG:
                    value = value.clamp_min(spec.start_floor)
                    if bool((value <= 0).any()):
                        raise ConfigError("--params", name, f"must be > 0 to be fitted in log scale, got {p.item()}")
                self.entries.append((name, target, spec, spec.to_coordinate(value)))
        self.push()

    def groups(self, lr: float, lr_physics: float) -> list[dict]:
        """Adam parameter groups: physical scalars at ``lr_physics``, images and network weights at ``lr``."""
        out = []
        for group, rate in (("physics", lr_physics), ("network", lr)):
            params = [c for _, _, s, c in self.entries if s.group == group]
            if params:
                out.append({"params": params, "lr": rate, "name": group})
        return out

    @torch.no_grad()
    def push(self, coords: list[torch.Tensor] | None = None) -> None:
        """Write the values of ``coords`` (default: the current coordinates) into the pipeline."""
        coords = coords if coords is not None else self.coordinates()
        for (_, target, spec, _), c in zip(self.entries, coords, strict=True):
            self.named[target].copy_(c if spec.holds == COORDINATE else spec.from_coordinate(c))

    def pull_grads(self) -> None:
        """coordinate.grad = d loss / d value * d value / d coordinate (0 where the pipeline got no gradient)."""
        for _, target, spec, coord in self.entries:
            g = self.named[target].grad
            if g is None:
                coord.grad = torch.zeros_like(coord)
                continue
            if spec.holds == COORDINATE:
                coord.grad = g.detach().clone()
                continue
            coord.grad = g.detach() * slope(spec.coordinate, spec.unit, self.named[target].detach())

    @torch.no_grad()
    def project(self) -> None:
        for _, _, spec, coord in self.entries:
            if spec.clamp is not None:
                coord.clamp_(spec.clamp[0] / spec.unit, spec.clamp[1] / spec.unit)

    def coordinates(self) -> list[torch.Tensor]:
        return [c for _, _, _, c in self.entries]

    def snapshot(self) -> list[torch.Tensor]:
        return [c.detach().clone() for c in self.coordinates()]

    @torch.no_grad()
    def load(self, coords: list[torch.Tensor]) -> None:
        """Set the coordinates (e.g. from a checkpoint) and push them."""
        if len(coords) != len(self.entries):
            raise ConfigError("checkpoint", "meta.train_state.coordinates", "does not match the fitted parameters")
        for (_, target, _, c), new in zip(self.entries, coords, strict=True):
            if tuple(new.shape) != tuple(c.shape):
                raise ConfigError("checkpoint", target, f"has shape {tuple(new.shape)}, expected {tuple(c.shape)}")
            c.copy_(new)
        self.push()

    def scalar_values(self, coords: list[torch.Tensor] | None = None) -> dict[str, float]:
        """Physical values of the scalar parameters (for reports), e.g. {"xi": 0.012, "beta": 25.0}."""
        coords = coords if coords is not None else self.coordinates()
        return {
            name: float(spec.from_coordinate(c))
            for (name, _, spec, _), c in zip(self.entries, coords, strict=True)
            if spec.group == "physics"
        }


def check_finite(values: dict[str, float]) -> None:
    """Raises ConfigError (field ``--params``) when a fitted scalar (by ``--params`` name) is not finite."""
    for key, v in values.items():
        if not math.isfinite(v):
            raise ConfigError("--params", key, f"fitted to a non-finite value ({v}); lower --lr-physics")


def fitted_sensor(nominal: SensorConfig, values: dict[str, float]) -> SensorConfig:
    """The nominal sensor with fitted scalar values (by ``--params`` name) written into their file keys through the
    parameter table (others keep their exact values), as ``DDSPipeline.to_sensor`` writes them.

    Raises:
        ConfigError: a value is not finite (field ``--params``).
    """
    check_finite(values)
    return with_values(nominal, {PARAMS[name].file_key: v for name, v in values.items()})
