"""The local map edit of thesis chapter 3: per landmark region, segment both meshes (3.1.2),
flatten the segments with ABF++, deform the segment with the lower L2 stretch onto the other
with ILSCM (3.1.3) and extract the new maps (3.1.4); regions are edited one after the other.

    editor = MapEditor().fit(VA, FA, VB, FB, initial_map, regions)
    editor.map_          # the edited CrossMap; only vertices inside segments changed
    editor.regions_      # per region a RegionEdit: segments, flattenings, the fitted ILSCM, timings
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from ..geometry.topology import boundary_vertices
from .embeddings import lscm_free
from .flatten import flatten
from .extract import extract_maps
from .ilscm import ILSCM, PointConstraints
from .maps import CrossMap, LandmarkRegion, SurfaceMap, project_to_surface
from .metrics import flipped, sander_stretch
from .segmentation import clean_segment, edge_face_adjacency, face_vertex_incidence, grow_ring, segment_region, submesh

log = logging.getLogger("scan3dmm.mapping")


def map_point(points: SurfaceMap, F_from: np.ndarray, m: SurfaceMap, V_to: np.ndarray, F_to: np.ndarray) -> SurfaceMap:
    """Image of surface points (on mesh 'from') under a vertex map from -> to: the barycentric
    blend of the corners' images, projected back onto the 'to' surface."""
    X = np.einsum("ij,ijk->ik", points.bary, m.points(V_to, F_to)[F_from[points.tri]])
    return project_to_surface(X, V_to, F_to)


@dataclass
class Patch:
    """A segment as its own mesh: 3D vertices, local faces, ids in the whole mesh, flattening."""

    V: np.ndarray
    F: np.ndarray
    vid: np.ndarray
    fid: np.ndarray
    uv: np.ndarray
    method: str
    l2_stretch: float
    cut: np.ndarray | None = None   # patch vertices on the segment's cut (not on a hole of the mesh)

    def local_faces(self, n_faces: int) -> np.ndarray:
        loc = -np.ones(n_faces, np.int64)
        loc[self.fid] = np.arange(len(self.fid))
        return loc


def make_patch(V, F, mask, max_iter=100) -> Patch:
    Vs, Fs, vid, fid = submesh(V, F, mask)
    fl = flatten(Vs, Fs, max_iter=max_iter)
    st = sander_stretch(Vs, Fs, fl.uv)["L2"]
    return Patch(Vs, Fs, vid, fid, fl.uv, fl.method, st)


@dataclass
class RegionProblem:
    """Everything ILSCM (or a baseline) needs for one region: the source patch laid in the
    target patch's plane (``U0``) and the three constraint sets."""

    name: str
    source: str              # "A" or "B"
    src: Patch
    tgt: Patch
    U0: np.ndarray
    landmarks: PointConstraints
    boundary: PointConstraints
    boundary_star: PointConstraints
    seg_a: object
    seg_b: object
    boundary_star_gap: float = 0.0   # largest disagreement of the two map directions on the target boundary
    seconds_prepare: float = 0.0

    @property
    def patch_a(self) -> Patch:
        """The segment on mesh A (source or target, whichever A is here)."""
        return self.src if self.source == "A" else self.tgt

    @property
    def patch_b(self) -> Patch:
        """The segment on mesh B."""
        return self.tgt if self.source == "A" else self.src


def _near(patch: Patch, tris: np.ndarray, n_faces: int, radius: float) -> np.ndarray:
    """Patch vertices within edge-graph distance ``radius`` (mm) of the corners of ``tris``
    (whole-mesh face ids)."""
    from scipy.sparse.csgraph import dijkstra

    from ..geometry.topology import edge_graph

    seeds = np.unique(patch.F[patch.local_faces(n_faces)[tris]])
    D = dijkstra(edge_graph(patch.V, patch.F), indices=seeds, min_only=True, limit=max(radius, 0.0))
    return np.isfinite(D)


def _free_matched_borders(src: Patch, tgt: Patch, hole_s, hole_t, loc_s, loc_t, m_st, m_ts) -> None:
    """Free (in place: ``cut`` False) a held mesh-border vertex of one segment whose image
    under the current map lies on a triangle of the other segment that touches that
    segment's freed mesh border: the two meshes' holes correspond (the mouth slit maps to the
    mouth slit), so holding one side at its drifted image while the other side's border is
    free pins the free border. Measured (reports/bench/ilscm.md, unseen cases): mouth seed 2,
    A's slit vertices 5.0-6.3 mm from a landmark, outside the 4.8 mm step-3 radius, held by
    E_B* 0.4 mm from B's freed slit, squeezed its triangles flat; every later step flipped them
    down to lambda 1e-6. One pass, from the freed sets of the step-3 rule (no propagation
    along the border)."""
    free_s = hole_s[src.vid] & ~src.cut
    free_t = hole_t[tgt.vid] & ~tgt.cut
    hits = []
    for a, b, free_b, hole_a, loc_b, m_ab in ((tgt, src, free_s, hole_t, loc_s, m_ts),
                                               (src, tgt, free_t, hole_s, loc_t, m_st)):
        cand = np.flatnonzero(hole_a[a.vid] & a.cut)
        lb = loc_b[m_ab.tri[a.vid[cand]]]
        inside = lb >= 0
        hit = np.zeros(len(cand), bool)
        hit[inside] = free_b[b.F[lb[inside]]].any(axis=1)
        hits.append(cand[hit])
    tgt.cut[hits[0]] = False
    src.cut[hits[1]] = False


