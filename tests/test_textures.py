"""Textures survive every stage (issue 12, deliver 1).

The probe scans are one demo head (its vertex colours are the truth) written in the forms users
bring, by the exporters people use: a Blender-style OBJ+MTL written by hand from Blender's
documented format (two materials, JPG + PNG, a folder and file names with spaces, ``-s/-o``,
``-bm``, ``-clamp`` map options, ``Tr``/``d``/``Ka``/``Kd``/``Ks``/``Ke``/``Ni``/``illum`` lines),
the same with an absolute texture path and with its texture missing; MeshLab's own textured
OBJ export (pymeshlab: per-triangle parametrisation + texture from vertex colour,
``save_current_mesh``); trimesh's OBJ and GLB (``baseColorTexture``; ``COLOR_0``) exports; PLY
with uchar colours (binary, ASCII) and float colours (binary, ASCII). Each goes through
``clean``: the texture files sit beside ``clean.obj``, the MTL references resolve, and the colour
sampled at random surface points (inside faces, so UV seams count) matches the truth. The
renders the landmark stage makes show those colours, and end to end (slow) the landmark record
says it ran on colour renders and the texture stage bakes the real colours.
"""
from __future__ import annotations

import json
import logging
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from pipeline.clean.cli import clean_one
from pipeline.clean.repair import CleanParams
from pipeline.core import colour
from pipeline.core.io import load_mesh, parse_map_statement

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
from bench_textures import box_uv  # noqa: E402

N_FACES = 20000


def bake_vertex_colours(W, F, C, size, face_sel=None, pad=4):
    """Texture whose texels interpolate the vertex colours of the face covering them."""
    from pipeline.wrap.texture import pad_charts, rasterize_uv

    sel = np.arange(len(F)) if face_sel is None else np.where(face_sel)[0]
    tri, ys, xs, bary = rasterize_uv(W[sel].reshape(-1, 2), np.arange(len(sel) * 3).reshape(-1, 3), size)
    img = np.zeros((size, size, 3), np.uint8)
    img[ys, xs] = np.clip(np.round(np.einsum("ij,ijk->ik", bary, C[F[sel][tri[ys, xs]]])), 0, 255)
    return pad_charts(img, tri >= 0, pad)


def write_blender_obj(path: Path, V, F, W, mats, images, map_opts=None, abs_paths=False):
    """OBJ + MTL the way Blender's exporter writes them (header comments, ``mtllib``, ``o``,
    ``v/vt/vn``, ``s off``, ``usemtl`` blocks, ``f v/vt/vn``; MTL ``Ns Ka Kd Ks Ke Ni d illum
    map_Kd``). ``images``: (file name relative to the OBJ, RGB array) per material."""
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
    names = ["Material" if i == 0 else f"Material.{i:03d}" for i in range(len(images))]
    L = ["# Blender 4.1.1 MTL File: 'scan.blend'", "# www.blender.org", ""]
    for i, (rel, img) in enumerate(images):
        tex = path.parent / rel
        tex.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(img).save(tex, **({"quality": 95} if rel.endswith(".jpg") else {}))
        ref = str(tex.resolve()) if abs_paths else rel
        opt = f"{map_opts[i]} " if map_opts else ""
        L += [f"newmtl {names[i]}", "Ns 250.000000", "Ka 1.000000 1.000000 1.000000", "Kd 0.800000 0.800000 0.800000",
              "Ks 0.500000 0.500000 0.500000", "Ke 0.000000 0.000000 0.000000", "Ni 1.450000", "d 1.000000",
              "Tr 0.000000", "illum 2", f"map_Kd {opt}{ref}", ""]
    mtl = path.with_suffix(".mtl")
    mtl.write_text("\n".join(L))
    O = ["# Blender 4.1.1", "# www.blender.org", f"mtllib {mtl.name}", "o Scan"]
    O += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in V]
    O += [f"vt {u:.6f} {v:.6f}" for u, v in W.reshape(-1, 2)]
    O += [f"vn {x:.4f} {y:.4f} {z:.4f}" for x, y, z in n]
    O.append("s off")
    cur = None
    for fi in np.argsort(mats, kind="stable"):
        if mats[fi] != cur:
            cur = mats[fi]
            O.append(f"usemtl {names[cur]}")
        a, b, c = F[fi] + 1
        t = 3 * fi + 1
        O.append(f"f {a}/{t}/{fi + 1} {b}/{t + 1}/{fi + 1} {c}/{t + 2}/{fi + 1}")
    path.write_text("\n".join(O) + "\n")
    return path


