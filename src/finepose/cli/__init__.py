"""The ``finepose`` command: thin over the library.

Each sub-command lives in its own module of this package and exposes
``add_parser(subparsers)``, which registers the parser and sets ``func`` to a
callable ``func(args) -> int``. Errors a user can cause print one line and
exit with status 2; ``--debug`` shows the traceback instead. Usage errors found by the argument
parser (an unknown option, a missing argument, a value of the wrong type) are such errors too:
:class:`_Parser` prints them as one line naming the command and the problem, for every
sub-command (sub-parsers inherit the class), while ``--help`` works as usual.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from .. import __version__
from ..errors import FineposeError

# Sub-command modules, in the order they appear in --help.
_COMMAND_MODULES = [
    "finepose.cli.demo_cmd",
    "finepose.cli.registration_cmd",
    "finepose.cli.rrbc_cmd",
    "finepose.cli.metrics_cmd",
    "finepose.cli.robot_cmd",
    "finepose.cli.camera_cmd",
    "finepose.cli.images_cmd",
    "finepose.cli.plan_cmd",
    "finepose.cli.hw_cmd",
    "finepose.cli.run_cmd",
]


class _Parser(argparse.ArgumentParser):
    """An argument parser whose usage errors are one line on stderr and exit status 2.

    argparse prints the usage block and then the error; a user (and a script reading stderr)
    gets the problem alone, with a pointer to ``--help`` for the usage.
    """

    def error(self, message: str):  # noqa: D102 (argparse's hook)
        text = " ".join(str(message).split())
        self.exit(2, f"{self.prog}: error: {text} (see '{self.prog} --help')\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="finepose",
        description="Camera-guided micrometre positioning of robot-held samples.",
    )
    parser.add_argument("--version", action="version", version=f"finepose {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks of errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _COMMAND_MODULES:
        importlib.import_module(name).add_parser(sub)
    return parser




def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except (FineposeError, OSError, ValueError) as exc:
        if args.debug:
            raise
        if isinstance(exc, OSError) and exc.filename is not None:
            msg = f"cannot open {exc.filename}: {exc.strerror or exc}"
        else:
            msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        print(f"finepose {args.command}: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("finepose: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
