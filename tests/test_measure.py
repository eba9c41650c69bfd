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
from pipeline.core.io import write_json
from pipeline.measure.compare import CONTROL, REGIMES, choose_variant, frozen_ranking, ranking
from pipeline.measure.subspace import GlobalPCASubspace, PartSubspace
from pipeline.geometry.rigid import apply, random_rigid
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
    assert np.allclose(J[j, a], u, atol=1e-12) and np.allclose(J[j, b], -u, atol=1e-12)   # closed form
    assert np.abs(np.delete(J[j], [a, b], axis=0)).max() < 1e-9
    # every type (distance, arc, angle, inclination, index) against central differences on a perturbed head
    Q = P + np.random.default_rng(0).normal(0.0, 1.0, P.shape)
    assert {m.type for m in ms.measurements} == {"distance", "arc", "angle", "inclination", "index"}
    assert np.abs(ms.jacobian_points(Q) - ms.jacobian_points_fd(Q)).max() < 5e-9   # measured 5e-10 (central differences)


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
        errs = [h["D_GE_mm"] for h in s.history_]
        assert all(e1 < e0 for e0, e1 in zip(errs, errs[1:])), part
        assert all(h["gain_mm"] >= sel["tol"] * e0 for h, e0 in zip(s.history_[1:], errs))   # the stop rule
        assert all(s.r2_[j] >= 0.5 for j in s.selected_)              # cross-validated on the training heads
        assert all(n in s.never_ for n in ms.names if n not in s.history_names())
    nose = sel["per_part"]["nose"]
    assert nose.history_[-1]["D_GE_mm"] < 0.8 * nose.history_[0]["D_GE_mm"]
    # honest value on the held-out heads (no part in any choice): better than random subsets of
    # the same size (measured 2.85 mm vs 3.63 mean, beats 100 %), about as good as all 38
    g = res.value["group"]
    assert g["selected"] < g["random_mean"] and g["share_beaten"] >= 0.8, g
    assert g["selected"] < 1.1 * g["all"] and g["selected"] < 0.85 * g["none"], g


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
    assert abs(r.after[j] - before[j] - 2.0) < 0.01 and met["max_error"] < 0.01
    assert np.abs(r.weights).max() <= 3.0 + 1e-9
    # Gauss-Newton with the analytic Jacobian from the start: <= 3 steps, each one much closer
    e = r.step_errors
    assert abs(e[0] - 2.0) < 1e-9 and 1 <= len(e) - 1 <= 3 and e[-1] < 1e-3
    assert all(b < 0.2 * a for a, b in zip(e[:-1], e[1:])), e
    nose = space.columns(["nose"])
    assert np.allclose(np.delete(r.weights, nose), 0.0)          # only the nose's coefficients moved
    parts = space.model.parts
    disp = np.linalg.norm(r.vertices - V0, axis=1)
    assert disp[parts.fixed].max() < 1e-9                         # mask beyond every transition ring: unchanged
    assert disp[parts.label == space.names.index("ears")].max() < 1e-9
    zone = parts.weight[space.names.index("nose")] > 0             # the nose's core and transition rings
    assert disp[~zone].max() < 1e-9                               # pinned blend: nothing else moves at all
    assert disp[parts.label == space.names.index("nose")].mean() > 0.3
    # the model's whole blend (pin_blend=False) carries the nose change into the eyes' and mouth's cores
    rf = FaceEditor(space, ms, res.binding, hold=hold, pin_blend=False).edit(w0, {"nose_width": before[j] + 2.0}, V0)
    df = np.linalg.norm(rf.vertices - V0, axis=1)
    assert abs(rf.after[j] - before[j] - 2.0) < 0.01
    assert df[parts.label == space.names.index("mouth")].mean() > 1e-3 and df[parts.fixed].max() < 1e-9
    # the learned linear map alone is the first step; refinement must do better
    rb = FaceEditor(space, ms, res.binding, hold=hold, method="binding").edit(w0, {"nose_width": before[j] + 2.0}, V0)
    assert abs(rb.after[j] - before[j] - 2.0) > abs(r.after[j] - before[j] - 2.0)
    # refine: exact on the re-blended head too, and close to the linearised one
    rr = FaceEditor(space, ms, res.binding, hold=hold, method="refine").edit(w0, {"nose_width": before[j] + 2.0}, V0)
    assert abs(rr.after[j] - before[j] - 2.0) < 0.01
    assert np.linalg.norm(rr.vertices - r.vertices, axis=1).mean() < 0.1
    # an impossible request stays within the plausible range and says it did not converge
    ri = ed.edit(w0, {"nose_width": before[j] + 40.0}, start_vertices=V0)
    assert not ri.converged and np.abs(ri.weights).max() <= 3.0 + 1e-9


