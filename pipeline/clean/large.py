"""Scans above the working-copy threshold: decimate first, repair at the working resolution.

A structured-light or photogrammetry head of 3-10 M vertices samples the surface every
0.1-0.3 mm; the landmark stage and the wrap read a decimated working copy of it
(``working.py``), and only the texture bake reads the full resolution. Repairing all of it
(every step of ``repair.py`` on 5 M vertices) cost 144-231 s CPU and 4.1 GB, for a mesh whose
topology no later stage reads. So a scan with more than ``max_vertices`` vertices is cleaned
in two parts:

* **full resolution**, the colour source of the texture bake, gets the vectorised steps the
  bake needs and the decimation must start from: unit (``units.detect_unit``), vertices at the
  same position merged (``steps.merge_vertices``: a crack of duplicated vertices would stay a
  crack in the copy), faces with a repeated vertex, zero area or another face's vertex set
  removed (``steps.remove_bad_faces``), floating components removed (``steps.
  remove_small_components``, the clean stage's rule); with ``multiple_heads="largest"`` and
  several heads found, the largest kept as in the copy. Not done at full resolution (the
  record says so, ``metrics.full_resolution``): faces on non-manifold elements, hole closing,
  orientation. The bake takes the closest surface point of each texel, which none of these
  changes by more than the hole's rim (a small hole's texels take the rim's colour);
* **the working copy**: the full-resolution mesh decimated to ``max_vertices`` by quadric edge
  collapse (``working.decimate``, Garland & Heckbert 1997), then repaired by the full
  ``repair.repair_arrays`` (non-manifold faces, components, holes at the 1 mm scale,
  orientation, several heads, outward), so it is the clean mesh with every defect class 0, as
  a scan of normal size; ``qa_after`` is its count (``metrics.qa_after_mesh``).

``qa_before`` counts the raw scan at full resolution as ``repair._repair_elements`` counts a
scan of normal size (the same numbers: the element classes from the merge and bad-face steps,
the rest from one edge sort, ``repair.topology_counts``); the count after is the working copy's.
"""
from __future__ import annotations

import logging

import numpy as np

log = logging.getLogger("scan3dmm.clean")

def clean_large_scan(mesh, colour: dict, meta: dict, path: str, params, max_vertices: int):
    """Clean a scan read by ``repair.read_scan`` with more than ``max_vertices`` vertices (module
    docstring). Returns ``(full, work, info, colour)``: the full-resolution arrays (mm, changed in
    place) and the repaired working copy (``steps.ScanArrays`` with vertex colours), the record's
    metrics (``working_copy``, ``full_resolution``) and the colour dict of ``read_scan``. A scan
    that is above ``max_vertices`` only as read (its duplicated vertices merged, it is not: an STL
    or unindexed OBJ) is repaired at full resolution like a normal-size scan (``work`` None)."""
    from . import steps as S
    from ..geometry.topology import vertex_components
    from .repair import (QA_ORDER, edge_topology, merge_and_count_elements, repair_arrays, scan_info, scan_unit,
                         topology_counts)
    from .working import WORKING_NAME, decimate, transfer_vertex_colours

    n_raw = (len(mesh.V), len(mesh.F))
    unit, to_mm, size, unit_note = scan_unit(mesh, params, path)
    if to_mm != 1.0:
        mesh.V *= to_mm
    before = merge_and_count_elements(mesh, "full_")
    mesh.drop_unreferenced()
    with S.step(mesh, "full_count_before"):
        comps = vertex_components(mesh.F, len(mesh.V))
        topo = edge_topology(mesh.F, len(mesh.V))    # not kept in ``mesh``: no later step at full size needs it
        before.update(topology_counts(mesh.V, mesh.F, topo, params.min_component_fraction, params.max_hole_mm,
                                      components=comps))
        del topo
        before = {k: before[k] for k in QA_ORDER}
    if len(mesh.V) <= max_vertices:
        # a normal-size head once merged (an STL or unindexed OBJ stores 3 vertices a face): the
        # whole repair at full resolution, as ``repair.clean_arrays`` does; no working copy
        del comps
        _, after, head_warning = repair_arrays(mesh, params, path)
        info = scan_info(mesh, colour, meta, params, n_raw, (unit, to_mm, size), before, after,
                         [unit_note, head_warning])
        log.info("%s: %d vertices as read, %d once merged: repaired at full resolution, no working copy",
                 path, n_raw[0], len(mesh.V))
        return mesh, None, info, colour
    with S.step(mesh, "decimate"):
        Vd, Fd, n_folded = decimate(mesh.V, mesh.F, max_vertices)
        work = S.ScanArrays(Vd, Fd)
        work.steps = mesh.steps
        del Vd, Fd
    with S.step(mesh, "colour_copy"):
        work.vc = transfer_vertex_colours(mesh, colour, work.V)
    _, after, head_warning = repair_arrays(work, params, path, cut_filled_duplicates=True)
    with S.step(mesh, "full_components"):
        n_floating = S.remove_small_components(mesh, params.min_component_fraction, comps)
        del comps
        n_dropped_heads = 0
        if head_warning:   # several heads, the largest kept in the copy: keep it at full resolution too
            n_dropped_heads = _keep_largest_head(mesh)
        mesh.drop_unreferenced()
    info = scan_info(mesh, colour, meta, params, n_raw, (unit, to_mm, size), before, after,
                     [unit_note, head_warning])
    info["qa_after_mesh"] = WORKING_NAME
    info["working_copy"] = {"file": WORKING_NAME, "method": "quadric edge collapse (fast-simplification) of the "
                            "merged full-resolution scan, then the full repair", "max_vertices": int(max_vertices),
                            "n_vertices": int(len(work.V)), "n_faces": int(len(work.F)),
                            "folded_faces_removed": int(n_folded), "n_vertices_full": int(len(mesh.V))}
    info["full_resolution"] = {
        "n_vertices": int(len(mesh.V)), "n_faces": int(len(mesh.F)),
        "done": ["unit", "duplicate vertices merged", "degenerate and duplicate faces removed",
                 f"{n_floating} floating components removed"]
        + ([f"{n_dropped_heads} other heads removed"] if n_dropped_heads else []),
        "not_done": "faces on non-manifold elements, hole closing, orientation (the working copy has them): "
                    "the texture bake's colour source only"}
    log.info("%s: %d vertices: repaired at %d (working copy, %s); full resolution merged, bad faces and %d floating "
             "components removed", path, len(mesh.V), len(work.V), WORKING_NAME, n_floating)
    return mesh, work, info, colour


def _keep_largest_head(mesh) -> int:
    """Keep the largest head-sized component of the full-resolution arrays (``heads.head_components``);
    returns the number of other heads removed."""
    from .heads import head_components

    heads = head_components(mesh.V, mesh.F)
    if heads.n_heads < 2:
        return 0
    keep = np.zeros(len(mesh.F), bool)
    keep[heads.faces[0]] = True
    mesh.keep_faces(keep)
    return heads.n_heads - 1
