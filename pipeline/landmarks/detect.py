"""dlib face detection and 68-point iBUG landmark prediction on rendered views.

The HOG frontal face detector gives a score per view (``run(img, upsample, threshold)``); the
shape predictor is the iBUG-300W 68-point ensemble-of-regression-trees model shipped by
``face-recognition-models``. Both are loaded once per process.
"""
from __future__ import annotations

import logging
from functools import lru_cache

import numpy as np

log = logging.getLogger("scan3dmm.landmarks")

NO_FACE = -np.inf


@lru_cache(maxsize=1)
def face_detector():
    """dlib's HOG frontal face detector (its five view filters).

    ``dlib.get_frontal_face_detector()`` decodes the model from a compressed string compiled
    into dlib: 0.6-0.9 s CPU in every process, 7-8 % of a landmark stage. The decoded detector
    is stored once with dlib's own serializer (``save``; 155 KB, in ``calibration_cache()``
    beside the grey calibrations, named by the dlib version) and read back from there (1 ms):
    the same filters, so the same detections and scores. A missing, unreadable or foreign file
    is rebuilt; a read-only cache only costs the decode."""
    import dlib

    from .calibration import calibration_cache

    path = calibration_cache() / f"frontal_face_detector_dlib{dlib.__version__}.svm"
    if path.exists():
        try:
            return dlib.fhog_object_detector(str(path))
        except RuntimeError as exc:  # dlib: "Unable to open", "Error deserializing ..."
            log.warning("detector cache %s unreadable (%s); rebuilding it", path, str(exc).splitlines()[0])
    det = dlib.get_frontal_face_detector()
    try:
        from ..core.io import atomic_path

        with atomic_path(path) as tmp:
            det.save(str(tmp))
    except OSError as err:  # a read-only home: decode in every process
        log.warning("cannot store the detector cache %s (%s)", path, err)
    return det


def predictor_path() -> str:
    """The iBUG 68-point model file of ``face-recognition-models``: the path its
    ``pose_predictor_model_location()`` gives, found without importing the package (its import
    loads ``pkg_resources``: 0.1 s CPU for one path)."""
    import importlib.util
    import os

    spec = importlib.util.find_spec("face_recognition_models")
    if spec is None or not spec.submodule_search_locations:
        raise ImportError("face-recognition-models is not installed (the 68-point landmark model)")
    return os.path.join(list(spec.submodule_search_locations)[0], "models", "shape_predictor_68_face_landmarks.dat")


@lru_cache(maxsize=1)
def shape_predictor():
    import dlib

    return dlib.shape_predictor(predictor_path())


def detect_face(img: np.ndarray, upsample: int = 0, threshold: float = -0.5):
    """Best face rectangle in ``img`` and its detector score: ``(score, (l, t, r, b))``, or
    ``(-inf, None)`` when dlib finds none above ``threshold``."""
    img = np.ascontiguousarray(img)
    rects, scores, _ = face_detector().run(img, upsample, threshold)
    if not len(rects):
        return NO_FACE, None
    k = int(np.argmax(scores))
    r = rects[k]
    return float(scores[k]), (r.left(), r.top(), r.right(), r.bottom())


def predict_landmarks(img: np.ndarray, rect) -> np.ndarray:
    """The 68 iBUG landmarks (68, 2) in pixel coordinates (x right, y down, pixel centres at
    +0.5) inside the face rectangle ``rect = (l, t, r, b)``."""
    import dlib

    shape = shape_predictor()(np.ascontiguousarray(img), dlib.rectangle(*[int(round(v)) for v in rect]))
    # dlib's integer part coordinates index pixels; +0.5 puts them at pixel centres, the
    # convention of RenderResult.backproject/project.
    return np.array([[p.x + 0.5, p.y + 0.5] for p in shape.parts()], float)


def _ibug_mirror() -> np.ndarray:
    """Index map of the 68 iBUG points under a left-right image flip (point i of the flipped
    face is point ``MIRROR[i]`` of the original)."""
    m = list(range(16, -1, -1))                       # jaw 0..16
    m += list(range(26, 21, -1)) + list(range(21, 16, -1))  # brows 17..26
    m += [27, 28, 29, 30] + [35, 34, 33, 32, 31]      # nose
    m += [45, 44, 43, 42, 47, 46] + [39, 38, 37, 36, 41, 40]  # eyes
    m += [54, 53, 52, 51, 50, 49, 48, 59, 58, 57, 56, 55]     # outer lips
    m += [64, 63, 62, 61, 60, 67, 66, 65]             # inner lips
    return np.asarray(m)


MIRROR = _ibug_mirror()


def predict_landmarks_ensemble(img: np.ndarray, rect, n_jitter: int = 0, jitter: float = 0.05,
                               flip: bool = True, seed: int = 0) -> np.ndarray:
    """Test-time augmented shape prediction: the 68 points predicted from the face box, from
    ``n_jitter`` boxes shifted/scaled by ~``jitter`` of the box size and, with ``flip``, from
    the mirrored image (points mapped back through the iBUG left-right permutation); the
    per-point median of all predictions. The regression-tree cascade (Kazemi & Sullivan 2014)
    starts from the mean shape placed in the box, so its error depends on the box and carries
    a left-right asymmetry; the median over boxes and mirror images cancels part of both.
    The detector runs once; every extra prediction costs ~1 ms."""
    img = np.ascontiguousarray(img)
    l, t, r, b = (float(v) for v in rect)
    w = img.shape[1]
    rng = np.random.default_rng(seed)
    boxes = [(l, t, r, b)]
    size = max(r - l, b - t)
    for _ in range(n_jitter):
        dx, dy = rng.normal(scale=jitter * size, size=2)
        ds = rng.normal(scale=jitter * size) / 2.0
        boxes.append((l + dx - ds, t + dy - ds, r + dx + ds, b + dy + ds))
    preds = [predict_landmarks(img, bx) for bx in boxes]
    if flip:
        fimg = np.ascontiguousarray(img[:, ::-1])
        for (l1, t1, r1, b1) in boxes:
            uv = predict_landmarks(fimg, (w - 1 - r1, t1, w - 1 - l1, b1))  # dlib boxes: inclusive pixel indices
            uv[:, 0] = w - uv[:, 0]
            preds.append(uv[MIRROR])
    return np.median(np.stack(preds), axis=0)


def rotate_image(img: np.ndarray, degrees: float) -> tuple[np.ndarray, np.ndarray]:
    """Image turned counter-clockwise by ``degrees`` about its centre and the 2x3 map from the
    turned image's pixels back to the original's (a camera roll is an image rotation about the
    principal point, so the roll search costs no render)."""
    import cv2

    h, w = img.shape[:2]
    A = cv2.getRotationMatrix2D((w / 2.0, h / 2.0), degrees, 1.0)
    out = cv2.warpAffine(img, A, (w, h), flags=cv2.INTER_LINEAR, borderValue=(0, 0, 0))
    return np.ascontiguousarray(out), cv2.invertAffineTransform(A)


def apply_affine(A: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Pixels ``uv`` (n, 2) mapped by the 2x3 affine ``A``."""
    return uv @ A[:, :2].T + A[:, 2]
