"""The ``dreamctl`` command line: one entry point, one subcommand group per service."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from protos.errors import InvalidInput

__all__ = ["CLI_MODULES", "build_parser", "main"]

CLI_MODULES: tuple[str, ...] = (
    "services.cli.data",
    "services.cli.motion",
    "services.retarget.cli",
    "services.robot_gateway.cli",
    "services.prior.cli",
    "services.trainer.cli",
    "services.cli.up",
    "services.demo.cli",
)
"""Modules whose ``register(subparsers)`` adds commands; each imports lightly (no torch/JAX)."""


def build_parser() -> argparse.ArgumentParser:
    """Build the top-level parser; each module adds its own subcommands."""
    parser = argparse.ArgumentParser(
        prog="dreamctl",
        description="DreamControl-v2 services: human motion capture to autonomous humanoid skills.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in CLI_MODULES:
        importlib.import_module(module).register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    from services.common.logging import setup_logging

    setup_logging("DEBUG" if args.verbose else "INFO", service=f"dreamctl-{args.command}")
    try:
        return int(args.func(args) or 0)
    except (InvalidInput, FileNotFoundError) as exc:
        print(f"dreamctl: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
