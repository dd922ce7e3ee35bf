"""The nuisance of ``dds diagnose`` (``diagnose_nuisance``): the IR noise level, fitted before the effects, on what a
noise level changes and a smooth deterministic effect does not."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

from dds_model.data.io import read_capture
from dds_model.diagnosis.diagnose import observe, split
from dds_model.diagnosis.nuisance import HIGHPASS_PX, fit_nuisance, highpass
from tests.diagnosis.test_diagnose import apply_in_numpy


def test_the_high_pass_removes_a_smooth_field_and_keeps_the_noise():
    """A tilted plane with and without a radial 2 % depth field, the same 3 mm noise, a tenth of the pixels
    invalid: the high-passed depths agree to 5 % of the noise in RMS (15 % at most: where invalid pixels leave the
    box uneven, the field's slope of up to 1 mm / px does not cancel), and their spread is the noise's, less the
    part the local mean takes (sqrt(1 - 1 / box^2))."""
    g = torch.Generator().manual_seed(0)
    h, w = 60, 80
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    plane = 1.5 + 0.002 * u + 0.001 * v
    r2 = ((u - w / 2) ** 2 + (v - h / 2) ** 2) / ((w / 2) ** 2 + (h / 2) ** 2)
    noise = 0.003 * torch.randn((h, w), generator=g, dtype=torch.float64)
    valid = (torch.rand((h, w), generator=g) > 0.1).view(1, 1, h, w)
    z = torch.stack([plane + noise, plane * (1 + 0.02 * r2) + noise]).view(2, 1, h, w)
    hp, ok = highpass(z, valid.expand(2, 1, h, w))
    inside = ok[0] & ok[1]
    inside[..., :HIGHPASS_PX, :] = inside[..., -HIGHPASS_PX:, :] = False
    inside[..., :HIGHPASS_PX] = inside[..., -HIGHPASS_PX:] = False
    diff = (hp[1] - hp[0])[inside]
    assert float(diff.pow(2).mean().sqrt()) < 0.05 * 0.003 and float(diff.abs().max()) < 0.15 * 0.003
    want = 0.003 * np.sqrt(1 - 1 / HIGHPASS_PX**2)
    assert float(hp[0][inside].std()) == pytest.approx(want, rel=0.1)


def test_the_noise_level_is_the_same_with_and_without_a_deterministic_error(tmp_path, mismatched_effect_capture):
    """The same mismatched capture with and without a depth scale of 2.5 % applied by numpy: the fitted noise
    level moves by less than 5 % (a noise level fitted on the whole residual grows with a deterministic error: the
    previous failed-share term, gross against the nominal depth, counted the scaled pixels as failures), and it is
    above the nominal one (the data's IR is noisier and darker, its pattern the real one)."""
    plain = mismatched_effect_capture(tmp_path / "plain")
    scaled = tmp_path / "scaled"
    shutil.copytree(plain, scaled)
    apply_in_numpy(scaled, "depth_scale", {"scale": 1.025})
    fitted = []
    for folder in (plain, scaled):
        cap = read_capture(folder)
        obs = observe(cap, cap.sensor, str(folder / "sensor.yaml"))
        fit_part, _, _ = split(obs, 12)
        fitted.append(fit_nuisance(cap.sensor, obs, fit_part, 0).parameters["sigma_n"])
    assert fitted[1]["fitted"] == pytest.approx(fitted[0]["fitted"], rel=0.05), fitted
    assert fitted[0]["fitted"] > 1.2 * fitted[0]["nominal"], fitted
