"""Which pipeline parameters ``dds train`` can fit, and the coordinates Adam moves them in.

Adam's step is about ``lr`` in whatever coordinate it sees, whatever the gradient's size, so each parameter is
optimised in a coordinate where a step of 0.01 means something:

| name      | pipeline parameter(s)          | coordinate                       | learning rate |
|-----------|--------------------------------|----------------------------------|---------------|
| xi        | capture.xi (m)                 | xi / 10 mm                       | lr_physics    |
| eta_c     | capture.eta_c (1.5e6 nominal)  | log(eta_c)                       | lr_physics    |
| beta      | matcher.beta                   | log(beta)                        | lr_physics    |
| mu_n      | capture.mu_n (intensity)       | mu_n / 0.1                       | lr_physics    |
| sigma_n   | capture.sigma_n (intensity)    | log(sigma_n)                     | lr_physics    |
| sigma_m   | post.sigma_m (m, kind normal)  | log(sigma_m)                     | lr_physics    |
| pattern   | capture.pattern.image          | the image itself, kept in 0..1   | lr            |
| conv      | post.conv1.*, post.conv2.*     | the weights themselves (A.1)     | lr            |

A log coordinate keeps a positive parameter positive and makes lr_physics a relative change per step (eta_c = 1.5e6
moves by the same share as beta = 15). Gradients reach the coordinates by the chain rule on the pipeline's own
parameters, so the pipeline (and its checkpoint layout) is unchanged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from dds_model.base.errors import ConfigError
from dds_model.config import NoiseConfig, SensorConfig

LOG, LINEAR = "log", "linear"
# A log coordinate needs a positive start: a parameter that is 0 in the sensor file starts here instead.
LOG_START_FLOOR = {"sigma_n": 1e-4, "sigma_m": 1e-4}


@dataclass(frozen=True)
class ParamSpec:
    """One fittable parameter name."""

    targets: tuple[str, ...]  # pipeline parameter names
    coordinate: str  # "log" or "linear"
    unit: float = 1.0  # linear coordinate = value / unit
    group: str = "physics"  # "physics" (lr_physics) or "network" (lr)
    needs_postprocess: str | None = None  # the post-process kind the parameter belongs to
    clamp: tuple[float, float] | None = None  # projected back into this range after each step


PARAMS: dict[str, ParamSpec] = {
    "xi": ParamSpec(("capture.xi",), LINEAR, unit=1e-2),
    "eta_c": ParamSpec(("capture.eta_c",), LOG),
    "beta": ParamSpec(("matcher.beta",), LOG),
    "mu_n": ParamSpec(("capture.mu_n",), LINEAR, unit=0.1),
    "sigma_n": ParamSpec(("capture.sigma_n",), LOG),
    "sigma_m": ParamSpec(("post.sigma_m",), LOG, needs_postprocess="normal"),
    "pattern": ParamSpec(("capture.pattern.image",), LINEAR, group="network", clamp=(0.0, 1.0)),
    "conv": ParamSpec(
        ("post.conv1.weight", "post.conv1.bias", "post.conv2.weight", "post.conv2.bias"),
        LINEAR,
        group="network",
        needs_postprocess="conv",
    ),
}


def parse_params(text: str) -> list[str]:
    """``"xi,beta,sigma_n"`` -> ["xi", "beta", "sigma_n"] in registry order.

    Raises:
        ConfigError: on an unknown or repeated name, or an empty list (field ``--params``).
    """
    names = [t.strip() for t in str(text).split(",") if t.strip()]
    if not names:
        raise ConfigError("--params", "", f"no parameter given (allowed: {', '.join(PARAMS)})")
    for name in names:
        if name not in PARAMS:
            raise ConfigError("--params", name, f"unknown parameter (allowed: {', '.join(PARAMS)})")
    if len(set(names)) != len(names):
        raise ConfigError("--params", "", f"a parameter is named twice: {text}")
    return [n for n in PARAMS if n in names]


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
        self.entries: list[tuple[str, str, ParamSpec, torch.Tensor]] = []  # (name, target, spec, coordinate)
        wanted = {t for n in self.names for t in PARAMS[n].targets}
        for target, p in self.named.items():
            p.requires_grad_(target in wanted)
        for name in self.names:
            spec = PARAMS[name]
            for target in spec.targets:
                p = self.named[target]
                value = p.detach().clone()
                if spec.coordinate == LOG:
                    value = value.clamp_min(LOG_START_FLOOR.get(name, 0.0))
                    if bool((value <= 0).any()):
                        raise ConfigError("--params", name, f"must be > 0 to be fitted in log scale, got {p.item()}")
                self.entries.append((name, target, spec, self._to_coord(spec, value)))
        self.push()

    @staticmethod
    def _to_coord(spec: ParamSpec, value: torch.Tensor) -> torch.Tensor:
        return torch.log(value) if spec.coordinate == LOG else value / spec.unit

    @staticmethod
    def _from_coord(spec: ParamSpec, coord: torch.Tensor) -> torch.Tensor:
        return torch.exp(coord) if spec.coordinate == LOG else coord * spec.unit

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
            self.named[target].copy_(self._from_coord(spec, c))

    def pull_grads(self) -> None:
        """coordinate.grad = d loss / d value * d value / d coordinate (0 where the pipeline got no gradient)."""
        for _, target, spec, coord in self.entries:
            g = self.named[target].grad
            if g is None:
                coord.grad = torch.zeros_like(coord)
                continue
            scale = self.named[target].detach() if spec.coordinate == LOG else spec.unit
            coord.grad = g.detach() * scale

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
            name: float(self._from_coord(spec, c))
            for (name, _, spec, _), c in zip(self.entries, coords, strict=True)
            if spec.group == "physics"
        }


def fitted_sensor(nominal: SensorConfig, values: dict[str, float]) -> SensorConfig:
    """The nominal sensor with fitted scalar values written into their fields (others keep their exact values)."""
    changes = {}
    if "xi" in values:
        changes["xi_m"] = values["xi"]
    if "eta_c" in values:
        changes["eta_c"] = values["eta_c"]
    if "beta" in values:
        changes["beta"] = values["beta"]
    if "mu_n" in values or "sigma_n" in values:
        changes["noise"] = NoiseConfig(
            mu_n=values.get("mu_n", nominal.noise.mu_n), sigma_n=values.get("sigma_n", nominal.noise.sigma_n)
        )
    if "sigma_m" in values:
        post = nominal.postprocess
        changes["postprocess"] = post.__class__(kind=post.kind, sigma_m=values["sigma_m"], hidden=post.hidden)
    for key, v in values.items():
        if not math.isfinite(v):
            raise ConfigError("--params", key, f"fitted to a non-finite value ({v}); lower --lr-physics")
    return nominal.replace(**changes)
