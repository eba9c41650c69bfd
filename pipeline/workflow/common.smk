# Scan list, output layout, logs. Input is one of (config `input`):
#   demo: {n_scans, seed}  -> synthetic scans made by the demo_data rule (default)
#   manifest: CSV with scan_id,file[,group,split] (paths relative to the CSV)
#   folder: every OBJ/PLY/STL/OFF/GLB/glTF file in it (scan id = file stem)
import csv
import sys
from pathlib import Path

# Rules call `scan3dmm`: use the one installed beside the Python running Snakemake (the venv).
os.environ["PATH"] = os.path.dirname(sys.executable) + os.pathsep + os.environ.get("PATH", "")

OUT = config["out"]
LOGS = config.get("logs", os.path.join(OUT, "logs"))
MESH_SUFFIXES = (".obj", ".ply", ".stl", ".off", ".glb", ".gltf")
_inp = config["input"]
INPUT_MODE = "manifest" if _inp.get("manifest") else ("folder" if _inp.get("folder") else "demo")


def _demo_meta(i):
    # Same rule as pipeline.data.synth.make_scan (group alternates; every 5th of a group is val).
    every = max(2, int(round(1 / _inp["demo"]["val_fraction"]))) if _inp["demo"]["val_fraction"] > 0 else 0
    return {"group": ("female", "male")[i % 2],
            "split": "val" if every and (i // 2) % every == every - 1 else "train"}


if INPUT_MODE == "demo":
    SCANS = [f"s{i:03d}" for i in range(_inp["demo"]["n_scans"])]
    SCAN_META = {s: _demo_meta(i) for i, s in enumerate(SCANS)}
    RAW = {s: os.path.join(OUT, "data", "scans", s, "status.json") for s in SCANS}
elif INPUT_MODE == "manifest":
    _man = Path(_inp["manifest"])
    with open(_man) as fh:
        _rows = list(csv.DictReader(fh))
    SCANS = [r["scan_id"] for r in _rows]
    SCAN_META = {r["scan_id"]: {"group": r.get("group") or "all", "split": r.get("split") or "train"} for r in _rows}
    RAW = {r["scan_id"]: str((_man.parent / r["file"]).resolve()) for r in _rows}
else:
    _files = sorted(p for p in Path(_inp["folder"]).iterdir() if p.suffix.lower() in MESH_SUFFIXES)
    SCANS = [p.stem for p in _files]
    SCAN_META = {p.stem: {"group": "all", "split": "train"} for p in _files}
    RAW = {p.stem: str(p.resolve()) for p in _files}

# Demo-only examples (rig bodies, the map-edit example) run in the demo build or when asked for.
RUN_EXAMPLES = INPUT_MODE == "demo" if config.get("examples") is None else bool(config["examples"])

wildcard_constraints:
    scan="|".join(map(re.escape, SCANS)) if SCANS else "NONE",


def raw_input(wildcards):
    return RAW[wildcards.scan]
