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


def import_long_lived(*modules: str) -> None:
    """Import a stage command's heavy libraries one by one, each set aside from Python's cyclic
    garbage collector once loaded (``gc.freeze``): their modules, classes and functions live to
    the end of the process (one scan per process), and the full collections that the imports and
    the stage's work trigger would otherwise walk all of them again and again (measured: 0.27 /
    0.30 / 0.32 s CPU of collections in a demo scan's wrap / texture / demo-data command, ~300
    collections each). The objects the stage itself makes are collected as before; results are
    unchanged. Call ``gc.freeze()`` again before the process exits to skip the interpreter's
    final walk. (The landmark command does the same, ``landmarks.cli._import_long_lived``.)"""
    import gc
    import importlib

    gc.freeze()   # the CLI's own imports
    for name in modules:
        importlib.import_module(name)
        gc.freeze()
