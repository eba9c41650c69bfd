"""Write the browser face editor: ``OUT/editor/index.html`` beside the vendored three.js bundle
and one data script per model group.

Layout of the editor folder (everything relative, no CDN, no network)::

    index.html            the page (template ``static/editor.html``)
    editor.js             the editor's own code (``static/editor.js``, a classic script)
    vendor/three.bundle.js three.js + GLTFLoader / GLTFExporter / OBJExporter / OrbitControls,
                           bundled by esbuild (npm, pinned in ``package-lock.json``) from the
                           module files into one IIFE exposing ``window.THREE``
    vendor/LICENSE.three  three.js's MIT licence
    data/<group>.js       ``SCAN3DMM_EDITOR.register(group, {...})``: the group's model GLB as
                           base64 plus its measurement definitions

Why classic scripts and base64: a page opened from ``file://`` may not ``fetch()`` a file, and
Chromium refuses ES module scripts from ``file://`` (origin ``null``), while a classic
``<script src>`` loads from both ``file://`` and ``http://``. The GLB travels as base64 inside
``data/<group>.js`` (33 % larger than the GLB) and is parsed with ``GLTFLoader.parse``; a group's
data script is loaded only when the group is selected.

Measurement definitions for live measuring (JS evaluates them, same formulas as
``pipeline/measure/definitions.py``): the GLB's ``mesh.extras.measurements`` when the export
stage wrote it (contract ``pipeline/export/README.md``), otherwise built here from
``models/base/measurements.json`` in the same form, with each landmark vertex mapped to the glTF
vertex at the same position as the model's mean (the GLB splits vertices along UV seams).
"""
from __future__ import annotations

import base64
import json
import logging
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np

from ..core.io import read_json, write_text

log = logging.getLogger("scan3dmm.editor")
HERE = Path(__file__).resolve().parent
STATIC = HERE / "static"
M_TO_MM = 1000.0


def node_prefix() -> Path:
    """The npm prefix ``scripts/setup.sh`` installs this folder's ``package-lock.json`` into."""
    return Path(os.environ.get("SCAN3DMM_EDITOR_NODE_PREFIX",
                               Path.home() / ".cache" / "scan3dmm" / "editor")).expanduser()


def node_modules() -> Path:
    """``<prefix>/node_modules`` holding three, esbuild and playwright-core; a clear error when absent."""
    nm = node_prefix() / "node_modules"
    missing = [p for p in ("three", "esbuild") if not (nm / p / "package.json").exists()]
    if missing:
        raise FileNotFoundError(f"{nm}: npm packages {', '.join(missing)} not installed "
                                f"(run scripts/setup.sh; it runs `npm ci` from {HERE / 'package-lock.json'})")
    return nm


def three_version(nm: Path | None = None) -> str:
    nm = nm or node_modules()
    return read_json(nm / "three" / "package.json")["version"]


def bundle_three(dest: str | Path) -> Path:
    """Bundle three.js and the add-ons the editor uses (``static/vendor_entry.js``) into one
    classic script ``dest`` with esbuild (format IIFE, global ``THREE``), plus the licence."""
    nm = node_modules()
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_name(f".{dest.name}.tmp")
    script = ("require('esbuild').buildSync({entryPoints:[process.argv[1]],bundle:true,format:'iife',"
              "globalName:'THREE',minify:true,legalComments:'inline',outfile:process.argv[2],"
              "nodePaths:[process.argv[3]],logLevel:'error'})")
    env = dict(os.environ, NODE_PATH=str(nm))
    r = subprocess.run(["node", "-e", script, str(STATIC / "vendor_entry.js"), str(tmp), str(nm)], env=env,
                       capture_output=True, text=True, cwd=nm.parent, timeout=120)
    if r.returncode != 0 or not tmp.exists():
        tmp.unlink(missing_ok=True)
        raise RuntimeError(f"{STATIC / 'vendor_entry.js'}: esbuild failed: {r.stderr.strip()[-500:]}")
    os.replace(tmp, dest)
    shutil.copyfile(nm / "three" / "LICENSE", dest.parent / "LICENSE.three")
    return dest


