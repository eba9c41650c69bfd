"""Export a part-based model to glTF 2.0 (GLB): one morph target per eigenvector and, with a
measurement binding, one per selected measurement and edit mode (the form game engines load:
Unity, Unreal, Godot, three.js all read glTF blend shapes). Contract: ``pipeline/export/README.md``.

Eigenvector targets. Engines blend morph targets linearly. The model's heads come from the
Laplacian blending of the parts (eq. 4.5), which is not linear in the weights, so each target is
the exact blended head at +1 standard deviation of one eigenvector minus the blended mean:
``target_(d,k) = blend(mean + std_dk e_dk on part d) - blend(mean)``. A single mode is therefore
exact; combinations are the first-order (linear) approximation of the blending. Weights are in
standard deviations. Names ``<part>_<jj>``, e.g. ``nose_03``.

Measurement targets (sliders). For each selected measurement j and edit mode (local / global,
correlation propagation off / on, thesis sections 4.3-4.4, eq. 4.11) the target is the measurement
stage's per-unit linear edit of the blended head at the mean (``pipeline.measure.api.
edit_directions``: the editor's least-squares edit linearised at the mean, for +1 mm / deg / % of
the measurement): weight t moves the head by t * direction and changes the measurement by about
t. It is the **linear approximation of the blended edit**; its error is measured at +-1 and +-2
standard deviations of the measurement (over the group's training heads): in the measurement
(the linear head's measured change minus t, every mode) and against the exact head (default
mode, ``exact="blend"``): the model's Laplacian blend (eq. 4.5) at the slider's own coefficient
change ``t * coefficients`` (one blend per step; max / RMS vertex distance to the linear head and
that head's measurement error). ``exact="refine"`` measures against the editor's refined edit
instead (Broyden on the blended head until the measurement is met: ~4.5 blends per step, 4.5x the
cost; ``scripts/bench_export.py --sliders`` measures both side by side). Names
``<measurement>@<mode>``; unit, mean, std, range and errors in ``mesh.extras.targets``; the
measurement definitions (glTF vertex indices) in ``mesh.extras.measurements`` and
``model.measurements.json`` beside the GLB, for live measuring in the browser editor.

Positions are in metres, y up, as glTF requires; the base UV layout is kept (vertices split along
UV seams); every target has POSITION and NORMAL deltas.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ..core.io import write_json
from .gltf import Material, MeshNode, Primitive, split_by_uv, write_glb

log = logging.getLogger("scan3dmm.model")
MODES = (("local", False), ("global", False), ("local", True), ("global", True))
ERROR_STEPS = (-2.0, -1.0, 1.0, 2.0)   # in standard deviations of the measurement
DEAD_SLIDER_MM = 1e-3       # a slider moving no vertex by this much at 1 std is not exported (gltf delta_tol_mm)


def mode_name(mode: str, correlate: bool) -> str:
    return mode + ("+corr" if correlate else "")


def morph_targets(model, max_per_part: int | None = None) -> tuple[np.ndarray, list[str], np.ndarray, list[dict]]:
    """(mean (N, 3) mm, names, deltas (T, N, 3) mm, extras) with one target per selected eigenvector."""
    mean = model.generate(None).vertices
    names, deltas, extras = [], [], []
    label = np.asarray(model.parts.label)
    for d, name in enumerate(model.parts.names):
        k = model.n_eigenvectors[d] if max_per_part is None else min(max_per_part, model.n_eigenvectors[d])
        core = label == d
        for j in range(k):
            v = model.generate(model.mode_weights(d, j, 1.0)).vertices
            deltas.append(v - mean)
            names.append(f"{name}_{j:02d}")
            rms = float(np.sqrt(np.mean(np.sum((v - mean)[core] ** 2, axis=1)))) if core.any() else 0.0
            extras.append({"name": names[-1], "kind": "eigenvector", "part": name, "unit": "std", "mean": 0.0,
                           "std": round(rms, 4), "range": [-3.0, 3.0], "mode_index": j})
        log.info("export: %s, %d morph targets", name, k)
    return mean, names, np.asarray(deltas) if deltas else np.zeros((0,) + mean.shape), extras


def slider_error(editor, ms, name: str, direction: np.ndarray, mean_head: np.ndarray, value: float, std: float,
                 exact: str | bool = "blend", coefficients: np.ndarray | None = None) -> dict:
    """Error of the linear slider of ``name`` at ERROR_STEPS standard deviations: measurement
    error (unit of the measurement) of the linear head mean + t d, and (``exact``) the vertex
    distance (mm) from it to the exact head of the same step and that head's measurement error:
    ``"blend"`` the blended head at the coefficients t * ``coefficients`` (one blend, the head the
    linear target approximates), ``"refine"`` the editor's refined edit to the value + t (a few
    blends), False: none."""
    j = ms.index(name)
    out = {}
    K = editor.space.n_coefficients
    if exact is True:
        exact = "blend"
    if exact == "blend" and coefficients is None:
        raise ValueError(f"slider {name}: exact='blend' needs the slider's coefficients")
    for s in ERROR_STEPS:
        t = s * std
        lin = mean_head + t * direction
        e = {"change": round(float(t), 4), "measure_error": round(float(ms.evaluate(lin)[j] - (value + t)), 4)}
        if exact == "refine":
            method = editor.method
            editor.method = "refine"
            try:
                V = editor.edit(np.zeros(K), {name: value + t}, start_vertices=mean_head).vertices
            finally:
                editor.method = method
        elif exact == "blend":
            V = editor.space.generate(t * np.asarray(coefficients, float))
        elif exact:
            raise ValueError(f"slider {name}: exact={exact!r}, expected 'blend', 'refine' or False")
        if exact:
            dist = np.linalg.norm(V - lin, axis=1)
            e.update(exact_max_mm=round(float(dist.max()), 4), exact_rms_mm=round(float(np.sqrt(np.mean(dist ** 2))), 4),
                     exact_measure_error=round(float(ms.evaluate(V)[j] - (value + t)), 4))
        out[f"{s:+g}std"] = e
    # README contract: pm1 / pm2 = the worse of the two signs at 1 / 2 std
    summary = {}
    for k in (1, 2):
        pair = [out[f"{-k:+g}std"], out[f"{k:+g}std"]]
        summary[f"pm{k}"] = {key: max(abs(p[key]) for p in pair) for key in pair[0] if key != "change"}
    return dict(summary, steps=out, exact=exact or "none")


def measurement_targets(model, binding: str | Path, exact_error: str | bool = "blend"):
    """(names, deltas (T, N, 3) mm, extras, modes, definitions of every measurement, errors, skipped)
    of the measurement sliders (module docstring); mode variants the binding cannot serve are
    skipped, and so are sliders that move no vertex by ``DEAD_SLIDER_MM`` at one standard
    deviation (``skipped``: slider name -> why)."""
    from ..measure.api import bound_editor, edit_directions

    names, deltas, extras, modes, errors, skipped = [], [], [], [], {}, {}
    first = None
    for mode, corr in MODES:
        try:
            d = edit_directions(model, binding, mode=mode, correlate=corr)
            ed, ms, _ = bound_editor(model, binding, mode=mode, correlate=corr)
        except ValueError as exc:   # e.g. no correlation matrix in this binding
            log.warning("export: measurement mode %s skipped: %s", mode_name(mode, corr), exc)
            continue
        mname = mode_name(mode, corr)
        modes.append(mname)
        first = first or (d, ms)
        for i, n in enumerate(d["names"]):
            std = float(d["std"][i])
            if np.linalg.norm(d["directions"][i], axis=-1).max() * std < DEAD_SLIDER_MM:
                # e.g. a measurement whose parts have no eigenvectors: a slider a game could not move
                why = (f"moves no vertex by {DEAD_SLIDER_MM} mm at 1 std (parts "
                       f"{'+'.join(d['parts_moved'][i]) or 'none'}): not exported")
                skipped[f"{n}@{mname}"] = why
                log.warning("export: slider %s@%s %s", n, mname, why)
                continue
            err = slider_error(ed, ms, n, d["directions"][i].astype(float), d["mean_head"], float(d["value_at_mean"][i]),
                               std, exact_error if mname == "local" else False, d["coefficients"][i])
            errors[f"{n}@{mname}"] = err
            names.append(f"{n}@{mname}")
            deltas.append(d["directions"][i])
            extras.append({"name": names[-1], "kind": "measurement", "measurement": n,
                           "part": "+".join(d["parts_moved"][i]), "unit": d["units"][i],
                           "mean": round(float(d["value_at_mean"][i]), 4), "std": round(std, 4),
                           "range": [round(-3 * std, 4), round(3 * std, 4)], "mode": mode, "correlate": corr,
                           "error": err})
        log.info("export: %d measurement sliders (%s)", len(d["names"]), mname)
    if first is None:
        return [], np.zeros((0,) + model.generate(None).vertices.shape), [], [], None, {}, {}
    d, ms = first
    return names, np.asarray(deltas, float), extras, modes, (ms, d), errors, skipped


def measurement_definitions(ms, sel: dict, mean_head: np.ndarray, first_vertex: np.ndarray) -> dict:
    """The live-measuring definitions (README: model GLB) with glTF vertex indices."""
    values = ms.evaluate(mean_head)
    std = dict(zip(sel["names"], np.asarray(sel["std"], float)))
    pts = {p: [int(first_vertex[v]) for v in vids] for p, vids in zip(ms.point_names, ms.point_vertices)}
    rows = []
    for j, m in enumerate(ms.measurements):
        rows.append({"name": m.name, "type": m.type, "unit": m.unit,
                     "points": [ms.point_names[p] for p in m.points], "of": [ms.names[k] for k in m.of],
                     "selected": m.name in std, "mean": round(float(values[j]), 4),
                     "std": round(float(std[m.name]), 4) if m.name in std else None, "parts": list(m.parts)})
    return {"units": "mm", "frame": "glTF vertex positions x 1000 (metres -> mm), y up, face toward +z",
            "points": pts, "measurements": rows}


def resolve_binding(binding) -> tuple[Path | None, str]:
    """(binding.npz, "") from a binding.npz, a bind-measurements ``status.json`` or its folder;
    (None, why) when that record failed (the GLB is then written without sliders)."""
    if binding is None:
        return None, ""
    p = Path(binding)
    if p.suffix == ".npz":
        return p, ""
    from ..core.status import read_status

    st = read_status(p)
    folder = p if p.is_dir() else p.parent
    if not st.ok:
        return None, f"measurement binding failed: {st.reason}"
    return folder / st.outputs.get("binding", "binding.npz"), ""


def export_gltf(model, path: str | Path, uv: np.ndarray | None = None, faces_uv: np.ndarray | None = None,
                max_per_part: int | None = None, binding: str | Path | None = None,
                metrics: dict | None = None, exact_error: str | bool = "blend") -> Path:
    """Write ``path`` (.glb): the blended mean head with one morph target per eigenvector and, with
    ``binding`` (binding.npz), the measurement sliders (+ ``model.measurements.json`` beside it).
    ``metrics`` (dict) receives the counts and the sliders' errors."""
    mean, names, deltas, extras = morph_targets(model, max_per_part)
    faces = np.asarray(model.faces, np.int64)
    if uv is not None and faces_uv is not None:
        vid, tid, F = split_by_uv(faces, faces_uv)
        UV = np.asarray(uv, np.float64)[tid].copy()
        UV[:, 1] = 1.0 - UV[:, 1]  # glTF's texture origin is top-left
    else:
        vid, F, UV = np.arange(len(mean)), faces.astype(np.uint32), None
    first_vertex = np.full(len(mean), -1, np.int64)
    first_vertex[vid[::-1]] = np.arange(len(vid))[::-1]
    mesh_extras = {"units": "metres", "target_weight_unit": "see targets[i].unit", "measurement_modes": []}
    n_eig = len(names)
    binding, why = resolve_binding(binding)
    if why and metrics is not None:
        metrics["sliders_missing"] = why
    if binding is not None:
        mnames, mdeltas, mextras, modes, first, errors, skipped = measurement_targets(model, binding, exact_error)
        if metrics is not None and skipped:
            metrics["sliders_skipped"] = skipped
        if len(mnames):
            names, extras = names + mnames, extras + mextras
            deltas = np.concatenate([deltas, mdeltas]) if len(deltas) else mdeltas
            ms, sel = first
            defs = measurement_definitions(ms, sel, mean, first_vertex)
            mesh_extras.update(measurement_modes=modes, measurements=defs)
            write_json(Path(path).with_name(Path(path).stem + ".measurements.json"), defs)
            if metrics is not None:
                metrics["slider_error"] = errors
                metrics["measurement_targets"] = len(mnames)
                metrics["measurement_modes"] = modes
    from ..geometry.topology import vertex_normals

    N0 = vertex_normals(mean, faces)
    TN = np.stack([vertex_normals(mean + d, faces) - N0 for d in deltas]) if len(deltas) else None
    prim = Primitive(mean[vid], F, 0, uv=UV, normals=N0[vid], targets=deltas[:, vid] if len(deltas) else None,
                     target_normals=TN[:, vid] if TN is not None else None, name="skin")
    out = write_glb(path, [MeshNode("head", [prim], names, extras, mesh_extras)],
                    [Material("skin", (0.8, 0.7, 0.62, 1.0), 0.8)], generator="scan3dmm part-based 3DMM export")
    if metrics is not None:
        metrics["eigenvector_targets"] = n_eig
        from ..rig.validate import node_available, require_valid

        metrics["validator"] = require_valid(out) if node_available() else "node not installed"
    return out