def test_global_mode_follows_the_selection_and_equals_local_for_one_part(bound, ms):
    space, res = bound
    hold = res.selection["selected"]
    sel = res.binding.part_selected_
    w0 = np.zeros(space.n_coefficients)
    V0 = space.generate(w0)
    before = ms.evaluate(V0)
    loc = FaceEditor(space, ms, res.binding, hold=hold)
    glo = FaceEditor(space, ms, res.binding, hold=hold, mode="global")
    holders = {n: {p for p, S in sel.items() if n in S} for n in hold}
    own_only = [n for n in hold if holders[n] <= set(ms.measurements[ms.index(n)].parts)]
    shared = [n for n in hold if holders[n] - set(ms.measurements[ms.index(n)].parts)]
    assert own_only and shared, holders
    n = own_only[0]
    t = {n: before[ms.index(n)] + 1.5}
    rl, rg = loc.edit(w0, t, V0), glo.edit(w0, t, V0)
    assert np.allclose(rl.weights, rg.weights, atol=1e-9) and np.allclose(rl.vertices, rg.vertices, atol=1e-9)
    n = shared[0]
    t = {n: before[ms.index(n)] + 1.5}
    rl, rg = loc.edit(w0, t, V0), glo.edit(w0, t, V0)
    other = space.columns(sorted(holders[n] - set(ms.measurements[ms.index(n)].parts)))
    assert np.abs(rl.weights[other]).max() == 0.0 and np.abs(rg.weights[other]).max() > 1e-3
    assert abs(rg.after[ms.index(n)] - t[n]) < 0.01                # still exact
    # the benchmark's control (every part's coefficients free) may move every column and is still exact
    ctl = FaceEditor(space, ms, res.binding, hold=hold, mode="all")
    assert np.array_equal(np.sort(ctl.plan({ms.index(n): 1.5})["cols"]), space.columns())
    assert abs(ctl.edit(w0, t, V0).after[ms.index(n)] - t[n]) < 0.01


def test_correlation_propagation_moves_a_correlated_measurement_by_cor_delta(bound, ms):
    space, res = bound
    C = res.binding.correlation_
    assert np.allclose(C, C.T) and np.allclose(np.diag(C), 1.0)
    assert np.allclose(C, np.corrcoef(res.M_train.T), atol=1e-9)   # eq. 4.11's Cor on the training heads
    hold = res.selection["selected"]
    w0 = np.zeros(space.n_coefficients)
    V0 = space.generate(w0)
    before = ms.evaluate(V0)
    ed = FaceEditor(space, ms, res.binding, hold=hold, correlate=True, min_correlation=0.5)
    M = ms.measurements
    pairs = [(abs(C[j, k]), k, j) for k in range(len(ms)) for j in range(len(ms)) if j != k and M[j].unit == M[k].unit == "mm"
             and not ed._linked(j, [k]) and M[k].type == "distance" and M[j].type == "distance"
             and not set(M[j].parts) & set(M[k].parts)]
    c, k, j = max(pairs)
    assert c > 0.6, (c, ms.names[k], ms.names[j])
    r = ed.edit(w0, {ms.names[k]: before[k] + 2.0}, V0)
    want = C[j, k] * 2.0
    assert abs(r.after[k] - before[k] - 2.0) < 0.02
    assert ms.names[j] in r.propagated
    assert abs((r.after[j] - before[j]) - want) < 0.25 * abs(want) + 0.05, (ms.names[k], ms.names[j], want, r.after[j] - before[j])
    r0 = FaceEditor(space, ms, res.binding, hold=hold).edit(w0, {ms.names[k]: before[k] + 2.0}, V0)
    assert abs(r0.after[j] - before[j]) < 0.5 * abs(want)          # without propagation it stays nearly put


