"""Browser tests (issue 13 item 4): the demo build's HTML opened in Debian's chromium, driven by
playwright-core (``pipeline/editor/browser.js``), pages served on 127.0.0.1 by an http.server
thread. One browser run per module: it crawls ``results/index.html`` and everything it links
within the build, then works the face editor (load, slider, measurement edit, downloads, group
switch, ``file://``) and loads the head GLBs in three.js's GLTFLoader.

Screenshots go to a tmp folder; ``SCAN3DMM_SCREENS=1`` refreshes the committed, downscaled set
in ``reports/screens/``.
"""
from __future__ import annotations

import functools
import http.server
import json
import os
import shutil
import subprocess
import threading
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = Path("/usr/bin/chromium")
SCREENS = ROOT / "reports" / "screens"
MEASURE_DELTA = 2.0     # mm asked of the editor
EIGEN_VALUE = 2.5       # standard deviations on the first eigenvector slider


class _Quiet(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args):  # noqa: ARG002 - keep the test output clean
        pass


@pytest.fixture(scope="module")
def served(demo_build):
    """The demo build folder on http://127.0.0.1:<port>/ (read-only; a thread of this process)."""
    handler = functools.partial(_Quiet, directory=str(demo_build))
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    t = threading.Thread(target=httpd.serve_forever, daemon=True)
    t.start()
    yield f"http://127.0.0.1:{httpd.server_address[1]}/"
    httpd.shutdown()
    httpd.server_close()


