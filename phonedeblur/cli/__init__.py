"""The ``phonedeblur`` command line: parses arguments, calls the library, reports.

Each subcommand lives in its own module of this package with ``add_parser(subparsers)``
(which sets ``func``) so that stages stay importable without the CLI. Nothing below the
CLI prints; the CLI prints through :data:`phonedeblur.cli._common.console`.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from .. import __version__
from ..errors import PhonedeblurError
from ._common import err_console

#: Subcommand modules of this package, in the order ``--help`` lists them.
SUBCOMMANDS = ["simulate", "info", "deblur", "evaluate", "sync", "rectify", "import_", "stream", "replay", "live", "batch"]

EXIT_ERROR = 2
EXIT_USAGE = 64


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="phonedeblur",
        description="Remove hand-shake blur from phone photos using the phone's gyroscope and "
                    "neighbouring video frames. Start with `phonedeblur info REC` and "
                    "`phonedeblur deblur REC -o out.png`; `phonedeblur simulate` makes test sessions.",
    )
    parser.add_argument("--version", action="version", version=f"phonedeblur {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv: debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in SUBCOMMANDS:
        importlib.import_module(f"{__name__}.{name}").add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    try:
        return int(args.func(args) or 0)
    except PhonedeblurError as e:
        err_console.print(f"[bold red]error:[/] {e}", highlight=False)
        return EXIT_ERROR
    except KeyboardInterrupt:
        err_console.print("interrupted")
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