def _one_hot(idx):
    idx = np.asarray(idx, np.int64)
    return np.c_[idx, idx, idx], np.tile([1.0, 0.0, 0.0], (len(idx), 1))


def prepare_region(VA, FA, VB, FB, cmap: CrossMap, region: LandmarkRegion, abf_iter: int = 100,
                   free_hole_borders: bool | str | None = None, grow_bands: int = 1,
                   max_img_rings: int = 20, free_matched_borders: bool = False) -> RegionProblem:
    """Segmentation (3.1.2), ABF++ flattening, choice of the deformed side and the ILSCM
    constraints for one region. ``grow_bands`` > 1 repeats step 3's growth (beyond the thesis;
    ``segmentation.segment_region``); ``free_hole_borders``: which mesh borders E_B, E_B*
    leave free (comment below); ``free_matched_borders``: with the default "near" rule, also
    free a held mesh-border vertex whose image lies next to the other segment's freed mesh
    border (``_free_matched_borders``; off by default: on the unseen-case sweep it did not
    remove the mouth seed 2 stall alone and, on top of the default ILSCM, raised the
    ground-truth error on 6/8 mouth cases while lowering it on 14/16 nose and ear ones, mean
    0.685 -> 0.683 mm: no clear gain, reports/bench/ilscm.md)."""
    t0 = time.perf_counter()
    corr_a = map_point(region.on_b, FB, cmap.ba, VA, FA)   # where the map sends B's landmarks on A
    corr_b = map_point(region.on_a, FA, cmap.ab, VB, FB)
    # step 2 only needs a hull test: one free-boundary LSCM solve; final segments get ABF++
    seg_a = segment_region(VA, FA, region.on_a, corr_a, lscm_free, grow_bands=grow_bands)
    seg_b = segment_region(VB, FB, region.on_b, corr_b, lscm_free, grow_bands=grow_bands)
    pa, pb = make_patch(VA, FA, seg_a.faces, abf_iter), make_patch(VB, FB, seg_b.faces, abf_iter)
    source = "A" if pa.l2_stretch <= pb.l2_stretch else "B"   # deform the lower-stretch segment
    if source == "A":
        src, tgt, Vt, Ft_all, m_st, m_ts, seg_t = pa, pb, VB, FB, cmap.ab, cmap.ba, seg_b
        lm_s, lm_t = region.on_a, region.on_b
    else:
        src, tgt, Vt, Ft_all, m_st, m_ts, seg_t = pb, pa, VA, FA, cmap.ba, cmap.ab, seg_a
        lm_s, lm_t = region.on_b, region.on_a
    # the target segment must hold the image of the source segment (plus a ring) to lay it out
    img = np.zeros(len(Ft_all), bool)
    img[m_st.tri[src.vid]] = True
    if not np.isin(np.flatnonzero(img), tgt.fid).all():
        FV = face_vertex_incidence(Ft_all, len(Vt))
        adj = edge_face_adjacency(Ft_all)
        mask = np.zeros(len(Ft_all), bool)
        mask[tgt.fid] = True
        want = mask | grow_ring(FV, img)
        # a drifted map can send a vertex across a slit (mouth) onto faces not connected to the
        # segment; clean_segment keeps one component, so grow until that piece joins it
        for _ in range(max_img_rings):
            mask = clean_segment(Ft_all, FV, adj, want)
            if mask[img].all():
                break
            want = grow_ring(FV, want)
        seg_t.faces = mask
        tgt = make_patch(Vt, Ft_all, mask, abf_iter)
    loc_t = tgt.local_faces(len(Ft_all))
    lt = loc_t[m_st.tri[src.vid]]
    if (lt < 0).any():
        raise RuntimeError(f"region '{region.name}': the map sends {int((lt < 0).sum())} segment vertices outside the target segment")
    U0 = np.einsum("ij,ijk->ik", m_st.bary[src.vid], tgt.uv[tgt.F[lt]])
    F_src_all = FA if source == "A" else FB
    loc_s = src.local_faces(len(F_src_all))
    ls, ltl = loc_s[lm_s.tri], loc_t[lm_t.tri]
    if (ls < 0).any() or (ltl < 0).any():
        raise RuntimeError(f"region '{region.name}': a landmark lies outside its segment")
    lm = PointConstraints(src.F[ls], lm_s.bary, np.einsum("ij,ijk->ik", lm_t.bary, tgt.uv[tgt.F[ltl]]))
    # E_B, E_B* hold the segment's boundary. Its cut (where it meets the rest of the mesh) must
    # be held: that keeps the map outside unchanged. The borders of the mesh's own holes and
    # its outer border inside the segment have no outside to protect; holding them at their
    # current (drifted) image pins any landmark near them, since no mesh beyond them can take
    # up the displacement (ear cases: the landmark at the drift's centre, 1.9 mm from the face
    # region's outer border whose image drifted 2.5-2.9 mm with it, stalled 0.64-0.74 mm short
    # after 200 iterations with lambda halved 12-19 times; growing the segment to 6x the step-3
    # radius moved its cut out of the drift, 0.6-1.2 -> 0.0003 mm, yet left the landmark as
    # stuck: reports/bench/ilscm.md, diagnosis). Default (None, "near"): free the mesh
    # border within the segment's step-3 radius (twice the largest landmark-to-corresponding
    # distance, the room step 3 gives a landmark's displacement) of any landmark, where holding
    # it would fight that landmark. Freeing whole borders (True) lets hole borders slide into
    # the other mesh's holes (nose, mouth) and lets E_D (similarity invariant) swing the far
    # part of the segment (ear: error 20 mm from any landmark rose 0.37 -> 0.97 mm).
    # "touching": session 2's rule (only near landmarks whose triangle touches the border).
    src.cut = boundary_vertices(src.F, len(src.V))
    tgt.cut = boundary_vertices(tgt.F, len(tgt.V))
    hole_s = boundary_vertices(F_src_all, int(F_src_all.max()) + 1)
    hole_t = boundary_vertices(Ft_all, len(Vt))
    seg_s = seg_a if source == "A" else seg_b
    if free_hole_borders is None or isinstance(free_hole_borders, str):
        mode = free_hole_borders or "near"
        if mode not in ("near", "touching"):
            raise ValueError(f"free_hole_borders: expected True, False, None, 'near' or 'touching', got {mode!r}")
        if mode == "near":
            near = np.ones(len(lm_s.tri), bool)
        else:
            near = hole_s[F_src_all[lm_s.tri]].any(axis=1) | hole_t[Ft_all[lm_t.tri]].any(axis=1)
        if near.any():
            src.cut &= ~(hole_s[src.vid] & _near(src, lm_s.tri[near], len(F_src_all), seg_s.grow_radius))
            tgt.cut &= ~(hole_t[tgt.vid] & _near(tgt, lm_t.tri[near], len(Ft_all), seg_t.grow_radius))
        if mode == "near" and free_matched_borders:
            _free_matched_borders(src, tgt, hole_s, hole_t, loc_s, loc_t, m_st, m_ts)
    elif free_hole_borders:
        src.cut &= ~hole_s[src.vid]
        tgt.cut &= ~hole_t[tgt.vid]
    bs = np.flatnonzero(src.cut)
    idx, w = _one_hot(bs)
    bnd = PointConstraints(idx, w, U0[bs])
    bt = np.flatnonzero(tgt.cut)
    lsb = loc_s[m_ts.tri[tgt.vid[bt]]]
    keep = lsb >= 0
    idx_s, w_s = src.F[lsb[keep]], m_ts.bary[tgt.vid[bt[keep]]]
    # eq. 3.2b: the target boundary keeps its preimage. Anchored where the source layout now
    # holds that preimage, which is the boundary vertex itself for a consistent pair of maps;
    # with real maps the two directions disagree slightly and forcing them together would
    # distort the segment to hide the input's inconsistency.
    bstar = PointConstraints(idx_s, w_s, np.einsum("ij,ijk->ik", w_s, U0[idx_s]))
    bstar_gap = float(np.linalg.norm(bstar.target - tgt.uv[bt[keep]], axis=1).max()) if keep.any() else 0.0
    return RegionProblem(region.name, source, src, tgt, U0, lm, bnd, bstar,
                         seg_a, seg_b, bstar_gap, time.perf_counter() - t0)