def test_edit_directions_api(data, bound, ms, tmp_path):
    from pipeline.measure.api import edit_directions
    from pipeline.measure.build import save_binding

    _, _, model = data
    space, res = bound
    bp = save_binding(tmp_path / "binding.npz", res, ms, model.n_eigenvectors)
    d = edit_directions(model, bp, mode="local")
    J = len(res.selection["selected"])
    assert d["names"] == res.selection["selected"] and d["directions"].shape == (J, len(space.label), 3)
    assert d["correlation"].shape == (J, J) and len(d["definitions"]) == J and d["units"][0] in ("mm", "deg", "%")
    for i, n in enumerate(d["names"][:4]):
        got = ms.evaluate(d["mean_head"] + 0.5 * d["directions"][i])[ms.index(n)] - d["value_at_mean"][i]
        assert abs(got - 0.5) < 0.05, (n, got)                      # a morph target at weight t moves it by ~t
        pts = [np.asarray(p) for p in d["definitions"][i]["points"]]
        assert all(len(p) for p in pts)
    g = edit_directions(model, bp, mode="global", correlate=True, names=d["names"][:4])
    assert g["directions"].shape == (4, len(space.label), 3) and not np.allclose(g["directions"], d["directions"][:4])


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
    assert main(["bind-measurements", str(mp), *statuses, "--val", *val, "--max-demo-edits", "1",
                 "--compare-edits", "8", "--baselines", "global_pca", "--out", str(out), "-q"]) == 0
    st = json.loads((out / "status.json").read_text())
    assert st["ok"] and st["metrics"]["n_val"] == N_VAL and st["metrics"]["demo_edits_within_0.1"] == 1
    html = (out / "report.html").read_text()
    assert "plotly" in html[:3_000_000] and "Table 4.3" in html and "Gallery: global edits" in html
    # the group's own random edits (every regime) with the target's verdicts, and the benchmark's section
    assert "Random edits on the held-out heads" in html and "met (lower or tie)" in html
    assert "random edits per method (scripts/bench_measure.py)" in html
    re_ = st["metrics"]["random_edits"]
    assert set(re_) == {"ours local", "ours local + correlation", "ours global", "ours global + correlation",
                        "global PCA"} and all(v["edits"] == 8 for v in re_.values())
    assert set(re_["ours local"]["by_regime"]) == set(REGIMES)
    assert re_["ours local"]["by_regime"]["single"]["median_error_std"] < 0.01      # measured 0.002
    assert st["metrics"]["selection_value_heldout"]["share_beaten"] > 0.5
    # the benchmark's section reads a measure.json of bench_measure.py's layout (here one written from this
    # group's own summaries, so the test needs no committed output) and says so when there is none
    from pipeline.core.report import Report
    from pipeline.measure.report import bench_comparison

    bdir = tmp_path / "bench"
    write_json(bdir / "measure.json", {"edits": 8, "n": N_HEADS, "n_val": N_VAL, "regimes": REGIMES, "groups": {
        "test group": {"n_train": N_HEADS - N_VAL, "n_val": N_VAL, "selected": st["metrics"]["selected"],
                       "summary": re_, "ranking": ranking(re_), "plot": "none.png"}}})
    rep = Report("bench")
    assert bench_comparison(rep, bdir) and not bench_comparison(Report("none"), tmp_path / "nothing")
    rep.write(tmp_path / "bench.html")
    bh = (tmp_path / "bench.html").read_text()
    assert "Group &#x27;test group&#x27;" in bh or "Group 'test group'" in bh
    assert "whole vector" in bh and "global PCA" in bh
    binding, selected = load_binding(out / "binding.npz", ms, model.n_eigenvectors)
    assert selected == st["metrics"]["selected"]
    eo = tmp_path / "edit"
    assert main(["edit-face", str(mp), "--binding", str(out / "binding.npz"), "--set", "mouth_width=+3mm",
                 "--set", "nose_width=-1", "--head", statuses[0], "--out", str(eo), "-q"]) == 0
    e = json.loads((eo / "edit.json").read_text())
    assert abs(e["achieved"]["mouth_width"] - 3.0) < 0.1 and abs(e["achieved"]["nose_width"] + 1.0) < 0.1
    assert 2 <= len(e["step_errors"]) <= 4 and e["step_errors"][-1] < 1e-3     # <= 3 Gauss-Newton steps
    eg = tmp_path / "edit_global"
    assert main(["edit-face", str(mp), "--binding", str(out / "binding.npz"), "--set", "nose_width=+2mm", "--mode",
                 "global", "--correlate", "--out", str(eg), "-q"]) == 0
    g = json.loads((eg / "edit.json").read_text())
    assert g["mode"] == "global" and g["correlate"] and abs(g["achieved"]["nose_width"] - 2.0) < 0.05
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


