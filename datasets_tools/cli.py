"""``python -m datasets_tools``: the dataset construction commands."""

from __future__ import annotations

import argparse

from .synthtown import cli as synthtown_cli


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m datasets_tools",
        description="Build aerial-ground place-recognition datasets: raw driving logs + aerial tiles.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    synthtown_cli.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)
