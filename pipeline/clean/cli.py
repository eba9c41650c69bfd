"""``scan3dmm clean SCAN --out DIR`` and ``scan3dmm clean-report STATUS... --out report.html``.

``clean`` writes ``DIR/clean.ply`` (vertex colours) or ``DIR/clean.obj`` + ``.mtl`` + texture
(textured scans), in millimetres, a thumbnail ``DIR/thumbnail.png`` and ``DIR/status.json``
(metrics: unit, to_mm, raw_to_clean, defect counts before/after, ``colour`` (texture / vertex /
none) and ``warnings``, e.g. a texture file the MTL names but that is missing: the scan is then
cleaned grey and the record says so). SCAN is a mesh file or a demo-data ``status.json``.
A textured scan keeps one texture: several materials' images are packed into one atlas
(``core.colour.pack_atlas``) and written as ``clean.png`` or ``clean.jpg`` beside ``clean.obj``,
referenced by ``clean.mtl``.
A scan above ``--working-max-vertices`` (default 500000) is decimated first and repaired at that
resolution (``pipeline.clean.large``): ``DIR/working.ply``, the repaired copy (quadric edge
collapse, ``pipeline.clean.working``) that the landmark and wrap stages read and whose defect
counts ``qa_after`` records, beside the full-resolution ``clean.ply`` the texture bake reads
(merged, bad faces and floating components removed; ``outputs.working``, ``metrics.working_copy``,
``metrics.full_resolution`` in the record).
"""
from __future__ import annotations

import argparse
import logging
from pathlib import Path

import numpy as np

from ..core.io import atomic_path, write_bytes
from ..core.status import read_status, run_stage, scan_id_of

log = logging.getLogger("scan3dmm.clean")


def resolve_input(path: str | Path) -> tuple[Path, str]:
    """A mesh file, or an upstream ``status.json``/folder: return (mesh path, scan id)."""
    p = Path(path)
    if p.is_dir() or p.name == "status.json":
        from ..core.status import require_ok

        st, folder = require_ok(p)
        return folder / st.outputs["mesh"], st.scan
    return p, scan_id_of(p)


def clean_one(scan: str, out: str, params, record_failure: bool = False, scan_id: str | None = None,
              working_max_vertices: int | None = None):
    """Clean ``scan`` into ``out``; a scan above ``working_max_vertices`` vertices (default
    ``working.WORKING_MAX_VERTICES``; 0: never) is decimated first and repaired at that resolution
    (``large.clean_large_scan``): the working copy the landmark and wrap stages read
    (``outputs["working"]``, ``metrics["working_copy"]``) beside the full-resolution mesh the
    texture bake reads (``outputs["mesh"]``, ``metrics["full_resolution"]``)."""
    from ..core.io import save_mesh
    from .repair import clean_arrays, mesh_of, read_scan
    from .working import WORKING_MAX_VERTICES

    out = Path(out)
    limit = WORKING_MAX_VERTICES if working_max_vertices is None else int(working_max_vertices)

    def work(st):
        src, sid = resolve_input(scan)
        st.scan = scan_id or sid
        arrays, colour, meta = read_scan(str(src))
        working = None
        if limit and len(arrays.V) > limit:   # decimate first, repair the working copy (large.py)
            from .large import clean_large_scan

            arrays, working, info, colour = clean_large_scan(arrays, colour, meta, str(src), params, limit)
        else:
            arrays, info, colour = clean_arrays(arrays, colour, meta, str(src), params)
        textured = info["has_texture"]
        name = "clean.obj" if textured else "clean.ply"
        full = mesh_of(arrays, colour)
        del arrays
        release_freed_memory()
        save_mesh(full, out / name)
        for w in info["warnings"]:
            log.warning("%s: %s", st.scan, w)
        st.outputs = {"mesh": name, "thumbnail": "thumbnail.png"}
        info["source"] = str(src)
        st.metrics = info
        shown = full
        if working is not None:
            del full
            shown = mesh_of(working, {"kind": "vertex" if working.vc is not None else None, "image": None})
            del working
            save_mesh(shown, out / info["working_copy"]["file"])
            st.outputs["working"] = info["working_copy"]["file"]
            log.info("%s: %d vertices: landmarks and wrap read the repaired working copy of %d vertices (%s), the "
                     "texture bake the full-resolution mesh", st.scan, info["n_vertices"],
                     info["working_copy"]["n_vertices"], info["working_copy"]["file"])
        try:
            write_bytes(out / "thumbnail.png", _thumbnail(_thumbnail_mesh(shown)))
        except Exception as exc:  # noqa: BLE001 - a missing picture must not fail the scan
            log.warning("%s: no thumbnail (%s)", st.scan, exc)
            st.outputs.pop("thumbnail")
        b, a = info["qa_before"], info["qa_after"]
        log.info("%s: unit %s, %d -> %d vertices; defects before %s; after %s", st.scan, info["unit"],
                 info["n_vertices_raw"], info["n_vertices"], _short(b), _short(a))

    return run_stage("clean", scan_id or scan_id_of(scan), out, work, record_failure=record_failure)


