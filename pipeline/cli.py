"""``scan3dmm <stage> INPUT... --out DIR``: every workflow rule is also a subcommand.

Each stage subpackage has a ``cli.py`` with ``register(subparsers)`` that adds its
subcommands; a subcommand's handler returns 0 or raises. Errors print one line
``scan3dmm <stage>: error: <reason>`` and exit with code 1 (2 for bad arguments).
"""
from __future__ import annotations

import argparse
import importlib
import logging
import sys

from . import __version__

# In data-flow order; the help lists subcommands in this order.
STAGE_MODULES = [
    "pipeline.data.cli",        # demo-data
    "pipeline.clean.cli",       # clean, clean-report
    "pipeline.landmarks.cli",   # landmarks (views, detection, back-projection, alignment, ears)
    "pipeline.wrap.cli",        # wrap, texture, stabilize
    "pipeline.model.cli",       # build-model (parts, pca, select_eigenvectors, blending)
    "pipeline.measure.cli",     # measure, edit-face (anthropometric measurements bound to the model)
    "pipeline.mapping.cli",     # map-edit (ILSCM)
    "pipeline.rig.cli",         # rig-transfer
    "pipeline.export.cli",      # export-head (animation-ready head GLBs)
    "pipeline.editor.cli",      # editor (browser face editor of the build's model GLBs)
    "pipeline.qa.cli",          # qa-summary (build index page + QA table of every scan)
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="scan3dmm", description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"scan3dmm {__version__}")
    sub = parser.add_subparsers(dest="stage", metavar="<stage>")
    sub.required = True
    for name in STAGE_MODULES:   # every stage ships in the package: a stage that cannot import is a bug
        importlib.import_module(name).register(sub)
    return parser


def add_common(p: argparse.ArgumentParser, out_required: bool = True) -> argparse.ArgumentParser:
    """Options every stage shares."""
    p.add_argument("--out", required=out_required, help="output folder (created)")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log lines (-vv for debug)")
    p.add_argument("-q", "--quiet", action="store_true",
                   help="warnings and errors only, no progress bar (a log file still gets the progress lines)")
    p.add_argument("--record-failure", action="store_true",
                   help="workflow mode: record a failing scan in OUT/status.json and exit 0 so the build goes on")
    return p


def setup_logging(verbose: int = 0, quiet: bool = False, logfile: str | None = None) -> None:
    level = logging.WARNING if quiet else (logging.DEBUG if verbose > 1 else logging.INFO)
    handlers: list[logging.Handler] = [logging.StreamHandler(sys.stderr)]
    if logfile:
        handlers.append(logging.FileHandler(logfile))
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s",
                        datefmt="%H:%M:%S", handlers=handlers, force=True)
    # Long steps: a bar on a terminal (not with -q), progress lines into a log file (core.progress).
    from .core.progress import configure

    configure(quiet=quiet)


def error_line(stage: str, exc: BaseException) -> str:
    """``scan3dmm <stage>: error: <reason>``; the reason names the scan when a stage failed for
    one (``run_stage`` tags the exception) and the message does not already say it."""
    from .core.status import one_line

    reason = one_line(exc)
    scan = getattr(exc, "scan3dmm_scan", None)
    if scan and scan not in reason:
        reason = f"scan {scan}: {reason}"
    return f"scan3dmm {stage}: error: {reason}"


def _terminate(signum, frame):  # noqa: ARG001
    # SIGTERM (Snakemake cancelling a job, a SLURM time limit) unwinds like Ctrl-C, so every
    # atomic writer's `finally` removes its temp file.
    from .core.status import TERMINATING

    TERMINATING.set()
    raise KeyboardInterrupt


def _exit_if_terminated() -> None:
    """After a SIGTERM has unwound the stage (every atomic writer's ``finally`` has removed its
    temp file), leave without interpreter finalization: a native module whose import the signal
    cut short (EGL, open3d, pymeshlab) can crash while being torn down, and the process then
    ends with 1 or SIGABRT instead of 130 (seen about 1 in 25 under load). Ctrl-C and in-process
    callers (tests) keep the normal return."""
    import os

    from .core.status import TERMINATING

    if TERMINATING.is_set():
        logging.shutdown()
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                pass
        os._exit(130)


def main(argv: list[str] | None = None) -> int:
    import signal
    import threading

    parser = build_parser()
    args = parser.parse_args(argv)
    setup_logging(getattr(args, "verbose", 0), getattr(args, "quiet", False))
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _terminate)
    try:
        rc = args.func(args)
    except KeyboardInterrupt:
        print(f"scan3dmm {args.stage}: interrupted", file=sys.stderr)
        _exit_if_terminated()
        return 130
    except PermissionError as exc:
        print(f"scan3dmm {args.stage}: error: {exc}", file=sys.stderr)
        return 1
    except Exception as exc:  # noqa: BLE001 - one-line reason, non-zero exit
        from .core.status import TERMINATING

        if TERMINATING.is_set():
            print(f"scan3dmm {args.stage}: interrupted", file=sys.stderr)
            _exit_if_terminated()
            return 130
        from .core.status import one_line

        logging.getLogger("scan3dmm").debug("traceback", exc_info=True)
        print(error_line(args.stage, exc), file=sys.stderr)
        return 1
    if argv is None:   # this process is the command: it ends here, no final walk over what is alive
        import gc

        gc.freeze()
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