def test_off_part_metrics_split_small_part_and_mask_edits():
    from pipeline.measure.compare import _shape_change, summarise

    D = np.zeros((6, 3))
    D[:3] = [1.0, 0.0, 0.0]                        # piece 0 rides along (a translation): no shape change
    D[3:, 0] = [-1.0, 0.0, 1.0]                    # piece 1 spreads apart
    sc = _shape_change(D, np.array([0, 0, 0, 1, 1, 1]), np.ones(6, bool))
    assert np.allclose(sc, [0, 0, 0, 1, 0, 1])
    row = dict(regime="single", head=0, measurement="x", prescribed=1.0, achieved=1.0, error=0.0, error_std=0.0,
               joint_error_std=0.05, drift_held_std=0.0, max_abs_w=1.0, at_bound=False, inside_mm=1.0,
               outside_shape_mm=0.1, binding_error=0.2, binding_error_std=0.1, seconds=0.1, converged=True)
    rows = [{**row, "outside_mm": 0.0, "mask_edit": False}] * 3 + [{**row, "outside_mm": 0.7, "mask_edit": True}] * 2
    s = summarise(rows)
    assert s["median_outside_over_inside_small_parts"] == 0.0 and s["edits_small_parts"] == 3
    assert abs(s["median_outside_over_inside_mask"] - 0.7) < 1e-12
    assert abs(s["median_outside_shape_over_inside_mask"] - 0.1) < 1e-12 and s["median_binding_error_std"] == 0.1
    assert s["by_regime"]["single"]["edits"] == 5 and s["by_regime"]["single"]["mean_joint_error_std"] == 0.05


def test_correlated_edit_meets_its_request_first(bound, data, ms):
    """Eq. 4.11 with the request first (lexicographic): the edit meets the prescribed value even
    when many propagated targets pull against each other and the held measurements; the
    propagated ones still move (most of the way to Cor * delta)."""
    space, res = bound
    heads, is_val, _ = data
    hold = res.selection["selected"]
    ed = FaceEditor(space, ms, res.binding, hold=hold, correlate=True)
    old = FaceEditor(space, ms, res.binding, hold=hold, correlate=True, priority="weighted")
    many = sorted(hold, key=lambda n: -len(ed.propagation({ms.index(n): 1.0})))[:3]
    W = np.clip(space.coefficients(heads[is_val][:2]), -3, 3)
    errs, errs_old, moved = [], [], []
    for w0 in W:
        V0 = space.generate(w0)
        before = ms.evaluate(V0)
        for n in many:
            j = ms.index(n)
            for z in (-1.5, 1.5):
                t = {n: before[j] + z * ed.scale[j]}
                r, ro = ed.edit(w0, t, V0), old.edit(w0, t, V0)
                assert len(r.propagated) >= 3 and np.abs(r.weights).max() <= 3.0 + 1e-9
                errs.append(abs(r.after[j] - t[n]))
                errs_old.append(abs(ro.after[j] - t[n]))
                for q, tq in r.propagated.items():
                    k = ms.index(q)
                    if abs(tq - before[k]) > 0.3 * ed.scale[k]:
                        moved.append((r.after[k] - before[k]) / (tq - before[k]))
    # measured: lexicographic max 2.3e-4, weighted (every step on all targets) max 0.24; moved median 1.00
    assert max(errs) < 1e-3, errs
    assert max(errs_old) > 10 * max(errs)        # the weighted steps overshoot on these edits
    assert np.median(moved) > 0.7, moved


