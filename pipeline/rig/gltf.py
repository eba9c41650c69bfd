"""Skinned glTF 2.0 in and out (joint hierarchy, inverse bind matrices, JOINTS_0 / WEIGHTS_0).

Reading: the first skinned mesh node of the default scene; all its triangle primitives are
concatenated; JOINTS_0/WEIGHTS_0 (and _1 if present) become a sparse (V, J) weight matrix. The
character is put in its rest pose in world space: v = sum_j w_j (N_j IBM_j) v_mesh with N_j the
joints' world node transforms (glTF's skinning equation), joints at N_j. glTF is in metres; we
convert to millimetres. Writing (pygltflib): one mesh node and the joint nodes (translation +
rotation relative to the parent), inverse bind matrices = inverse world bind transforms, at most
4 influences per vertex (renormalized, float32 sums exactly one as validators check).
"""
from __future__ import annotations

import base64
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.spatial.transform import Rotation

from ..geometry.rigid import nearest_rotation
from .rig import Rig, limit_influences, top_influences

M_TO_MM = 1000.0
_COMPONENT = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
_NCOMP = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
_NORM_MAX = {np.uint8: 255.0, np.uint16: 65535.0}


def _buffer_bytes(gltf, path: Path, index: int) -> bytes:
    buf = gltf.buffers[index]
    if buf.uri is None:
        blob = gltf.binary_blob()
        if blob is None:
            raise ValueError(f"{path}: buffer {index} has no data")
        return blob
    if buf.uri.startswith("data:"):
        return base64.b64decode(buf.uri.split(",", 1)[1])
    return (path.parent / buf.uri).read_bytes()


def load_gltf(path: str | Path):
    """The pygltflib document of a glTF / GLB file; FileNotFoundError / ValueError naming the file
    when it is missing or not readable glTF."""
    import pygltflib

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: file not found")
    try:
        return pygltflib.GLTF2.load(str(path))
    except Exception as exc:  # noqa: BLE001 - pygltflib raises anything on garbage
        raise ValueError(f"{path}: not a readable glTF file ({type(exc).__name__}: {exc})") from None


def _view_rows(gltf, path: Path, view_index: int, offset: int, count: int, dtype, ncomp: int, cache: dict):
    """(count, ncomp) rows of ``dtype`` from a bufferView (byteStride honoured)."""
    view = gltf.bufferViews[view_index]
    if view.buffer not in cache:
        cache[view.buffer] = _buffer_bytes(gltf, path, view.buffer)
    item = np.dtype(dtype).itemsize * ncomp
    stride = view.byteStride or item
    start = (view.byteOffset or 0) + (offset or 0)
    raw = np.frombuffer(cache[view.buffer], np.uint8, count=stride * (count - 1) + item, offset=start)
    rows = np.lib.stride_tricks.as_strided(raw, shape=(count, item), strides=(stride, 1))
    return np.ascontiguousarray(rows).view(dtype).reshape(count, ncomp)


def read_accessor(gltf, path: str | Path, index: int, cache: dict | None = None) -> np.ndarray:
    """An accessor's data (count, ncomp) (glTF 2.0 section 3.6): strided bufferViews, no
    bufferView (zeros), sparse substitution (indices + values over the base or zeros), normalized
    integers scaled to 0..1. ``cache`` keeps decoded buffers across calls."""
    cache = {} if cache is None else cache
    path = Path(path)
    acc = gltf.accessors[index]
    dtype = _COMPONENT[acc.componentType]
    ncomp = _NCOMP[acc.type]
    if acc.bufferView is None:
        out = np.zeros((acc.count, ncomp), dtype)
    else:
        out = _view_rows(gltf, path, acc.bufferView, acc.byteOffset, acc.count, dtype, ncomp, cache).copy()
    if acc.sparse is not None and acc.sparse.count:
        s = acc.sparse
        idx = _view_rows(gltf, path, s.indices.bufferView, s.indices.byteOffset, s.count,
                         _COMPONENT[s.indices.componentType], 1, cache).ravel().astype(np.int64)
        if idx.size and idx.max() >= acc.count:
            raise ValueError(f"{path}: accessor {index}: sparse index {idx.max()} >= count {acc.count}")
        out[idx] = _view_rows(gltf, path, s.values.bufferView, s.values.byteOffset, s.count, dtype, ncomp, cache)
    if acc.normalized and dtype in _NORM_MAX:
        out = out.astype(float) / _NORM_MAX[dtype]
    return out


def _node_matrix(node) -> np.ndarray:
    if node.matrix is not None:
        return np.asarray(node.matrix, float).reshape(4, 4).T  # glTF is column-major
    M = np.eye(4)
    if node.rotation is not None:
        M[:3, :3] = Rotation.from_quat(node.rotation).as_matrix()  # both x, y, z, w
    if node.scale is not None:
        M[:3, :3] = M[:3, :3] @ np.diag(node.scale)
    if node.translation is not None:
        M[:3, 3] = node.translation
    return M


