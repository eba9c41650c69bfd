"""GLB writer for meshes with named morph targets (pygltflib; trimesh cannot write morph targets).

One node per mesh (same name), one or more triangle primitives per mesh, every primitive of a
mesh with the same targets. Target deltas are written as sparse accessors (glTF 2.0 section
3.6.2.3: uint16 indices (uint32 above 65535 vertices) + float values of the moving rows, no
base bufferView = zeros) whenever that is smaller than the dense array (moving rows < 6/7 of the
vertices); rows under the mesh's
``delta_tol_mm`` (positions; default 1e-3 mm = solver round-off, the head GLB uses 0.01 mm, a
fifth of a pixel of a 4K frame filled by the face) and under 1e-3 (normal deltas, 0.06 degrees) are
written as zero. Positions, normals and target deltas are given in millimetres and
written in metres (glTF's unit), y up. Each target has POSITION and NORMAL deltas; POSITION
accessors carry min/max as the specification requires. Target names go to
``mesh.extras.targetNames`` and per-target metadata to ``mesh.extras.targets`` (the contract in
``pipeline/export/README.md``). Materials are metallic-roughness with a base colour factor and an
optional embedded PNG base colour texture.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..geometry.topology import vertex_normals
from ..core.io import write_bytes

MM_TO_M = 1e-3
NORMAL_TOL = 1e-3   # normal-delta rows below this (0.06 degrees) are written as zero


@dataclass
class Primitive:
    """Triangles of one material. ``vertices`` (N, 3) mm, ``faces`` (F, 3), optional ``uv`` (N, 2)
    in glTF's convention (origin top-left), ``normals`` (N, 3) (computed when None), ``targets``
    (T, N, 3) mm position deltas, ``target_normals`` (T, N, 3) normal deltas (computed when None)."""
    vertices: np.ndarray
    faces: np.ndarray
    material: int
    uv: np.ndarray | None = None
    normals: np.ndarray | None = None
    targets: np.ndarray | None = None
    target_normals: np.ndarray | None = None
    name: str = ""
    colors: np.ndarray | None = None     # (N, 4) linear RGBA in 0..1 (COLOR_0), multiplied with the material


@dataclass
class MeshNode:
    name: str
    primitives: list[Primitive]
    target_names: list[str] = field(default_factory=list)
    target_extras: list[dict] = field(default_factory=list)
    extras: dict = field(default_factory=dict)
    delta_tol_mm: float = 1e-3     # target rows moving less are written as zero (see module doc)


@dataclass
class Material:
    name: str
    color: tuple = (0.8, 0.7, 0.62, 1.0)
    roughness: float = 0.8
    texture_png: bytes | None = None


def target_normal_deltas(vertices: np.ndarray, faces: np.ndarray, targets: np.ndarray,
                         normals: np.ndarray | None = None) -> np.ndarray:
    """Normal deltas (T, N, 3): unit area-weighted normals of each target shape minus the base's."""
    n0 = vertex_normals(vertices, faces) if normals is None else normals
    out = np.zeros((len(targets),) + np.shape(vertices))
    for i, d in enumerate(targets):
        if np.any(d != 0):   # a target that leaves this primitive still has a zero normal delta
            out[i] = vertex_normals(vertices + d, faces) - n0
    return out


def split_by_uv(faces: np.ndarray, faces_uv: np.ndarray):
    """One glTF vertex per (position, uv) pair: returns (vertex index, uv index, new faces)."""
    pairs = np.stack([np.asarray(faces).ravel(), np.asarray(faces_uv).ravel()], axis=1)
    uniq, inv = np.unique(pairs, axis=0, return_inverse=True)
    return uniq[:, 0], uniq[:, 1], inv.reshape(-1, 3).astype(np.uint32)