def _short(q: dict) -> str:
    keys = ["duplicate_vertices", "degenerate_faces", "non_manifold_edges", "non_manifold_vertices",
            "floating_components", "small_holes"]
    return ",".join(str(q.get(k, 0)) for k in keys)


THUMBNAIL_FACES = 300_000


def _thumbnail_mesh(tm):
    """The mesh the 192-px thumbnail is rendered from: vertex-coloured scans above
    ``THUMBNAIL_FACES`` faces are vertex-clustered (``working.cluster_decimate``) with a
    cell of sqrt(area / THUMBNAIL_FACES) (~2 faces per cell): a thumbnail pixel covers ~2 mm, and
    the render of a 10M-face scan costs seconds and a GPU-side copy for nothing."""
    if len(tm.faces) <= THUMBNAIL_FACES or "uv" in tm.metadata:
        return tm
    from .working import cluster_decimate

    return cluster_decimate(tm, float(np.sqrt(tm.area / THUMBNAIL_FACES)))


def _thumbnail(tm) -> bytes:
    """Shaded picture (in the scan's colours or texture) along the scan's least-variance axis
    (the scan's pose is still unknown)."""
    from ..core.render import thumbnail
    from ..core.report import encode_png

    V = np.asarray(tm.vertices)
    C = V - V.mean(0)
    _, _, vt = np.linalg.svd(C[:: max(1, len(C) // 5000)], full_matrices=False)
    d = vt[2]
    # Look from the side most normals face.
    if np.mean(tm.face_normals @ d) < 0:
        d = -d
    return encode_png(thumbnail(tm, direction=d, up=vt[0], size=192))


HEAP_MMAP_THRESHOLD = 1 << 30   # bytes: arrays below this come from the reusable heap
HEAP_TRIM_THRESHOLD = 1 << 31   # bytes of free heap top kept instead of returned to the kernel


def keep_freed_memory() -> bool:
    """Make glibc's ``malloc`` reuse freed memory for the repair's large temporaries instead of
    mapping fresh pages each time (``mallopt(M_MMAP_THRESHOLD)`` / ``M_TRIM_THRESHOLD``, glibc's
    documented tunables, through ``ctypes``). By default every array above 128 kB-32 MB is its
    own ``mmap``: freed, it goes back to the kernel, and the next one of that size faults in and
    zeroes new pages, which at 5 M vertices (hundreds of arrays of 40-240 MB) was 104 s of system
    time against 127 s of user time. Measured on the 1 M probe (``clean_scan``): system time
    6.6 -> 1.5 s, user time the same, peak RSS 569 -> 556 MB. A no-op (False) where the C
    library is not glibc. Hand-written: numpy offers no allocator setting for this."""
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3   # glibc malloc.h
    # each setting on its own: a glibc that caps M_MMAP_THRESHOLD (32 MiB up to 2.34) refuses it
    ok_mmap = bool(mallopt(M_MMAP_THRESHOLD, HEAP_MMAP_THRESHOLD))
    ok_trim = bool(mallopt(M_TRIM_THRESHOLD, HEAP_TRIM_THRESHOLD))
    log.info("clean: heap reuse: mmap threshold %s, trim threshold %s", "set" if ok_mmap else "refused by the C library",
             "set" if ok_trim else "refused by the C library")
    global _HEAP_REUSE
    _HEAP_REUSE = ok_mmap or ok_trim
    return ok_mmap and ok_trim


_HEAP_REUSE = False   # set by keep_freed_memory: what release_freed_memory has to undo


def release_freed_memory() -> None:
    """After the repair: the heap's free pages back to the kernel (glibc ``malloc_trim(0)``) and
    glibc's default thresholds again (128 kB: large blocks ``mmap``ed, freed ones returned), so the
    memory ``keep_freed_memory`` kept for the repair's temporaries is not held under the write and
    the decimation's own allocations (with the reuse settings left on, the 5 M probe peaked at
    6.2-6.7 GB in the working-copy phase against 2.9 GB in the repair). A no-op without glibc and
    when ``keep_freed_memory`` did not run (the default): setting the thresholds explicitly would
    turn off glibc's own adaptive mmap threshold for the write."""
    global _HEAP_REUSE
    if not _HEAP_REUSE:
        return
    _HEAP_REUSE = False
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.malloc_trim(0)
        libc.mallopt(-3, 128 * 1024)   # M_MMAP_THRESHOLD: glibc's default
        libc.mallopt(-1, 128 * 1024)   # M_TRIM_THRESHOLD: glibc's default
    except (OSError, AttributeError):
        pass


def _run(args) -> int:
    from tqdm import tqdm

    from .repair import CleanParams

    if args.reuse_heap:
        keep_freed_memory()

    params = CleanParams(max_hole_mm=args.max_hole_mm, min_component_fraction=args.min_component_fraction,
                         unit=args.unit, multiple_heads=args.multiple_heads)
    scans = args.scans
    failed = 0
    for s in tqdm(scans, desc="clean", disable=args.quiet or len(scans) < 2):
        out = args.out if len(scans) == 1 else str(Path(args.out) / scan_id_of(s))
        st = clean_one(s, out, params, record_failure=args.record_failure or len(scans) > 1, scan_id=args.id,
                       working_max_vertices=args.working_max_vertices)
        failed += not st.ok
    if failed and not args.record_failure:
        raise RuntimeError(f"{failed} of {len(scans)} scans failed (see their status.json)")
    return 0


def _report(args) -> int:
    from .report import clean_report

    clean_report([Path(p) for p in args.statuses], Path(args.out), title=args.title)
    return 0


def register(sub) -> None:
    from ..cli import add_common

    p = add_common(sub.add_parser("clean", help="repair raw scans, convert to mm, QA counts",
                                  description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter))
    p.add_argument("scans", nargs="+", metavar="SCAN", help="mesh file(s) or demo-data status.json")
    p.add_argument("--id", default=None, help="scan id to record (default: from the input)")
    p.add_argument("--unit", default=None, choices=["mm", "cm", "dm", "m", "in"],
                   help="force the input unit (inches are never detected: pass --unit in)")
    p.add_argument("--max-hole-mm", type=float, default=60.0, help="close holes with a shorter perimeter")
    p.add_argument("--multiple-heads", choices=["fail", "largest"], default="fail",
                   help="a file with several head-sized surfaces: fail (default: the file names one subject) "
                        "or keep the largest with a warning in the record")
    p.add_argument("--min-component-fraction", type=float, default=0.1,
                   help="remove components whose size is below this fraction of the largest")
    p.add_argument("--reuse-heap", action="store_true",
                   help="let malloc reuse freed memory for the repair's large arrays (measured when the whole 5 M "
                        "scan was repaired, before the decimate-first path: system time 104 -> 24 s but peak "
                        "memory 5.3 GB instead of 4.1 GB); off by default, so the memory a job requests holds")
    p.add_argument("--working-max-vertices", type=int, default=None,
                   help="above this many scan vertices decimate first and repair the decimated working copy that "
                        "landmarks and wrap read (default 500000; 0: never); the texture bake reads the "
                        "full-resolution mesh (merged, bad faces and floating components removed)")
    p.set_defaults(func=_run)
    r = add_common(sub.add_parser("clean-report", help="HTML cleaning report from clean status.json files"))
    r.add_argument("statuses", nargs="+", metavar="STATUS")
    r.add_argument("--title", default="Cleaning report")
    r.set_defaults(func=_report)