def read_skinned_gltf(path: str | Path) -> Rig:
    """A skinned glTF/GLB as a ``Rig`` in millimetres, rest pose, world space (see module doc)."""
    path = Path(path)
    gltf = load_gltf(path)
    if not gltf.skins:
        raise ValueError(f"{path}: glTF has no skin (not a rigged character)")
    parent = {c: i for i, n in enumerate(gltf.nodes) for c in (n.children or [])}
    world: dict[int, np.ndarray] = {}

    def world_of(i: int) -> np.ndarray:
        if i not in world:
            local = _node_matrix(gltf.nodes[i])
            world[i] = world_of(parent[i]) @ local if i in parent else local
        return world[i]

    skinned = [i for i, n in enumerate(gltf.nodes) if n.mesh is not None and n.skin is not None]
    if not skinned:
        raise ValueError(f"{path}: no mesh node uses the skin")
    node = gltf.nodes[skinned[0]]
    skin = gltf.skins[node.skin]
    cache: dict = {}
    joints_nodes = list(skin.joints)
    J = len(joints_nodes)
    if skin.inverseBindMatrices is not None:
        ibm = read_accessor(gltf, path, skin.inverseBindMatrices, cache).astype(float).reshape(J, 4, 4).transpose(0, 2, 1)
    else:
        ibm = np.tile(np.eye(4), (J, 1, 1))
    Nw = np.array([world_of(j) for j in joints_nodes])
    skin_mats = Nw @ ibm                                        # (J, 4, 4) mesh -> world at rest
    verts, faces, rows, cols, vals = [], [], [], [], []
    offset = 0
    for prim in gltf.meshes[node.mesh].primitives:
        if prim.mode not in (None, 4):
            continue
        P = read_accessor(gltf, path, prim.attributes.POSITION, cache).astype(float)
        n = len(P)
        if prim.indices is not None:
            idx = read_accessor(gltf, path, prim.indices, cache).astype(np.int64).ravel()
        else:
            idx = np.arange(n)
        faces.append(idx.reshape(-1, 3) + offset)
        for k in (0, 1):
            ja = getattr(prim.attributes, f"JOINTS_{k}", None)
            wa = getattr(prim.attributes, f"WEIGHTS_{k}", None)
            if ja is None or wa is None:
                continue
            jj = read_accessor(gltf, path, ja, cache).astype(np.int64)
            ww = read_accessor(gltf, path, wa, cache).astype(float)
            rows.append(np.repeat(np.arange(n) + offset, 4))
            cols.append(jj.ravel())
            vals.append(ww.ravel())
        verts.append(P)
        offset += n
    if not verts:
        raise ValueError(f"{path}: the skinned mesh has no triangle primitives")
    V = np.concatenate(verts)
    rows, cols, vals = np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)
    if len(vals) == 0:
        raise ValueError(f"{path}: the skinned mesh has no JOINTS_0/WEIGHTS_0")
    if cols.max() >= J:
        raise ValueError(f"{path}: JOINTS_0 refers to joint {cols.max()} but the skin has {J}")
    pos = vals > 0
    W = sp.csr_matrix((vals[pos], (rows[pos], cols[pos])), shape=(len(V), J))  # duplicates are summed
    Wn = limit_influences(W, k=8)
    # rest pose in world space (glTF skinning equation)
    Vh = np.c_[V, np.ones(len(V))]
    posed = np.zeros((len(V), 3))
    Wc = Wn.tocoo()
    np.add.at(posed, Wc.row, Wc.data[:, None] * np.einsum("nij,nj->ni", skin_mats[Wc.col][:, :3], Vh[Wc.row]))
    # joint hierarchy restricted to the skin's joints, parents first
    jset = {nid: k for k, nid in enumerate(joints_nodes)}

    def joint_parent(nid):
        p = parent.get(nid)
        while p is not None and p not in jset:
            p = parent.get(p)
        return jset[p] if p is not None else -1

    par = np.array([joint_parent(n) for n in joints_nodes])
    order, placed = [], set()
    while len(order) < J:
        progressed = False
        for k in range(J):
            if k not in placed and (par[k] < 0 or par[k] in placed):
                order.append(k), placed.add(k)
                progressed = True
        if not progressed:
            raise ValueError(f"{path}: joint hierarchy has a cycle")
    inv = np.argsort(order)
    names = [gltf.nodes[joints_nodes[k]].name or f"joint{k}" for k in order]
    parents = np.array([inv[par[k]] if par[k] >= 0 else -1 for k in order])
    joints = Nw[order, :3, 3] * M_TO_MM
    orient = nearest_rotation(np.array([Nw[k, :3, :3] for k in order]))
    P = sp.csr_matrix((np.ones(J), (order, np.arange(J))), shape=(J, J))  # old column -> new column
    return Rig(vertices=posed * M_TO_MM, faces=np.concatenate(faces), joint_names=names, parents=parents,
               joints=joints, orientations=orient, weights=Wn @ P,
               metadata={"source": str(path), "unit_in": "m", "to_mm": M_TO_MM})


