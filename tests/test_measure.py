"""Measurement stage: definitions, binding, selection, editing by measurement, CLI.

Heads: ICT identity modes with independently varying features (pipeline.model.synth), base
topology, mm; the model is built by the model stage's real build_model."""
from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.measure.binding import MeasurementBinding
from pipeline.measure.build import bind_measurements, load_binding
from pipeline.measure.definitions import MeasurementSet, load_measurements, to_base_frame
from pipeline.measure.edit import FaceEditor, edit_metrics, parse_edit
from pipeline.measure.subspace import GlobalPCASubspace, PartSubspace
from pipeline.model.align import apply, random_rigid
from pipeline.model.build import BuildParams, build_model
from pipeline.model.synth import sample_part_mixed_heads

N_HEADS, N_VAL = 30, 8


@pytest.fixture(scope="module")
def ms(parts):
    return load_measurements(parts=parts)


@pytest.fixture(scope="module")
def data(base, parts):
    heads = sample_part_mixed_heads(N_HEADS, seed=21)
    is_val = np.zeros(N_HEADS, bool)
    is_val[-N_VAL:] = True
    model = build_model(heads, is_val, parts, base.vertices, base.faces, BuildParams()).model
    return heads, is_val, model


@pytest.fixture(scope="module")
def bound(base, ms, data):
    heads, is_val, model = data
    space = PartSubspace(model)
    return space, bind_measurements(space, ms, base, heads[~is_val], heads[is_val])


def test_definitions_values_invariance_and_parts(base, ms):
    V = base.vertices.astype(float)
    lm = base.landmarks68
    m = dict(zip(ms.names, ms.evaluate(V)))
    assert m["mouth_width"] == pytest.approx(np.linalg.norm(V[lm[48]] - V[lm[54]]), abs=1e-9)
    sto = (V[lm[62]] + V[lm[66]]) / 2
    assert m["upper_lip_height"] == pytest.approx(np.linalg.norm(V[lm[33]] - sto), abs=1e-9)
    assert m["nasal_index"] == pytest.approx(100 * m["nose_width"] / m["nose_height"], rel=1e-12)
    assert m["upper_lip_arc"] > m["mouth_width"]                 # an arc is longer than its chord
    assert 90 < m["nasolabial_angle"] < 150 and 40 < m["biocular_width"] - m["intercanthal_width"] < 70
    # rigid motion changes nothing once the head is brought back to the base frame
    moved = apply(random_rigid(np.random.default_rng(3), 20, 30), V)
    assert np.allclose(ms.evaluate(to_base_frame(moved, base)), ms.evaluate(V), atol=1e-6)
    parts = {mm.name: mm.parts for mm in ms.measurements}
    assert parts["nose_width"] == ("nose",) and parts["mouth_width"] == ("mouth",)
    assert parts["biocular_width"] == ("eyes",) and set(parts["face_height"]) == {"nose", "facial_mask"}
    assert "ears" in parts["ear_length_r"]
    assert all(r["vertices"] for r in ms.table())


def test_bad_definitions_name_the_problem(base, tmp_path):
    d = json.loads(open(load_measurements().source).read())
    d["points"]["ex_r"] = ["lm:99"]
    with pytest.raises(ValueError, match="ex_r.*lm:99"):
        MeasurementSet(d, base, source="defs.json")
    p = tmp_path / "broken.json"
    p.write_text("{not json")
    with pytest.raises(ValueError, match="broken.json"):
        load_measurements(p)


def test_jacobian_matches_analytic_distance(base, ms):
    P = ms.points(base.vertices.astype(float))
    J = ms.jacobian_points(P)
    j = ms.index("mouth_width")
    a, b = ms.measurements[j].points
    u = (P[a] - P[b]) / np.linalg.norm(P[a] - P[b])
    assert np.allclose(J[j, a], u, atol=1e-6) and np.allclose(J[j, b], -u, atol=1e-6)
    assert np.abs(np.delete(J[j], [a, b], axis=0)).max() < 1e-9


def test_landmark_map_reproduces_part_shapes(data, ms):
    _, _, model = data
    space = PartSubspace(model)
    w = np.random.default_rng(0).standard_normal(space.n_coefficients)
    mean, basis = space.landmark_map(ms.vertex_ids)
    pos = mean + np.tensordot(w, basis, axes=1)
    shapes = model.part_shapes(space.split(w))
    for i, v in enumerate(ms.vertex_ids):
        d = model.parts.label[v]
        li = np.flatnonzero(model.regions[d] == v)[0]
        assert np.allclose(pos[i], shapes[d][li], atol=1e-4)