def glb_bytes(meshes: list[MeshNode], materials: list[Material], scene_extras: dict | None = None,
              generator: str = "scan3dmm") -> bytes:
    """The GLB file's bytes."""
    import pygltflib as g

    blobs: list[bytes] = []
    views, accessors = [], []

    def blob(data: bytes, target=None) -> int:
        offset = sum(len(b) for b in blobs)
        blobs.append(data + b"\0" * (-len(data) % 4))
        views.append(g.BufferView(buffer=0, byteOffset=offset, byteLength=len(data), target=target))
        return len(views) - 1

    def add(arr: np.ndarray, kind: str, comp: int, target: int | None, minmax: bool = False) -> int:
        arr = np.ascontiguousarray(arr)
        acc = g.Accessor(bufferView=blob(arr.tobytes(), target), componentType=comp, count=len(arr), type=kind)
        if minmax:
            acc.min = arr.min(axis=0).astype(float).tolist()
            acc.max = arr.max(axis=0).astype(float).tolist()
        accessors.append(acc)
        return len(accessors) - 1

    def add_delta(arr: np.ndarray, minmax: bool, tol: float) -> int:
        """A morph-target delta accessor, sparse (glTF sparse accessor: indices + values of the
        non-zero rows, no base bufferView = zeros) when that is smaller (14 bytes a moving row,
        16 with uint32 indices, against 12 a row); rows below ``tol`` are zero."""
        arr = np.ascontiguousarray(arr, np.float32)
        arr[np.abs(arr).max(axis=1) < tol] = 0.0
        short = len(arr) <= 65535
        rows = np.where(np.any(arr != 0, axis=1))[0].astype(np.uint16 if short else np.uint32)
        if (14 if short else 16) * len(rows) >= 12 * len(arr):
            return add(arr, "VEC3", g.FLOAT, g.ARRAY_BUFFER, minmax)
        acc = g.Accessor(componentType=g.FLOAT, count=len(arr), type="VEC3", byteOffset=None)
        if len(rows):
            acc.sparse = g.Sparse(count=len(rows), indices=g.AccessorSparseIndices(
                bufferView=blob(rows.tobytes()), componentType=g.UNSIGNED_SHORT if short else g.UNSIGNED_INT),
                                  values=g.AccessorSparseValues(bufferView=blob(np.ascontiguousarray(arr[rows]).tobytes())))
        if minmax:
            acc.min = arr.min(axis=0).astype(float).tolist()
            acc.max = arr.max(axis=0).astype(float).tolist()
        accessors.append(acc)
        return len(accessors) - 1

    images, textures, gmats = [], [], []
    for m in materials:
        pbr = g.PbrMetallicRoughness(baseColorFactor=[float(c) for c in m.color], metallicFactor=0.0,
                                     roughnessFactor=float(m.roughness))
        if m.texture_png is not None:
            images.append(g.Image(bufferView=blob(m.texture_png), mimeType="image/png", name=m.name))
            textures.append(g.Texture(source=len(images) - 1, sampler=0))
            pbr.baseColorTexture = g.TextureInfo(index=len(textures) - 1)
        gmats.append(g.Material(name=m.name, pbrMetallicRoughness=pbr))

    gmeshes, nodes = [], []
    for mesh in meshes:
        prims = []
        n_targets = len(mesh.target_names)
        for p in mesh.primitives:
            V = np.asarray(p.vertices, float)
            F = np.asarray(p.faces, np.int64)
            N = vertex_normals(V, F) if p.normals is None else np.asarray(p.normals, float)
            T = np.zeros((0,) + V.shape) if p.targets is None else np.asarray(p.targets, float)
            if len(T) != n_targets:
                raise ValueError(f"mesh {mesh.name}: primitive {p.name} has {len(T)} targets, the mesh names {n_targets}")
            TN = target_normal_deltas(V, F, T, N) if p.target_normals is None else np.asarray(p.target_normals, float)
            attrs = g.Attributes(POSITION=add((V * MM_TO_M).astype(np.float32), "VEC3", g.FLOAT, g.ARRAY_BUFFER, True),
                                 NORMAL=add(N.astype(np.float32), "VEC3", g.FLOAT, g.ARRAY_BUFFER))
            if p.uv is not None:
                attrs.TEXCOORD_0 = add(np.asarray(p.uv, np.float32), "VEC2", g.FLOAT, g.ARRAY_BUFFER)
            if p.colors is not None:
                attrs.COLOR_0 = add(np.clip(np.asarray(p.colors, np.float32), 0, 1), "VEC4", g.FLOAT, g.ARRAY_BUFFER)
            idx = add(F.astype(np.uint32).ravel(), "SCALAR", g.UNSIGNED_INT, g.ELEMENT_ARRAY_BUFFER)
            targets = [{"POSITION": add_delta(d * MM_TO_M, True, mesh.delta_tol_mm * MM_TO_M),
                        "NORMAL": add_delta(dn, False, NORMAL_TOL)}
                       for d, dn in zip(T, TN)]
            prims.append(g.Primitive(attributes=attrs, indices=idx, targets=targets or None, material=p.material))
        extras = dict(mesh.extras)
        if n_targets:
            extras["targetNames"] = list(mesh.target_names)
            extras["targets"] = list(mesh.target_extras)
        gmeshes.append(g.Mesh(name=mesh.name, primitives=prims, weights=[0.0] * n_targets or None,
                              extras=extras or None))
        nodes.append(g.Node(mesh=len(gmeshes) - 1, name=mesh.name))
    gltf = g.GLTF2(
        asset=g.Asset(version="2.0", generator=generator),
        scenes=[g.Scene(nodes=list(range(len(nodes))), extras=scene_extras or None)], scene=0, nodes=nodes,
        meshes=gmeshes, materials=gmats, accessors=accessors, bufferViews=views,
        images=images, textures=textures,
        samplers=[g.Sampler(magFilter=9729, minFilter=9987, wrapS=33071, wrapT=33071)] if textures else [],
        buffers=[g.Buffer(byteLength=sum(len(b) for b in blobs))])
    gltf.set_binary_blob(b"".join(blobs))
    return b"".join(gltf.save_to_bytes())