@pytest.fixture(scope="module")
def truth(tmp_path_factory):
    """One cleaned demo head (mm, vertex colours) decimated to N_FACES: (V, F, C) and its path."""
    import pymeshlab as ml

    from pipeline.data.cli import write_scan
    from pipeline.data.synth import SynthConfig

    d = tmp_path_factory.mktemp("texsrc")
    write_scan(0, d, seed=7, n_scans=3, cfg=SynthConfig())
    st = clean_one(str(d / "scans" / "s000" / "status.json"), str(d / "clean"), CleanParams())
    ms = ml.MeshSet()
    ms.load_new_mesh(str(d / "clean" / st.outputs["mesh"]))
    ms.meshing_decimation_quadric_edge_collapse(targetfacenum=N_FACES, preservenormal=True)
    m = ms.current_mesh()
    V, F = m.vertex_matrix(), m.face_matrix().astype(np.int64)
    C = np.round(np.clip(m.vertex_color_matrix()[:, :3], 0, 1) * 255)
    return {"V": V, "F": F, "C": C, "dir": d}


@pytest.fixture(scope="module")
def probes(truth, tmp_path_factory):
    """Every form, written by its exporter. name -> (path, expected colour form)."""
    import pymeshlab as ml
    from PIL import Image

    V, F, C = truth["V"], truth["F"], truth["C"]
    d = tmp_path_factory.mktemp("probes")
    W, size = box_uv(V, F, texel_mm=0.5)
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    mats = (np.abs(n).argmax(1) == 1).astype(int)  # faces looking up/down: the second material
    img = bake_vertex_colours(W, F, C, size)
    out = {}
    out["blender_multi"] = (write_blender_obj(
        d / "blender export" / "head scan.obj", V, F, W, mats,
        [("tex dir/skin a.jpg", bake_vertex_colours(W, F, C, size, mats == 0)),
         ("tex dir/top b.png", bake_vertex_colours(W, F, C, size, mats == 1))],
        map_opts=["-s 1 1 1 -o 0 0 0", "-bm 1.0 -clamp on"]), "texture")
    out["blender_abs"] = (write_blender_obj(d / "blender_abs" / "scan.obj", V, F, W, np.zeros(len(F), int),
                                            [("tex.jpg", img)], abs_paths=True), "texture")
    missing = write_blender_obj(d / "blender_missing" / "scan.obj", V, F, W, np.zeros(len(F), int), [("tex.jpg", img)])
    (missing.parent / "tex.jpg").unlink()
    out["blender_missing"] = (missing, "none")
    ms = ml.MeshSet()
    ms.add_mesh(ml.Mesh(V, F.astype(np.int32), v_color_matrix=np.c_[C / 255, np.ones(len(C))]))
    ms.compute_texcoord_parametrization_triangle_trivial_per_wedge(textdim=2048, border=1)
    (d / "meshlab").mkdir()
    ms.compute_texmap_from_color(textname="scan_tex.png", textw=2048, texth=2048)
    ms.save_current_mesh(str(d / "meshlab" / "scan.obj"), save_vertex_color=False, save_textures=True)
    out["meshlab"] = (d / "meshlab" / "scan.obj", "texture")
    Vw, Fw = V[F].reshape(-1, 3), np.arange(len(F) * 3).reshape(-1, 3)
    tm = trimesh.Trimesh(Vw, Fw, process=False,
                         visual=trimesh.visual.TextureVisuals(uv=W.reshape(-1, 2), image=Image.fromarray(img)))
    tm.merge_vertices(merge_tex=False, merge_norm=True)
    (d / "trimesh_obj").mkdir()
    tm.export(d / "trimesh_obj" / "scan.obj")
    out["trimesh_obj"] = (d / "trimesh_obj" / "scan.obj", "texture")
    tm.export(d / "scan_tex.glb")
    out["glb_texture"] = (d / "scan_tex.glb", "texture")
    vc = trimesh.Trimesh(V, F, vertex_colors=np.c_[C, np.full(len(C), 255)].astype(np.uint8), process=False)
    vc.export(d / "scan_vc.glb")
    out["glb_color0"] = (d / "scan_vc.glb", "vertex")
    vc.export(d / "bin_uchar.ply")
    out["ply_binary_uchar"] = (d / "bin_uchar.ply", "vertex")
    vc.export(d / "ascii_uchar.ply", encoding="ascii")
    out["ply_ascii_uchar"] = (d / "ascii_uchar.ply", "vertex")
    hdr = lambda fmt: (f"ply\nformat {fmt} 1.0\nelement vertex {len(V)}\nproperty float x\nproperty float y\n"  # noqa: E731
                       "property float z\nproperty float red\nproperty float green\nproperty float blue\n"
                       f"element face {len(F)}\nproperty list uchar int vertex_indices\nend_header\n")
    with open(d / "ascii_float.ply", "w") as fh:
        fh.write(hdr("ascii"))
        np.savetxt(fh, np.c_[V, C / 255], fmt="%.6f")
        np.savetxt(fh, np.c_[np.full(len(F), 3), F], fmt="%d")
    out["ply_ascii_float"] = (d / "ascii_float.ply", "vertex")
    vd = np.zeros(len(V), [("p", "<f4", 3), ("c", "<f4", 3)])
    vd["p"], vd["c"] = V, C / 255
    fd = np.zeros(len(F), [("n", "u1"), ("i", "<i4", 3)])
    fd["n"], fd["i"] = 3, F
    with open(d / "bin_float.ply", "wb") as fh:
        fh.write(hdr("binary_little_endian").encode() + vd.tobytes() + fd.tobytes())
    out["ply_binary_float"] = (d / "bin_float.ply", "vertex")
    return out