def test_edit_plan_regimes_and_the_target_ranking(ms):
    """The random edits' regimes (the same plan for every method) and the target's test: against
    each baseline, the best of our variants with equal or lower off-part movement."""
    from pipeline.measure.compare import edit_plan

    names = [m.name for m in ms.measurements]
    plan = edit_plan(ms, names, n_starts=5, n_edits=40, seed=3)
    assert plan == edit_plan(ms, names, n_starts=5, n_edits=40, seed=3)          # reproducible
    assert [p[0] for p in plan[:4]] == list(REGIMES)
    M = ms.measurements
    for reg, h, req in plan:
        k, lo, hi = REGIMES[reg]
        assert 0 <= h < 5 and len(req) <= k and all(lo <= abs(z) <= hi for _, z in req)
        js = [j for j, _ in req]
        assert all(set(M[j].parts) & set(M[js[0]].parts) for j in js)              # three of one part
        assert not any(a in M[b].of for a in js for b in js)                        # never an index and its terms
    assert max(len(req) for r, _, req in plan if r.startswith("three")) == 3

    def s(err, off):
        x = {"mean_error_std": err, "mean_joint_error_std": err, "median_outside_over_inside_small_parts": off}
        return {"by_regime": {"single": x}}

    rk = ranking({"ours local": s(0.2, 0.0), "ours global": s(0.1, 0.3), "global PCA": s(0.15, 0.8),
                  "SPLOCS": s(0.15, 0.2)})["single"]
    v = rk["mean_error_std"]
    assert v["global PCA"]["verdict"] == "lower" and v["global PCA"]["ours"] == ["ours global", 0.1]
    assert v["SPLOCS"]["verdict"] == "higher" and v["SPLOCS"]["ours"][0] == "ours local"   # global moves more
    assert not rk["met"]
    rk = ranking({"ours local": s(0.10005, 0.0), "global PCA": s(0.1, 0.8)})["single"]
    assert rk["mean_error_std"]["global PCA"]["verdict"] == "tie" and rk["met"] and not rk["strict"]


def test_ours_is_chosen_on_dev_and_frozen():
    """Honest ranking: which variant is "ours" per regime is chosen on dev summaries
    (most comparisons lower or tied, at no more off-part movement than the baseline) and then
    frozen: on the report summaries that one variant answers every comparison, a variant that
    moves more than a baseline is "moves more" (not met), and the control is neither ours nor a
    baseline."""
    def s(err, off):
        x = {"mean_error_std": err, "mean_joint_error_std": err, "median_outside_over_inside_small_parts": off}
        return {"by_regime": {"single": x}}

    dev = {"a": {"ours local": s(0.2, 0.0), "ours global": s(0.1, 0.3), "global PCA": s(0.15, 0.8),
                 "SPLOCS": s(0.25, 0.2), CONTROL: s(0.01, 0.9)},
           "b": {"ours local": s(0.2, 0.0), "ours global": s(0.1, 0.3), "global PCA": s(0.15, 0.8),
                 "SPLOCS": s(0.25, 0.2), CONTROL: s(0.01, 0.9)}}
    c = choose_variant(dev)["single"]
    # ours global: lower than global PCA (2 measures x 2 groups) but moves more than SPLOCS; ours local:
    # lower than SPLOCS, higher than global PCA: 4 each, the tie broken by the lower error sum
    assert c["comparisons"] == 8 and c["wins"] == {"ours local": 4, "ours global": 4}
    assert c["chosen"] == "ours global"
    rep = {"ours local": s(0.05, 0.0), "ours global": s(0.12, 0.3), "global PCA": s(0.15, 0.8),
           "SPLOCS": s(0.2, 0.2), CONTROL: s(0.01, 0.9)}
    fr = frozen_ranking(rep, {"single": c["chosen"]})["single"]
    v = fr["mean_error_std"]
    assert set(v) == {"global PCA", "SPLOCS"}                                     # the control is no baseline
    assert v["global PCA"]["verdict"] == "lower" and v["global PCA"]["ours"] == ["ours global", 0.12]
    assert v["SPLOCS"]["verdict"] == "moves more" and v["SPLOCS"]["off"] == [0.3, 0.2] and not fr["met"]
    # the oracle (best of four on the report summaries) would have answered SPLOCS with ours local
    assert ranking(rep)["single"]["mean_error_std"]["SPLOCS"]["ours"][0] == "ours local"
