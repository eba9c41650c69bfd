"""Texture baking: the scan's colour reprojected into the base head's UV layout.

For every texel the base UV triangle covering it gives barycentric coordinates; the same
barycentrics on the wrapped head give a 3D point, whose closest point on the scan (open3d BVH)
gives the colour: the scan's own texture (interpolated per-wedge scan UVs, bilinear lookup: a UV
seam or several packed materials are read right, see ``core.colour``) or its vertex colours
(barycentric). Texels whose match is far (a scan hole) or on a hole border are filled
from their neighbours (OpenCV Telea inpainting) and the charts are padded so mip-mapping does not
bleed background across seams. Rasterisation uses ``cv2.fillConvexPoly`` per UV triangle.
"""
from __future__ import annotations

import logging

import numpy as np

log = logging.getLogger("scan3dmm.wrap")


def rasterize_uv(uv: np.ndarray, faces_uv: np.ndarray, size: int):
    """Triangle id per texel (-1 outside the charts) and the texel's barycentric coordinates.

    Row 0 of the image is v = 1 (OBJ/OpenGL convention, image stored top row first)."""
    import cv2

    px = np.c_[uv[:, 0] * size - 0.5, (1.0 - uv[:, 1]) * size - 0.5]
    tri_id = np.full((size, size), -1, np.int32)
    fixed = np.round(px * 16).astype(np.int32)  # 4 fractional bits: sub-texel accurate edges
    polys = np.ascontiguousarray(fixed[np.asarray(faces_uv)])   # (F, 3, 2), gathered once, not per face
    fill = cv2.fillConvexPoly
    for f in range(len(polys)):   # in face order: a later face owns the texels of a shared edge
        fill(tri_id, polys[f], f, lineType=cv2.LINE_8, shift=4)
    ys, xs = np.nonzero(tri_id >= 0)
    f = tri_id[ys, xs]
    a, b, c = px[faces_uv[f, 0]], px[faces_uv[f, 1]], px[faces_uv[f, 2]]
    p = np.c_[xs, ys].astype(float)
    v0, v1, v2 = b - a, c - a, p - a
    den = v0[:, 0] * v1[:, 1] - v1[:, 0] * v0[:, 1]
    den = np.where(np.abs(den) < 1e-12, 1e-12, den)
    l1 = (v2[:, 0] * v1[:, 1] - v1[:, 0] * v2[:, 1]) / den
    l2 = (v0[:, 0] * v2[:, 1] - v2[:, 0] * v0[:, 1]) / den
    bary = np.clip(np.c_[1 - l1 - l2, l1, l2], 0.0, 1.0)
    bary /= bary.sum(axis=1, keepdims=True)
    return tri_id, ys, xs, bary


def has_colour(mesh) -> bool:
    """True when the scan carries colour to bake: a UV texture image or per-vertex colours."""
    from ..core.colour import colour_kind

    return colour_kind(mesh) is not None


