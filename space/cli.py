"""The ``space`` command: one entry point with subcommands."""

from __future__ import annotations

import argparse
import sys

from space.errors import SpaceError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="space", description=__doc__)
    parser.add_subparsers(dest="command", required=True)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except SpaceError as exc:
        print(f"space {args.command}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
