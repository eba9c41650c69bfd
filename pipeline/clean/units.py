"""Unit detection for head scans.

Scanner exports come in mm, cm, dm or m with nothing in the file to say which. A human head
(with some neck) measures about 150-400 mm along its largest extent, so the unit is the one that
puts the scan's size nearest, on a log scale, to a reference head size of 250 mm. Neighbouring
units are 10x apart, so the decision is safe for any head-sized object between ~80 mm and
~790 mm: a face-only scan (~150 mm) and a head-and-shoulders scan (~450 mm) both resolve.
The size is the largest extent of the largest connected component's oriented bounding box, so
floating junk far away cannot inflate it (components of the vertex positions: an STL's triangle
soup has a vertex per face corner).
"""
from __future__ import annotations

import numpy as np

UNIT_TO_MM = {"mm": 1.0, "cm": 10.0, "dm": 100.0, "m": 1000.0}
FORCED_UNITS = UNIT_TO_MM | {"in": 25.4}   # inches only when asked for: 2.5x from cm, too close to detect
REFERENCE_HEAD_MM = 250.0
PLAUSIBLE_MM = (80.0, 790.0)    # the sizes the detection resolves safely (module docstring)
FULL_HEAD_MM = (170.0, 450.0)   # a whole head with some neck


def scan_size(vertices: np.ndarray, faces: np.ndarray | None = None) -> float:
    """Largest extent of the largest connected component (oriented bounding box); components by
    ``geometry.topology.vertex_components`` (sparse connected components, linear time)."""
    from ..geometry.topology import vertex_components

    V = np.asarray(vertices, float)
    if faces is not None and len(faces):
        F = np.asarray(faces)        # int32 as the clean arrays hold them: no int64 copy
        if len(V) > len(F):
            # more vertices than faces: not an indexed head surface (that has about half as many)
            # but a triangle soup, as every STL stores it (3 vertices a face): its components are
            # single triangles until the vertices at the same position are one
            from .repair import _unique_rows

            first, inv = _unique_rows(V)
            V, F = V[first], inv[F]
        ncomp, lab = vertex_components(F, len(V))
        big = np.bincount(lab[F[:, 0]], minlength=ncomp).argmax()
        used = np.zeros(len(V), bool)
        used[F.ravel()] = True
        V = V[used & (lab == big)]
    if len(V) < 4:
        return float(np.ptp(V, axis=0).max()) if len(V) else 0.0
    # PCA-oriented extent: robust to any rotation of the scan.
    C = V - V.mean(0)
    _, _, vt = np.linalg.svd(C[:: max(1, len(C) // 20000)], full_matrices=False)
    return float(np.ptp(C @ vt.T, axis=0).max())


def unit_warning(size: float, unit: str) -> str | None:
    """A warning when the detected unit is doubtful (None when the size is unremarkable):
    the head fits no unit (outside ``PLAUSIBLE_MM`` in every unit), or it is smaller than a
    whole head in the detected cm but a whole head if the file were in inches (a face-only
    scan in cm looks the same: the user must say)."""
    size_mm = size * UNIT_TO_MM[unit]
    if not PLAUSIBLE_MM[0] <= size_mm <= PLAUSIBLE_MM[1]:
        return (f"head size {size:.4g} file units fits no unit: read as {unit} it is {size_mm:.0f} mm "
                f"(a head is {PLAUSIBLE_MM[0]:.0f}-{PLAUSIBLE_MM[1]:.0f} mm); check the scan or pass --unit")
    if unit == "cm" and size_mm < FULL_HEAD_MM[0] and FULL_HEAD_MM[0] <= size * 25.4 <= FULL_HEAD_MM[1]:
        return (f"head size {size:.4g} file units read as cm is {size_mm:.0f} mm, small for a whole head; "
                f"in inches it would be {size * 25.4:.0f} mm: if the file is in inches pass --unit in")
    return None


def detect_unit(vertices: np.ndarray, faces: np.ndarray | None = None) -> tuple[str, float, float]:
    """Return ``(unit, to_mm, size_in_file_units)`` for a head scan."""
    size = scan_size(vertices, faces)
    if not np.isfinite(size) or size <= 0:
        raise ValueError("scan has zero size; cannot detect its unit")
    unit = min(UNIT_TO_MM, key=lambda u: abs(np.log(size * UNIT_TO_MM[u] / REFERENCE_HEAD_MM)))
    return unit, UNIT_TO_MM[unit], size