def apply_solution(cmap: CrossMap, prob: RegionProblem, uv_src: np.ndarray) -> tuple[CrossMap, tuple]:
    """Extraction (3.1.4) of both map directions from a deformed source layout."""
    src, tgt = prob.src, prob.tgt
    m_st, m_ts = (cmap.ab, cmap.ba) if prob.source == "A" else (cmap.ba, cmap.ab)
    new_st, new_ts, changed = extract_maps(uv_src, src.F, src.vid, src.fid, ~src.cut,
                                           tgt.uv, tgt.F, tgt.vid, tgt.fid, ~tgt.cut,
                                           m_st, m_ts)
    out = CrossMap(new_st, new_ts) if prob.source == "A" else CrossMap(new_ts, new_st)
    return out, changed


@dataclass
class RegionEdit:
    """What editing one landmark region did (a result, not an estimator): the landmark distances
    (mm, on B) before and after, the prepared problem (segments, flattenings) and the fitted
    ``ILSCM`` (its ``converged_``, ``n_iter_``, ``history_``), the vertices whose map changed
    (A -> B, B -> A), flipped triangles of the flattening before and after, wall seconds.
    ``skipped``: the landmarks already agreed (< 1e-6 mm); then only the first fields are set."""

    name: str
    n_landmarks: int
    landmark_error_before: np.ndarray
    skipped: bool = False
    seconds: float = 0.0
    problem: RegionProblem | None = None
    solver: ILSCM | None = None
    changed: tuple = (0, 0)
    landmark_error_after: np.ndarray | None = None
    flips_initial: int = 0
    flips_final: int = 0