def test_binding_recovers_a_linear_map_and_predicts_heads(bound, ms):
    rng = np.random.default_rng(1)
    W = rng.standard_normal((40, 6))
    coef = rng.normal(size=(2, 6))
    M = W @ coef.T + [10.0, -3.0]
    b = MeasurementBinding().fit(W, M, [np.arange(6), np.arange(3)])
    assert np.allclose(b.coef_[0], coef[0], atol=0.02) and np.abs(b.coef_[1, 3:]).max() == 0.0
    space, res = bound
    sc = res.binding.score(res.W_val, res.M_val)
    r2 = dict(zip(ms.names, sc["r2"]))
    # well-defined distances between part-core landmarks are predicted on unseen heads
    for n in ("biocular_width", "mouth_width", "upper_lip_arc"):
        assert r2[n] > 0.8, (n, r2[n])
    assert np.nanmedian(sc["r2"]) > 0.4


def test_selection_lowers_the_error_step_by_step(bound, ms):
    space, res = bound
    sel = res.selection
    assert 3 <= len(sel["selected"]) < len(ms)
    for part, s in sel["per_part"].items():
        errs = [h["error_mm"] for h in s.history_]
        assert all(e1 < e0 for e0, e1 in zip(errs, errs[1:])), part
        assert all(h["gain_mm"] >= 0.01 * e0 for h, e0 in zip(s.history_[1:], errs))
        assert all(sel["r2"][j] >= 0.5 for j in s.selected_)
    nose = sel["per_part"]["nose"]
    assert nose.history_[-1]["error_mm"] < 0.8 * nose.history_[0]["error_mm"]


def test_edit_reaches_the_request_locally_and_plausibly(base, bound, ms):
    space, res = bound
    hold = res.selection["selected"]
    w0 = np.zeros(space.n_coefficients)
    V0 = space.generate(w0)
    before = ms.evaluate(V0)
    j = ms.index("nose_width")
    ed = FaceEditor(space, ms, res.binding, hold=hold)
    r = ed.edit(w0, {"nose_width": before[j] + 2.0}, start_vertices=V0)
    met = edit_metrics(r, ms, hold, space.model.parts.label, space.names, base.face_mask)
    assert abs(r.after[j] - before[j] - 2.0) < 0.05 and met["max_error"] < 0.05
    assert np.abs(r.weights).max() <= 3.0 + 1e-9
    nose = space.columns(["nose"])
    assert np.allclose(np.delete(r.weights, nose), 0.0)          # only the nose's coefficients moved
    assert met["displacement_inside_mm"] > 5 * met["displacement_outside_mm"]
    mw = ms.index("mouth_width")
    assert abs(r.after[mw] - before[mw]) < 0.15 * 2.0            # an unrelated feature moves < 15 % (blending)
    # the learned linear map alone is the first step; refinement must do better on the blended head
    rb = FaceEditor(space, ms, res.binding, hold=hold, method="binding").edit(w0, {"nose_width": before[j] + 2.0}, V0)
    assert abs(rb.after[j] - before[j] - 2.0) > abs(r.after[j] - before[j] - 2.0)
    # an impossible request stays within the plausible range and says it did not converge
    ri = ed.edit(w0, {"nose_width": before[j] + 40.0}, start_vertices=V0)
    assert not ri.converged and np.abs(ri.weights).max() <= 3.0 + 1e-9


def test_global_pca_baseline_is_not_local(base, bound, data, ms):
    heads, is_val, model = data
    space, res = bound
    g = GlobalPCASubspace(base.vertices, base.faces, space.n_coefficients).fit(heads[~is_val])
    gres = bind_measurements(g, ms, base, heads[~is_val], heads[is_val])
    w0 = np.zeros(g.n_coefficients)
    V0 = g.generate(w0)
    j = ms.index("nose_width")
    r = FaceEditor(g, ms, gres.binding, hold=gres.selection["selected"]).edit(
        w0, {"nose_width": ms.evaluate(V0)[j] + 2.0}, start_vertices=V0)
    met = edit_metrics(r, ms, (), model.parts.label, model.parts.names, base.face_mask)
    assert met["max_error"] < 0.05
    assert met["displacement_outside_mm"] > 0.2 * met["displacement_inside_mm"]


def test_parse_edit():
    assert parse_edit("nose_width=+3mm", 30.0, "mm") == ("nose_width", 33.0)
    assert parse_edit("nose_width=-2", 30.0, "mm") == ("nose_width", 28.0)
    assert parse_edit("nose_width=28.5", 30.0, "mm") == ("nose_width", 28.5)
    assert parse_edit("nose_width=+10%", 30.0, "mm")[1] == pytest.approx(33.0)
    assert parse_edit("nasolabial_angle=-4deg", 120.0, "deg") == ("nasolabial_angle", 116.0)
    for bad in ("nose_width", "nose_width=wide", "nose_width=+3deg"):
        with pytest.raises(ValueError):
            parse_edit(bad, 30.0, "mm")