# -- GLB --------------------------------------------------------------------------------------
def read_glb_mesh(path: str | Path) -> dict:
    """First mesh of a GLB: ``positions`` (n, 3) metres of its first primitive, ``target_names``,
    ``n_targets`` (its morph target count), ``extras`` (the mesh's extras dict),
    ``n_targets_per_mesh`` (mesh name -> morph target count, every mesh)."""
    from ..rig.gltf import load_gltf, read_accessor

    path = Path(path)
    gltf = load_gltf(path)
    if not gltf.meshes or not gltf.meshes[0].primitives:
        raise ValueError(f"{path}: GLB has no mesh")
    mesh = gltf.meshes[0]
    prim = mesh.primitives[0]
    cache: dict = {}
    P = read_accessor(gltf, path, prim.attributes.POSITION, cache).astype(float)
    extras = mesh.extras or {}
    counts = {m.name or f"mesh{i}": max((len(p.targets or []) for p in m.primitives), default=0)
              for i, m in enumerate(gltf.meshes)}
    return {"positions": P, "n_targets": len(prim.targets or []),
            "target_names": list(extras.get("targetNames", [])), "extras": extras, "n_targets_per_mesh": counts}


def glb_base_ids(positions_m: np.ndarray, mean_mm: np.ndarray, path: str | Path = "<glb>",
                 tol_mm: float = 1e-3) -> np.ndarray:
    """Base-topology vertex id of each glTF vertex: the mean-head vertex at its position
    (the export splits vertices along UV seams; split copies share a position). scipy cKDTree."""
    from scipy.spatial import cKDTree

    d, i = cKDTree(np.asarray(mean_mm, float)).query(np.asarray(positions_m, float) * M_TO_MM)
    if len(d) and d.max() > tol_mm:
        raise ValueError(f"{path}: {int((d > tol_mm).sum())} glTF vertices are not on the model's mean head "
                         f"(max {d.max():.3g} mm): GLB and model.npz do not belong together")
    return i


def base_topology(positions_m: np.ndarray, base_ids: np.ndarray, n_vertices: int) -> np.ndarray:
    """(n_vertices, 3) mm head in base topology from glTF vertices (first copy of each split vertex)."""
    V = np.full((n_vertices, 3), np.nan)
    V[base_ids[::-1]] = np.asarray(positions_m, float)[::-1] * M_TO_MM
    return V


def measurement_definitions(glb: dict, mean_mm: np.ndarray, label: np.ndarray, part_names, selected,
                            path: str | Path = "<glb>", definitions: str | Path | None = None) -> dict:
    """The contract's ``measurements`` object (``pipeline/export/README.md``, Live measuring)
    for a GLB without one: points as glTF vertex indices, the definitions, parts, selection."""
    from ..face.base_model import load_base
    from ..measure.definitions import DEFINITIONS_FILE, load_measurements

    base = load_base()
    ms = load_measurements(definitions or DEFINITIONS_FILE, base)
    ms.assign_parts(label, list(part_names))
    ids = glb_base_ids(glb["positions"], mean_mm, path)
    first = {}
    for g, b in enumerate(ids):
        first.setdefault(int(b), g)
    points = {}
    for name, vids in zip(ms.point_names, ms.point_vertices):
        points[name] = [first[int(v)] for v in vids]
    mean_vals = ms.evaluate(np.asarray(mean_mm, float))
    out = []
    for j, m in enumerate(ms.measurements):
        d = {"name": m.name, "type": m.type, "unit": m.unit, "selected": m.name in set(selected),
             "parts": list(m.parts), "mean": float(mean_vals[j]), "farkas": m.farkas}
        if m.type == "index":
            d["of"] = [ms.names[k] for k in m.of]
        else:
            d["points"] = [ms.point_names[p] for p in m.points]
        out.append(d)
    return {"units": "mm", "frame": "glTF vertex positions x 1000", "points": points, "measurements": out,
            "source": str(definitions or DEFINITIONS_FILE)}


