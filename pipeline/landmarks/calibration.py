"""Detector-convention offsets measured on renders of the base head (thesis section 4.5.4).

dlib's 68 points on a render are not the base mesh's landmark vertices (brows low on grey
renders, eyelid points on the eyeball, the jaw on the silhouette). Rendering the base head from
the same base-frame cameras as the scan and running the same detection gives, per point, the
offset ``landmark vertex - detection`` (base frame), which is added to the scan's detections.
Grey and curvature-shaded renders of the base do not depend on the scan: those offsets are
computed once and cached on disk (``calibration_cache``), keyed by everything they depend on.
The colour modality's offsets come from the stored table of ``convention`` (learned on held-out
synthetic scans); when that table does not match the settings, the base head wearing the scan's
colours (transferred through the alignment) is the fallback, which carries some of the scan's
own feature positions into the offsets (``landmarker`` module docstring).
"""
from __future__ import annotations

import hashlib
import logging
import os
from pathlib import Path

import numpy as np

log = logging.getLogger("scan3dmm.landmarks")

_GREY_CALIBRATION: dict = {}   # per process: key -> (68, 3) offsets or None


def calibration_cache() -> Path:
    """Folder of the stored base-head self-calibrations: ``$SCAN3DMM_CACHE`` or
    ``~/.cache/scan3dmm``."""
    return Path(os.environ.get("SCAN3DMM_CACHE") or Path.home() / ".cache" / "scan3dmm")


def calibration_key(base, poses_base, width, height, yfov, detector: str, msaa) -> str:
    """Digest of what the grey base calibration depends on: the base mesh, the cameras, the
    image size, field of view and anti-aliasing, the detector settings and the dlib model."""
    import dlib

    from ..face.base_model import load_demo_extras
    from .detect import predictor_path

    h = hashlib.sha1()
    ex = load_demo_extras()  # the eyeballs rendered with the base head
    for a in (base.vertices, base.faces, base.landmarks68, ex["vertices"], ex["faces"], ex["part"],
              np.round(np.stack(poses_base), 6)):
        h.update(np.ascontiguousarray(a).tobytes())
    model = predictor_path()
    h.update(f"{width}x{height}:{yfov:.6f}:{msaa}:{detector}:{dlib.__version__}:{os.path.getsize(model)}:v1".encode())
    return h.hexdigest()[:16]


def detector_settings(est) -> str:
    """The detection settings an offset depends on, as they entered the cache keys (the two
    zeros and ``False`` are the retired test-time augmentation and eyelid-depth settings, kept
    so that the stored caches stay valid)."""
    return f"{est.threshold}:{est.detect_scale}:0:False:0"


def base_head_offsets(est, R, base, poses_base, sim=None, snap_to=None, colors=None,
                      cavity: bool = False) -> np.ndarray | None:
    """(68, 3) offsets, base frame: base landmark vertices minus what ``est`` detects on the
    base head (with its eyeballs) rendered from ``poses_base``: grey, wearing the scan's
    ``colors`` (transferred by nearest vertex through ``sim`` onto the base), or in its own
    curvature shading (``cavity``). None if the detector finds nothing on the base."""
    import trimesh

    from ..face.base_model import load_demo_extras

    # The base head with its eyeballs (ICT's sclera/iris; scanners see eyes, and eyelid
    # points need a surface under them).
    ex = load_demo_extras()
    ef = ex["faces"][(ex["part"][ex["faces"]] == 0).all(axis=1)]
    Vb = np.r_[base.vertices.astype(float), ex["vertices"].astype(float)]
    Fb = np.r_[base.faces, ef + len(base.vertices)]
    kw = {}
    if colors is not None:
        _, idx = snap_to.tree.query(sim.inverse().apply(Vb))
        kw["vertex_colors"] = np.c_[colors[idx], np.full(len(Vb), 255)].astype(np.uint8)
    elif cavity:
        from .geometric import cavity_colors

        kw["vertex_colors"] = cavity_colors(Vb, Fb, est.cavity)
    head = trimesh.Trimesh(Vb, Fb, process=False, **kw)
    target = base.vertices[base.landmarks68].astype(float)
    offs = []
    key = R.add_mesh(head)
    R.show(key)
    try:
        for pb in poses_base:
            _, uv, res = est.detect_in_view(R, pb, scaled=True)
            if uv is None:
                continue
            P, _ = est.lift(res, uv)
            offs.append(target - P)
    finally:
        R.show(0)
    if not offs:
        return None
    return np.nanmedian(np.stack(offs), axis=0)


def grey_calibration(est, R, base, poses_base, mode: str = "grey") -> np.ndarray | None:
    """``base_head_offsets`` of the grey modality (or, ``mode="cavity"``, of the curvature-
    shaded one), cached in memory per process and on disk (``calibration_cache``)."""
    tag = "" if mode == "grey" else f":{mode}{est.cavity}"
    key = calibration_key(base, poses_base, R.width, R.height, R.yfov, detector_settings(est) + tag, R.msaa)
    if key in _GREY_CALIBRATION:
        return _GREY_CALIBRATION[key]
    path = calibration_cache() / f"grey_calibration_{key}.npz"
    try:
        with np.load(path) as z:
            calib = z["offsets"].copy() if bool(z["found"]) else None
        log.info("refine: grey self-calibration read from %s", path)
    except (OSError, KeyError, ValueError) as exc:  # absent or unreadable: compute it
        if path.exists():
            log.warning("refine: recomputing the unreadable calibration cache %s (%s)", path, exc)
        calib = base_head_offsets(est, R, base, poses_base, cavity=mode == "cavity")
        try:
            from ..core.io import save_npz

            save_npz(path, offsets=np.zeros((68, 3)) if calib is None else calib, found=calib is not None)
        except OSError as err:  # a read-only home: keep it in memory only
            log.warning("refine: cannot store the calibration cache %s (%s)", path, err)
    _GREY_CALIBRATION[key] = calib
    return calib