def write_glb(path: str | Path, meshes: list[MeshNode], materials: list[Material], scene_extras: dict | None = None,
              generator: str = "scan3dmm") -> Path:
    """Write ``path`` atomically (see ``glb_bytes``)."""
    return write_bytes(path, glb_bytes(meshes, materials, scene_extras, generator))


def read_glb(path: str | Path) -> dict:
    """{mesh name: {"primitives": [{"positions" (N, 3) m, "normals", "faces" (F, 3), "uv",
    "targets" (T, N, 3) m, "target_normals", "material"}], "target_names", "extras"}} of a GLB,
    sparse accessors included (the counterpart of ``glb_bytes``, for tests and benchmarks)."""
    from ..rig.gltf import load_gltf, read_accessor

    gltf = load_gltf(path)
    cache: dict = {}

    def acc(i):
        return read_accessor(gltf, path, i, cache)

    out = {}
    for mesh in gltf.meshes:
        prims = []
        for p in mesh.primitives:
            a = p.attributes
            prims.append({
                "positions": acc(a.POSITION).astype(float),
                "normals": acc(a.NORMAL).astype(float) if a.NORMAL is not None else None,
                "uv": acc(a.TEXCOORD_0).astype(float) if a.TEXCOORD_0 is not None else None,
                "colors": acc(a.COLOR_0).astype(float) if a.COLOR_0 is not None else None,
                "faces": acc(p.indices).reshape(-1, 3).astype(np.int64),
                "targets": np.array([acc(t["POSITION"]) for t in (p.targets or [])], float),
                "target_normals": np.array([acc(t["NORMAL"]) for t in (p.targets or [])
                                            if "NORMAL" in t], float),
                "material": p.material})
        ex = mesh.extras or {}
        out[mesh.name] = {"primitives": prims, "target_names": list(ex.get("targetNames", [])), "extras": ex}
    return out