@dataclass
class MapEditor:
    """Local map editing with ILSCM (scikit-learn convention: parameters here, ``fit`` returns
    self, ``map_`` and ``regions_`` fitted).

    ``ilscm``: the deformation with its parameters (the thesis' constants by default); each
    edited region is solved by a fresh copy of it (``ILSCM.clone``). The rest are segmentation
    and flattening settings: ``abf_iter`` ABF++ iterations; ``free_hole_borders`` None ("near":
    mesh borders near landmarks), see ``prepare_region``; ``grow_bands`` segmentation step 3
    applied this many times (1: the thesis); ``free_matched_borders`` free mesh borders facing
    the other side's freed ones."""

    ilscm: ILSCM = field(default_factory=ILSCM)
    abf_iter: int = 100
    free_hole_borders: bool | str | None = None
    grow_bands: int = 1
    free_matched_borders: bool = False
    map_: CrossMap | None = field(default=None, init=False)
    regions_: list[RegionEdit] = field(default_factory=list, init=False)

    def fit(self, VA, FA, VB, FB, cmap: CrossMap, regions: list[LandmarkRegion]) -> "MapEditor":
        VA, VB = np.asarray(VA, float), np.asarray(VB, float)
        FA, FB = np.asarray(FA, np.int64), np.asarray(FB, np.int64)
        cmap.validate(VA, FA, VB, FB)
        current = cmap.copy()
        self.regions_ = []
        for region in regions:
            t0 = time.perf_counter()
            before = np.linalg.norm(map_point(region.on_a, FA, current.ab, VB, FB).points(VB, FB)
                                    - region.on_b.points(VB, FB), axis=1)
            if before.max() < 1e-6:
                log.info("region %s: landmarks already agree; map unchanged", region.name)
                self.regions_.append(RegionEdit(region.name, len(region), before, skipped=True,
                                                seconds=time.perf_counter() - t0))
                continue
            prob = prepare_region(VA, FA, VB, FB, current, region, self.abf_iter, self.free_hole_borders,
                                  self.grow_bands, free_matched_borders=self.free_matched_borders)
            solver = self.ilscm.clone().fit(prob.U0, prob.src.F, prob.landmarks, prob.boundary, prob.boundary_star,
                                            V3=prob.src.V)
            if solver.n_iter_ > 0:
                current, changed = apply_solution(current, prob, solver.uv_)
            else:
                changed = (0, 0)
            after = np.linalg.norm(map_point(region.on_a, FA, current.ab, VB, FB).points(VB, FB)
                                   - region.on_b.points(VB, FB), axis=1)
            info = RegionEdit(region.name, len(region), before, skipped=False, problem=prob, solver=solver,
                              changed=changed, landmark_error_after=after,
                              flips_initial=int(len(flipped(prob.U0, prob.src.F, 1.0))),
                              flips_final=int(len(flipped(solver.uv_, prob.src.F, 1.0))),
                              seconds=time.perf_counter() - t0)
            log.info("region %s: source %s, %d+%d faces, %s/%s, %d iterations, lambda %.4g, %.2f s, landmark error "
                     "%.3f -> %.3f mm", region.name, prob.source, len(prob.src.F), len(prob.tgt.F), prob.src.method,
                     prob.tgt.method, solver.n_iter_, solver.lambda_, info.seconds, before.max(), after.max())
            self.regions_.append(info)
        self.map_ = current
        return self
