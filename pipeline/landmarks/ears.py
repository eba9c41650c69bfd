"""Ear landmarks by registering the base mesh's rendered ear to the scan's (thesis 4.5.4 needs
ears; dlib has no ear model).

For each ear, in the frame of the face alignment (scan similarity-aligned to the base), a side
camera at +-90 degrees yaw looks at the base ear's centre. Both the base head (mean shape) and
the scan are rendered from it; from each depth buffer a normal image is computed and shaded by
a fixed oblique light, which shows the helix, antihelix, concha and tragus as ridges and
valleys whatever the scan's colours. OpenCV's ECC image alignment (Evangelidis & Psarakis 2008,
``cv2.findTransformECC``, affine motion, coarse to fine, masked to the base ear's
neighbourhood) finds the 2D warp taking the base ear image onto the scan's; the base ear
landmark vertices, projected into the base image, are carried by the warp into the scan image,
lifted with the scan's depth and snapped to its surface. Confidence = the ECC correlation
coefficient.

``method="icp"`` (the default) first registers the base ear region to the scan in 3D
(``ear_icp``: point-to-plane ICP with normal rejection, then the identity modes restricted to
the ear). Per ear the fallback order is: 3D non-rigid fit, 3D rigid fit, the 2D ECC
registration above, the base's ear mapped by the similarity and snapped (confidence 0.1).
``method="ecc"`` skips the 3D step (session 1's method, kept as the benchmark baseline).
"""
from __future__ import annotations

import logging

import numpy as np

from ..core.render import RenderResult, look_at

log = logging.getLogger("scan3dmm.landmarks")

SIDES = (("right", -1.0), ("left", 1.0))
RIM = ("superaurale", "subaurale", "postaurale")


def normal_image(result) -> np.ndarray:
    """(H, W, 3) camera-space unit normals from a depth buffer (central differences of the
    back-projected points); zeros on background."""
    d = result.depth.astype(float)
    H, W = d.shape
    f = result.focal
    u = np.arange(W) + 0.5 - W / 2.0
    v = np.arange(H) + 0.5 - H / 2.0
    X = u[None, :] * d / f
    Y = -v[:, None] * d / f
    P = np.stack([X, Y, -d], axis=2)
    du = np.gradient(P, axis=1)
    dv = np.gradient(P, axis=0)
    n = np.cross(dv, du)
    norm = np.linalg.norm(n, axis=2, keepdims=True)
    n = np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)
    # Background and depth jumps give no normal.
    fg = d > 0
    edge = np.zeros_like(fg)
    edge[1:-1, 1:-1] = ~(fg[:-2, 1:-1] & fg[2:, 1:-1] & fg[1:-1, :-2] & fg[1:-1, 2:])
    n[~fg | edge] = 0.0
    return n


def shaded(result, light=(0.45, 0.55, 0.7)) -> np.ndarray:
    """Float32 image: normal image lit by a fixed oblique light (colour-independent)."""
    n = normal_image(result)
    l_dir = np.asarray(light, float)
    l_dir /= np.linalg.norm(l_dir)
    return np.clip(n @ l_dir, 0.0, 1.0).astype(np.float32)