def test_cli_bind_edit_measure(tmp_path, base, data, ms):
    from pipeline.cli import main
    from pipeline.core.io import save_mesh
    from pipeline.core.status import StageStatus

    heads, is_val, model = data
    mp = model.save(tmp_path / "model" / "model.npz")
    statuses, val = [], []
    for i, V in enumerate(heads):
        d = tmp_path / "stab" / f"h{i:02d}"
        save_mesh(base.trimesh(V), d / "head.ply")
        StageStatus(stage="stabilize", scan=d.name, outputs={"mesh": "head.ply"}).write(d)
        statuses.append(str(d / "status.json"))
        if is_val[i]:
            val.append(d.name)
    out = tmp_path / "measure"
    assert main(["bind-measurements", str(mp), *statuses, "--val", *val, "--max-demo-edits", "2",
                 "--out", str(out), "-q"]) == 0
    st = json.loads((out / "status.json").read_text())
    assert st["ok"] and st["metrics"]["n_val"] == N_VAL and st["metrics"]["demo_edits_within_0.1"] == 2
    assert "plotly" in (out / "report.html").read_text()[:3_000_000]
    binding, selected = load_binding(out / "binding.npz", ms, model.n_eigenvectors)
    assert selected == st["metrics"]["selected"]
    eo = tmp_path / "edit"
    assert main(["edit-face", str(mp), "--binding", str(out / "binding.npz"), "--set", "mouth_width=+3mm",
                 "--set", "nose_width=-1", "--head", statuses[0], "--out", str(eo), "-q"]) == 0
    e = json.loads((eo / "edit.json").read_text())
    assert abs(e["achieved"]["mouth_width"] - 3.0) < 0.1 and abs(e["achieved"]["nose_width"] + 1.0) < 0.1
    assert (eo / "edited.ply").stat().st_size > 0 and (eo / "edit.png").stat().st_size > 0
    # no binding: bound on samples of the model's prior, still exact on the blended head
    e2 = tmp_path / "edit2"
    assert main(["edit-face", str(mp), "--set", "nose_width=+1.5mm", "--out", str(e2), "-q"]) == 0
    assert abs(json.loads((e2 / "edit.json").read_text())["achieved"]["nose_width"] - 1.5) < 0.1
    mo = tmp_path / "m"
    assert main(["measure", str(eo / "edited.ply"), "--out", str(mo), "-q"]) == 0
    got = {r["name"]: r["value"] for r in json.loads((mo / "measurements.json").read_text())["measurements"]}
    assert got["mouth_width"] == pytest.approx(e["after"]["mouth_width"], abs=0.05)
    assert main(["measure", statuses[0], statuses[1], str(mp), "--out", str(tmp_path / "mb"), "-q"]) == 0
    import pandas as pd

    tab = pd.read_csv(tmp_path / "mb" / "measurements.csv").set_index("head")
    assert list(tab.index) == ["h00", "h01", "model"] and tab.shape[1] == len(ms)
    assert tab.loc["h00", "mouth_width"] == pytest.approx(e["before"]["mouth_width"], abs=1.0)   # projection error
    # bad input: a mesh that is not in base topology, and a binding of another model
    import trimesh

    save_mesh(trimesh.creation.icosphere(), tmp_path / "ball.ply")
    assert main(["measure", str(tmp_path / "ball.ply"), "--out", str(tmp_path / "bad")]) == 1
    assert "base topology" in json.loads((tmp_path / "bad" / "status.json").read_text())["reason"]
    with pytest.raises(ValueError, match="eigenvectors per part"):
        load_binding(out / "binding.npz", ms, [k + 1 for k in model.n_eigenvectors])


def test_workflow_rule_is_wired(tmp_path):
    """Dry run: the group's binding record is built by bind_measurements from build_model's record."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "out"
    cfg = tmp_path / "config.yaml"
    cfg.write_text(f"out: {out}\ninput:\n  demo:\n    n_scans: 4\n")
    r = subprocess.run([sys.executable, "-m", "snakemake", "-n", "-p", str(out / "measure" / "female" / "status.json"),
                        "--snakefile", str(root / "Snakefile"), "--directory", str(root), "--cores", "1",
                        "--configfile", str(cfg)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "bind_measurements" in r.stdout and "build_model" in r.stdout
    assert "scan3dmm bind-measurements" in r.stdout and "--min-r2 0.5" in r.stdout