def _pad4(b: bytes) -> bytes:
    return b + b"\x00" * (-len(b) % 4)


def skinned_glb_bytes(rig: Rig, name: str = "character", max_influences: int = 4) -> bytes:
    """The rig as GLB bytes (metres; see module doc)."""
    import pygltflib
    from pygltflib import (GLTF2, Accessor, Asset, Attributes, Buffer, BufferView, Mesh, Node, Primitive, Scene,
                           Skin)

    from ..geometry.topology import vertex_normals

    J = rig.n_joints
    mm = 1.0 / M_TO_MM
    G = np.tile(np.eye(4), (J, 1, 1))
    G[:, :3, :3] = rig.orientations
    G[:, :3, 3] = rig.joints * mm
    jidx, wval = top_influences(rig.weights, max_influences)
    w32 = wval.astype(np.float32)
    w32[:, 0] = np.float32(1.0) - w32[:, 1:].sum(1, dtype=np.float32)   # float32 sums exactly one
    jidx[w32 == 0] = 0
    pos = (rig.vertices * mm).astype(np.float32)
    nrm = vertex_normals(rig.vertices, rig.faces, weighting="angle").astype(np.float32)   # trimesh's, the one implementation
    ibm = np.linalg.inv(G).transpose(0, 2, 1).astype(np.float32)          # column-major
    blobs = [pos.tobytes(), nrm.tobytes(), jidx.astype(np.uint16).tobytes(), w32.tobytes(),
             rig.faces.astype(np.uint32).tobytes(), ibm.tobytes()]
    targets = [pygltflib.ARRAY_BUFFER] * 4 + [pygltflib.ELEMENT_ARRAY_BUFFER, None]
    views, data, off = [], b"", 0
    for blob, tgt in zip(blobs, targets):
        views.append(BufferView(buffer=0, byteOffset=off, byteLength=len(blob), target=tgt))
        data += _pad4(blob)
        off = len(data)
    V, F = len(pos), len(rig.faces)
    accessors = [
        Accessor(bufferView=0, componentType=pygltflib.FLOAT, count=V, type="VEC3",
                 min=pos.min(0).tolist(), max=pos.max(0).tolist()),
        Accessor(bufferView=1, componentType=pygltflib.FLOAT, count=V, type="VEC3"),
        Accessor(bufferView=2, componentType=pygltflib.UNSIGNED_SHORT, count=V, type="VEC4"),
        Accessor(bufferView=3, componentType=pygltflib.FLOAT, count=V, type="VEC4"),
        Accessor(bufferView=4, componentType=pygltflib.UNSIGNED_INT, count=F * 3, type="SCALAR"),
        Accessor(bufferView=5, componentType=pygltflib.FLOAT, count=J, type="MAT4"),
    ]
    nodes = [Node(name=name, mesh=0, skin=0)]
    for j in range(J):
        p = rig.parents[j]
        L = np.linalg.inv(G[p]) @ G[j] if p >= 0 else G[j]
        q = Rotation.from_matrix(L[:3, :3]).as_quat()
        nodes.append(Node(name=rig.joint_names[j], translation=L[:3, 3].tolist(), rotation=q.tolist()))
    for j in range(J):
        kids = [int(k) + 1 for k in np.flatnonzero(rig.parents == j)]
        if kids:
            nodes[j + 1].children = kids
    roots = [int(j) + 1 for j in np.flatnonzero(rig.parents < 0)]
    gltf = GLTF2(
        asset=Asset(version="2.0", generator="scan3dmm rig-transfer"),
        scene=0, scenes=[Scene(nodes=[0] + roots)], nodes=nodes,
        meshes=[Mesh(name=name, primitives=[Primitive(
            attributes=Attributes(POSITION=0, NORMAL=1, JOINTS_0=2, WEIGHTS_0=3), indices=4, mode=4)])],
        skins=[Skin(name=f"{name}_skin", joints=list(range(1, J + 1)), inverseBindMatrices=5,
                    skeleton=roots[0] if len(roots) == 1 else None)],
        accessors=accessors, bufferViews=views, buffers=[Buffer(byteLength=len(data))],
    )
    gltf.set_binary_blob(data)
    return b"".join(gltf.save_to_bytes())


def write_skinned_glb(rig: Rig, path: str | Path, name: str | None = None, max_influences: int = 4) -> Path:
    """Write the rig as a binary glTF atomically (``pipeline.core.io.write_bytes``)."""
    from ..core.io import write_bytes

    path = Path(path)
    return write_bytes(path, skinned_glb_bytes(rig, name or path.stem, max_influences))