def _interior_points(truth, n=3000, seed=0):
    """Random points inside the truth's faces and their true colour (barycentric)."""
    V, F, C = truth["V"], truth["F"], truth["C"]
    rng = np.random.default_rng(seed)
    fi = rng.choice(len(F), n, replace=False)
    b = rng.dirichlet([1, 1, 1], n)
    return np.einsum("ij,ijk->ik", b, V[F[fi]]), np.einsum("ij,ijk->ik", b, C[F[fi]])


def _colour_error(mesh, pts, col):
    cp, d, tri = trimesh.proximity.closest_point(mesh, pts)
    bary = trimesh.triangles.points_to_barycentric(mesh.triangles[tri], cp)
    return float(np.abs(colour.sample(mesh, tri, bary) - col).mean()), float(np.percentile(d, 95))


@pytest.fixture(scope="module")
def cleaned(probes, tmp_path_factory):
    d = tmp_path_factory.mktemp("cleaned")
    return {name: (clean_one(str(p), str(d / name), CleanParams(), scan_id=name), d / name)
            for name, (p, _) in probes.items()}


FORMS = ["blender_multi", "blender_abs", "meshlab", "trimesh_obj", "glb_texture", "glb_color0", "ply_binary_uchar",
         "ply_ascii_uchar", "ply_ascii_float", "ply_binary_float"]


@pytest.mark.parametrize("form", FORMS)
def test_clean_keeps_colour(form, probes, cleaned, truth):
    st, folder = cleaned[form]
    assert st.ok, st.reason
    kind = probes[form][1]
    assert st.metrics["colour"] == kind and not st.metrics["warnings"]
    mesh_file = folder / st.outputs["mesh"]
    if kind == "texture":
        assert mesh_file.name == "clean.obj"
        mtllib = re.findall(r"^mtllib (.+)$", mesh_file.read_text(), re.M)
        assert mtllib and (folder / mtllib[0]).is_file()
        maps = re.findall(r"^map_Kd (.+)$", (folder / mtllib[0]).read_text(), re.M)
        assert maps and all((folder / m).is_file() for m in maps), maps   # beside clean.obj
    m = load_mesh(mesh_file)
    assert colour.colour_kind(m) == kind
    pts, col = _interior_points(truth)
    err, dist = _colour_error(m, pts, col)
    assert dist < 0.05          # same surface
    # 0..255 per channel; JPEG and texel quantisation cost ~1, a lost texture ~50 (grey) or more
    assert err < 2.5, (form, err)


