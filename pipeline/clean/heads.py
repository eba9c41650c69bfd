"""Several heads in one scan file: find head-sized connected components.

A scan file that holds two subjects (two captures merged into one file, a bust beside a head,
a scene exported whole) passes every repair step, because each head is a large, clean
component; the landmark stage would then pick one silently. Cleaning counts the head-sized
components first and applies the ``multiple_heads`` policy:

* ``"fail"`` (default): the scan fails with a reason naming the file, the number of heads and
  their sizes. Default because the manifest names one subject per file: keeping the wrong one
  would put another person's face into the dataset without a trace.
* ``"largest"``: keep the component with the largest surface area, drop the others, and record
  a warning (status metrics ``warnings``, the cleaning report).

Components come from ``geometry.topology.vertex_components`` (``scipy.sparse.csgraph`` on the vertex graph,
linear time; the mesh is repaired first, so vertex and edge connectivity agree).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MULTIPLE_HEADS = ("fail", "largest")


@dataclass
class HeadComponents:
    faces: list[np.ndarray]      # face indices of each head-sized component, largest area first
    area_mm2: np.ndarray         # surface area of each
    extent_mm: np.ndarray        # bounding-box diagonal of each

    @property
    def n_heads(self) -> int:
        return len(self.faces)

    def describe(self) -> str:
        return ", ".join(f"{e:.0f} mm across / {a / 100:.0f} cm^2" for a, e in zip(self.area_mm2, self.extent_mm))


def head_components(V: np.ndarray, F: np.ndarray, min_extent_mm: float = 120.0,
                    min_area_fraction: float = 0.25, components: tuple[int, np.ndarray] | None = None) -> HeadComponents:
    """Components that could each be a head: bounding diagonal >= ``min_extent_mm`` (a face
    scan is ~150-250 mm across) and area >= ``min_area_fraction`` of the largest component's
    (junk and detached ears or hair are far smaller). ``V`` in mm; ``components``: the
    ``vertex_components`` of ``F`` when the caller has them."""
    from ..geometry.topology import vertex_components
    from .repair import _face_areas

    V, F = np.asarray(V, float), np.asarray(F)
    if len(F) == 0:
        return HeadComponents([], np.zeros(0), np.zeros(0))
    ncomp, vlab = components if components is not None else vertex_components(F, len(V))
    flab = vlab[F[:, 0]]
    area = np.bincount(flab, weights=_face_areas(V, F), minlength=ncomp)
    cand = np.flatnonzero(area >= min_area_fraction * area.max())   # few: extents only for these
    extent = np.zeros(ncomp)
    comps = {}
    for i in cand:
        comps[i] = np.flatnonzero(flab == i)
        extent[i] = np.linalg.norm(np.ptp(V[(vlab == i) & (np.bincount(F.ravel(), minlength=len(V)) > 0)], axis=0))
    keep = (extent >= min_extent_mm) & (area >= min_area_fraction * area.max())
    order = [i for i in np.argsort(-area, kind="stable") if keep[i]]
    return HeadComponents([np.asarray(comps[i]) for i in order], area[order], extent[order])
