"""The ``torch-gpdm`` command line: the parser of every command group, and the dispatch.

Each group lives in its own module and adds its subcommands with ``register(commands)``:
``fit``/``simulate``/``demo`` (:mod:`.gpdm`), ``sample`` (:mod:`.sample`), ``kinematics``
(:mod:`.kinematics`), ``capture`` (:mod:`.capture`, with :mod:`.capture_rig`), ``pipeline``
(:mod:`.pipeline`) and ``track`` (:mod:`.track`). The command line uses
:mod:`torch_gpdm.app.pipeline`, never the reverse.
"""

from __future__ import annotations

import argparse
import logging
import sys

from torch_gpdm import __version__
from torch_gpdm.errors import CheckpointError, GPDMNumericalError

from . import capture, gpdm, kinematics, pipeline, sample, track

#: the command groups, in the order ``--help`` lists them
COMMAND_GROUPS = (gpdm, kinematics, sample, capture, pipeline, track)


#: exit status of an expected failure (bad input, a file or device that says no), and of Ctrl-C
USAGE_ERROR, FAILURE, INTERRUPTED = 2, 1, 130
#: the failures a user causes and can fix from the message: exit status 2 (usage)
INPUT_ERRORS = (ValueError, FileNotFoundError, IsADirectoryError, NotADirectoryError, PermissionError, KeyError,
                CheckpointError, GPDMNumericalError)


def describe(error: BaseException) -> str:
    """One line naming what failed: the file and the cause for OS errors, the message otherwise."""
    if isinstance(error, UnicodeDecodeError):
        return (f"a file is not UTF-8 text (byte {error.start}: {error.reason}); save it as UTF-8, or check "
                "that it is the file you meant")
    if isinstance(error, OSError) and error.filename is not None:
        return f"{error.filename}: {error.strerror or error}"
    if isinstance(error, KeyError) and error.args:
        return str(error.args[0])
    text = str(error) or type(error).__name__
    if isinstance(error, INPUT_ERRORS):
        return text
    return f"{type(error).__name__}: {text}"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="torch-gpdm", description="Gaussian Process Dynamical Models of motion.")
    parser.add_argument("--version", action="version", version=f"torch-gpdm {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress at INFO level")
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error (and log at DEBUG)")
    commands = parser.add_subparsers(dest="command", required=True)
    for group in COMMAND_GROUPS:
        group.register(commands)
    _accept_debug_anywhere(commands)
    return parser


def _accept_debug_anywhere(subparsers) -> None:
    """``--debug`` after the command too (``torch-gpdm fit data.csv --debug``); SUPPRESS keeps a
    subcommand from resetting the top-level flag."""
    for parser in set(subparsers.choices.values()):
        parser.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help=argparse.SUPPRESS)
        for action in parser._subparsers._group_actions if parser._subparsers else ():
            _accept_debug_anywhere(action)


def main(argv: list[str] | None = None) -> int:
    """Run one command: its exit status (0 done, 2 bad input or usage, 1 another failure, 130
    Ctrl-C). Every expected failure is one line on stderr naming the file, option or value;
    ``--debug`` shows the traceback instead."""
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.DEBUG if args.debug else logging.INFO if args.verbose else logging.WARNING
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    if getattr(args, "steps", 1) < 1:
        parser.error("--steps must be >= 1")
    name = " ".join(filter(None, (args.command, getattr(args, "capture_command", None),
                                  getattr(args, "kinematics_command", None))))
    try:
        return args.run(args)
    except KeyboardInterrupt:
        # the commands' own clean-up (temporary files, the dongle's stop and log) ran on the way out
        print(f"torch-gpdm {name}: interrupted", file=sys.stderr)
        return INTERRUPTED
    except Exception as error:  # noqa: BLE001 - the one place every failure becomes a message
        if args.debug:
            raise
        print(f"torch-gpdm {name}: error: {describe(error)}", file=sys.stderr)
        if not isinstance(error, INPUT_ERRORS):
            print("(run again with --debug for the traceback)", file=sys.stderr)
        return USAGE_ERROR if isinstance(error, INPUT_ERRORS) else FAILURE


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