def test_several_materials_become_one_atlas(probes, cleaned):
    st, folder = cleaned["blender_multi"]
    m = load_mesh(folder / "clean.obj")
    raw = load_mesh(probes["blender_multi"][0])
    assert len(raw.metadata["texture_files"]) == 2 and all(" " in Path(f).name for f in raw.metadata["texture_files"])
    img = colour.texture_image(m)
    # both 2048 pages kept side by side at full resolution (no resampling)
    assert img.shape[0] * img.shape[1] >= 2 * 2048 * 2048
    assert st.metrics["texture_files"] == raw.metadata["texture_files"]
    # the UV seams of the box projection are not geometric boundaries: one welded surface
    assert len(m.vertices) == len(raw.vertices)


def test_missing_texture_warns_and_goes_grey(probes, cleaned, caplog):
    st, folder = cleaned["blender_missing"]
    assert st.ok and st.metrics["colour"] == "none"
    (w,) = st.metrics["warnings"]
    assert "tex.jpg" in w and str(probes["blender_missing"][0]) in w and "not found" in w
    assert st.outputs["mesh"] == "clean.ply"
    with caplog.at_level(logging.WARNING, logger="scan3dmm.io"):
        m = load_mesh(probes["blender_missing"][0])
    assert colour.colour_kind(m) is None and any("tex.jpg" in r.getMessage() for r in caplog.records)


def test_map_statement_options():
    assert parse_map_statement("-s 1 1 1 -o 0 0 0 tex dir/skin a.jpg") == (
        "tex dir/skin a.jpg", {"-s": ["1", "1", "1"], "-o": ["0", "0", "0"]})
    assert parse_map_statement("-bm 1.0 -clamp on top.png") == ("top.png", {"-bm": ["1.0"], "-clamp": ["on"]})
    assert parse_map_statement("-o 0.5 tex.jpg")[0] == "tex.jpg"      # one number of up to three
    assert parse_map_statement("C:\\scans\\tex.jpg")[0] == "C:\\scans\\tex.jpg"


def test_map_scale_offset_applied(truth, tmp_path):
    """``-s 0.5 1 1 -o 0.5 0 0``: the UVs address the right half of an image twice as wide."""
    V, F, C = truth["V"], truth["F"], truth["C"]
    W, size = box_uv(V, F, texel_mm=0.5)
    img = bake_vertex_colours(W, F, C, size)
    wide = np.concatenate([np.zeros_like(img), img], axis=1)   # the real texture is the right half
    p = write_blender_obj(tmp_path / "s" / "scan.obj", V, F, W, np.zeros(len(F), int), [("wide.png", wide)],
                          map_opts=["-s 0.5 1 1 -o 0.5 0 0"])
    pts, col = _interior_points(truth, 1500, seed=1)
    err, _ = _colour_error(load_mesh(p), pts, col)
    assert err < 2.5, err


@pytest.mark.parametrize("form", ["blender_multi", "meshlab", "glb_texture", "ply_binary_float"])
def test_landmark_renders_show_the_colours(form, cleaned):
    """The renderer the landmark stage uses shows each form's colours: a frontal render matches
    the render of the same scan delivered as PLY with vertex colours, and not the grey one."""
    from pipeline.core.render import MeshRenderer, look_at
    from pipeline.landmarks.landmarker import vertex_colors_of

    ref = load_mesh(cleaned["ply_binary_uchar"][1] / "clean.ply")
    m = load_mesh(cleaned[form][1] / cleaned[form][0].outputs["mesh"])
    assert vertex_colors_of(m) is not None
    c = ref.vertices.mean(0)
    r = float(np.linalg.norm(ref.extents))
    imgs = []
    for mesh, use in ((ref, True), (m, True), (m, False)):
        with MeshRenderer(mesh, 128, 128, use_color=use) as R:
            res = R.render(look_at(c + np.array([0.0, 0.0, 1.2 * r]), c))
            imgs.append((res.color.astype(float), res.depth > 0))
    mask = imgs[0][1] & imgs[1][1]
    d_col = np.abs(imgs[1][0] - imgs[0][0])[mask].mean()
    d_grey = np.abs(imgs[2][0] - imgs[0][0])[mask].mean()
    assert d_col < 4.0 and d_grey > 4 * d_col, (form, d_col, d_grey)