def ecc_register(template: np.ndarray, image: np.ndarray, mask: np.ndarray, levels: int = 3,
                 iters: int = 100, motions=("euclidean", "affine"), init=None) -> tuple[np.ndarray, float]:
    """Warp (2x3) with ``image(W x) ~ template(x)`` by ECC, coarse to fine: the coarsest level
    with ``motions[0]``, the finer ones with ``motions[-1]``. Returns the warp and the final
    correlation coefficient (raises ``cv2.error`` if it diverges)."""
    import cv2

    kinds = {"translation": cv2.MOTION_TRANSLATION, "euclidean": cv2.MOTION_EUCLIDEAN,
             "affine": cv2.MOTION_AFFINE}
    W = np.eye(2, 3, dtype=np.float32) if init is None else np.asarray(init, np.float32).copy()
    rho = 0.0
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, iters, 1e-5)
    for lev in range(levels - 1, -1, -1):
        s = 0.5 ** lev
        t = cv2.resize(template, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        im = cv2.resize(image, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        mk = cv2.resize(mask.astype(np.uint8), (t.shape[1], t.shape[0]), interpolation=cv2.INTER_NEAREST)
        Ws = W.copy()
        Ws[:, 2] *= s
        motion = kinds[motions[0] if lev == levels - 1 else motions[-1]]
        rho, Ws = cv2.findTransformECC(t, im, Ws, motion, crit, mk, 5)
        W = Ws.copy()
        W[:, 2] /= s
    return W, float(rho)


def coarse_shift(template: np.ndarray, image: np.ndarray, center, half: int, search: int) -> np.ndarray:
    """Translation (2,) of the template's square around ``center`` found in ``image`` within
    +-``search`` px by normalised cross-correlation (an initial guess for ECC)."""
    import cv2

    H, W = image.shape
    cu, cv_ = int(round(center[0])), int(round(center[1]))
    half = int(min(half, cu, cv_, W - cu - 1, H - cv_ - 1))
    tpl = template[cv_ - half:cv_ + half + 1, cu - half:cu + half + 1]
    x0, y0 = max(cu - half - search, 0), max(cv_ - half - search, 0)
    win = image[y0:min(cv_ + half + search + 1, H), x0:min(cu + half + search + 1, W)]
    if tpl.std() < 1e-3 or win.shape[0] < tpl.shape[0] or win.shape[1] < tpl.shape[1]:
        return np.zeros(2)
    res = cv2.matchTemplate(win, tpl, cv2.TM_CCOEFF_NORMED)
    _, _, _, loc = cv2.minMaxLoc(res)
    return np.array([x0 + loc[0] - (cu - half), y0 + loc[1] - (cv_ - half)], float)


def plausible(W: np.ndarray, max_shift_px: float, scale=(0.75, 1.33)) -> bool:
    """An ear warp that keeps an ear an ear: bounded scale, shear and shift."""
    A = W[:, :2].astype(float)
    sv = np.linalg.svd(A, compute_uv=False)
    return bool(scale[0] <= sv.min() and sv.max() <= scale[1] and sv.max() / sv.min() < 1.3
                and np.linalg.det(A) > 0 and np.linalg.norm(W[:, 2]) < max_shift_px)


class EarLandmarker:
    """Estimator for the 12 ear landmarks (see module docstring)."""

    def __init__(self, size: int = 384, distance: float = 220.0, yfov: float | None = None, roi_mm: float = 45.0,
                 min_rho: float = 0.6, method: str = "icp", icp=None, max_snap_mm: float = 3.0):
        if method not in ("icp", "ecc"):
            raise ValueError(f"ear method must be 'icp' or 'ecc', got {method!r}")
        self.method = method
        self.icp = icp
        # A fitted ear point farther than this from the scan lies over a hole (behind the ear,
        # under the lobe): snapping would move it onto another surface (17 mm seen).
        self.max_snap_mm = max_snap_mm
        self.min_rho = min_rho
        self.size = size
        self.distance = distance
        self.yfov = yfov
        self.roi_mm = roi_mm

    def refine_local(self, tb, ts, uv_b, uv_s, Wm, half: int = 14, search: int = 8) -> np.ndarray:
        """Per-landmark translation refinement: the base patch around each landmark (warped by
        the global affine) is matched in the scan image within +-``search`` px by normalised
        cross-correlation (``cv2.matchTemplate``); kept when the correlation exceeds 0.6."""
        import cv2

        H, W = ts.shape
        # Base image warped into the scan image's pixels so patches are comparable.
        tb_w = cv2.warpAffine(tb, Wm, (W, H), flags=cv2.INTER_LINEAR)  # dst(y) = tb(Wm^-1 y)
        out = uv_s.copy()
        for i, (u, v) in enumerate(uv_s):
            cu, cv_ = int(round(u - 0.5)), int(round(v - 0.5))
            r = half + search
            if cu - r < 0 or cv_ - r < 0 or cu + r >= W or cv_ + r >= H:
                continue
            tpl = tb_w[cv_ - half:cv_ + half + 1, cu - half:cu + half + 1]
            win = ts[cv_ - r:cv_ + r + 1, cu - r:cu + r + 1]
            if tpl.std() < 1e-3 or win.std() < 1e-3:
                continue
            res = cv2.matchTemplate(win, tpl, cv2.TM_CCOEFF_NORMED)
            _, mx, _, loc = cv2.minMaxLoc(res)
            if mx > 0.6:
                out[i] = (u + loc[0] - search, v + loc[1] - search)
        return out

    def side_pose(self, center: np.ndarray, side: float) -> np.ndarray:
        eye = center + np.array([side * self.distance, 0.0, 0.0])
        return look_at(eye, center, (0.0, 1.0, 0.0))

    def fit(self, R, base, sim, snap_to, base_key: int) -> "EarLandmarker":
        """Fit the ear points; returns self with ``ears_`` (12, 3) in the scan frame,
        ``confidence_`` (12,), ``images_`` (QA images [(name, rgb)]) and ``kinds_``.

        ``R`` renders the scan as mesh 0 and the grey base head as ``base_key``."""
        self.ears_, self.confidence_, self.images_ = self._fit(R, base, sim, snap_to, base_key)
        return self

    def _fit(self, R, base, sim, snap_to, base_key: int):
        import cv2

        from .backproject import lift, lift_silhouette
        from .cameras import pose_to_scan as _pose_to_scan
        from .qa import draw_landmarks

        V = base.vertices.astype(float)
        inv = sim.inverse()
        pts, conf, images = [], [], []
        self.kinds_ = []

        def record(name, render, uv_base, points, uv_scan, confidence):
            """Keep one ear's points and its QA picture (base ear red, placed landmarks green)."""
            pts.append(points)
            conf.append(confidence)
            img = np.ascontiguousarray(render.color.copy())
            img = draw_landmarks(img, uv_base, color=(255, 80, 80), polylines=False, radius=2)
            img = draw_landmarks(img, uv_scan, color=(0, 255, 0), polylines=False, radius=3,
                                 labels=[n[:4] for n in base.ear_landmark_names])
            images.append((name, img))
        if self.method == "icp":
            from ..geometry.topology import vertex_normals
            from .ear_icp import EarICP

            icp = self.icp if self.icp is not None else EarICP()
            Q = sim.apply(snap_to.vertices)
            NQ = vertex_normals(snap_to.vertices, snap_to.faces) @ sim.rotation.T
            NB = vertex_normals(V, base.faces)
        for k, (name, side) in enumerate(SIDES):
            idx = base.ear_landmarks[k]
            center = V[idx].mean(axis=0)
            pose_b = self.side_pose(center, side)
            R.show(0)
            rs = R.render(_pose_to_scan(pose_b, inv))
            # The base ear's pixels: a projection needs the camera only; the base head's render
            # (its pixels) only the 2D registration below, so an ear the 3D fit places is not
            # rendered from the base at all.
            cam_b = RenderResult(None, None, pose_b, rs.yfov, rs.width, rs.height)
            uv_b = cam_b.project(V[idx])
            fit3d = icp.fit(Q, NQ, base, k, NB).fit_ if self.method == "icp" else None
            if fit3d is not None:
                fitted = inv.apply(fit3d.points)
                snap = snap_to(fitted)
                c = np.full(len(idx), fit3d.confidence)
                # scan frame, mm; a point the snapper could not place (NaN) counts as far
                far = ~(np.linalg.norm(snap.points - fitted, axis=1) <= self.max_snap_mm)
                placed = np.where(far[:, None], fitted, snap.points)   # over a hole: keep the fitted ear
                c[far] *= 0.5
                if far.any():
                    log.info("ears: %s: %d fitted points over a hole kept off the surface", name, int(far.sum()))
                uv_s = rs.project(placed)
                log.info("ears: %s 3D %s fit, %.0f %% inliers, rms %.2f mm", name, fit3d.kind,
                         100 * fit3d.inliers, fit3d.rms)
                self.kinds_.append(f"3d_{fit3d.kind}")
                record(name, rs, uv_b, placed, uv_s, c)
                continue
            R.show(base_key)
            rb = R.render(pose_b)
            R.show(0)
            tb, ts = shaded(rb), shaded(rs)
            c_uv = rb.project(center[None])[0]
            rad = self.roi_mm * rb.focal / self.distance
            yy, xx = np.mgrid[0:rb.height, 0:rb.width]
            mask = ((xx + 0.5 - c_uv[0]) ** 2 + (yy + 0.5 - c_uv[1]) ** 2 < rad ** 2) & (rb.depth > 0)
            try:
                best = None
                init = np.eye(2, 3, dtype=np.float32)
                init[:, 2] = coarse_shift(tb, ts, c_uv, int(rad), int(0.6 * rad))
                for motions in (("euclidean", "affine"), ("translation", "euclidean"), ("translation",)):
                    try:
                        Wc, rc = ecc_register(tb, ts, mask, motions=motions, init=init)
                    except cv2.error:
                        continue
                    if plausible(Wc, rad) and (best is None or rc > best[1]):
                        best = (Wc, rc)
                    if best is not None and best[1] >= self.min_rho:
                        break
                if best is None or best[1] < self.min_rho:
                    raise ValueError(f"no plausible ECC warp (best rho {best[1] if best else float('nan'):.2f})")
                Wm, rho = best
                uv_s = (uv_b - 0.5) @ Wm[:, :2].T + Wm[:, 2] + 0.5
                uv_s = self.refine_local(tb, ts, uv_b, uv_s, Wm)
                P, st = lift(rs, uv_s, search_px=4)
                # Rim points (superaurale, subaurale, postaurale) sit on the ear's outline with
                # the head behind it: take the front-most surface near them.
                rim = [i for i, n in enumerate(base.ear_landmark_names) if n in RIM]
                P[rim], st[rim] = lift_silhouette(rs, uv_s[rim], radius_px=4)
                snap = snap_to(P)
                c = np.full(len(idx), max(rho, 0.0)) * np.where(st == 0, 1.0, 0.5)
                miss = ~snap.valid
                if miss.all():
                    raise ValueError("ear points off the scan")
                if miss.any():  # behind a hole: the aligned base point, snapped
                    fb = snap_to(inv.apply(V[idx][miss]))
                    for a in ("points", "triangles", "barycentric", "distance"):
                        getattr(snap, a)[miss] = getattr(fb, a)
                    c[miss] = 0.1
                log.info("ears: %s ECC rho %.3f, %d points behind holes", name, rho, int(miss.sum()))
                self.kinds_.append("ecc")
            except (cv2.error, ValueError) as exc:
                log.warning("ears: %s registration failed (%s); using the aligned base ear", name, exc)
                snap = snap_to(inv.apply(V[idx]))
                uv_s = rs.project(snap.points)
                c = np.full(len(idx), 0.1)
                self.kinds_.append("base")
            record(name, rs, uv_b, snap.points, uv_s, c)
        R.show(0)
        return np.concatenate(pts), np.concatenate(conf), images
