"""Detector-convention offsets, calibrated once on simulated scans with held-out seeds.

dlib's 68 points are not the base mesh's landmark vertices: on renders the brows sit low, the
eyelid points sit on the eyeball behind the lid margin, the jaw follows the silhouette. The
offset ``c_i = x_i(truth) - x_i(detected)`` of each point (base frame, after the landmark
similarity of section 4.5.4) is a property of the detector and of how scans look, not of a
particular face, so it is estimated once and stored
(``pipeline/landmarks/convention_offsets.npz``):

* data: synthetic scans (``pipeline.data.synth.make_scan``: random ICT identities, painted,
  sampled with sensor noise and holes, screened-Poisson reconstructed, posed, in mm/cm/m) with
  the dataset seed ``CALIBRATION_SEED`` (the demo data uses seed 0, so no scan is shared), cleaned
  by ``pipeline.clean``;
* each is landmarked by ``ScanLandmarker`` with the calibration off; per modality (colour
  renders, grey renders) and per refinement view the offsets to the scan's true landmark
  vertices are taken in the frame of the multi-view alignment (the frame the correction is
  applied in);
* ``c_i`` is the per-point median over scans and views (robust to a failed view);
* ``sigma_i`` per modality is the RMS over scans of the calibrated multi-view median's error:
  how far each modality can be trusted for each point. ``ScanLandmarker`` fuses the
  modalities' per-view medians with weights ``1 / (sigma_i^2 + spread_i^2)`` (inverse-variance
  weighting with this scan's spread over views added; ``landmarker.fuse_modalities`` also drops
  a modality that is far off the other and from the mean face): geometry decides the nose,
  colour the brows and lips, without a hand-set rule.

The table is keyed by every setting it depends on (refinement cameras, image size, field of
view, anti-aliasing, detector threshold, predictor ensemble, dlib version and model); with
other settings ``ScanLandmarker`` falls back to calibrating on renders of the base head.

Rebuild: ``python -m pipeline.landmarks.convention [--n 10] [--work DIR]``.
"""
from __future__ import annotations

import argparse
import logging
from pathlib import Path

import numpy as np

log = logging.getLogger("scan3dmm.landmarks")

TABLE = Path(__file__).with_name("convention_offsets.npz")
CALIBRATION_SEED = 1  # dataset seed of the calibration scans (the demo's is 0)


def settings_key(est, width: int, height: int, yfov: float, msaa: int) -> str:
    """Digest of what the offsets depend on (not the scan)."""
    import hashlib
    import os

    import dlib

    from ..face.base_model import load_base
    from .detect import predictor_path

    base = load_base()
    h = hashlib.sha1()
    for a in (base.vertices, base.landmarks68, np.round(np.stack(est.refine_poses(base, yfov)), 6)):
        h.update(np.ascontiguousarray(a).tobytes())
    model = predictor_path()
    # "0:False" and the second "0": the retired test-time augmentation and eyelid-depth settings,
    # as the stored table was keyed
    h.update(f"{width}x{height}:{yfov:.6f}:{msaa}:{est.threshold}:{est.detect_scale}:0:"
             f"False:{est.render_voxel}:0:{dlib.__version__}:{os.path.getsize(model)}:v1".encode())
    return h.hexdigest()[:16]


def load_offsets(key: str, path: Path = TABLE) -> dict | None:
    """``{"colour": (68, 3), "grey": (68, 3), "sigma_colour": (68,), "sigma_grey": (68,)}`` from
    the stored table when it was built with the same settings ``key``; None otherwise."""
    try:
        with np.load(path) as z:
            if str(z["key"]) != key:
                log.info("convention offsets in %s were built for other settings; not used", path)
                return None
            return {m: z[m].copy() for m in z.files if m.startswith(("colour", "grey", "sigma_"))}
    except (OSError, KeyError, ValueError):
        return None


def view_offsets(result, truth68: np.ndarray) -> dict:
    """Per-modality (n_views, 68, 3) offsets ``truth - detection`` of one uncalibrated
    ``LandmarkResult`` in its multi-view alignment frame (``diagnostics['sim1']``)."""
    d = result.diagnostics
    Pb, modes = d["views_base"], d["modes"]
    tb = d["sim1"].apply(truth68)
    per = len(Pb) // len(modes)
    return {m: tb[None] - Pb[k * per:(k + 1) * per] for k, m in enumerate(modes)}