def _cli(*args):
    r = subprocess.run([sys.executable, "-m", "pipeline", *map(str, args), "-q"], capture_output=True, text=True,
                       cwd=ROOT)
    assert r.returncode == 0, r.stderr[-2000:]


def _bake_error(chain: Path, truth, n=4000):
    """Texture stage output vs the truth colours, face region of the base head, base frame."""
    from pipeline.face.base_model import load_base

    pts, col = _interior_points(truth, n, seed=2)
    M = np.asarray(json.loads((chain / "B" / "landmarks.json").read_text())["raw_to_base"], float)
    P = pts @ M[:3, :3].T + M[:3, 3]
    tex = load_mesh(chain / "D" / "textured.obj")
    cp, d, tri = trimesh.proximity.closest_point(tex, P)
    base = load_base()
    sel = (d < 2.0) & (base.vertex_group[base.faces] == 0).all(axis=1)[tri]
    bary = trimesh.triangles.points_to_barycentric(tex.triangles[tri], cp)
    baked = colour.sample(tex, tri[sel], bary[sel])
    return float(np.abs(baked - col[sel]).mean()), float(np.abs(204.0 - col[sel]).mean()), int(sel.sum())


@pytest.mark.slow
@pytest.mark.parametrize("form", ["blender_multi", "ply_binary_uchar"])
def test_end_to_end_bakes_the_real_colours(form, probes, truth, tmp_path):
    """clean -> landmarks -> wrap -> texture through the CLI: the landmark record says colour
    renders, and the baked texture reproduces the scan's colours on the face (the same scan
    as PLY with vertex colours is the reference; a grey bake is ~50 off)."""
    c = tmp_path / form
    _cli("clean", probes[form][0], "--out", c / "A")
    _cli("landmarks", c / "A", "--out", c / "B", "--no-ears")
    lst = json.loads((c / "B" / "status.json").read_text())
    assert lst["metrics"]["modality"] == "colour" and lst["metrics"]["has_colour"]
    _cli("wrap", c / "B", "--out", c / "C")
    _cli("texture", c / "C", "--out", c / "D", "--size", "1024")
    tst = json.loads((c / "D" / "status.json").read_text())
    assert tst["metrics"]["has_colour"] and tst["metrics"]["scan_coverage"] > 0.8
    err, grey, n = _bake_error(c, truth)
    assert n > 1000
    assert err < 4.0 and err < 0.1 * grey, (err, grey)


def test_missing_texture_landmark_record_says_grey(cleaned):
    """Without colour the landmark stage's record says grey renders (``colour_record``)."""
    m = load_mesh(cleaned["blender_missing"][1] / "clean.ply")
    rec = colour.colour_record(m)
    assert rec["modality"] == "grey" and rec["has_colour"] is False and rec["colour_source"] == "none"
    rec = colour.colour_record(load_mesh(cleaned["meshlab"][1] / "clean.obj"))
    assert rec["modality"] == "colour" and rec["colour_source"] == "texture"


def test_atlas_pages_keep_their_texels():
    """``pack_atlas``: a UV on page k, moved by its transform, reads the same colour in the atlas."""
    rng = np.random.default_rng(3)
    pages = [rng.integers(0, 256, (64, 96, 3), dtype=np.uint8), rng.integers(0, 256, (128, 32, 3), dtype=np.uint8)]
    atlas, tfs = colour.pack_atlas(pages)
    assert atlas.shape[0] * atlas.shape[1] >= sum(p.shape[0] * p.shape[1] for p in pages)
    for page, (scale, offset) in zip(pages, tfs):
        h, w = page.shape[:2]
        ij = np.c_[rng.integers(0, w, 200), rng.integers(0, h, 200)]
        uv = np.c_[(ij[:, 0] + 0.5) / w, 1.0 - (ij[:, 1] + 0.5) / h]     # texel centres
        np.testing.assert_allclose(colour.lookup(atlas, uv * scale + offset), page[ij[:, 1], ij[:, 0]], atol=1e-3)


