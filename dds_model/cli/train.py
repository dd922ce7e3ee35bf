"""``dds train``: fit sensor parameters to a measured capture folder (paper 4.2), or with ``--unpaired`` to real depth
frames whose scenes are unknown, against a discriminator (PixelDA, the paper's Table 2 b and c)."""

from __future__ import annotations

import argparse

from dds_model.base.errors import DDSError
from dds_model.cli.common import SENSOR_HELP, options, sensor_file
from dds_model.config.parameters import TRAIN_PARAMETERS as PARAMS  # what train.fitting.PARAMS is, without torch


class T:
    """The defaults of ``dds_model.train.loop.TrainOptions``, here so that building the parser (``dds train --help``)
    does not import torch; tests/cli/test_help.py holds them to the dataclass's."""

    epochs, batch, samples, lr, lr_physics, lr_decay, seed = 20, 1, 2, 1e-3, 0.02, 1.0, 0
    heldout_every, patience, huber_delta_mm, w_grad, w_valid = 4, 5, 20.0, 1.0, 10.0


class U:
    """The defaults of ``dds_model.train.unpaired.UnpairedOptions`` (held to it by tests/cli/test_help.py)."""

    views, views_per_step, steps, patches, lr_d, d_steps, history, average, log_every = (
        16, 1, 300, 64, 3e-3, 4, 1024, 0.5, 25)  # fmt: skip


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("train", help="fit sensor parameters to a measured capture folder (or, --unpaired, to "
                                            "real frames of unknown scenes)")  # fmt: skip
    p.add_argument("capture", nargs="?", help="measured capture folder (docs/formats.md); not with --unpaired")
    p.add_argument("--sensor", required=True, type=sensor_file, help=f"nominal {SENSOR_HELP}, to start from")
    p.add_argument("--params", required=True, help=f"comma-separated parameters to fit: {', '.join(PARAMS)}")
    p.add_argument("--out", required=True, help="checkpoint to write (the fitted sensor goes to STEM.sensor.yaml)")
    p.add_argument("--epochs", type=int, default=T.epochs, help=f"passes over the fitting frames (default {T.epochs})")
    p.add_argument("--batch", type=int, default=T.batch, help=f"frames per step (default {T.batch})")
    p.add_argument("--samples", type=int, default=T.samples, choices=(1, 2),
                   help=f"simulations per frame (default {T.samples})")  # fmt: skip
    p.add_argument("--lr", type=float, default=T.lr, help="Adam lr of the pattern and conv weights (default 1e-3)")
    p.add_argument("--lr-physics", type=float, default=T.lr_physics,
                   help=f"Adam lr of the physical scalars (default {T.lr_physics:g})")  # fmt: skip
    p.add_argument("--lr-decay", type=float, default=T.lr_decay,
                   help=f"both lrs times this after each epoch (default {T.lr_decay:g})")  # fmt: skip
    p.add_argument("--seed", type=int, default=T.seed,
                   help=f"seed of all noise and of the frame order (default {T.seed})")  # fmt: skip
    p.add_argument("--heldout-every", type=int, default=T.heldout_every,
                   help=f"hold out every k-th frame; 0 = none (default {T.heldout_every})")  # fmt: skip
    p.add_argument("--patience", type=int, default=T.patience,
                   help=f"epochs without held-out improvement (default {T.patience})")  # fmt: skip
    p.add_argument("--postprocess", choices=("none", "normal", "conv"), default=None, help="post-process kind")
    p.add_argument("--resume", action="store_true", help="continue the run stored in --out")
    p.add_argument("--overwrite", action="store_true", help="replace an existing checkpoint (and its sensor file)")
    p.add_argument("--huber-delta-mm", type=float, default=T.huber_delta_mm,
                   help=f"pseudo-Huber delta of the depth term, mm (default {T.huber_delta_mm:g})")  # fmt: skip
    p.add_argument("--w-grad", type=float, default=T.w_grad, help="weight of the Sobel-gradient term")
    p.add_argument("--w-valid", type=float, default=T.w_valid, help="weight of the validity term")
    u = p.add_argument_group("unpaired fitting (PixelDA): real frames, no scene or pose known")
    u.add_argument("--unpaired", metavar="REAL", help="folder of real depth PNGs (uint16 mm) or a capture folder")
    u.add_argument("--scenes", help="folder of scene files (*.yaml) to render the synthetic side from")
    u.add_argument("--views", type=int, default=U.views, help=f"views drawn per scene (default {U.views})")
    u.add_argument("--views-config", help="viewpoint sampler file, as dds render-dataset's (default: its defaults)")
    u.add_argument("--views-per-step", type=int, default=U.views_per_step,
                   help=f"simulated views per step (default {U.views_per_step}; not --batch)")  # fmt: skip
    u.add_argument("--steps", type=int, default=U.steps, help=f"D / G steps (default {U.steps})")
    u.add_argument("--patches", type=int, default=U.patches,
                   help=f"32 px patches per simulated view (default {U.patches})")  # fmt: skip
    u.add_argument("--lr-d", type=float, default=U.lr_d, help=f"Adam lr of the discriminator (default {U.lr_d:g})")
    u.add_argument("--d-steps", type=int, default=U.d_steps,
                   help=f"discriminator steps per generator step (default {U.d_steps})")  # fmt: skip
    u.add_argument("--history", type=int, default=U.history,
                   help=f"simulated patches the discriminator learns from (default {U.history})")  # fmt: skip
    u.add_argument("--average", type=float, default=U.average,
                   help=f"the last share of the steps averaged into the result (default {U.average:g})")  # fmt: skip
    u.add_argument("--log-every", type=int, default=U.log_every,
                   help=f"steps between history rows and checkpoint writes (default {U.log_every})")  # fmt: skip
    u.add_argument("--task", help="Python file defining task_loss(result, view) -> 0-d tensor, added to G's loss")
    return p


def run(args: argparse.Namespace) -> int:
    if (args.capture is None) == (args.unpaired is None):
        raise DDSError("dds train: give a capture folder, or --unpaired REAL with --scenes (not both)")
    if args.unpaired is not None:
        if args.scenes is None:
            raise DDSError("--scenes: required with --unpaired (the scene files the synthetic side is rendered from)")
        from dds_model.train.unpaired import UnpairedOptions, run_unpaired

        return run_unpaired(options(UnpairedOptions, args))
    from dds_model.train.loop import TrainOptions, run_train

    return run_train(options(TrainOptions, args))
