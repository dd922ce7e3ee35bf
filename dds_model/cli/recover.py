"""``dds recover SRC DST``: a complete MCAP file from one a killed recorder left unfinished
(``dds_node.recover.recover_mcap``). Needs the ``node`` extra."""

from __future__ import annotations

import argparse
import signal
import sys

from dds_model.base.extras import require
from dds_model.cli.common import EXIT_USAGE


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("recover", help="a complete MCAP file from one a killed recorder left unfinished")
    p.add_argument("src", help="the unfinished MCAP file")
    p.add_argument("dst", help="the complete MCAP file to write (not the source)")
    return p


def run(args: argparse.Namespace) -> int:
    require("node", "dds recover")
    from mcap.exceptions import McapError

    from dds_node.recover import Interrupted, RecoverError, recover_mcap

    def raise_interrupted(signum, frame) -> None:
        raise Interrupted(signum)

    previous = {s: signal.signal(s, raise_interrupted) for s in (signal.SIGINT, signal.SIGTERM)}
    try:  # the temporary is removed on the way out, as for any error
        r = recover_mcap(args.src, args.dst)
    except (OSError, McapError, RecoverError) as exc:
        print(f"dds recover: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return EXIT_USAGE
    except Interrupted as exc:
        print(f"dds recover: interrupted ({exc}); {args.dst} left as it was", file=sys.stderr)
        return 128 + exc.signum
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    state = "was complete" if r.complete else f"stopped: {r.stopped_at}"
    print(f"recovered {r.messages} messages on {r.channels} channels into {args.dst} ({state})")
    return 0
