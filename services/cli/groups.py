"""Shared ``dreamctl`` command groups that several services add to: ``serve NAME`` and ``bench NAME``.

A service's CLI module does, inside its ``register(sub)``::

    serve = subgroup(sub, "serve", "run a service's HTTP API")
    p = serve.add_parser("retarget", help="the retarget API")
    add_serve_arguments(p, default_port=8101)
    p.set_defaults(func=_serve)            # _serve calls run_app("services.retarget.app:create_app", args)

CLI modules must import lightly (no torch/JAX at import time): the whole CLI is built on every call.
"""

from __future__ import annotations

import argparse
import importlib
from typing import Any

__all__ = ["add_serve_arguments", "run_app", "subgroup"]


def subgroup(sub: argparse._SubParsersAction, name: str, help: str) -> argparse._SubParsersAction:
    """Get or create the sub-parsers of a shared group (``serve``, ``bench``)."""
    if name in sub.choices:
        return sub.choices[name]._dreamctl_group  # type: ignore[attr-defined, no-any-return]
    parser = sub.add_parser(name, help=help)
    group = parser.add_subparsers(dest=f"{name}_target", metavar="NAME", required=True)
    parser._dreamctl_group = group  # type: ignore[attr-defined]
    return group


def add_serve_arguments(parser: argparse.ArgumentParser, default_port: int) -> None:
    """``--host`` / ``--port`` / ``--log-level`` for a ``serve`` subcommand."""
    parser.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=default_port, help=f"port (default {default_port})")
    parser.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])


def run_app(factory: str, args: argparse.Namespace, **factory_kwargs: Any) -> int:
    """Import ``module:function``, build the FastAPI app and serve it with uvicorn until stopped."""
    import uvicorn

    module, func = factory.split(":")
    app = getattr(importlib.import_module(module), func)(**factory_kwargs)
    uvicorn.run(app, host=args.host, port=args.port, log_level=args.log_level, log_config=None)
    return 0