# -- the page ---------------------------------------------------------------------------------
def binding_data(path: str | Path, names: list[str]) -> dict | None:
    """What the editor's local/global and correlation modes need from a ``binding.npz``
    (``pipeline/measure/build.py``): the measurements' Pearson correlation over the training
    heads (eq. 4.11) in the editor's measurement order, and each part's selected set (eq. 4.10).
    None when the file or those arrays are absent (older bindings)."""
    path = Path(path)
    if not path.exists():
        return None
    z = np.load(path)
    if "correlation" not in z.files or "part_selected" not in z.files:
        return None
    bnames = [str(n) for n in z["names"]]
    if sorted(bnames) != sorted(names):
        raise ValueError(f"{path}: binding measurements differ from the GLB's ({len(bnames)} vs {len(names)})")
    order = [bnames.index(n) for n in names]
    C = np.nan_to_num(np.asarray(z["correlation"], float))[np.ix_(order, order)]
    return {"source": path.name, "correlation": np.round(C, 4).tolist(),
            "part_selected": json.loads(str(z["part_selected"]))}


def group_data(group: str, glb_path: str | Path, model_npz: str | Path | None, selected=(),
               definitions: str | Path | None = None, binding: str | Path | None = None) -> dict:
    """Everything the page needs for one group (JSON-serialisable)."""
    glb_path = Path(glb_path)
    glb = read_glb_mesh(glb_path)
    meas = glb["extras"].get("measurements")
    source = "glb"
    if not meas:
        if model_npz is None or not Path(model_npz).exists():
            raise FileNotFoundError(f"{glb_path}: GLB has no extras.measurements and no model.npz beside it "
                                    f"to derive them from")
        z = np.load(model_npz)
        meas = measurement_definitions(glb, z["mean"], z["label"], [str(n) for n in z["part_names"]],
                                       selected, glb_path, definitions)
        source = "model.npz + measurement definitions"
    names = [m["name"] for m in meas["measurements"]]
    return {"group": group, "binding": binding_data(binding, names) if binding else None, "glb": base64.b64encode(glb_path.read_bytes()).decode("ascii"),
            "glb_name": glb_path.name, "glb_bytes": glb_path.stat().st_size, "measurements": meas,
            "measurement_source": source, "n_targets": glb["n_targets"]}


def write_editor(out: str | Path, groups: dict, title: str = "scan3dmm face editor") -> dict:
    """Write the editor into ``out`` from ``groups`` (name -> ``group_data`` dict); return a
    summary (files, sizes) for the stage record."""
    out = Path(out)
    (out / "data").mkdir(parents=True, exist_ok=True)
    bundle = bundle_three(out / "vendor" / "three.bundle.js")
    shutil.copyfile(STATIC / "editor.js", out / ".editor.js.tmp")
    os.replace(out / ".editor.js.tmp", out / "editor.js")
    files = {"bundle": bundle.relative_to(out).as_posix(), "script": "editor.js", "data": {}}
    for name, data in groups.items():
        rel = f"data/{name}.js"
        write_text(out / rel, "SCAN3DMM_EDITOR.register(" + json.dumps(name) + ", " + json.dumps(data) + ");\n")
        files["data"][name] = rel
    index = {n: {"script": files["data"][n], "n_targets": d["n_targets"],
                 "n_selected": sum(m["selected"] for m in d["measurements"]["measurements"])}
             for n, d in groups.items()}
    html = (STATIC / "editor.html").read_text()
    html = html.replace("__TITLE__", title).replace("__GROUPS__", json.dumps(index))
    html = html.replace("__THREE_VERSION__", three_version())
    write_text(out / "index.html", html)
    sizes = {p.relative_to(out).as_posix(): p.stat().st_size for p in sorted(out.rglob("*"))
             if p.is_file() and not p.name.startswith(".")}
    log.info("editor: %d groups, %s", len(groups), ", ".join(f"{k} {v / 1e6:.2f} MB" for k, v in sizes.items()))
    return {"files": files, "sizes": sizes}
