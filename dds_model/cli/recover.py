"""``python -m dds_model.cli.recover SRC DST``: a complete MCAP file from one a killed recorder left unfinished
(``dds_node.recover.recover_mcap``)."""

from __future__ import annotations

import argparse
import signal
import sys

from mcap.exceptions import McapError

from dds_node.recover import EXIT_USAGE, Interrupted, RecoverError, recover_mcap


def _raise_interrupted(signum, frame) -> None:
    raise Interrupted(signum)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m dds_model.cli.recover", description=__doc__.split("\n\n")[0])
    p.add_argument("src", help="the unfinished MCAP file")
    p.add_argument("dst", help="the complete MCAP file to write (not the source)")
    args = p.parse_args(argv)
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, _raise_interrupted)  # the temporary is removed on the way out, as for any error
    try:
        r = recover_mcap(args.src, args.dst)
    except (OSError, McapError, RecoverError) as exc:
        print(f"recover: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return EXIT_USAGE
    except Interrupted as exc:
        print(f"recover: interrupted ({exc}); {args.dst} left as it was", file=sys.stderr)
        return 128 + exc.signum
    state = "was complete" if r.complete else f"stopped: {r.stopped_at}"
    print(f"recovered {r.messages} messages on {r.channels} channels into {args.dst} ({state})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
