"""Per-scan stage records: the contract between workflow rules.

Every per-scan stage writes ``<out>/status.json``::

    {"stage": "clean", "scan": "s000", "ok": true, "reason": null,
     "outputs": {"mesh": "clean.ply", ...},   # paths relative to <out>
     "metrics": {...}, "seconds": 1.23, "version": "0.1.0"}

A failing scan writes ``ok: false`` with a one-line reason instead of crashing the build, so
the rest of the dataset goes on and reports list what failed and why. A downstream stage that
receives a failed upstream record fails alone with ``upstream <stage> failed for <scan>: <reason>``.
"""
from __future__ import annotations

import logging
import threading
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

from .io import read_json, write_json

log = logging.getLogger("scan3dmm")


class StageError(RuntimeError):
    """An expected, explainable failure of one scan in one stage (message is the reason)."""


class UpstreamFailed(StageError):
    pass


@dataclass
class StageStatus:
    stage: str
    scan: str
    ok: bool = True
    reason: str | None = None
    outputs: dict[str, str] = field(default_factory=dict)
    metrics: dict[str, Any] = field(default_factory=dict)
    seconds: float = 0.0
    version: str = ""

    def write(self, out_dir: str | Path) -> Path:
        from .. import __version__

        self.version = __version__
        return write_json(Path(out_dir) / "status.json", asdict(self))

    def output(self, out_dir: str | Path, key: str) -> Path:
        return Path(out_dir) / self.outputs[key]


def read_status(path: str | Path) -> StageStatus:
    """Read a ``status.json`` (or the one inside a folder)."""
    path = Path(path)
    if path.is_dir():
        path = path / "status.json"
    data = read_json(path)
    return StageStatus(**{k: data.get(k) for k in StageStatus.__dataclass_fields__ if k in data})


def require_ok(path: str | Path) -> tuple[StageStatus, Path]:
    """Return an upstream record and its folder, raising ``UpstreamFailed`` if it failed."""
    st = read_status(path)
    folder = Path(path) if Path(path).is_dir() else Path(path).parent
    if not st.ok:
        raise UpstreamFailed(f"upstream {st.stage} failed for {st.scan}: {st.reason}")
    return st, folder


GENERIC_STEMS = {"scan", "clean", "aligned", "wrapped", "stabilized", "mesh", "head"}


def scan_id_of(path: str | Path) -> str:
    """The scan id an input stands for: the ``scan`` field of an upstream record (a
    ``status.json`` or a folder holding one), else the file stem, or the folder name when the
    stem is a stage's generic file name (``results/clean/s007/clean.ply`` -> ``s007``)."""
    path = Path(path)
    record = path / "status.json" if path.is_dir() else path
    if record.name == "status.json" and record.is_file():
        try:
            scan = read_json(record).get("scan")
        except Exception:  # noqa: BLE001 - an unreadable record is reported by require_ok
            scan = None
        if scan:
            return str(scan)
        return record.parent.name
    if path.is_dir():
        return path.name
    return path.parent.name if path.stem in GENERIC_STEMS else path.stem


def one_line(exc: BaseException) -> str:
    msg = str(exc).strip().splitlines()
    text = msg[0] if msg else ""
    if isinstance(exc, (StageError, ValueError, FileNotFoundError)) and text:
        return text
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


# Set by the CLI's SIGTERM handler: an exception raised while terminating (a KeyboardInterrupt
# turned into ImportError by a native module being imported) is an interruption, not a failure.
TERMINATING = threading.Event()

OUTPUTS_MANIFEST = ".outputs.json"   # the files the last run wrote (Snakemake may delete status.json)


def check_writable(out_dir: Path) -> None:
    """Create ``out_dir`` and prove a file can be written there, before any work is done."""
    import tempfile

    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out_dir, prefix=".probe.", delete=True):
            pass
    except OSError as exc:
        raise PermissionError(f"{out_dir}: output folder is not writable ({exc.strerror or exc})") from None


