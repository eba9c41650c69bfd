"""Facial parts on the base mesh and their transition rings (thesis section 4.1, Fig. 4.1).

The part-based model splits the head into five parts: eyes, nose, mouth, ears and the facial
mask (everything else, here the rest of the ICT face *and* head/neck). Each small part is a
landmark-seeded geodesic region: the heat-method geodesic distance (libigl) from the part's
landmark vertices, divided by a radius in units of the inter-ocular distance, and every vertex
goes to the part with the smallest normalised distance if that is below one. Small islands are
merged into their surroundings so each part is a clean patch.

Around each small part three vertex rings (graph hops 1, 2, 3 from the part) form the
transition zone with blending weights beta = 0.75, 0.5, 0.25 for that part; the fourth ring is
the *fixed ring*: mask-only vertices that are the Dirichlet boundary of the Laplacian blending
(eq. 4.5). The mask's own weight is ``1 - max_d beta_d`` and the weights are normalised per
vertex (they overlap where two parts' rings meet, e.g. between eyes and nose).

Written by hand: the region growing and ring bookkeeping are the thesis's segmentation; the
geodesics come from libigl and the graph operations from scipy.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from ..face.base_model import MODELS_DIR
from ..geometry.geodesic import HeatGeodesics
from ..geometry.topology import components, grow, hop_distance, vertex_adjacency
from ..core.io import save_npz

log = logging.getLogger("scan3dmm.model")

PART_NAMES = ("eyes", "nose", "mouth", "ears", "facial_mask")
MASK = len(PART_NAMES) - 1
BETAS = (0.75, 0.5, 0.25)
PARTS_FILE = MODELS_DIR / "base" / "parts.npz"

# Seeds (iBUG-68 indices, or "ear" for the six ear landmarks per side) and geodesic radii in
# units of the inter-ocular distance (outer eye corners 36-45). Chosen once on the ICT base so
# each part covers its feature with a margin (eyes include the lids and the orbit up to the
# brows' lower edge; nose includes the alae; mouth includes the lips and philtrum).
DEFAULT_SEEDS = {
    "eyes": list(range(36, 48)),
    "nose": list(range(27, 36)),
    "mouth": list(range(48, 68)),
    "ears": "ear",
}
DEFAULT_RADII = {"eyes": 0.19, "nose": 0.16, "mouth": 0.17, "ears": 0.15}


def _clean_labels(adj: sp.csr_matrix, label: np.ndarray, keep: dict[int, int], min_island: int) -> np.ndarray:
    """Keep the ``keep[p]`` largest components of each small part and merge islands of any
    label smaller than ``min_island`` vertices into the most common neighbouring label."""
    label = label.copy()
    for p, k in keep.items():
        comp = components(adj, label == p)
        sizes = np.bincount(comp[comp >= 0])
        for c in np.argsort(sizes)[::-1][k:]:
            label[comp == c] = MASK
    for _ in range(3):
        changed = False
        for p in range(len(PART_NAMES)):
            comp = components(adj, label == p)
            sizes = np.bincount(comp[comp >= 0]) if (comp >= 0).any() else np.zeros(0, int)
            for c in np.flatnonzero(sizes < min_island):
                isl = comp == c
                nb = grow(adj, isl) & ~isl
                if nb.any():
                    label[isl] = np.bincount(label[nb]).argmax()
                    changed = True
        if not changed:
            break
    return label


@dataclass
class Parts:
    """Part labels, transition rings and blending weights on the base mesh.

    label   (N,) core part index per vertex (0..4 in ``names`` order)
    hops    (P-1, N) graph hops from each small part (0 core, 1-3 transition, 4 fixed, -1 beyond)
    beta    (P, N) raw blending weights (small parts: 1, .75, .5, .25; mask: 1 - max small beta)
    weight  (P, N) beta normalised per vertex (sums to 1)
    region  (P, N) support of each part's PCA: weighted vertices plus their one ring
    fixed   (N,) mask-only vertices (beta_mask == 1): Dirichlet boundary of the blending
    """

    label: np.ndarray
    hops: np.ndarray
    beta: np.ndarray
    weight: np.ndarray
    region: np.ndarray
    fixed: np.ndarray
    names: tuple = PART_NAMES
    betas: tuple = BETAS
    meta: dict = field(default_factory=dict)

    @property
    def n_parts(self) -> int:
        return len(self.names)

    @property
    def fixed_ring(self) -> np.ndarray:
        """(N,) True on the ring just outside the transition zones (hop 4, mask-only)."""
        return ((self.hops == len(self.betas) + 1).any(axis=0)) & self.fixed

    def region_index(self, d: int) -> np.ndarray:
        return np.flatnonzero(self.region[d])

    def save(self, path: str | Path = PARTS_FILE) -> Path:
        return save_npz(path, label=self.label.astype(np.int8), hops=self.hops, beta=self.beta.astype(np.float32),
                        weight=self.weight.astype(np.float32), region=self.region, fixed=self.fixed,
                        names=np.array(self.names), betas=np.array(self.betas),
                        meta_keys=np.array(list(self.meta)), meta_values=np.array([str(v) for v in self.meta.values()]))


def load_parts(path: str | Path = PARTS_FILE, n_vertices: int | None = None) -> Parts:
    """Read a parts label file; ``n_vertices`` checks it matches the mesh it will be used on."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: parts file missing; run scripts/make_parts.py")
    d = np.load(path)
    need = {"label", "hops", "beta", "weight", "region", "fixed", "names", "betas"}
    if need - set(d.files):
        raise ValueError(f"{path}: not a parts file (missing {sorted(need - set(d.files))})")
    if n_vertices is not None and len(d["label"]) != n_vertices:
        raise ValueError(f"{path}: parts are for {len(d['label'])} vertices, the mesh has {n_vertices}")
    meta = dict(zip(d["meta_keys"].tolist(), d["meta_values"].tolist())) if "meta_keys" in d.files else {}
    return Parts(label=d["label"].astype(int), hops=d["hops"], beta=d["beta"], weight=d["weight"],
                 region=d["region"], fixed=d["fixed"], names=tuple(str(n) for n in d["names"]),
                 betas=tuple(float(b) for b in d["betas"]), meta=meta)


