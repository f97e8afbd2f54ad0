"""The ``hspose`` command line: argv → arguments → one function call per subcommand.

Each subcommand lives in its own module of this package and defines ``NAME``, ``HELP``,
``add_arguments(parser)`` and ``run(args) -> int``. Modules import their heavy dependencies
inside ``run`` so that ``hspose --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import pkgutil
import sys

import hspose

__all__ = ["main", "build_parser", "describe_os_error"]


def _command_modules():
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        if not info.name.startswith("_"):
            yield importlib.import_module(f"{__name__}.{info.name}")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hspose",
        description="HS-Pose: category-level 6D object pose and size from a segmented depth cloud.",
    )
    parser.add_argument("--version", action="version", version=f"hspose {hspose.__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module in _command_modules():
        p = sub.add_parser(module.NAME, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    from hspose.process import prefer_passive_wait

    # The entry point, not the library, sets the process's OpenMP policy: before any subcommand
    # module (or torch) is imported, since libgomp reads it once when it loads.
    prefer_passive_wait()
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    if not getattr(args, "_run", None):
        parser.print_help()
        return 0
    from hspose.process import configure_process

    configure_process()  # heap retention (hspose.allocator); a subcommand's --threads sets the count
    from hspose.extras import MissingExtra

    try:
        return int(args._run(args) or 0)
    except (ValueError, MissingExtra) as error:
        # Bad input and missing extras are reported in one line, never as a traceback deep inside.
        logging.getLogger("hspose").error("%s", error)
        return 2
    except OSError as error:
        # Unreadable inputs, unwritable outputs, a full disk: one line naming the path.
        logging.getLogger("hspose").error("%s", describe_os_error(error))
        return 2


def describe_os_error(error: OSError) -> str:
    """``path: reason`` for an OSError (both paths of a failed rename), else its text."""
    if error.filename is None:
        return str(error)
    names = f"{error.filename} -> {error.filename2}" if error.filename2 is not None else f"{error.filename}"
    return f"{names}: {error.strerror or error}"


if __name__ == "__main__":
    sys.exit(main())
