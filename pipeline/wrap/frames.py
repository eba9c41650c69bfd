"""Inputs of the wrap stage: the landmarks record (``landmarks.json``, data contract) and the
frames it relates: raw scan -> cleaned (mm) -> base frame (mm)."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.io import read_json
from ..core.status import require_ok


@dataclass
class ScanLandmarks:
    base68: np.ndarray              # (68, 3) base frame, mm
    confidence68: np.ndarray        # (68,)
    ears_base: np.ndarray | None    # (12, 3) or None
    ears_confidence: np.ndarray | None
    ear_names: list
    raw_to_base: np.ndarray         # 4x4 similarity (incl. unit scale)
    path: Path

    @property
    def base_to_raw(self) -> np.ndarray:
        return np.linalg.inv(self.raw_to_base)


def apply(T: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Apply a 4x4 affine transform to (N, 3) points."""
    T = np.asarray(T, float)
    return np.asarray(X, float) @ T[:3, :3].T + T[:3, 3]


def read_landmarks(path: str | Path) -> ScanLandmarks:
    """Read ``landmarks.json``; raises ValueError naming the file and the missing/odd field."""
    path = Path(path)
    d = read_json(path)
    try:
        ib = d["ibug68"]
        base68 = np.asarray(ib["base"], float)
        conf = np.asarray(ib.get("confidence") or np.ones(len(base68)), float)
        T = np.asarray(d["raw_to_base"], float)
    except (KeyError, TypeError) as exc:
        raise ValueError(f"{path}: landmarks record lacks {exc}") from None
    if base68.shape != (68, 3) or not np.isfinite(base68).all():
        raise ValueError(f"{path}: ibug68.base must be 68 finite 3D points, got shape {base68.shape}")
    if T.shape != (4, 4):
        raise ValueError(f"{path}: raw_to_base must be 4x4, got {T.shape}")
    ears, ec, names = None, None, []
    if d.get("ears") and d["ears"].get("base") is not None:
        ears = np.asarray(d["ears"]["base"], float)
        ec = np.asarray(d["ears"].get("confidence") or np.ones(len(ears)), float)
        names = list(d["ears"].get("names") or [])
        bad = ~np.isfinite(ears).all(axis=1)
        if bad.any():  # undetected ears: keep the slot, give it no weight
            ears[bad] = 0.0
            ec[bad] = 0.0
    conf = np.where(np.isfinite(base68).all(axis=1), np.nan_to_num(conf), 0.0)
    return ScanLandmarks(base68, conf, ears, ec, names, T, path)


def resolve_inputs(scan: str | Path, landmarks: str | Path | None):
    """``(aligned mesh path, landmarks.json path)`` from a mesh + ``--landmarks`` or from a
    landmarks stage ``status.json`` / folder."""
    scan = Path(scan)
    if not scan.exists():
        raise FileNotFoundError(f"{scan}: no such file or folder (expected a landmarks stage folder or its "
                                "status.json, or a mesh with --landmarks)")
    if scan.name == "status.json" or scan.is_dir():
        st, folder = require_ok(scan)
        try:
            mesh = folder / st.outputs["aligned"]
            lm = Path(landmarks) if landmarks else folder / st.outputs["landmarks"]
        except KeyError as exc:
            raise ValueError(f"{scan}: landmarks record has no output {exc}") from None
        return mesh, lm
    if landmarks is None:
        raise ValueError(f"{scan}: a mesh input needs --landmarks landmarks.json")
    return scan, Path(landmarks)
