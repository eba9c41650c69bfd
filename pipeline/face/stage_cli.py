"""The argument set every per-scan stage command shares (``scan3dmm landmarks``, ``scan3dmm
wrap``): the parser with its one-line description, the input positional and ``--id``."""
from __future__ import annotations

import argparse


def scan_stage_parser(subparsers, name: str, help: str, description: str, input_help: str,
                      id_help: str = "scan id for the record (default: folder or file name)") -> argparse.ArgumentParser:
    """A subcommand parser ``name`` with the positional ``scan`` (``input_help``) and ``--id``;
    the caller adds its own options and ``pipeline.cli.add_common``."""
    p = subparsers.add_parser(name, help=help, description=description)
    p.add_argument("scan", help=input_help)
    p.add_argument("--id", help=id_help)
    return p
