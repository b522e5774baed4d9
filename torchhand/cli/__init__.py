"""The ``torchhand`` command line: parses arguments, calls the library, prints one-line errors.

One module per command (:mod:`torchhand.cli.track`, ...), each with ``HELP``, ``add_arguments(parser)`` and
``run(args) -> exit code``; they hold no algorithm. What several share is :mod:`torchhand.cli.common`. Building
the parser (``--help``) imports none of the heavy layers: each command imports the library inside ``run``.
"""

from __future__ import annotations

import argparse
import signal
import sys

from torchhand.cli import bench, calibrate, carve, demo, generate, model, simulate, track, view
from torchhand.cli import eval as eval_command
from torchhand.cli.common import CliError, warn
from torchhand.errors import TorchhandError
from torchhand.version import __version__

__all__ = ["main", "build_parser", "COMMANDS"]

#: the commands in the order ``--help`` lists them: name and module
COMMANDS = [
    ("demo", demo),
    ("model", model),
    ("simulate", simulate),
    ("carve", carve),
    ("track", track),
    ("calibrate", calibrate),
    ("bench", bench),
    ("eval", eval_command),
    ("generate", generate),
    ("view", view),
]
#: commands whose arguments pass through to another entry point, ``--help`` included
_PASS_THROUGH = ("bench",)


class _Parser(argparse.ArgumentParser):
    """An argument parser whose usage errors are one line, like the commands' errors (``--help`` has the rest)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="torchhand",
        description="Hand pose estimation from voxel data by Expectation-Constrained-Maximization.",
    )
    parser.add_argument("--version", action="version", version=f"torchhand {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module in COMMANDS:
        p = sub.add_parser(name, help=module.HELP, description=module.HELP, add_help=name not in _PASS_THROUGH)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def _parse(parser: argparse.ArgumentParser, argv: list[str] | None) -> argparse.Namespace:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] in _PASS_THROUGH:  # everything after the command is its entry point's, --help too
        module = dict(COMMANDS)[argv[0]]
        return argparse.Namespace(command=argv[0], arguments=argv[1:], _run=module.run)
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = _parse(parser, argv)
    if getattr(args, "_run", None) is None:
        parser.print_help()
        return 2
    previous = _sigterm_like_ctrl_c()
    try:
        return int(_run_showing_warnings(args) or 0)
    except (TorchhandError, CliError, OSError) as e:
        print(f"torchhand {args.command}: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as e:  # Ctrl-C, or SIGTERM as atomic.Interrupted: temporary files are removed
        signum = int(getattr(e, "signum", signal.SIGINT))
        word = "terminated" if signum == signal.SIGTERM else "interrupted"
        print(f"torchhand {args.command}: {word}", file=sys.stderr)
        return 128 + signum  # 130 for SIGINT, 143 for SIGTERM, as the shell reports a process killed by them
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _sigterm_like_ctrl_c():
    """Handle SIGTERM like Ctrl-C while a command runs (an exception, so that writes clean up); returns the
    previous handler (None when not in the main thread, where handlers cannot be set)."""
    from torchhand.atomic import raise_interrupted

    try:
        return signal.signal(signal.SIGTERM, raise_interrupted)
    except ValueError:
        return None


def _run_showing_warnings(args: argparse.Namespace) -> int:
    """Run the command; the package's warnings (:class:`~torchhand.errors.TorchhandWarning`: clamped input, a hand
    outside an image, a file without a hand) become one line each on stderr, other warnings show as usual."""
    import warnings

    from torchhand.errors import TorchhandWarning

    with warnings.catch_warnings():
        warnings.simplefilter("always", TorchhandWarning)
        show = warnings.showwarning

        def one_line(message, category, filename, lineno, file=None, line=None):
            if issubclass(category, TorchhandWarning):
                warn(args, str(message))
            else:
                show(message, category, filename, lineno, file, line)

        warnings.showwarning = one_line
        return args._run(args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