def test_lookup_edges_and_repeat():
    img = np.zeros((8, 8, 3), np.uint8)
    img[0] = 200          # top row: v = 1
    img[-1] = 50          # bottom row: v = 0
    got = colour.lookup(img, np.array([[0.5, 1.0], [0.5, 0.0], [0.5, 1.0 + 1 / 16], [0.5, -1 / 16]]))
    np.testing.assert_allclose(got[:, 0], [200, 50, 50, 200])   # 1.0 is the top edge; outside repeats


def test_texture_render_any_width(cleaned):
    """A texture whose RGB rows are not a multiple of 4 bytes wide (OpenGL's unpack alignment)
    renders as the same texture does at an aligned width."""
    import cv2
    from PIL import Image

    from pipeline.core.render import MeshRenderer, look_at

    m = load_mesh(cleaned["meshlab"][1] / "clean.obj")
    c, r = m.vertices.mean(0), float(np.linalg.norm(m.extents))
    pose = look_at(c + np.array([0.0, 0.0, 1.2 * r]), c)
    out = []
    for w in (1024, 1001):
        mm = m.copy()
        img = cv2.resize(colour.texture_image(m), (w, 1024), interpolation=cv2.INTER_AREA)
        mm.visual.material.image = Image.fromarray(img)
        with MeshRenderer(mm, 128, 128) as R:
            out.append(R.render(pose).color.astype(float))
    assert np.abs(out[0] - out[1]).mean() < 2.0


@pytest.mark.slow
# One texture form, one vertex-colour form and the missing texture here (about 6 s each): the
# end-to-end test runs the stage on two more forms, and test_landmark_renders_show_the_colours
# checks the colour renders of meshlab, glb_texture and the float PLY.
@pytest.mark.parametrize("form", ["blender_abs", "glb_color0", "blender_missing"])
def test_landmark_record_says_colour(form, cleaned, tmp_path):
    """The landmark stage on each cleaned form records the modality it rendered: colour for
    every coloured form, grey for the OBJ whose texture file is missing."""
    from pipeline.landmarks.cli import landmarks_one

    st = landmarks_one(str(cleaned[form][1]), str(tmp_path / form), ears=False)
    assert st.ok, st.reason
    want = "grey" if form == "blender_missing" else "colour"
    assert st.metrics["modality"] == want and st.metrics["has_colour"] == (want == "colour")
    assert st.metrics["inner51_rms_mm"] < 5.0


def test_bake_index_equals_the_scan_surface_it_replaces(base):
    """``texture.scan_index`` (the bake's lean index) gives the bake what ``face.surface.ScanSurface``
    with no boundary rings gives: the same boundary-face mask and the same closest points and
    triangles, on the base head (open neck, eye and mouth holes) with a non-manifold fin added
    (the full-resolution mesh of a large scan is not repaired)."""
    import trimesh

    from pipeline.face.surface import ScanSurface
    from pipeline.wrap.texture import scan_index

    V = np.asarray(base.vertices, float)
    F = np.asarray(base.faces, np.int64)
    a, b = F[0, 0], F[0, 1]                      # a third face on one edge: a non-manifold fin
    V = np.vstack([V, V[a] + np.array([0.0, 0.0, 5.0])])
    F = np.vstack([F, [a, b, len(V) - 1]])
    mesh = trimesh.Trimesh(V, F, process=False)
    index, on_boundary = scan_index(mesh)
    ref = ScanSurface(V, F, boundary_rings=0)
    assert np.array_equal(on_boundary, ref.on_boundary) and 0 < on_boundary.sum() < len(F)
    P = V[::97] + np.random.default_rng(0).normal(0, 2.0, (len(V[::97]), 3))
    _, tri, _, pts = index.query(P)
    _, tri_ref, _, pts_ref = ref.index.query(P)
    assert np.array_equal(tri, tri_ref) and np.array_equal(pts, pts_ref)
