"""The ``dds`` command line (docs/cli.md): one module per subcommand, each with ``add_parser(subparsers)`` and
``run(args) -> int``, which turns the parsed options into the library's typed options object. The top layer: it imports
the library, nothing imports it. Every command a user runs is a ``dds`` subcommand (no ``python -m`` entry points; the
studies' own scripts are examples/); the parsers import no torch (the work's imports are inside ``run``), so ``dds
--help`` and ``dds SUB --help`` answer at once.

One error path: every command's expected failures (DDSError, a missing optional dependency group among them; OSError
such as a read-only or vanished folder; text that is not UTF-8; a value too large for a float or for memory) end in
``main`` as one line and exit 2; bad option values are one line too (the parser's own errors included), checked before
any work. SIGTERM is handled like SIGINT: the work stops, temporaries are removed on the way out, and the exit status is
128 + the signal's number.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from dds_model.base.errors import DDSError
from dds_model.base.extras import MissingExtra, extra_of
from dds_model.cli.common import (
    EXIT_USAGE,
    EXPECTED_ERRORS,
    Interrupted,
    OneLineParser,
    check_bounds,
    error_line,
    raise_interrupted,
)


def build_parser() -> argparse.ArgumentParser:
    from dds_model.cli import (
        bench,
        bench_dataset,
        bench_node,
        diagnose,
        export,
        node,
        noise_study,
        optimize,
        realism,
        recover,
        render_dataset,
        simulate,
        stereo_eval,
        train,
    )

    p = OneLineParser(prog="dds", description="DDS: differentiable structured-light depth sensor simulation")
    sub = p.add_subparsers(dest="command", required=True)
    for command in (simulate, train, node, export, bench, noise_study, stereo_eval, diagnose, optimize,
                    render_dataset, realism, recover, bench_node, bench_dataset):  # fmt: skip
        command.add_parser(sub).set_defaults(func=command.run)
    return p


def main(argv: list[str] | None = None) -> int:
    main_thread = threading.current_thread() is threading.main_thread()  # only there can a handler be set
    previous = signal.signal(signal.SIGTERM, raise_interrupted) if main_thread else None  # the node sets its own
    try:
        try:
            args = build_parser().parse_args(argv)
        except SystemExit as exc:  # --help (0), or a bad option already printed in one line (2)
            return int(exc.code or 0)
        check_bounds(args)
        return args.func(args)
    except DDSError as exc:
        print(f"dds: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return EXIT_USAGE
    except ModuleNotFoundError as exc:  # an optional group's module that no ``require`` checked first
        extra = extra_of(exc.name)
        if extra is None:
            raise
        print(f"dds: error: {MissingExtra(extra, exc.name, 'this command')}", file=sys.stderr)
        return EXIT_USAGE
    except EXPECTED_ERRORS as exc:
        print(f"dds: error: {' '.join(error_line(exc).split())[:300]}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt as exc:
        signum = exc.signum if isinstance(exc, Interrupted) else signal.SIGINT
        print(f"dds: interrupted ({signal.Signals(signum).name})", file=sys.stderr)
        return 128 + signum
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, previous)
