"""The one way to read a scan's colour: a UV texture (per-wedge UVs + one image) or vertex colours.

A loaded mesh (``core.io.load_mesh``) carries colour in one of two forms:

* **texture**: one RGB image and per-wedge texture coordinates, stored like the base head's
  (``mesh.metadata["uv"]`` (T, 2) and ``mesh.metadata["faces_uv"]`` (F, 3): face corner ->
  UV row, the OBJ ``f v/vt`` layout). Geometry stays welded (one vertex per surface point):
  a UV seam is not a hole for the geometric stages (snapping, boundary tests, the wrap).
  ``mesh.visual`` is a trimesh ``TextureVisuals`` with one UV per vertex for tools that need
  one, but it is only right away from seams; everything here uses the wedge UVs.
* **vertex**: ``mesh.visual.vertex_colors`` (RGBA uint8).

Several texture images (several materials) are packed into one atlas at load time
(``pack_atlas``), see its docstring for why.

Sampling: a point on face ``f`` with barycentric ``b`` has UV ``sum_i b_i uv[faces_uv[f, i]]``
(linear interpolation of the wedge UVs) and colour the bilinear lookup of the image there
(``cv2.remap``; row 0 of the image is v = 1, the OBJ/OpenGL convention); for vertex colours the
colour is ``sum_i b_i c[faces[f, i]]``.
"""
from __future__ import annotations

import numpy as np


def wedge_uv(mesh) -> tuple[np.ndarray, np.ndarray] | None:
    """``(uv (T, 2), faces_uv (F, 3))`` of a textured mesh, None without UVs.

    From the loader's metadata when it matches the faces, else from trimesh's per-vertex UVs
    (``faces_uv = faces``)."""
    md = getattr(mesh, "metadata", {}) or {}
    uv, fuv = md.get("uv"), md.get("faces_uv")
    if uv is not None and fuv is not None and len(fuv) == len(mesh.faces):
        return np.asarray(uv, float), np.asarray(fuv, np.int64)
    vis = getattr(mesh, "visual", None)
    if vis is not None and vis.kind == "texture" and getattr(vis, "uv", None) is not None \
            and len(vis.uv) == len(mesh.vertices):
        return np.asarray(vis.uv, float), np.asarray(mesh.faces, np.int64)
    return None


def _image(mesh):
    """The texture image object (PIL or array), or None; no pixel conversion."""
    vis = getattr(mesh, "visual", None)
    if vis is None or vis.kind != "texture":
        return None
    mat = getattr(vis, "material", None)
    img = getattr(mat, "image", None)
    return img if img is not None else getattr(mat, "baseColorTexture", None)


def texture_image(mesh) -> np.ndarray | None:
    """The texture as an (H, W, 3) uint8 array (SimpleMaterial ``image`` or PBR
    ``baseColorTexture``), None when the mesh has none."""
    img = _image(mesh)
    if img is None:
        return None
    if hasattr(img, "mode") and img.mode != "RGB":
        img = img.convert("RGB")
    return np.ascontiguousarray(np.asarray(img)[..., :3])


def colour_kind(mesh) -> str | None:
    """``"texture"`` (image + UVs), ``"vertex"`` (vertex colours) or None (geometry only)."""
    vis = getattr(mesh, "visual", None)
    if vis is None:
        return None
    if vis.kind == "vertex":
        return "vertex"
    if _image(mesh) is not None and wedge_uv(mesh) is not None:
        return "texture"
    return None


