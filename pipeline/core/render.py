"""The one way to render a mesh: pyrender offscreen (headless EGL), colour + depth.

``PYOPENGL_PLATFORM`` must be set before anything imports OpenGL, so this module sets it to
``egl`` unless the user chose another platform (``osmesa``). Cameras are 4x4 camera-to-world
poses in OpenGL convention (camera looks down its -z, y up).
"""
from __future__ import annotations

import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from contextlib import contextmanager  # noqa: E402
from dataclasses import dataclass  # noqa: E402

import numpy as np  # noqa: E402


def look_at(eye, target, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """Camera-to-world pose for a camera at ``eye`` looking at ``target`` (OpenGL convention)."""
    eye = np.asarray(eye, float)
    target = np.asarray(target, float)
    z = eye - target
    z /= np.linalg.norm(z)
    up = np.asarray(up, float)
    if abs(np.dot(up / np.linalg.norm(up), z)) > 0.999:  # up parallel to view: pick another
        up = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = x, y, z, eye
    return pose


def fibonacci_sphere(n: int) -> np.ndarray:
    """``n`` unit directions spread evenly on the sphere (golden-angle spiral)."""
    i = np.arange(n) + 0.5
    phi = np.arccos(1.0 - 2.0 * i / n)
    theta = np.pi * (1.0 + 5.0 ** 0.5) * i
    return np.stack([np.cos(theta) * np.sin(phi), np.cos(phi), np.sin(theta) * np.sin(phi)], axis=1)


@dataclass
class RenderResult:
    color: np.ndarray  # (H, W, 3) uint8, C-contiguous, row 0 at the top
    depth: np.ndarray  # (H, W) float32 distance along the view axis, 0 where background
    pose: np.ndarray   # 4x4 camera-to-world
    yfov: float
    width: int
    height: int

    @property
    def focal(self) -> float:
        return (self.height / 2.0) / np.tan(self.yfov / 2.0)

    def backproject(self, uv: np.ndarray) -> np.ndarray:
        """World points under pixel coordinates ``uv`` (N, 2) (x right, y down), using the depth
        buffer; NaN where the pixel shows background."""
        uv = np.atleast_2d(np.asarray(uv, float))
        u = np.clip(np.round(uv[:, 0] - 0.5).astype(int), 0, self.width - 1)
        v = np.clip(np.round(uv[:, 1] - 0.5).astype(int), 0, self.height - 1)
        d = self.depth[v, u].astype(float)
        d[d <= 0] = np.nan
        f = self.focal
        x = (uv[:, 0] - self.width / 2.0) * d / f
        y = -(uv[:, 1] - self.height / 2.0) * d / f
        pc = np.stack([x, y, -d, np.ones_like(d)], axis=1)
        return (pc @ self.pose.T)[:, :3]

    def project(self, points: np.ndarray) -> np.ndarray:
        """Pixel coordinates (N, 2) of world points (x right, y down)."""
        p = np.c_[np.asarray(points, float), np.ones(len(points))] @ np.linalg.inv(self.pose).T
        f = self.focal
        u = f * p[:, 0] / -p[:, 2] + self.width / 2.0
        v = -f * p[:, 1] / -p[:, 2] + self.height / 2.0
        return np.stack([u, v], axis=1)


class MeshRenderer:
    """Render one mesh from many cameras with a single offscreen context.

    Colour comes from the mesh's texture (rendered as a texture: per-pixel lookups, seams right
    through ``core.colour``'s wedge UVs) or vertex colours when it has them (``use_color=True``),
    otherwise a grey material; a head light follows the camera so
    shading is Lambert-like from every view.

    ``msaa``: multisample anti-aliasing samples (pyrender's fixed 4 by default). ``0`` turns it
    off: on a software rasteriser (Mesa llvmpipe) that makes each frame 2-2.5x faster, for
    analysis renders (detectors, depth) where smooth edges are not needed.
    """

    def __init__(self, mesh, width: int = 512, height: int = 512, yfov: float = np.deg2rad(30.0),
                 use_color: bool = True, smooth: bool = True, bg=(0, 0, 0), msaa: int = 4):
        import pyrender

        self.width, self.height, self.yfov = width, height, float(yfov)
        self.msaa = int(msaa)
        self.scene = pyrender.Scene(bg_color=[*(c / 255.0 for c in bg), 1.0], ambient_light=[0.25, 0.25, 0.25])
        pm = _pyrender_mesh(mesh, use_color, smooth)
        self._nodes = [self.scene.add(pm)]
        self.camera = pyrender.PerspectiveCamera(yfov=self.yfov, aspectRatio=width / height)
        self.cam_node = self.scene.add(self.camera, pose=np.eye(4))
        self.light_node = self.scene.add(pyrender.DirectionalLight(color=np.ones(3), intensity=3.0), pose=np.eye(4))
        self.renderer = pyrender.OffscreenRenderer(width, height)

    def add_mesh(self, mesh, use_color: bool = True, smooth: bool = True) -> int:
        """Add another mesh to the same context (EGL contexts cannot be nested: deleting one
        terminates the display); returns its key for ``show``. New meshes start hidden."""
        node = self.scene.add(_pyrender_mesh(mesh, use_color, smooth))
        node.mesh.is_visible = False
        self._nodes.append(node)
        return len(self._nodes) - 1

    def set_mesh(self, mesh, use_color: bool = True, smooth: bool = True, key: int = 0) -> None:
        """Replace mesh ``key`` (0: the constructor's) in the same context, keeping its key and
        visibility: a stage that renders a coarse copy of a scan first and the detailed one after
        uses one context (one EGL context, one shader compile, one teardown) for both."""
        old = self._nodes[key]
        self.scene.remove_node(old)
        node = self.scene.add(_pyrender_mesh(mesh, use_color, smooth))
        node.mesh.is_visible = old.mesh.is_visible
        self._nodes[key] = node

    def resize(self, width: int, height: int) -> None:
        """Render at ``width`` x ``height`` from now on, in the same context (pyrender makes the
        framebuffer of the new size at the next ``render``; the field of view is kept)."""
        self.width, self.height = int(width), int(height)
        self.camera.aspectRatio = self.width / self.height
        self.renderer.viewport_width, self.renderer.viewport_height = self.width, self.height

    def show(self, *keys: int) -> None:
        """Render only the meshes with these keys (0 = the constructor's mesh)."""
        for k, node in enumerate(self._nodes):
            node.mesh.is_visible = k in keys

    def render(self, pose: np.ndarray) -> RenderResult:
        self.scene.set_pose(self.cam_node, pose)
        self.scene.set_pose(self.light_node, pose)
        if self.msaa == 4:
            color, depth = self.renderer.render(self.scene)
        else:
            with _multisample(self.msaa):
                color, depth = self.renderer.render(self.scene)
        # pyrender returns a vertically flipped view with negative strides: copy (dlib needs it).
        return RenderResult(np.ascontiguousarray(color[..., :3]), np.ascontiguousarray(depth), pose, self.yfov,
                            self.width, self.height)

    def close(self):
        """Free the context. pyrender's ``delete`` frees its GL objects, then runs a full
        ``gc.collect()`` over every object of the process (0.1-0.15 s CPU in a landmark stage
        holding a scan and the base model, per renderer closed); the objects alive before the
        call are frozen for its duration (``gc.freeze``), so that collection only looks at what
        the teardown released, and the next ordinary collection sees them all again (unless the
        caller had frozen objects itself: its freeze is left as it was)."""
        from .process import set_aside_from_gc

        with set_aside_from_gc():
            self.renderer.delete()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


@contextmanager
def _multisample(samples: int):
    """pyrender hard-codes 4 samples when it creates its framebuffer (lazily, in the first
    ``render``): swap the sample count in the GL call it makes for the duration of a render."""
    import pyrender.renderer as prr

    orig = prr.glRenderbufferStorageMultisample
    prr.glRenderbufferStorageMultisample = lambda target, _, fmt, w, h: orig(target, samples, fmt, w, h)
    try:
        yield
    finally:
        prr.glRenderbufferStorageMultisample = orig


def has_color(mesh) -> bool:
    """True when the mesh carries a texture image (with UVs) or vertex colours pyrender can show."""
    from .colour import colour_kind

    return colour_kind(mesh) is not None


MAX_RENDER_TEXTURE = 4096
_c = np.arange(256) / 255.0
# sRGB encoding as a 256-entry table (uint8 -> uint8): enc(c) = 12.92 c or 1.055 c^(1/2.4) - 0.055
_SRGB_ENCODE = np.clip(np.round(255.0 * np.where(_c <= 0.0031308, 12.92 * _c, 1.055 * _c ** (1.0 / 2.4) - 0.055)),
                       0, 255).astype(np.uint8)


def _pyrender_mesh(mesh, use_color: bool, smooth: bool):
    import pyrender
    import trimesh

    from .colour import colour_kind, split_for_rendering

    kind = colour_kind(mesh) if use_color else None
    if kind == "texture":
        # The texture itself (pyrender samples it per pixel): one vertex per (vertex, UV) pair
        # so seams are right. pyrender lights the two differently: a vertex colour c multiplies
        # the lit colour as is (out = (L c)^(1/2.2)), a texture is decoded from sRGB first
        # (out = (L' lin(c))^(1/2.2)). The texture is handed over sRGB-encoded (lin(enc(c)) = c)
        # with base factor L/L' = 0.93 (measured: uniform colours 0.2/0.5/0.8 then render
        # within 4 grey levels of the same vertex colour), so a texture is shaded the way the
        # detectors and the landmark calibration know from vertex colours; opaque (a scan's
        # MTL ``d``/``Tr`` lines are not transparency).
        # Renders are at most a few hundred pixels across the face: textures above
        # MAX_RENDER_TEXTURE px are area-averaged down before upload.
        import cv2

        from .colour import texture_image

        tm = split_for_rendering(mesh)
        img = texture_image(mesh)
        # Rows must also be a multiple of 4 bytes (OpenGL's default unpack alignment; an RGB
        # row of another width is read skewed): the width is resampled to a multiple of 4.
        h, w = img.shape[:2]
        f = min(1.0, MAX_RENDER_TEXTURE / max(h, w))
        w4, h4 = max(4, int(round(w * f / 4.0)) * 4), max(1, int(round(h * f)))
        if (w4, h4) != (w, h):
            img = cv2.resize(img, (w4, h4), interpolation=cv2.INTER_AREA)
        tex = pyrender.Texture(source=np.ascontiguousarray(_SRGB_ENCODE[img]), source_channels="RGB")
        mat = pyrender.MetallicRoughnessMaterial(baseColorFactor=[0.93, 0.93, 0.93, 1.0], baseColorTexture=tex,
                                                 metallicFactor=0.2, roughnessFactor=0.8, alphaMode="OPAQUE")
        prim = pyrender.Primitive(positions=np.asarray(tm.vertices, np.float32),
                                  normals=np.asarray(tm.vertex_normals, np.float32) if smooth else None,
                                  texcoord_0=np.asarray(tm.visual.uv, np.float32),
                                  indices=np.asarray(tm.faces, np.uint32), material=mat, mode=4)
        if not smooth:
            return pyrender.Mesh.from_trimesh(tm, smooth=False)
        return pyrender.Mesh(primitives=[prim])
    if kind == "vertex":
        # No material argument: from_trimesh drops vertex colours silently when given one.
        return pyrender.Mesh.from_trimesh(mesh, smooth=smooth)
    plain = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    # Float factors: an integer [1, 1, 1, 1] is read as 0..255.
    mat = pyrender.MetallicRoughnessMaterial(baseColorFactor=[0.8, 0.8, 0.8, 1.0], metallicFactor=0.0,
                                             roughnessFactor=1.0)
    return pyrender.Mesh.from_trimesh(plain, material=mat, smooth=smooth)


def framing_distance(radius: float, yfov: float, margin: float = 1.15) -> float:
    """Distance at which a sphere of ``radius`` fills the view (with ``margin``)."""
    return margin * radius / np.sin(yfov / 2.0)


def thumbnail(mesh, direction=(0.0, 0.0, 1.0), up=(0.0, 1.0, 0.0), size: int = 256) -> np.ndarray:
    """A quick shaded picture of a mesh seen from ``direction`` (for report thumbnails)."""
    center = mesh.bounding_box.centroid
    radius = float(np.linalg.norm(mesh.extents)) / 2.0
    with MeshRenderer(mesh, size, size) as r:
        d = np.asarray(direction, float)
        d /= np.linalg.norm(d)
        eye = center + d * framing_distance(radius, r.yfov, 1.05)
        return r.render(look_at(eye, center, up)).color