def _scan_colors(mesh, tri: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """RGB (float 0..255) on the scan at triangle ``tri`` with barycentrics ``bary``: the texture
    through the scan's wedge UVs (bilinear) or its vertex colours (``core.colour.sample``)."""
    from ..core.colour import sample

    return sample(mesh, tri, bary)


def pad_charts(img: np.ndarray, filled: np.ndarray, padding: int) -> np.ndarray:
    """Pad the UV charts outward (a gutter of ``padding`` texels) by repeated 3x3 dilation of the
    filled texels, so bilinear lookups and mipmaps at a chart's edge do not read background."""
    import cv2

    filled = np.asarray(filled, bool).copy()
    kernel = np.ones((3, 3), np.uint8)
    for _ in range(padding):
        grown = cv2.dilate(img, kernel)
        ring = cv2.dilate(filled.astype(np.uint8), kernel).astype(bool) & ~filled
        img[ring] = grown[ring]
        filled |= ring
    return img


def scan_index(scan_mesh):
    """The bake's closest-point index on the scan and the mask of its faces touching the open
    boundary: what ``face.surface.ScanSurface(V, F, boundary_rings=0)`` gives the bake (the same
    float32-rounded positions in ``geometry.closest.ClosestPointIndex``, the same faces:
    ``face.surface.boundary_faces``), built without its copies and normals, which at a 5 M-vertex
    scan are much of the bake's memory. Returns ``(index, on_boundary)``."""
    from ..face.surface import boundary_faces
    from ..geometry.closest import ClosestPointIndex

    F = np.asarray(scan_mesh.faces)
    if len(F) == 0:
        raise ValueError("scan has no faces")
    on_boundary = boundary_faces(F, len(scan_mesh.vertices), 0)   # before the BVH: its temporaries freed first
    V = np.asarray(scan_mesh.vertices, np.float32).astype(float)   # as ScanSurface rounds them
    return ClosestPointIndex(V, F), on_boundary


def bake_texture(wrapped_vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray, faces_uv: np.ndarray,
                 scan_mesh, size: int = 1024, max_distance_mm: float = 3.0, padding: int = 8):
    """Bake ``scan_mesh``'s colour (same frame as ``wrapped_vertices``) into the base UV layout.

    Returns ``(image (size, size, 3) uint8, stats)``; ``stats`` has the fraction of chart texels
    that found scan colour (the rest were inpainted)."""
    import cv2

    tri_id, ys, xs, bary = rasterize_uv(np.asarray(uv, float), np.asarray(faces_uv), size)
    f = tri_id[ys, xs]
    P = np.einsum("ij,ijk->ik", bary, np.asarray(wrapped_vertices, float)[np.asarray(faces)[f]])
    index, on_boundary = scan_index(scan_mesh)
    dist, tri, sb, _ = index.query(P)  # closest scan point: triangle and barycentric weights
    del index
    ok = (dist <= max_distance_mm) & ~on_boundary[tri]
    col = _scan_colors(scan_mesh, tri, sb)
    img = np.zeros((size, size, 3), np.uint8)
    img[ys[ok], xs[ok]] = np.clip(np.round(col[ok]), 0, 255).astype(np.uint8)
    chart = tri_id >= 0
    hole = np.zeros((size, size), np.uint8)
    hole[ys[~ok], xs[~ok]] = 255
    if hole.any():  # scan holes inside the charts: fill from surrounding colour
        img = cv2.inpaint(img, hole, 5, cv2.INPAINT_TELEA)
    img = pad_charts(img, chart, padding)
    stats = {"texture_size": size, "chart_texels": int(chart.sum()), "scan_coverage": float(ok.mean())}
    log.info("texture: %dx%d, %.1f%% of chart texels from the scan", size, size, 100 * ok.mean())
    return img, stats


def obj_with_uv(vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray, faces_uv: np.ndarray,
                mtl_name: str, material: str = "head") -> str:
    """OBJ text keeping the base vertex order exactly, with separate UV indices (``f v/vt``),
    which trimesh's writer cannot do without splitting seam vertices."""
    lines = [f"mtllib {mtl_name}", f"o {material}"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in np.asarray(vertices, float)]
    lines += [f"vt {u:.6f} {v:.6f}" for u, v in np.asarray(uv, float)]
    lines.append(f"usemtl {material}")
    F = np.asarray(faces) + 1
    T = np.asarray(faces_uv) + 1
    lines += [f"f {a}/{ta} {b}/{tb} {c}/{tc}" for (a, b, c), (ta, tb, tc) in zip(F, T)]
    return "\n".join(lines) + "\n"


def mtl_text(texture_name: str | None, material: str = "head") -> str:
    """MTL text; without a texture (a scan with no colour) a plain light-grey material."""
    if texture_name is None:
        return (f"newmtl {material}\nKa 1.000 1.000 1.000\nKd 0.800 0.800 0.800\nKs 0.000 0.000 0.000\n"
                "d 1.0\nillum 1\n")
    return (f"newmtl {material}\nKa 1.000 1.000 1.000\nKd 1.000 1.000 1.000\nKs 0.000 0.000 0.000\n"
            f"d 1.0\nillum 1\nmap_Kd {texture_name}\n")