def lookup(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear colour (N, 3) float of ``img`` at texture coordinates ``uv`` (N, 2); UVs outside
    [0, 1] repeat (the OBJ default), the border texel is replicated at the edge."""
    import cv2

    h, w = img.shape[:2]
    t = np.asarray(uv, float)
    t = np.where((t >= 0.0) & (t <= 1.0), t, t % 1.0)   # repeat, but 1.0 is the top/right edge
    mx = (t[:, 0] * w - 0.5).astype(np.float32)
    my = ((1.0 - t[:, 1]) * h - 0.5).astype(np.float32)
    n = len(t)
    cols = 4096  # cv2.remap maps are limited to 32767 per side: lay the points out in rows
    rows = max(1, (n + cols - 1) // cols)
    pa = np.zeros(rows * cols, np.float32)
    pb = np.zeros(rows * cols, np.float32)
    pa[:n], pb[:n] = mx, my
    r = cv2.remap(img, pa.reshape(rows, cols), pb.reshape(rows, cols), cv2.INTER_LINEAR,
                  borderMode=cv2.BORDER_REPLICATE)
    out = r.reshape(-1, 3)[:n].astype(float)
    return out


def sample(mesh, tri: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """RGB (N, 3) float 0..255 on the mesh at faces ``tri`` with barycentrics ``bary`` (N, 3)."""
    tri = np.asarray(tri, np.int64)
    bary = np.asarray(bary, float)
    kind = colour_kind(mesh)
    if kind == "texture":
        uv, fuv = wedge_uv(mesh)
        t = np.einsum("ij,ijk->ik", bary, uv[fuv[tri]])
        return lookup(texture_image(mesh), t)
    if kind == "vertex":
        vc = np.asarray(mesh.visual.vertex_colors, float)[:, :3]
        return np.einsum("ij,ijk->ik", bary, vc[np.asarray(mesh.faces)[tri]])
    raise ValueError("scan has neither a texture nor vertex colours")


def vertex_colours(mesh) -> np.ndarray | None:
    """Per-vertex RGB (V, 3) uint8 from vertex colours or the texture; None without colour.

    For a texture each vertex gets the mean over its wedges of the texture averaged over the
    wedge's corner region: the lookup is taken at the corner and at points 1/3 of the way to
    the face centroid (a small area average, so one noisy or seam texel does not decide a
    coarse scan's vertex colour)."""
    kind = colour_kind(mesh)
    if kind == "vertex":
        return np.asarray(mesh.visual.vertex_colors)[:, :3].astype(np.uint8)
    if kind != "texture":
        return None
    uv, fuv = wedge_uv(mesh)
    img = texture_image(mesh)
    F = np.asarray(mesh.faces, np.int64)
    W = uv[fuv]                               # (F, 3, 2)
    c = W.mean(axis=1, keepdims=True)
    pts = [W, W + (c - W) / 3.0]
    col = np.mean([lookup(img, p.reshape(-1, 2)) for p in pts], axis=0)   # (3F, 3)
    n = len(mesh.vertices)
    cnt = np.bincount(F.ravel(), minlength=n).astype(float)
    out = np.stack([np.bincount(F.ravel(), col[:, k], n) for k in range(3)], axis=1)
    out = out / np.maximum(cnt, 1)[:, None]
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


def split_for_rendering(mesh):
    """A trimesh copy with one vertex per (vertex, UV) pair and a ``TextureVisuals``: the layout
    renderers (pyrender, glTF) need, where a seam vertex is duplicated once per UV."""
    import trimesh
    from PIL import Image

    uv, fuv = wedge_uv(mesh)
    F = np.asarray(mesh.faces, np.int64)
    pairs = np.stack([F.ravel(), fuv.ravel()], axis=1)
    key = pairs[:, 0] * (len(uv) + 1) + pairs[:, 1]
    _, first, inv = np.unique(key, return_index=True, return_inverse=True)
    vi, ti = pairs[first, 0], pairs[first, 1]
    img = _image(mesh)
    img = img if hasattr(img, "mode") else Image.fromarray(texture_image(mesh))
    mat = trimesh.visual.material.SimpleMaterial(image=img, diffuse=[255, 255, 255, 255])
    vis = trimesh.visual.TextureVisuals(uv=uv[ti], material=mat)
    return trimesh.Trimesh(np.asarray(mesh.vertices)[vi], inv.reshape(-1, 3), visual=vis, process=False)


def pack_atlas(images: list[np.ndarray], pad: int = 4, max_side: int = 16384):
    """Pack several texture images into one atlas without resampling.

    Why one atlas: every consumer downstream takes one image per mesh (trimesh's
    ``TextureVisuals``, a pyrender primitive's ``baseColorTexture``, the texture baker's
    lookup), and one ``map_Kd`` is the OBJ every viewer reads the same way. Packing the pages
    side by side keeps every texel (no resampling); a ``pad``-texel replicated border keeps
    bilinear lookups at a page edge from reading the neighbour. Pages are placed on shelves
    (tallest first); a page larger than ``max_side`` is downscaled (the only resampling,
    logged by the caller through the returned scales).

    Returns ``(atlas (H, W, 3) uint8, transforms)``: per image ``(scale (2,), offset (2,))``
    mapping its UV (wrapped into [0, 1]) to atlas UV: ``uv_atlas = uv * scale + offset``.
    """
    import cv2

    pages = []
    for img in images:
        img = np.ascontiguousarray(np.asarray(img)[..., :3]).astype(np.uint8)
        if max(img.shape[:2]) > max_side:
            f = max_side / max(img.shape[:2])
            img = cv2.resize(img, (max(1, int(img.shape[1] * f)), max(1, int(img.shape[0] * f))),
                             interpolation=cv2.INTER_AREA)
        pages.append(cv2.copyMakeBorder(img, pad, pad, pad, pad, cv2.BORDER_REPLICATE))
    order = np.argsort([-p.shape[0] for p in pages], kind="stable")
    total = sum(p.shape[0] * p.shape[1] for p in pages)
    width = max(max(p.shape[1] for p in pages), int(np.ceil(np.sqrt(total))))
    pos = [None] * len(pages)
    x = y = shelf = 0
    for i in order:
        h, w = pages[i].shape[:2]
        if x + w > width:
            x, y, shelf = 0, y + shelf, 0
        pos[i] = (x, y)
        x += w
        shelf = max(shelf, h)
    height = y + shelf
    atlas = np.zeros((height, width, 3), np.uint8)
    tf = []
    for (x, y), p, img in zip(pos, pages, images):
        h, w = p.shape[:2]
        atlas[y:y + h, x:x + w] = p
        ih, iw = h - 2 * pad, w - 2 * pad
        scale = np.array([iw / width, ih / height])
        # image row 0 is v = 1: the page's top-left texel is at atlas (x + pad, y + pad)
        offset = np.array([(x + pad) / width, 1.0 - (y + pad + ih) / height])
        tf.append((scale, offset))
    return atlas, tf


def colour_record(mesh, use_color: bool = True) -> dict:
    """What a stage record says about the colour a scan was seen in: ``modality`` (``"colour"``
    when the renders showed the scan's texture or vertex colours, else ``"grey"``),
    ``has_colour``, ``colour_source`` (texture / vertex / none) and the loader's warnings."""
    kind = colour_kind(mesh)
    rec = {"modality": "colour" if (kind is not None and use_color) else "grey", "has_colour": kind is not None,
           "colour_source": kind or "none"}
    warn = (getattr(mesh, "metadata", {}) or {}).get("colour_warnings")
    if warn:
        rec["colour_warnings"] = list(warn)
    return rec
