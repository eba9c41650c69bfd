"""Anthropometric measurements on base-topology heads (thesis section 4.3; Farkas 1994).

A measurement is a function of a few landmark points of the base mesh: a point is the mean of
landmark vertices (iBUG-68 or ear landmarks, ``models/base/measurements.json``), and

    distance     ||p_a - p_b||                                   (mm)
    arc          sum_i ||p_{i+1} - p_i||  (the tape's path)       (mm)
    angle        angle(p_a - p_b, p_c - p_b) at p_b               (deg)
    inclination  atan2(dy, |dx|) of p_a -> p_b in the frontal plane (deg; base frame: y up)
    index        100 * m_num / m_den                              (%)

Each measurement belongs to the part(s) whose core holds its landmark vertices (``Parts.label``),
so it is bound to those parts' coefficients (section 4.3). Evaluation is vectorised over a
leading batch axis of point sets; the Jacobian w.r.t. the points is analytic (``jacobian_points``).
Written by hand: the measurement set is the thesis's (after Farkas); nothing here is a library's.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..face.base_model import MODELS_DIR
from ..core.io import read_json

DEFINITIONS_FILE = MODELS_DIR / "base" / "measurements.json"
TYPES = ("distance", "arc", "angle", "inclination", "index")


@dataclass(frozen=True)
class Measurement:
    name: str
    type: str
    points: tuple      # point indices into MeasurementSet.point_names (empty for index)
    of: tuple = ()     # (numerator, denominator) measurement indices for index
    farkas: str = ""
    note: str = ""
    unit: str = "mm"
    parts: tuple = ()  # part names (filled by MeasurementSet.assign_parts)


class MeasurementSet:
    """Resolved measurement definitions.

    ``point_names``; ``point_vertices[i]`` the vertex ids averaged for point i;
    ``measurements`` (Measurement list); ``A`` (n_points, n_vids) averaging matrix over
    ``vertex_ids`` (the unique landmark vertices used)."""

    def __init__(self, definitions: dict, base, source: str = "<dict>"):
        self.source = source
        units = definitions.get("units", {})
        pts = definitions.get("points", {})
        if not pts or not definitions.get("measurements"):
            raise ValueError(f"{source}: needs 'points' and 'measurements'")
        ear = {("ear_r", n): int(base.ear_landmarks[0, i]) for i, n in enumerate(base.ear_landmark_names)}
        ear |= {("ear_l", n): int(base.ear_landmarks[1, i]) for i, n in enumerate(base.ear_landmark_names)}
        self.point_names = list(pts)
        self.point_refs = [list(pts[p]) for p in self.point_names]
        self.point_vertices = []
        for p, refs in zip(self.point_names, self.point_refs):
            vids = []
            for r in refs:
                kind, _, key = str(r).partition(":")
                if kind == "lm" and key.isdigit() and 0 <= int(key) < len(base.landmarks68):
                    vids.append(int(base.landmarks68[int(key)]))
                elif (kind, key) in ear:
                    vids.append(ear[(kind, key)])
                else:
                    raise ValueError(f"{source}: point {p}: unknown landmark reference {r!r}")
            self.point_vertices.append(vids)
        self.vertex_ids = np.unique(np.concatenate([np.array(v, int) for v in self.point_vertices]))
        col = {v: i for i, v in enumerate(self.vertex_ids)}
        self.A = np.zeros((len(self.point_names), len(self.vertex_ids)))
        for i, vids in enumerate(self.point_vertices):
            for v in vids:
                self.A[i, col[v]] += 1.0 / len(vids)
        pidx = {p: i for i, p in enumerate(self.point_names)}
        self.measurements: list[Measurement] = []
        names = [m["name"] for m in definitions["measurements"]]
        if len(set(names)) != len(names):
            raise ValueError(f"{source}: duplicate measurement names")
        for m in definitions["measurements"]:
            t = m.get("type")
            if t not in TYPES:
                raise ValueError(f"{source}: measurement {m.get('name')}: type {t!r} not in {TYPES}")
            need = {"distance": 2, "angle": 3, "inclination": 2}.get(t)
            if t == "index":
                of = m.get("of", [])
                if len(of) != 2 or any(o not in names[: len(self.measurements)] for o in of):
                    raise ValueError(f"{source}: index {m['name']}: 'of' must name two measurements defined before it")
                self.measurements.append(Measurement(m["name"], t, (), tuple(names.index(o) for o in of),
                                                     m.get("farkas", ""), m.get("note", ""), units.get(t, "%")))
                continue
            p = m.get("points", [])
            if any(q not in pidx for q in p) or (need and len(p) != need) or (t == "arc" and len(p) < 2):
                raise ValueError(f"{source}: measurement {m['name']}: bad points {p}")
            self.measurements.append(Measurement(m["name"], t, tuple(pidx[q] for q in p), (), m.get("farkas", ""),
                                                 m.get("note", ""), units.get(t, "mm" if t in ("distance", "arc") else "deg")))

    # -- bookkeeping ------------------------------------------------------------------
    @property
    def names(self) -> list[str]:
        return [m.name for m in self.measurements]

    def __len__(self) -> int:
        return len(self.measurements)

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"unknown measurement {name!r} (known: {', '.join(self.names)})") from None

    def measurement_vertices(self, j: int) -> np.ndarray:
        m = self.measurements[j]
        if m.type == "index":
            return np.unique(np.concatenate([self.measurement_vertices(k) for k in m.of]))
        return np.unique(np.concatenate([self.point_vertices[p] for p in m.points]))

    def assign_parts(self, label: np.ndarray, part_names) -> "MeasurementSet":
        """Parts of each measurement: the core part labels of its landmark vertices."""
        out = []
        for j, m in enumerate(self.measurements):
            labs = sorted(set(np.asarray(label)[self.measurement_vertices(j)].tolist()))
            out.append(Measurement(m.name, m.type, m.points, m.of, m.farkas, m.note, m.unit,
                                   tuple(part_names[i] for i in labs)))
        self.measurements = out
        return self

    def table(self) -> list[dict]:
        rows = []
        for j, m in enumerate(self.measurements):
            what = (f"{self.names[m.of[0]]} / {self.names[m.of[1]]}" if m.type == "index"
                    else " - ".join(self.point_names[p] for p in m.points))
            rows.append({"name": m.name, "type": m.type, "unit": m.unit, "farkas": m.farkas, "points": what,
                         "vertices": " ".join(map(str, self.measurement_vertices(j).tolist())),
                         "parts": "+".join(m.parts), "note": m.note})
        return rows

    # -- evaluation -------------------------------------------------------------------
    def points(self, vertices: np.ndarray) -> np.ndarray:
        """Landmark points (..., n_points, 3) of heads (..., N, 3)."""
        V = np.asarray(vertices, float)
        return np.einsum("pv,...vd->...pd", self.A, V[..., self.vertex_ids, :])

    def _plan(self) -> dict:
        """Index arrays of every measurement type (built once per measurement list), so that
        ``evaluate_points`` is a handful of vectorised numpy operations instead of a loop."""
        key = tuple((m.type, m.points, m.of) for m in self.measurements)
        if getattr(self, "_plan_cache", (None,))[0] == key:
            return self._plan_cache[1]
        M = self.measurements
        by = {t: [j for j, m in enumerate(M) if m.type == t] for t in TYPES}
        pt = lambda t, i: np.array([M[j].points[i] for j in by[t]], int)   # noqa: E731
        seg = [(j, a, b) for j in by["arc"] for a, b in zip(M[j].points[:-1], M[j].points[1:])]
        S = np.zeros((len(seg), len(by["arc"])))
        for i, (j, _, _) in enumerate(seg):
            S[i, by["arc"].index(j)] = 1.0
        plan = {"by": {t: np.array(v, int) for t, v in by.items()},
                "distance": (pt("distance", 0), pt("distance", 1)),
                "arc": (np.array([a for _, a, _ in seg], int), np.array([b for _, _, b in seg], int), S),
                "angle": (pt("angle", 0), pt("angle", 1), pt("angle", 2)),
                "inclination": (pt("inclination", 0), pt("inclination", 1)),
                "index": [(j, M[j].of[0], M[j].of[1]) for j in by["index"]]}
        self._plan_cache = (key, plan)
        return plan

    def evaluate_points(self, P: np.ndarray) -> np.ndarray:
        """Measurements (..., J) of point sets P (..., n_points, 3): distance |p_a - p_b|; arc
        sum of the polyline's segment lengths; angle at the middle point (deg); inclination
        atan2(dy, |dx|) in the base frame (deg); index 100 num / den (vectorised per type)."""
        P = np.asarray(P, float)
        out = np.empty(P.shape[:-2] + (len(self.measurements),))
        q = self._plan()
        by = q["by"]
        a, b = q["distance"]
        out[..., by["distance"]] = np.linalg.norm(P[..., a, :] - P[..., b, :], axis=-1)
        a, b, S = q["arc"]
        if len(a):
            out[..., by["arc"]] = np.linalg.norm(P[..., b, :] - P[..., a, :], axis=-1) @ S
        a, m, c = q["angle"]
        if len(a):
            u, v = P[..., a, :] - P[..., m, :], P[..., c, :] - P[..., m, :]
            cos = (u * v).sum(-1) / (np.linalg.norm(u, axis=-1) * np.linalg.norm(v, axis=-1))
            out[..., by["angle"]] = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
        a, b = q["inclination"]
        if len(a):
            d = P[..., b, :] - P[..., a, :]
            out[..., by["inclination"]] = np.degrees(np.arctan2(d[..., 1], np.abs(d[..., 0])))
        for j, num, den in q["index"]:   # in definition order: an index may use an earlier index
            out[..., j] = 100.0 * out[..., num] / out[..., den]
        return out

    def evaluate(self, vertices: np.ndarray) -> np.ndarray:
        """Measurements (..., J) of heads (..., N, 3) in the base frame."""
        return self.evaluate_points(self.points(vertices))

    def jacobian_points(self, P: np.ndarray) -> np.ndarray:
        """d measurement / d point coordinates (J, n_points, 3) at P, analytic (chain rule per
        type; every measurement is smooth away from degenerate point sets):

            distance     d|p_a - p_b| = u . (dp_a - dp_b),  u = (p_a - p_b) / |p_a - p_b|
            arc          the sum of its segments' distance rows
            angle        theta = acos(c), c = u.v / (|u||v|), u = p_a - p_m, v = p_c - p_m:
                         dtheta/du = -(v/(|u||v|) - c u/|u|^2) / sin(theta)  (deg: x 180/pi),
                         likewise for v, and p_m gets -(dtheta/du + dtheta/dv)
            inclination phi = atan2(dy, |dx|), d = p_b - p_a: dphi/d(dy) = |dx| / r^2,
                         dphi/d(dx) = -sign(dx) dy / r^2, r^2 = dx^2 + dy^2  (deg)
            index        100 n / d: (100 / d) dn - (100 n / d^2) dd  (quotient rule, in order)

        ``jacobian_points_fd`` is the central-difference check."""
        P = np.asarray(P, float)
        J = np.zeros((len(self.measurements),) + P.shape)
        q = self._plan()
        by = q["by"]
        a, b = q["distance"]
        if len(a):
            d = P[a] - P[b]
            u = d / np.linalg.norm(d, axis=-1, keepdims=True)
            np.add.at(J, (by["distance"], a), u)
            np.add.at(J, (by["distance"], b), -u)
        a, b, S = q["arc"]
        if len(a):
            d = P[b] - P[a]
            u = d / np.linalg.norm(d, axis=-1, keepdims=True)
            js = by["arc"][S.argmax(axis=1)]            # the arc of each segment
            np.add.at(J, (js, b), u)
            np.add.at(J, (js, a), -u)
        a, m, c = q["angle"]
        if len(a):
            u, v = P[a] - P[m], P[c] - P[m]
            nu, nv = np.linalg.norm(u, axis=-1, keepdims=True), np.linalg.norm(v, axis=-1, keepdims=True)
            cos = np.clip((u * v).sum(-1, keepdims=True) / (nu * nv), -1.0, 1.0)
            sin = np.maximum(np.sqrt(1.0 - cos ** 2), 1e-12)
            k = -np.degrees(1.0) / sin
            du = k * (v / (nu * nv) - cos * u / nu ** 2)
            dv = k * (u / (nu * nv) - cos * v / nv ** 2)
            np.add.at(J, (by["angle"], a), du)
            np.add.at(J, (by["angle"], c), dv)
            np.add.at(J, (by["angle"], m), -(du + dv))
        a, b = q["inclination"]
        if len(a):
            d = P[b] - P[a]
            r2 = np.maximum(d[:, 0] ** 2 + d[:, 1] ** 2, 1e-24)
            g = np.zeros_like(d)
            g[:, 0] = -np.sign(d[:, 0]) * d[:, 1] / r2
            g[:, 1] = np.abs(d[:, 0]) / r2
            g *= np.degrees(1.0)
            np.add.at(J, (by["inclination"], b), g)
            np.add.at(J, (by["inclination"], a), -g)
        if q["index"]:
            m = self.evaluate_points(P)
            for j, num, den in q["index"]:   # in definition order: an index may use an earlier index
                J[j] = 100.0 / m[den] * J[num] - 100.0 * m[num] / m[den] ** 2 * J[den]
        return J

    def jacobian_points_fd(self, P: np.ndarray, eps: float = 1e-4) -> np.ndarray:
        """The central-difference Jacobian (J, n_points, 3) at P (check of ``jacobian_points``)."""
        P = np.asarray(P, float)
        n = P.size
        E = np.eye(n).reshape(n, *P.shape) * eps
        f = self.evaluate_points(np.concatenate([P + E, P - E]))
        return ((f[:n] - f[n:]) / (2 * eps)).T.reshape(len(self.measurements), *P.shape)


def load_measurements(path: str | Path = DEFINITIONS_FILE, base=None, parts=None) -> MeasurementSet:
    """Measurement definitions resolved on the base mesh (``load_base()`` by default) and, when
    ``parts`` is given, assigned to parts."""
    from ..face.base_model import load_base

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: measurement definitions not found")
    try:
        d = read_json(path)
    except ValueError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None
    ms = MeasurementSet(d, base or load_base(), source=str(path))
    if parts is not None:
        ms.assign_parts(parts.label, parts.names)
    return ms


def to_base_frame(vertices: np.ndarray, base) -> np.ndarray:
    """A head rigidly aligned (Procrustes on the face vertices) onto the base head, so that
    frame-dependent measurements (inclinations) read in Farkas's standard posture (base frame)."""
    from ..geometry.rigid import apply, rigid_transform

    V = np.asarray(vertices, float)
    face = np.flatnonzero(base.face_mask)
    return apply(rigid_transform(V[face], np.asarray(base.vertices, float)[face]), V)