def rings_and_weights(label: np.ndarray, faces: np.ndarray, betas=BETAS) -> Parts:
    """Transition rings, blending weights, PCA regions and the fixed boundary from core labels."""
    n = len(label)
    adj = vertex_adjacency(faces, n)
    P = len(PART_NAMES)
    nr = len(betas)
    hops = np.stack([hop_distance(adj, label == p, nr + 1) for p in range(P - 1)])
    ramp = np.r_[1.0, np.asarray(betas, float), 0.0]          # hop 0..4 -> beta
    beta = np.zeros((P, n))
    for p in range(P - 1):
        h = hops[p]
        beta[p, h >= 0] = ramp[h[h >= 0]]
    beta[MASK] = 1.0 - beta[: P - 1].max(axis=0)
    weight = beta / beta.sum(axis=0, keepdims=True)
    region = np.stack([grow(adj, beta[p] > 0) for p in range(P)])
    fixed = beta[MASK] >= 1.0
    return Parts(label=label, hops=hops, beta=beta, weight=weight, region=region, fixed=fixed, betas=tuple(betas))


def make_parts(base=None, radii: dict | None = None, seeds: dict | None = None, betas=BETAS,
               min_island: int = 30) -> Parts:
    """Landmark-seeded geodesic parts on the base head (see module docstring)."""

    from ..face.base_model import load_base

    base = base or load_base()
    radii = {**DEFAULT_RADII, **(radii or {})}
    seeds = {**DEFAULT_SEEDS, **(seeds or {})}
    V = base.vertices.astype(np.float64)
    F = base.faces.astype(np.int64)
    lm = base.landmarks68
    iod = float(np.linalg.norm(V[lm[36]] - V[lm[45]]))
    heat = HeatGeodesics(V, F)
    small = PART_NAMES[:-1]
    u = np.full((len(small), len(V)), np.inf)
    for p, name in enumerate(small):
        s = seeds[name]
        src = base.ear_landmarks.ravel() if s == "ear" else lm[np.asarray(s)]
        src = np.unique(src).astype(np.int64)
        if name == "ears":  # each ear grows from its own landmarks (heat geodesics from both
            # sides at once would be fine too; per side keeps the two patches symmetric)
            g = np.min([heat.distance(side) for side in base.ear_landmarks], axis=0)
        else:
            g = heat.distance(src)
        u[p] = np.maximum(g, 0.0) / (radii[name] * iod)
        log.info("parts: %s seeded at %d vertices, radius %.1f mm", name, len(src), radii[name] * iod)
    label = np.full(len(V), MASK)
    best = u.argmin(axis=0)
    inside = u.min(axis=0) < 1.0
    label[inside] = best[inside]
    adj = vertex_adjacency(F, len(V))
    label = _clean_labels(adj, label, keep={0: 2, 1: 1, 2: 1, 3: 2}, min_island=min_island)
    parts = rings_and_weights(label, F, betas)
    parts.meta = {"method": "landmark-seeded heat geodesic regions, min normalised distance, islands merged",
                  "iod_mm": round(iod, 3), "radii_iod": radii, "seeds": {k: str(v) for k, v in seeds.items()},
                  "min_island": min_island, "n_vertices": len(V)}
    for p, name in enumerate(PART_NAMES):
        log.info("parts: %-12s core %5d vertices, PCA region %5d", name, int((label == p).sum()), int(parts.region[p].sum()))
    return parts


PART_COLORS = np.array([[66, 133, 244], [234, 67, 53], [251, 188, 5], [52, 168, 83], [200, 200, 200]], np.uint8)


def part_colors(parts: Parts) -> np.ndarray:
    """(N, 3) uint8 vertex colours: the weighted mix of part colours (shows the transition rings)
    with the fixed ring in black."""
    c = (parts.weight.T @ PART_COLORS.astype(float)).clip(0, 255).astype(np.uint8)
    c[parts.fixed_ring] = 30
    return c
