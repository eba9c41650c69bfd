"""The one way to read and write files in scan3dmm.

* ``load_mesh`` reads OBJ, PLY, STL, OFF, glTF/GLB into a single ``trimesh.Trimesh`` and raises
  ``MeshError`` naming the file and the problem (empty, unreadable, no faces, NaN vertices).
* Every writer is atomic: data goes to a temporary file in the destination folder, which is
  renamed over the target only once complete, so an interrupted or failing run never leaves a
  truncated output or destroys a previous good one.
"""
from __future__ import annotations

import contextlib
import json
import logging
import os
import tempfile
from pathlib import Path
from typing import Any, Iterator

import numpy as np

_UMASK = os.umask(0)
os.umask(_UMASK)
MESH_SUFFIXES = (".obj", ".ply", ".stl", ".off", ".glb", ".gltf")


class MeshError(ValueError):
    """A mesh file that cannot be used; the message names the file and the problem."""

    def __init__(self, path: str | os.PathLike, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; rename it onto ``path`` if the block succeeds.

    The temporary keeps the target's suffix (writers such as trimesh pick the format by it).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    suffix = suffix if suffix is not None else "".join(path.suffixes) or ".tmp"
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; outputs are ordinary files
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_text(path: str | os.PathLike, text: str) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


def write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


class _NumpyJSON(json.JSONEncoder):
    def default(self, o: Any):
        if isinstance(o, np.integer):
            return int(o)
        if isinstance(o, np.floating):
            return float(o)
        if isinstance(o, np.ndarray):
            return o.tolist()
        if isinstance(o, Path):
            return str(o)
        return super().default(o)


def write_json(path: str | os.PathLike, obj: Any) -> Path:
    return write_text(path, json.dumps(obj, indent=2, cls=_NumpyJSON, allow_nan=True) + "\n")


def read_json(path: str | os.PathLike) -> Any:
    path = Path(path)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: file not found") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None


def save_npz(path: str | os.PathLike, **arrays: Any) -> Path:
    with atomic_path(path, suffix=".npz") as tmp:
        np.savez_compressed(tmp, **arrays)
    return Path(path)


def load_npz(path: str | os.PathLike, kind: str, required: str):
    """Open an ``.npz`` written by ``save_npz``; errors name the file and what is wrong with it
    (``kind`` says what the file should be, ``required`` is a key only such files have)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: {kind} file not found")
    try:
        d = np.load(path)
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: not a readable .npz ({exc})") from None
    if required not in d.files:
        raise ValueError(f"{path}: not a {kind} file (no {required})")
    return d


def load_mesh(path: str | os.PathLike, *, process: bool = False, require_faces: bool = True):
    """Load a triangle mesh from OBJ, PLY, STL, OFF or glTF/GLB.

    Multi-object files (scenes) are concatenated into one mesh in world coordinates. Vertex
    colours are kept (``mesh.visual``: PLY uchar or float, OBJ ``v x y z r g b``, glTF
    ``COLOR_0``). Textures come in one form (``core.colour``): one image and per-wedge UVs in
    ``metadata["uv"]``/``metadata["faces_uv"]``. A textured OBJ is read by our own reader
    (``_load_textured_obj``: vertices welded as written, several materials packed into one
    atlas, MTL map options, spaces and absolute paths; a missing texture is a warning in
    ``metadata["colour_warnings"]`` naming the file, and the scan loads grey); trimesh's OBJ
    reader with ``maintain_order`` kept one UV per vertex, which scrambled the colour inside
    every face on a UV seam, and its MTL parser took map options for part of the file name.
    ``process=False`` keeps the file's vertices exactly (no merging), which cleaning needs to
    count defects.

    Raises ``MeshError`` naming the file for: a missing or empty file, bytes no reader
    understands, a file with no faces (a point cloud) when ``require_faces``, non-finite
    vertex coordinates.
    """
    import trimesh

    path = Path(path)
    if not path.exists():
        raise MeshError(path, "file not found")
    if path.is_dir():
        raise MeshError(path, "is a folder, not a mesh file")
    if path.stat().st_size == 0:
        raise MeshError(path, "empty file (0 bytes)")
    ext = path.suffix.lower()
    if ext not in MESH_SUFFIXES:
        raise MeshError(path, f"unsupported mesh format '{ext}' (expected one of {', '.join(MESH_SUFFIXES)})")
    try:
        textured = _textured_obj(path) if ext == ".obj" else None
        loaded = None
        if textured is not None:
            try:
                loaded = _load_textured_obj(path, *textured)
            except MeshError as exc:
                if "no faces" in exc.problem:
                    raise
                # an OBJ our reader does not take (mixed corner formats, ...): trimesh's reader
                logging.getLogger("scan3dmm.io").warning("%s; read without per-wedge UVs", exc)
        if loaded is None:
            loaded = trimesh.load(str(path), process=process, maintain_order=True, skip_materials=False)
    except MeshError:
        raise
    except Exception as exc:  # readers raise anything from ValueError to IndexError on garbage
        raise MeshError(path, f"cannot be read as {ext[1:].upper()} ({type(exc).__name__}: {exc})") from None
    if isinstance(loaded, trimesh.Scene):
        geoms = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)] if loaded.geometry else []
        if not geoms:
            kinds = sorted({type(g).__name__ for g in loaded.geometry.values()})
            what = f"only {', '.join(kinds)}" if kinds else "no geometry"
            raise MeshError(path, f"contains no triangle mesh ({what})")
        loaded = geoms[0] if len(geoms) == 1 else trimesh.util.concatenate(geoms)
    if isinstance(loaded, trimesh.PointCloud) or not hasattr(loaded, "faces"):
        n = len(getattr(loaded, "vertices", []))
        raise MeshError(path, f"has no faces: a point cloud of {n} points, not a surface")
    mesh = loaded
    if len(mesh.vertices) == 0:
        raise MeshError(path, "has no vertices")
    if require_faces and len(mesh.faces) == 0:
        raise MeshError(path, f"has no faces: a point cloud of {len(mesh.vertices)} points, not a surface")
    bad = ~np.isfinite(np.asarray(mesh.vertices)).all(axis=1)
    if bad.any():
        raise MeshError(path, f"{int(bad.sum())} of {len(mesh.vertices)} vertices have NaN or infinite coordinates")
    if len(mesh.faces) and (mesh.faces.max() >= len(mesh.vertices) or mesh.faces.min() < 0):
        raise MeshError(path, "face indices point outside the vertex list")
    _normalise_texture(mesh)
    mesh.metadata["source_path"] = str(path)
    return mesh


def save_mesh(mesh, path: str | os.PathLike, **export_kwargs: Any) -> Path:
    """Write a trimesh mesh atomically; the format follows the suffix.

    A textured mesh (``core.colour``: one image, wedge UVs) is written as OBJ ``f v/vt`` with
    ``<stem>.mtl`` and ``<stem>.png`` (or ``.jpg`` when the texture came from JPEG files)
    beside it; the vertex order is kept and seams are not split. Other OBJ files go through
    trimesh (vertex colours kept). Side files are written atomically too.
    """
    import trimesh

    path = Path(path)
    ext = path.suffix.lower().lstrip(".")
    from .colour import colour_kind

    if ext == "obj" and colour_kind(mesh) == "texture":
        return _save_textured_obj(mesh, path)
    if ext in ("glb", "gltf") and colour_kind(mesh) == "texture":
        from .colour import split_for_rendering

        mesh = split_for_rendering(mesh)  # glTF has one UV per vertex: seams split
    if ext == "obj":
        # trimesh returns the OBJ text plus a dict of side files (mtl, textures).
        text, files = trimesh.exchange.obj.export_obj(
            mesh, include_texture=True, return_texture=True, mtl_name=f"{path.stem}.mtl", **export_kwargs
        )
        for name, data in (files or {}).items():
            write_bytes(path.parent / name, data)
        write_text(path, text)
        return path
    with atomic_path(path) as tmp:
        mesh.export(str(tmp), file_type=ext, **export_kwargs)
    return path


# -- textured OBJ + MTL ---------------------------------------------------------------------
# MTL texture map options (Wavefront MTL spec, "Options for texture map statements") and the
# number of values each takes; -o/-s/-t take one to three numbers.
_MAP_OPTIONS = {"-blendu": 1, "-blendv": 1, "-bm": 1, "-boost": 1, "-cc": 1, "-clamp": 1, "-imfchan": 1,
                "-mm": 2, "-texres": 1, "-type": 1, "-o": 3, "-s": 3, "-t": 3}


def parse_map_statement(rest: str) -> tuple[str, dict]:
    """``map_Kd`` arguments -> (file name, options). The options (``-s 1 1 1 -o 0 0 0``,
    ``-bm 1``, ``-clamp on``, ...) come first; the file name is the rest of the line, spaces
    included (``map_Kd -s 1 1 1 my scan/tex 01.jpg`` names ``my scan/tex 01.jpg``)."""
    opts: dict = {}
    s = rest.strip()
    while s.startswith("-"):
        parts = s.split(None, 1)
        key = parts[0].lower()
        s = parts[1] if len(parts) > 1 else ""
        n = _MAP_OPTIONS.get(key, 1)
        vals = []
        for _ in range(n):
            parts = s.split(None, 1)
            if not parts:
                break
            if key in ("-o", "-s", "-t") and vals:
                try:
                    float(parts[0])
                except ValueError:
                    break  # fewer than three numbers: the next token is the file name
            vals.append(parts[0])
            s = parts[1] if len(parts) > 1 else ""
        opts[key] = vals
    return s.strip().strip('"'), opts


def parse_mtl(path: Path) -> dict:
    """Materials of an MTL file: ``{name: {"map_Kd": (file, options) | None, "Kd": rgb}}``.
    ``d``/``Tr`` (dissolve / transparency) are read past: a scan is opaque, and writers
    disagree on whether ``Tr 0`` or ``Tr 1`` means opaque."""
    mats: dict = {}
    cur = None
    for raw in path.read_text(encoding="utf-8", errors="replace").splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split(None, 1)
        key = parts[0].lower()
        rest = parts[1] if len(parts) > 1 else ""
        if key == "newmtl":
            cur = mats.setdefault(rest.strip(), {"map_Kd": None, "Kd": None})
        elif cur is None:
            continue
        elif key == "map_kd" and rest.strip():
            cur["map_Kd"] = parse_map_statement(rest)
        elif key == "kd":
            try:
                cur["Kd"] = [float(x) for x in rest.split()[:3]]
            except ValueError:
                pass
    return mats


def resolve_texture(name: str, folders: list[Path]) -> Path | None:
    """The texture file an MTL names: absolute or relative to the MTL's folder (then the OBJ's),
    Windows separators accepted, then the bare file name, then a case-insensitive match."""
    name = name.replace("\\", "/")
    cand = [Path(name)] if Path(name).is_absolute() else []
    for d in folders:
        cand += [d / name, d / Path(name).name]
    for c in cand:
        if c.is_file():
            return c
    base = Path(name).name.lower()
    for d in folders:
        if d.is_dir():
            for f in d.iterdir():
                if f.name.lower() == base and f.is_file():
                    return f
    return None


def _textured_obj(path: Path):
    """(mtl paths, text) when an OBJ references an MTL with a diffuse map and has texture
    coordinates; None otherwise (trimesh's reader handles the rest, vertex colours included)."""
    text = path.read_text(encoding="utf-8", errors="replace")
    if "\nvt " not in text and not text.startswith("vt "):
        return None
    mtls = []
    for line in text.splitlines():
        if line.startswith("mtllib"):
            rest = line[6:].strip()
            whole = path.parent / rest.replace("\\", "/")
            names = [rest] if whole.is_file() else rest.split()
            for n in names:
                p = path.parent / n.replace("\\", "/")
                if not p.is_file():
                    p = resolve_texture(n, [path.parent]) or p
                mtls.append(p)
    if not mtls:
        return None
    return mtls, text


def _ints(tokens: list[str], path: Path) -> np.ndarray:
    """Face corner tokens (``v``, ``v/vt``, ``v/vt/vn``, ``v//vn``) -> (N, 2) int (v, vt; vt 0
    when absent), 1-based as written."""
    first = tokens[0]
    n = first.count("/") + 1
    joined = " ".join(tokens).replace("//", "/0/").replace("/", " ")
    arr = np.array(joined.split(), dtype=np.int64)
    if len(arr) != n * len(tokens):
        raise MeshError(path, "face lines mix corner formats (v, v/vt, v/vt/vn)")
    arr = arr.reshape(-1, n)
    return np.c_[arr[:, 0], arr[:, 1] if n > 1 else np.zeros(len(arr), np.int64)]


def _load_textured_obj(path: Path, mtl_paths: list[Path], text: str):
    """An OBJ with per-wedge UVs and one or more textured materials as one welded mesh.

    Vertices keep the file's ``v`` order (cleaning counts the file's defects); the texture
    coordinates stay per wedge (``metadata["uv"]``, ``metadata["faces_uv"]``), so a UV seam is
    not a geometric boundary. Polygons are fanned into triangles. The materials' images are
    packed into one atlas (``core.colour.pack_atlas``); ``-s``/``-o`` map options scale/offset
    the UVs, UVs outside [0, 1] repeat per face (or are clamped with ``-clamp on``). A missing
    texture file is a warning (``metadata["colour_warnings"]``, naming the file): its faces
    get the material's flat ``Kd`` colour (grey), and the scan goes on."""
    import trimesh
    from PIL import Image

    from .colour import pack_atlas

    log = logging.getLogger("scan3dmm.io")
    warnings: list[str] = []
    mats: dict = {}
    for mp in mtl_paths:
        if mp.is_file():
            mats.update(parse_mtl(mp))
        else:
            warnings.append(f"{path}: material library {mp} not found; the scan has no texture")
    v_rows, vt_rows, f_lines, f_mat, names = [], [], [], [], []
    cur = -1
    for line in text.splitlines():
        if not line:
            continue
        c = line[0]
        if c == "v":
            if line.startswith("v "):
                v_rows.append(line[2:])
            elif line.startswith("vt "):
                vt_rows.append(line[3:])
        elif c == "f" and line.startswith("f "):
            f_lines.append(line[2:])
            f_mat.append(cur)
        elif c == "u" and line.startswith("usemtl"):
            name = line[6:].strip()
            if name not in names:
                names.append(name)
            cur = names.index(name)
    V = _rows(v_rows, path, "v")
    VT = _rows(vt_rows, path, "vt")[:, :2]
    colours = None
    if V.shape[1] >= 6:
        colours = V[:, 3:6]
        colours = colours * 255.0 if colours.max() <= 1.0 else colours
    V = V[:, :3]
    # faces: fan-triangulate polygons, one corner list per triangle
    toks = " ".join(f_lines).split()
    tri_mat = f_mat
    if len(toks) != 3 * len(f_lines):  # polygons among the faces: fan them
        toks, tri_mat = [], []
        for line, m in zip(f_lines, f_mat):
            t = line.split()
            for i in range(1, len(t) - 1):
                toks += (t[0], t[i], t[i + 1])
                tri_mat.append(m)
    if not toks:
        raise MeshError(path, f"has no faces: a point cloud of {len(V)} points, not a surface")
    C = _ints(toks, path)
    vi, ti = C[:, 0], C[:, 1]
    vi = np.where(vi < 0, vi + len(V), vi - 1)
    ti = np.where(ti < 0, ti + len(VT), ti - 1)
    F = vi.reshape(-1, 3)
    if (ti < 0).any() or (ti >= len(VT)).any():
        raise MeshError(path, "face texture indices point outside the vt list (or some faces have no vt)")
    FT = ti.reshape(-1, 3)
    tri_mat = np.asarray(tri_mat)
    if len(F) and (F.max() >= len(V) or F.min() < 0):
        raise MeshError(path, "face indices point outside the vertex list")
    # pages: one per used material with a readable image, flat Kd pages for the others
    pages, page_of, opts_of, files = [], {}, {}, []
    for m in np.unique(tri_mat):
        name = names[m] if m >= 0 else None
        mat = mats.get(name) if name is not None else None
        img = None
        if mat is None and name is not None and mats:
            warnings.append(f"{path}: material '{name}' is not in {', '.join(str(p) for p in mtl_paths)}; "
                            "its faces stay grey")
        elif mat is not None and mat["map_Kd"] is not None:
            fname, opts = mat["map_Kd"]
            folders = [p.parent for p in mtl_paths] + [path.parent]
            tex = resolve_texture(fname, folders)
            if tex is None:
                warnings.append(f"{path}: texture file '{fname}' of material '{name}' not found (looked in "
                                f"{', '.join(sorted({str(d) for d in folders}))}); its faces stay grey")
            else:
                try:
                    with Image.open(tex) as im:
                        img = np.asarray(im.convert("RGB"))
                    files.append(str(tex))
                    opts_of[m] = opts
                except Exception as exc:  # noqa: BLE001
                    warnings.append(f"{tex}: texture of material '{name}' cannot be read ({exc}); its faces stay grey")
        if img is None:
            kd = (mat or {}).get("Kd") or [0.8, 0.8, 0.8]
            img = np.tile(np.clip(np.round(np.asarray(kd) * 255), 0, 255).astype(np.uint8), (4, 4, 1))
        page_of[m] = len(pages)
        pages.append(img)
    for w in warnings:
        log.warning(w)
    if not files:  # nothing to show: an untextured mesh (grey), the warnings say why
        mesh = trimesh.Trimesh(V, F, process=False,
                               **({"vertex_colors": np.clip(np.round(colours), 0, 255).astype(np.uint8)}
                                  if colours is not None else {}))
        mesh.metadata["colour_warnings"] = warnings
        return mesh
    source_file = None
    if len(pages) == 1 and not opts_of.get(tri_mat[0]):
        atlas, uv, fuv = pages[0], VT, FT
        fmt = _image_format(files[0])
        source_file = files[0]  # the image is the file's: a writer may copy its bytes
    else:
        atlas, tfs = pack_atlas(pages)
        W = VT[FT].copy()                                # (F, 3, 2) wedge UVs
        keys = np.zeros(F.shape, np.int64)
        for m, k in page_of.items():
            sel = tri_mat == m
            w = W[sel]
            o = opts_of.get(m, {})
            sc = [float(x) for x in o.get("-s", [])] + [1.0, 1.0]
            of = [float(x) for x in o.get("-o", [])] + [0.0, 0.0]
            w = w * np.array(sc[:2]) + np.array(of[:2])
            if o.get("-clamp", ["off"])[0].lower() != "on":
                w = w - np.floor(w.mean(axis=1, keepdims=True))   # repeat: each face in its tile
            w = np.clip(w, 0.0, 1.0)
            if m not in opts_of:  # a flat page: every corner at its centre
                w = np.full_like(w, 0.5)
            scale, offset = tfs[k]
            W[sel] = w * scale + offset
            keys[sel] = k
        flat = W.reshape(-1, 2)
        uv, inv = np.unique(np.round(flat, 9), axis=0, return_inverse=True)
        fuv = inv.reshape(-1, 3)
        fmt = "PNG" if any(_image_format(f) == "PNG" for f in files) else "JPEG"
    # one UV per vertex for trimesh (right away from seams; the wedge UVs are authoritative)
    per_vertex = np.zeros((len(V), 2))
    per_vertex[F.ravel()] = uv[fuv.ravel()]
    vis = trimesh.visual.TextureVisuals(uv=per_vertex, image=Image.fromarray(np.ascontiguousarray(atlas)))
    mesh = trimesh.Trimesh(V, F, visual=vis, process=False)
    mesh.metadata.update({"uv": uv, "faces_uv": fuv, "texture_files": files, "texture_format": fmt,
                          "colour_warnings": warnings})
    if source_file is not None:
        mesh.metadata["texture_source_file"] = source_file
    return mesh


def _image_format(name: str) -> str:
    return "JPEG" if str(name).lower().endswith((".jpg", ".jpeg")) else "PNG"


def _rows(rows: list[str], path: Path, what: str) -> np.ndarray:
    if not rows:
        return np.zeros((0, 3 if what == "v" else 2))
    k = len(rows[0].split())
    arr = np.array(" ".join(rows).split(), dtype=float)
    if len(arr) == k * len(rows):
        return arr.reshape(-1, k)
    k = min(len(r.split()) for r in rows)  # mixed widths (some with colours): the common part
    return np.array([r.split()[:k] for r in rows], dtype=float)


def _normalise_texture(mesh) -> None:
    """Every textured mesh in one form: a ``SimpleMaterial`` image (a glTF ``baseColorTexture``
    included) and wedge UVs in ``metadata`` (``uv``, ``faces_uv``)."""
    import trimesh

    vis = mesh.visual
    if vis.kind != "texture" or "faces_uv" in mesh.metadata:
        return
    mat = getattr(vis, "material", None)
    img = getattr(mat, "image", None)
    if img is None:
        img = getattr(mat, "baseColorTexture", None)
    if img is None or getattr(vis, "uv", None) is None or len(vis.uv) != len(mesh.vertices):
        return
    mesh.visual = trimesh.visual.TextureVisuals(uv=np.asarray(vis.uv, float), image=img)
    mesh.metadata.update({"uv": np.asarray(vis.uv, float), "faces_uv": np.asarray(mesh.faces, np.int64),
                          "texture_format": getattr(img, "format", None) or "PNG"})


def _save_textured_obj(mesh, path: Path) -> Path:
    """OBJ + MTL + texture image, keeping the vertex order and the wedge UVs (``f v/vt``)."""
    import cv2

    from .colour import texture_image, wedge_uv

    uv, fuv = wedge_uv(mesh)
    img = texture_image(mesh)
    jpeg = str(mesh.metadata.get("texture_format", "PNG")).upper() in ("JPEG", "JPG")
    tex_name = f"{path.stem}.{'jpg' if jpeg else 'png'}"
    src = mesh.metadata.get("texture_source_file")
    data = None
    if src and Path(src).is_file() and _image_format(src) == ("JPEG" if jpeg else "PNG"):
        # the image is still the file it was read from: copy its bytes (no re-encoding loss,
        # and an 8k PNG takes seconds to encode)
        from PIL import Image

        with Image.open(src) as im:
            if im.size == (img.shape[1], img.shape[0]):
                data = Path(src).read_bytes()
    if data is None:
        ok, enc = cv2.imencode(".jpg" if jpeg else ".png", np.ascontiguousarray(img[..., ::-1]),
                               [cv2.IMWRITE_JPEG_QUALITY, 95] if jpeg else [cv2.IMWRITE_PNG_COMPRESSION, 1])
        if not ok:
            raise MeshError(path, "cannot encode the texture image")
        data = enc.tobytes()
    mtl_name = f"{path.stem}.mtl"
    write_bytes(path.parent / tex_name, data)
    write_text(path.parent / mtl_name, "# scan3dmm\nnewmtl material_0\nKa 1.000000 1.000000 1.000000\n"
               "Kd 1.000000 1.000000 1.000000\nKs 0.000000 0.000000 0.000000\nd 1.0\nillum 1\n"
               f"map_Kd {tex_name}\n")
    V = np.asarray(mesh.vertices, float)
    F = np.asarray(mesh.faces, np.int64) + 1
    T = fuv + 1
    buf = [f"mtllib {mtl_name}\n", "o scan\n"]
    buf.append("".join(f"v {x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in V))
    buf.append("".join(f"vt {u:.7f} {v:.7f}\n" for u, v in uv))
    buf.append("usemtl material_0\n")
    FT = np.c_[F[:, 0], T[:, 0], F[:, 1], T[:, 1], F[:, 2], T[:, 2]]
    buf.append("".join("f %d/%d %d/%d %d/%d\n" % tuple(r) for r in FT.tolist()))
    write_text(path, "".join(buf))
    return path
