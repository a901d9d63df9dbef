"""The ``softarm`` command line.

Subcommands (more to come: ``experiment``, ``bench``, ``recordings``; each is an
``add_<name>_parser`` function that registers its arguments and a handler)::

    softarm serve [--plant grub|king-louie|baxter] [--host 127.0.0.1]
                  [--port 8000] [--viser-port 8080] [-v]

Heavy modules (numpy, viser, uvicorn) are imported inside the handlers, after
:func:`main` has set the process environment (one BLAS thread: the loop's
matrices are tiny and BLAS threads only add latency).
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from collections.abc import Sequence

__all__ = ["main", "build_parser"]

PLANT_CHOICES = ("grub", "king-louie", "baxter")  # plant.PLANT_NAMES, without importing numpy yet


def _cmd_serve(args: argparse.Namespace) -> int:
    """Run the console until Ctrl-C / SIGTERM."""
    # A shorter GIL switch interval lets the 1 kHz loop thread wake on time while
    # the viewer and the servers compute (the default is 5 ms).
    sys.setswitchinterval(0.001)

    from console.serve import PortInUseError, ServeUrls, serve

    def on_ready(urls: ServeUrls) -> None:
        print(f"softarm console: {args.plant}", flush=True)
        print(f"  operator page: {urls.console_url}", flush=True)
        print(f"  3D view:       {urls.viser_url}", flush=True)
        print(f"  API docs:      {urls.docs_url}", flush=True)
        print("Press Ctrl-C to stop.", flush=True)

    try:
        serve(args.plant, host=args.host, port=args.port, viser_port=args.viser_port, on_ready=on_ready)
    except PortInUseError as err:
        print(f"softarm serve: {err}", file=sys.stderr, flush=True)
        return 1
    except KeyboardInterrupt:
        print("softarm console: stop forced.", file=sys.stderr, flush=True)
        return 130
    print("softarm console stopped.", flush=True)
    return 0


def _common_options() -> argparse.ArgumentParser:
    """Options every subcommand takes."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    return common


def add_serve_parser(subparsers: argparse._SubParsersAction) -> None:
    """``softarm serve``: the live console (REST API, operator page, 3D view)."""
    p = subparsers.add_parser(
        "serve",
        parents=[_common_options()],
        help="run the live console: REST API, operator page and viser 3D view",
        description="Simulate a plant in real time and serve the operator page, the REST API "
        "(docs at /docs) and the viser 3D view, until Ctrl-C.",
    )
    p.add_argument("--plant", choices=PLANT_CHOICES, default="king-louie", help="plant to start with")
    p.add_argument("--host", default="127.0.0.1", help="interface to listen on (default: %(default)s)")
    p.add_argument(
        "--port", type=int, default=8000, help="REST API and operator page port (default: %(default)s)"
    )
    p.add_argument(
        "--viser-port",
        type=int,
        default=8080,
        help="viser port; the next free one is taken if busy (default: %(default)s)",
    )
    p.set_defaults(handler=_cmd_serve)


def build_parser() -> argparse.ArgumentParser:
    """The ``softarm`` argument parser with all subcommands."""
    parser = argparse.ArgumentParser(
        prog="softarm", description="Lab console for pneumatic soft robot arms."
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    add_serve_parser(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``softarm`` console script; returns the exit status."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy is imported
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    return int(args.handler(args))


if __name__ == "__main__":
    sys.exit(main())