def fit_offsets(scans, **params) -> tuple[dict, dict]:
    """Offsets from ``scans`` = iterable of (clean mesh mm, truth68 in the clean frame): the
    per-point median over scans and views per modality. Returns (offsets, per-scan info)."""
    from .landmarker import ScanLandmarker

    # The detector's offsets alone: no model fit after the detections.
    est = ScanLandmarker(**{**params, "calibrate": False, "ears": False, "keep_images": False, "model_fit": 0.0})
    acc = {"colour": [], "grey": []}
    info = []
    for sid, mesh, truth in scans:
        r = est.fit(mesh).result_
        offs = view_offsets(r, truth)
        for m, o in offs.items():
            acc[m].append(o)
        e = np.linalg.norm(r.landmarks68 - truth, axis=1)
        info.append({"scan": sid, "modes": list(offs), "uncalibrated_inner51_mm": float(np.nanmean(e[17:]))})
        log.info("convention: %s %s, uncalibrated inner-51 %.2f mm", sid, "+".join(offs), info[-1]["uncalibrated_inner51_mm"])
    out = {}
    for m, lst in acc.items():
        if not lst:
            raise ValueError(f"no calibration scan was seen in the {m} modality")
        out[m] = np.nanmedian(np.concatenate(lst), axis=0)
        # Residual of one scan's calibrated multi-view median: c - median_v(offsets) (the
        # componentwise median commutes with the shift); its RMS over scans is the point's noise.
        res = np.stack([out[m] - np.nanmedian(o, axis=0) for o in lst])
        out[f"sigma_{m}"] = np.sqrt(np.nanmean((res ** 2).sum(axis=2), axis=0))
    return out, {"scans": info}


def calibration_scans(work: Path, n: int, seed: int = CALIBRATION_SEED):
    """Synthetic scans ``[seed, 0..n-1]`` made and cleaned in ``work`` (kept for reuse), as
    (scan id, clean mesh mm, truth68 in the clean frame)."""
    from ..data.cli import ensure_clean_scans
    from .cli import load_clean_input

    for sid in ensure_clean_scans(work, n, seed):
        gt = np.load(work / "ground_truth" / sid / "ground_truth.npz")
        mesh, raw_to_clean, _ = load_clean_input(work / "clean" / sid / "status.json", work / "tmp")
        truth = gt["landmarks68"] @ raw_to_clean[:3, :3].T + raw_to_clean[:3, 3]
        yield sid, mesh, truth


def main(argv=None):
    from ..core.io import save_npz
    from ..core.render import MeshRenderer  # noqa: F401 - sets up headless GL before dlib/pyrender use
    from .landmarker import ScanLandmarker

    ap = argparse.ArgumentParser(description="Build the detector-convention offset table.")
    ap.add_argument("--n", type=int, default=10, help="calibration scans")
    ap.add_argument("--seed", type=int, default=CALIBRATION_SEED)
    ap.add_argument("--work", default="/tmp/scan3dmm_convention", help="folder for the calibration scans")
    ap.add_argument("--out", default=str(TABLE))
    ap.add_argument("--params", default="{}", help="JSON ScanLandmarker parameters to build the table for")
    args = ap.parse_args(argv)
    if args.seed == 0:
        ap.error("seed 0 is the demo data's; calibrate on other scans")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    import json

    params = json.loads(args.params)
    est = ScanLandmarker(**params)
    key = settings_key(est, est.detect_size, est.detect_size, np.deg2rad(30.0), 0)
    offs, info = fit_offsets(calibration_scans(Path(args.work), args.n, args.seed), **params)
    save_npz(args.out, key=np.array(key), seed=args.seed, n_scans=args.n, **offs)
    log.info("convention offsets (%s) written to %s: median |c| colour %.2f mm, grey %.2f mm", key, args.out,
             float(np.median(np.linalg.norm(offs["colour"][17:], axis=1))),
             float(np.median(np.linalg.norm(offs["grey"][17:], axis=1))))
    return info


if __name__ == "__main__":
    main()
