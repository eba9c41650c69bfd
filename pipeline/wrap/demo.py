"""Ground-truth landmark records for demo and evaluation scans (benchmarks and tests only:
pipeline stages never read ground truth). Builds what the landmarks stage would deliver from the
ground truth's ``scan_from_base``: the scan aligned to the base frame and ``landmarks.json``
(ICT heads: their landmark and ear vertices; other sources, ``pipeline.data.sources``: their
``landmarks68``, undefined points with confidence 0, no ears)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from ..face.base_model import load_base
from ..core.io import load_mesh, save_mesh, write_json
from ..core.status import StageStatus
from .frames import apply


def ground_truth_landmarks(clean_status: str | Path, ground_truth: str | Path, out: str | Path,
                           scan_id: str = "scan") -> Path:
    """Write ``out/aligned.ply``, ``out/landmarks.json`` and ``out/status.json`` (stage
    ``landmarks``) from a clean record and a demo ``ground_truth.npz``."""
    from ..core.status import require_ok

    base = load_base()
    st, folder = require_ok(clean_status)
    mesh = load_mesh(folder / st.outputs["mesh"])
    gt = np.load(ground_truth)
    raw_to_base = np.linalg.inv(gt["scan_from_base"])
    raw_to_clean = np.asarray(st.metrics["raw_to_clean"], float)
    clean_to_base = raw_to_base @ np.linalg.inv(raw_to_clean)
    aligned = trimesh.Trimesh(apply(clean_to_base, mesh.vertices), mesh.faces, process=False,
                              visual=mesh.visual)
    out = Path(out)
    save_mesh(aligned, out / "aligned.ply")
    sR = clean_to_base[:3, :3]
    scale = float(np.cbrt(np.linalg.det(sR)))
    if "vertices" in gt.files:  # an ICT head: landmarks and ears are its vertices
        V = apply(raw_to_base, gt["vertices"])
        L68, ears = V[base.landmarks68], V[base.ear_landmarks.reshape(-1)]
    else:  # another source (``pipeline.data.sources``): its landmarks, NaN where undefined, no ears
        L68, ears = apply(raw_to_base, gt["landmarks68"]), None
    known = np.isfinite(L68).all(axis=1)
    rec = {
        "ibug68": {"scan": np.where(known[:, None], gt["landmarks68"], 0.0), "base": np.where(known[:, None], L68, 0.0),
                   "confidence": known.astype(float)},
        "ears": None if ears is None else {"names": base.ear_landmark_labels(), "scan": gt["ear_landmarks"],
                                           "base": ears, "confidence": np.ones(len(ears))},
        "similarity": {"scale": scale, "rotation": sR / scale, "translation": clean_to_base[:3, 3],
                       "matrix": clean_to_base},
        "raw_to_base": raw_to_base, "raw_to_clean": raw_to_clean, "source": "ground truth",
    }
    write_json(out / "landmarks.json", rec)
    s = StageStatus(stage="landmarks", scan=scan_id, outputs={"landmarks": "landmarks.json", "aligned": "aligned.ply"},
                    metrics={"source": "ground truth"})
    s.write(out)
    return out / "status.json"
