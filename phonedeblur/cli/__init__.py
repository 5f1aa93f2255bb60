"""The ``phonedeblur`` command line: parses arguments, calls the library, reports.

Each subcommand lives in its own module of this package with ``add_parser(subparsers)``
(which sets ``func``) so that stages stay importable without the CLI. Nothing below the
CLI prints; the CLI prints through :data:`phonedeblur.cli._common.console`.

Adding a subcommand is one line in :data:`COMMANDS` (name → module, one-line help). Only
the module of the subcommand being run is imported, so ``phonedeblur --help`` and
``phonedeblur info`` do not pay for numpy, OpenCV, SciPy or matplotlib of other stages.

Exit codes (:data:`EXIT_CODES`): 0 success; 2 an error in the data or in what the command
was asked to do (a :class:`~phonedeblur.errors.PhonedeblurError`: bad or damaged input, a
refused output); 64 a usage error (unknown option, bad or missing argument: the argparse
message and the subcommand's usage), as ``EX_USAGE`` of BSD ``sysexits.h``; 130
interrupted (Ctrl-C). With ``--json``, errors are also a JSON object on stdout:
``{"error": {"kind": ..., "message": ..., "exit_code": ...}}`` (the message stays on stderr).
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import sys

from .. import __version__

#: command → (module of this package, one-line help for ``phonedeblur --help``), in the
#: order ``--help`` lists them. A new subcommand: one line here and a module with
#: ``add_parser(subparsers)``.
COMMANDS: dict[str, tuple[str, str]] = {
    "simulate": ("simulate", "write a synthetic session with ground truth (recording + truth)"),
    "info": ("info", "summarise a recording: topics, frames, gyro, calibration, problems"),
    "deblur": ("deblur", "deblur one frame (or all) of a recording with the gyro and neighbouring frames"),
    "evaluate": ("evaluate", "score the deblurring against the simulator's ground truth, write a report"),
    "sync": ("sync", "estimate the gyro-camera calibration (time offset, focal, readout, bias)"),
    "calibrate": ("calibrate", "sync recordings of one phone and save its calibration profile (for bursts)"),
    "rectify": ("rectify", "undo the rolling-shutter distortion of frames"),
    "import": ("import_", "convert a phone-logger recording or ROS 2 bag into a phonedeblur recording"),
    "stream": ("stream", "play a recording over a serial/pty/socket link, as a phone would"),
    "replay": ("replay", "run the live pipeline on a recording as if it arrived over the link"),
    "live": ("live", "receive a phone's link, record it, synchronise and deblur as it arrives"),
    "kernels": ("kernels", "plot or dump the per-tile blur kernels of a frame (from the gyro)"),
    "batch": ("batch", "process many recordings as Dask tasks (local cluster or --scheduler): images, table, summary"),
}
#: Subcommand modules in ``--help`` order (kept for callers of the old list).
SUBCOMMANDS = [m for m, _ in COMMANDS.values()]

EXIT_OK = 0
EXIT_ERROR = 2
EXIT_USAGE = 64
EXIT_INTERRUPTED = 130
EXIT_CODES = {EXIT_OK: "success", EXIT_ERROR: "data or operation error (phonedeblur.errors)",
              EXIT_USAGE: "usage error (bad command line)", EXIT_INTERRUPTED: "interrupted"}

_EPILOG = ("exit status: 0 success, 2 data or operation error, 64 usage error, 130 interrupted. "
           "`phonedeblur COMMAND --help` for a command's options; `phonedeblur completion bash` "
           "prints a shell completion script.")


class HelpFormatter(argparse.HelpFormatter):
    """Shows each option's default after its help (not for flags, ``None`` or lists), and
    marks an option without help text as a defect of this CLI (``tests/test_cli.py``).
    A description with line breaks (examples) is kept as written; others are wrapped."""

    def _fill_text(self, text, width, indent):
        if "\n" in text:
            return "".join(indent + line for line in text.splitlines(keepends=True))
        return super()._fill_text(text, width, indent)

    def _get_help_string(self, action):
        text = action.help or ""
        d = action.default
        if ("%(default)" in text or d is None or d is argparse.SUPPRESS or isinstance(d, bool)
                or isinstance(d, (list, tuple)) or not action.option_strings):
            return text
        return f"{text} (default: %(default)s)" if text else "(default: %(default)s)"


class Parser(argparse.ArgumentParser):
    """ArgumentParser with :class:`HelpFormatter` and usage errors that exit with
    :data:`EXIT_USAGE` (as JSON on stdout when ``--json`` is on the command line)."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message):
        if _json_requested(sys.argv[1:] if _ARGV is None else _ARGV):
            _emit_json_error("usage", f"{self.prog}: {message}", EXIT_USAGE)
        self.print_usage(sys.stderr)
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        sys.exit(EXIT_USAGE)


_ARGV: list[str] | None = None


def _json_requested(argv) -> bool:
    return "--json" in (argv or [])


def _emit_json_error(kind: str, message: str, code: int) -> None:
    sys.stdout.write(json.dumps({"error": {"kind": kind, "message": message, "exit_code": code}}, indent=2) + "\n")
    sys.stdout.flush()