@pytest.fixture(scope="module")
def browser(demo_build, served, tmp_path_factory):
    """One chromium run over the build (see module doc); returns (result dict, work folder)."""
    from pipeline.editor.build import node_modules

    assert CHROMIUM.exists(), f"{CHROMIUM}: chromium not installed (scripts/setup.sh installs Debian's chromium)"
    nm = node_modules()
    assert (nm / "playwright-core").exists(), f"{nm}/playwright-core: not installed (run scripts/setup.sh)"
    work = tmp_path_factory.mktemp("browser")
    heads = sorted(demo_build.glob("export/*/head.glb"))
    plan = {"chromium": str(CHROMIUM), "screens": str(work / "screens"), "viewport": [1280, 800],
            "crawl": {"start": served + "index.html", "root": served},
            "editor": {"url": served + "editor/index.html", "file_url": (demo_build / "editor" / "index.html").as_uri(),
                       "downloads": str(work), "measure_delta": MEASURE_DELTA, "eigen_value": EIGEN_VALUE},
            "heads": [served + h.relative_to(demo_build).as_posix() for h in heads]}
    (work / "plan.json").write_text(json.dumps(plan))
    r = subprocess.run(["node", str(ROOT / "pipeline" / "editor" / "browser.js"), str(work / "plan.json"),
                        str(work / "result.json")], env=dict(os.environ, NODE_PATH=str(nm)),
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0 and (work / "result.json").exists(), r.stderr[-3000:]
    result = json.loads((work / "result.json").read_text())
    assert "fatal" not in result, result.get("fatal")
    if os.environ.get("SCAN3DMM_SCREENS"):
        _refresh_screens(work / "screens")
    return result, work


def _refresh_screens(src: Path, width: int = 560) -> None:
    """Downscaled, palette-quantised copies of a chosen set of screenshots into reports/screens/
    (the index, the editor at start / after an eigenvector / after a measurement edit / on the
    second group, and the first few stage reports)."""
    from PIL import Image

    keep = ["index.png", "editor_http.png", "editor_eigenvector.png", "editor_measurement.png", "editor_male.png"]
    keep += [p.name for p in sorted(src.glob("*report.png"))][:4]
    SCREENS.mkdir(parents=True, exist_ok=True)
    for old in SCREENS.glob("*.png"):
        old.unlink()
    for name in keep:
        if (src / name).exists():
            im = Image.open(src / name).convert("RGB")
            im.thumbnail((width, width * 10))
            im.quantize(colors=128, method=Image.Quantize.MEDIANCUT).save(SCREENS / name, optimize=True)


def _problems(rec: dict) -> list[str]:
    return [f"{k}: {v}" for k in ("console", "page_errors", "failed_requests", "broken_links", "broken_images")
            for v in rec.get(k, [])]


# -- the build writes the editor ----------------------------------------------------------------
def test_build_writes_editor_linked_from_index(demo_build):
    ed = demo_build / "editor"
    st = json.loads((ed / "status.json").read_text())
    assert st["ok"], st["reason"]
    assert sorted(st["metrics"]["groups"]) == ["female", "male"]
    html = (ed / "index.html").read_text()
    assert "http://" not in html and "https://" not in html          # no CDN, nothing remote
    assert (ed / "vendor" / "three.bundle.js").stat().st_size > 300_000
    for g in ("female", "male"):
        rec = json.loads((demo_build / "measure" / g / "status.json").read_text())
        if rec["ok"]:      # the group's selected measurements get sliders
            assert sorted(st["metrics"]["selected"][g]) == sorted(rec["metrics"]["selected"]) != []
        assert (ed / "data" / f"{g}.js").stat().st_size > (demo_build / "models" / g / "model.glb").stat().st_size
    assert 'href="editor/index.html"' in (demo_build / "index.html").read_text()


# -- every HTML page of the build ---------------------------------------------------------------
def test_every_report_page_loads_cleanly(browser, demo_build, served):
    from pipeline.qa.summary import find_reports

    result, _ = browser
    pages = result["pages"]
    bad = {p["url"]: _problems(p) for p in pages if _problems(p)}
    assert not bad, json.dumps(bad, indent=1)[:4000]
    visited = {p["url"] for p in pages}
    expected = {served + p.relative_to(demo_build).as_posix() for p in find_reports(demo_build)}
    assert expected <= visited, f"pages not reached from index.html: {sorted(expected - visited)}"
    assert sum(p.get("images", 0) for p in pages) >= 10      # the reports' pictures were checked
    assert all(Path(p["screenshot"]).stat().st_size > 5000 for p in pages)


# -- the face editor ----------------------------------------------------------------------------
def test_editor_loads_and_slider_changes_pixels(browser):
    from PIL import Image

    ed = browser[0]["editor"]
    for where in ("http", "file"):
        assert not _problems(ed[where]), (where, ed[where])
    assert ed["file_ready"] is True and ed["errors_after"] == []
    assert ed["groups"] == ["female", "male"] and ed["switched_to"] == "male"
    assert ed["eigen_weight"] == pytest.approx(EIGEN_VALUE)
    a = np.asarray(Image.open(ed["before"]).convert("RGB"), float)
    b = np.asarray(Image.open(ed["after"]).convert("RGB"), float)
    changed = (np.abs(a - b).max(axis=2) > 8).mean()
    assert changed > 0.005, f"an eigenvector slider at {EIGEN_VALUE} sigma changed only {changed:.2%} of the pixels"


def _measured_download(path: Path, group_dir: Path, mm: bool):
    """Measurements (pipeline/measure) of a downloaded head, mapped back to base topology
    through the model GLB's vertex order."""
    from pipeline.face.base_model import load_base
    from pipeline.editor.build import base_topology, glb_base_ids, read_glb_mesh
    from pipeline.measure.definitions import load_measurements

    z = np.load(group_dir / "model.npz")
    ids = glb_base_ids(read_glb_mesh(group_dir / "model.glb")["positions"], z["mean"])
    if mm:
        P = np.array([[float(t) for t in ln.split()[1:4]] for ln in path.read_text().splitlines()
                      if ln.startswith("v ")]) / 1000.0
    else:
        P = read_glb_mesh(path)["positions"]
    assert len(P) == len(ids), f"{path}: {len(P)} vertices, the model GLB has {len(ids)}"
    ms = load_measurements(base=load_base())
    return ms, ms.evaluate(base_topology(P, ids, len(z["mean"]))), ms.evaluate(z["mean"])


def test_downloaded_head_measurement_moved_by_the_asked_amount(browser, demo_build):
    ed = browser[0]["editor"]
    m = ed["measurement"]
    assert m is not None, "no measurement the editor can edit locally"
    assert ed["last_edit"]["ok"], ed["last_edit"]
    group = ed["group"]
    for key, mm in (("edited_glb", False), ("edited_obj", True)):
        ms, after, start = _measured_download(Path(ed[key]), demo_build / "models" / group, mm)
        j = ms.index(m["name"])
        assert start[j] == pytest.approx(m["start"], abs=1e-3)         # JS and Python measure alike
        assert after[j] - start[j] == pytest.approx(MEASURE_DELTA, abs=0.01), (key, m["name"], after[j] - start[j])
        assert ed["values"][m["name"]] == pytest.approx(after[j], abs=0.01)
    # local edit: only the eigenvectors of the measurement's own parts moved
    moved = {k for k, v in ed["weights"].items() if abs(v) > 1e-9}
    assert moved and all(k.rsplit("_", 1)[0] in m["parts"] for k in moved), (m["parts"], ed["weights"])


def test_global_and_correlated_edit(browser, demo_build):
    """Global mode moves at least the local columns and still meets the edit; with correlation
    propagation (eq. 4.11) the measurements correlated with the edited one move the way Cor says."""
    ed = browser[0]["editor"]
    g, loc, m = ed["global_edit"], ed["last_edit"], ed["measurement"]
    # near-hard edit row (1000 / spread) against soft propagated / held rows (30, 3): within 0.05 mm
    assert g["achieved"] == pytest.approx(ed["target"], abs=0.05), g
    assert g["cols"] >= loc["cols"]
    rec = json.loads((demo_build / "measure" / ed["group"] / "status.json").read_text())
    z = np.load(demo_build / "measure" / ed["group"] / "binding.npz") if rec["ok"] else None
    if z is None or "correlation" not in z.files:   # no binding (or an older one): the page disables it
        assert not ed["correlate_enabled"]
        return
    assert ed["correlate_enabled"]
    names = [str(n) for n in z["names"]]
    C = np.nan_to_num(z["correlation"])
    j = names.index(m["name"])
    pairs = []
    for name in g["propagated"]:
        asked = C[names.index(name), j] * MEASURE_DELTA
        moved = ed["global_values"][name] - ed["start_values"][name]
        if abs(asked) > 0.2:
            pairs.append((asked, moved))
    # The propagated rows are soft (weight 30 against the edit's 1000): with more of them than the
    # edit has coefficients (demo groups of 3 heads: ~24 rows on ~5 columns) they cannot all be met,
    # so the check is that the edit follows Cor as a whole: most signs agree (chance: half) and the
    # asked and achieved changes correlate.
    asked, moved = np.array(pairs).T
    agree = float(np.mean(np.sign(asked) == np.sign(moved)))
    assert len(pairs) >= 3 and agree >= 0.75, (agree, pairs)
    assert np.corrcoef(asked, moved)[0, 1] > 0.5, pairs


def test_glb_slider_followers_equal_python_edit_directions(browser, demo_build):
    """The page's GLB slider (the model GLB's linear measurement target, local mode) moves every
    measurement, the edited one and its followers, by what Python's measure.api.edit_directions
    predicts for that weight: m(mean + t d) - m(mean), d the direction, measured in Python."""
    from pipeline.measure.api import bound_editor, edit_directions
    from pipeline.model.model import load_model

    ed = browser[0]["editor"]
    m, lin = ed["measurement"], ed["linear_edit"]
    binding = demo_build / "measure" / ed["group"] / "binding.npz"
    assert binding.exists() and lin["ok"], lin          # the demo build binds both groups
    assert lin["slider"] == f"{m['name']}@local" and list(ed["linear_sliders"]) == [lin["slider"]]
    model = load_model(demo_build / "models" / ed["group"] / "model.npz")
    d = edit_directions(model, binding, mode="local", correlate=False, names=[m["name"]])
    ms = bound_editor(model, binding, mode="local")[1]
    t = lin["weight"]
    assert t == pytest.approx(MEASURE_DELTA, abs=1e-3)    # from the start head, the weight is the asked change
    D = d["directions"][0].astype(float)
    D[np.abs(D).max(axis=1) < 1e-3] = 0.0                # rows the GLB writes as zero (export.gltf delta_tol_mm)
    pred = ms.evaluate(d["mean_head"] + t * D) - ms.evaluate(d["mean_head"])
    js = np.array([ed["linear_values"][n] - ed["linear_start"][n] for n in ms.names])
    err = np.abs(js - pred)
    worst = ms.names[int(np.argmax(err))]
    # measured 1.3e-7 (demo female group); float32 metre positions resolve ~6e-6 mm
    assert err.max() < 1e-5, (worst, js[ms.index(worst)], pred[ms.index(worst)])
    assert np.abs(pred).max() > 0.5 and (np.abs(pred) > 0.05).sum() >= 2   # followers do move


# -- head GLBs in three.js ----------------------------------------------------------------------
def test_head_glbs_load_in_threejs_with_their_morph_targets(browser, demo_build, served):
    from pipeline.editor.build import read_glb_mesh

    heads = sorted(demo_build.glob("export/*/head.glb"))
    if not heads:
        pytest.skip("this build writes no export/<id>/head.glb (rule export_head not part of the workflow yet)")
    got = browser[0]["editor"]["heads"]
    for h in heads:
        url = served + h.relative_to(demo_build).as_posix()
        loaded = got[url]
        assert "error" not in loaded, (h, loaded)
        expected = read_glb_mesh(h)["n_targets_per_mesh"]
        assert loaded.get("head") == expected["head"] == 53, (h, loaded, expected)
        assert set(loaded.values()) == {53}, (h, loaded)       # every mesh carries the same 53 shapes