def _previous_outputs(out_dir: Path, stage: str) -> tuple[set[Path], list[str]]:
    """Files a previous run of ``stage`` recorded in ``out_dir`` (its record and the manifest),
    and which of those two files belong to that stage (another stage's record is left alone:
    a folder may hold the input of this stage)."""
    found: set[Path] = set()
    mine = []
    for name in ("status.json", OUTPUTS_MANIFEST):
        path = out_dir / name
        if not path.is_file():
            continue
        try:
            data = read_json(path)
        except Exception:  # noqa: BLE001 - an unreadable old record is simply replaced
            mine.append(name)
            continue
        if not isinstance(data, dict) or data.get("stage") != stage:
            continue
        mine.append(name)
        outs = data.get("outputs", {})
        for rel in (outs.values() if isinstance(outs, dict) else outs):
            if isinstance(rel, str):
                found.add(out_dir / rel)
    return found, mine


def remove_stale_outputs(out_dir: Path, stage: str) -> list[str]:
    """Delete what a previous run of ``stage`` wrote into ``out_dir`` (files inside the folder
    only) and its record, so a rerun that fails or is killed never leaves the old outputs
    beside a new record: outputs and record are one unit."""
    root = out_dir.resolve()
    removed = []
    found, mine = _previous_outputs(out_dir, stage)
    for path in sorted(found):
        try:
            inside = path.resolve().is_relative_to(root)
        except OSError:
            inside = False
        if inside and path.is_file():
            path.unlink()
            removed.append(path.name)
    for name in mine:
        (out_dir / name).unlink(missing_ok=True)
    return removed


def run_stage(stage: str, scan: str, out_dir: str | Path, fn: Callable[[StageStatus], None],
              record_failure: bool = False) -> StageStatus:
    """Run ``fn(status)`` for one scan, timing it and writing ``status.json``.

    ``fn`` fills ``status.outputs`` and ``status.metrics``. On an exception the record gets
    ``ok=False`` and the one-line reason; with ``record_failure`` the failure is only recorded
    (workflow mode, the build goes on), otherwise it is re-raised after recording.

    Before the work: the output folder must be writable (checked first, so an unwritable folder
    fails in milliseconds and names the folder), and what a previous run recorded there is
    removed (``remove_stale_outputs``). Besides ``status.json`` a hidden manifest lists the
    outputs, because Snakemake deletes a job's declared output (the record) when it starts it.
    """
    out_dir = Path(out_dir)
    check_writable(out_dir)
    stale = remove_stale_outputs(out_dir, stage)
    if stale:
        log.debug("%s %s: removed %d outputs of the previous run", stage, scan, len(stale))
    st = StageStatus(stage=stage, scan=scan)
    t0 = time.perf_counter()
    try:
        fn(st)
    except Exception as exc:  # noqa: BLE001 - every failure becomes a record
        if TERMINATING.is_set():   # interrupted, not failed: no record, the rerun redoes the scan
            raise KeyboardInterrupt from exc
        st.ok = False
        st.reason = one_line(exc)
        log.error("%s %s failed: %s", stage, scan, st.reason)
        log.debug("%s", traceback.format_exc())
        st.seconds = round(time.perf_counter() - t0, 3)
        # what the failed run wrote before failing is not an output
        for rel in st.outputs.values():
            if isinstance(rel, str) and (out_dir / rel).resolve().is_relative_to(out_dir.resolve()):
                (out_dir / rel).unlink(missing_ok=True)
        st.outputs = {}
        st.write(out_dir)
        if not record_failure:
            exc.scan3dmm_scan = scan   # the CLI's error line names the scan
            raise
        return st
    st.seconds = round(time.perf_counter() - t0, 3)
    write_json(out_dir / OUTPUTS_MANIFEST, {"stage": stage, "scan": scan,
                                            "outputs": [v for v in st.outputs.values() if isinstance(v, str)]})
    st.write(out_dir)
    log.info("%s %s done in %.1f s", stage, scan, st.seconds)
    return st