def _command_of(argv: list[str]) -> str | None:
    """The subcommand named in ``argv`` (the first word that is not an option): the top-level
    options take no values."""
    for a in argv:
        if a == "--":
            return None
        if not a.startswith("-"):
            return a
    return None


def _add_verbose(p: argparse.ArgumentParser, dest: str) -> None:
    try:
        p.add_argument("-v", "--verbose", action="count", default=0, dest=dest,
                       help="more log output (-vv: debug); also accepted before the command")
    except argparse.ArgumentError:  # the subcommand has its own -v
        pass


def build_parser(argv: list[str] | None = None, *, full: bool = False) -> argparse.ArgumentParser:
    """The parser; only the subcommand named in ``argv`` (or all, ``full``) is imported,
    the others are listed with their one-line help."""
    parser = Parser(
        prog="phonedeblur",
        description="Remove hand-shake blur from phone photos using the phone's gyroscope and "
                    "neighbouring video frames. Start with `phonedeblur info REC` and "
                    "`phonedeblur deblur REC -o out.png`; `phonedeblur simulate` makes test sessions.",
        epilog=_EPILOG,
    )
    parser.add_argument("--version", action="version", version=f"phonedeblur {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv: debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True, parser_class=Parser)
    wanted = None if full else _command_of(list(argv or []))
    for name, (module, line) in COMMANDS.items():
        if full or name == wanted:
            importlib.import_module(f"{__name__}.{module}").add_parser(sub)
            _add_verbose(sub.choices[name], "verbose_sub")
        else:
            sub.add_parser(name, help=line, description=line, add_help=False)
    c = sub.add_parser("completion", help="print a shell completion script (bash or zsh)",
                       description="Print a completion script: `eval \"$(phonedeblur completion bash)\"` "
                                   "in ~/.bashrc; for zsh, `autoload -U bashcompinit && bashcompinit` first.")
    c.add_argument("shell", choices=["bash", "zsh"], help="the shell")
    c.set_defaults(func=_completion)
    return parser


def _completion(args) -> int:
    """A bash completion function built from the full parser: subcommands, then each
    subcommand's options and choices (files otherwise)."""
    parser = build_parser(full=True)
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    cases = []
    for name, p in sub.choices.items():
        opts, choices = [], []
        for a in p._actions:
            opts += [o for o in a.option_strings if o.startswith("--")]
            if a.option_strings and a.choices:
                choices.append(f'        {"|".join(a.option_strings)}) COMPREPLY=($(compgen -W '
                               f'"{" ".join(map(str, a.choices))}" -- "$cur")); return;;')
        cases.append(f"    {name})\n      case \"$prev\" in\n" + "\n".join(choices) +
                     ("\n" if choices else "") +
                     f"      esac\n      if [[ $cur == -* ]]; then COMPREPLY=($(compgen -W \"{' '.join(opts)}\" "
                     f"-- \"$cur\")); else COMPREPLY=($(compgen -f -- \"$cur\")); fi;;")
    script = ("# phonedeblur completion (generated by `phonedeblur completion bash`)\n"
              "_phonedeblur() {\n  local cur prev cmd i\n  cur=${COMP_WORDS[COMP_CWORD]}\n"
              "  prev=${COMP_WORDS[COMP_CWORD-1]}\n  cmd=\n"
              "  for ((i=1; i<COMP_CWORD; i++)); do [[ ${COMP_WORDS[i]} != -* ]] && { cmd=${COMP_WORDS[i]}; break; }; done\n"
              "  if [[ -z $cmd ]]; then\n"
              f"    COMPREPLY=($(compgen -W \"{' '.join(sub.choices)} --help --version -v\" -- \"$cur\")); return\n"
              "  fi\n  case \"$cmd\" in\n" + "\n".join(cases) + "\n  esac\n}\n"
              "complete -o filenames -F _phonedeblur phonedeblur\n")
    sys.stdout.write(script)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the exit status (usage errors raise ``SystemExit(64)``)."""
    global _ARGV
    argv = list(sys.argv[1:] if argv is None else argv)
    _ARGV = argv
    try:
        parser = build_parser(argv)
        args = parser.parse_args(argv)
    finally:
        _ARGV = None
    args.argv = list(argv)
    verbose = int(getattr(args, "verbose", 0) or 0) + int(getattr(args, "verbose_sub", 0) or 0)
    logging.basicConfig(level=logging.WARNING - 10 * min(verbose, 2),
                        format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    from ..errors import PhonedeblurError

    as_json = bool(getattr(args, "json", False))
    try:
        return int(args.func(args) or 0)
    except PhonedeblurError as e:
        if as_json:
            _emit_json_error(type(e).__name__, str(e), EXIT_ERROR)
        from rich.markup import escape

        from ._common import err_console
        err_console.print(f"[bold red]error:[/] {escape(str(e))}", highlight=False)
        return EXIT_ERROR
    except KeyboardInterrupt:
        if as_json:
            _emit_json_error("interrupted", "interrupted", EXIT_INTERRUPTED)
        else:
            sys.stderr.write("interrupted\n")
        return EXIT_INTERRUPTED


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
