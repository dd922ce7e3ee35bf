"""``dds train``: fit sensor parameters to a measured capture folder (paper 4.2)."""

from __future__ import annotations

import argparse

from dds_model.cli.common import SENSOR_HELP, options, sensor_file
from dds_model.config.parameters import TRAIN_PARAMETERS as PARAMS  # what train.fitting.PARAMS is, without torch


class T:
    """The defaults of ``dds_model.train.loop.TrainOptions``, here so that building the parser (``dds train --help``)
    does not import torch; tests/cli/test_help.py holds them to the dataclass's."""

    epochs, batch, samples, lr, lr_physics, lr_decay, seed = 20, 1, 2, 1e-3, 0.02, 1.0, 0
    heldout_every, patience, huber_delta_mm, w_grad, w_valid = 4, 5, 20.0, 1.0, 10.0


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("train", help="fit sensor parameters to a measured capture folder")
    p.add_argument("capture", help="measured capture folder (docs/formats.md)")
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
    return p


def run(args: argparse.Namespace) -> int:
    from dds_model.train.loop import TrainOptions, run_train

    return run_train(options(TrainOptions, args))
