"""Offscreen OpenGL rendering of meshes given in an OpenCV camera frame.

Two layers share one pyrender scene:

* :class:`SceneRenderer` draws any :class:`SurfaceMesh` (solid, per-vertex coloured or textured)
  through a pinhole :class:`~anonymizer.core.records.Camera`, with static scenery kept on the GPU
  across frames. The demo synthesiser uses it for its textured room.
* :class:`MeshRenderer` is what the render stage uses: solid-coloured body meshes over a constant
  background and nothing else.

Geometry is given in the OpenCV camera frame (x right, y down, z forward, metres); pyrender looks
down -z with y up, so points are turned 180 degrees about x (y and z negated) and the GL camera
sits at the identity. The principal point is shifted by half a pixel because GL addresses pixel
edges where OpenCV addresses pixel centres: a point projecting to (u, v) lands in pixel
(round(u), round(v)).

OpenGL picks its platform once per process, when it is first imported, from
``$PYOPENGL_PLATFORM``; :func:`select_backend` sets that variable and must run first, which the
renderers do before they import pyrender.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import math
import os
import sys
from dataclasses import dataclass
from typing import Literal, Sequence

import numpy as np

from anonymizer.core.errors import AnonymizerError
from anonymizer.core.records import Camera
from anonymizer.render.config import RenderConfig

logger = logging.getLogger(__name__)

PLATFORM_ENV = "PYOPENGL_PLATFORM"
BACKENDS: tuple[str, ...] = ("egl", "osmesa")
_PLATFORM_CLASSES = {"EGLPlatform": "egl", "OSMesaPlatform": "osmesa"}
_EGL_PLATFORM_DEVICE_EXT = 0x313F

Z_NEAR_M = 0.05
Z_FAR_M = 200.0

# OpenCV camera frame -> OpenGL camera frame: 180 degrees about x.
_CV_TO_GL = np.array([1.0, -1.0, -1.0], dtype=np.float32)


class RenderBackendError(AnonymizerError):
    """No usable offscreen OpenGL platform, or OpenGL already runs on another one."""


def _loaded_backend() -> str | None:
    """Backend OpenGL already runs on in this process ('egl', 'osmesa', other class name), or None."""
    module = sys.modules.get("OpenGL.platform")
    platform = getattr(module, "PLATFORM", None) if module is not None else None
    if platform is None:
        return None
    name = type(platform).__name__
    return _PLATFORM_CLASSES.get(name, name)


def _egl_usable() -> bool:
    """Whether an EGL device display initialises, probed with ctypes so OpenGL stays unimported."""
    name = ctypes.util.find_library("EGL")
    if name is None:
        return False
    try:
        lib = ctypes.CDLL(name)
        get_proc = lib.eglGetProcAddress
        get_proc.restype = ctypes.c_void_p
        get_proc.argtypes = [ctypes.c_char_p]
        query_ptr = get_proc(b"eglQueryDevicesEXT")
        display_ptr = get_proc(b"eglGetPlatformDisplayEXT")
        if not query_ptr or not display_ptr:
            return False
        query_devices = ctypes.CFUNCTYPE(
            ctypes.c_uint, ctypes.c_int, ctypes.POINTER(ctypes.c_void_p), ctypes.POINTER(ctypes.c_int)
        )(query_ptr)
        count = ctypes.c_int(0)
        if not query_devices(0, None, ctypes.byref(count)) or count.value == 0:
            return False
        devices = (ctypes.c_void_p * count.value)()
        query_devices(count.value, devices, ctypes.byref(count))
        index = int(os.environ.get("EGL_DEVICE_ID", "0"))
        if not 0 <= index < count.value:
            return False
        get_display = ctypes.CFUNCTYPE(
            ctypes.c_void_p, ctypes.c_uint, ctypes.c_void_p, ctypes.POINTER(ctypes.c_int)
        )(display_ptr)
        display = get_display(_EGL_PLATFORM_DEVICE_EXT, devices[index], None)
        if not display:
            return False
        lib.eglInitialize.restype = ctypes.c_uint
        lib.eglInitialize.argtypes = [ctypes.c_void_p, ctypes.POINTER(ctypes.c_int), ctypes.POINTER(ctypes.c_int)]
        major, minor = ctypes.c_int(0), ctypes.c_int(0)
        return bool(lib.eglInitialize(display, ctypes.byref(major), ctypes.byref(minor)))
    except (OSError, AttributeError, ValueError):
        return False


def _osmesa_usable() -> bool:
    name = ctypes.util.find_library("OSMesa")
    if name is None:
        return False
    try:
        ctypes.CDLL(name)
    except OSError:
        return False
    return True


def select_backend(preference: Literal["auto", "egl", "osmesa"] = "auto") -> str:
    """Choose the offscreen OpenGL platform and set ``$PYOPENGL_PLATFORM`` accordingly.

    ``auto`` keeps the platform OpenGL already runs on, else an existing ``$PYOPENGL_PLATFORM``,
    else EGL when an EGL device initialises, else OSMesa.

    Returns:
        ``"egl"`` or ``"osmesa"``.
    Raises:
        RenderBackendError: OpenGL was already imported on another platform (it cannot switch
            within a process), the variable names an unsupported platform, or none is usable.
    """
    loaded = _loaded_backend()
    current = os.environ.get(PLATFORM_ENV)
    if preference == "auto":
        if loaded is not None:
            choice = loaded
        elif current:
            choice = current
        elif _egl_usable():
            choice = "egl"
        elif _osmesa_usable():
            choice = "osmesa"
        else:
            raise RenderBackendError(
                "no offscreen OpenGL platform: neither an EGL device nor libOSMesa is available "
                "(install Mesa's libegl1 or libosmesa6)"
            )
        if choice not in BACKENDS:
            raise RenderBackendError(
                f"OpenGL platform {choice!r} cannot render offscreen; "
                f"set ${PLATFORM_ENV} to one of {', '.join(BACKENDS)} before OpenGL is imported"
            )
    else:
        if loaded is not None and loaded != preference:
            raise RenderBackendError(
                f"OpenGL is already running on {loaded!r} in this process and cannot switch to "
                f"{preference!r}; use backend 'auto' or start a new process"
            )
        if current and current != preference and loaded is None:
            logger.info("overriding $%s=%s with %s", PLATFORM_ENV, current, preference)
        choice = preference
    os.environ[PLATFORM_ENV] = choice
    return choice


def opencv_to_opengl(points: np.ndarray) -> np.ndarray:
    """(N, 3) points or directions in the OpenCV camera frame -> (N, 3) float32 OpenGL frame."""
    return np.ascontiguousarray(np.asarray(points, dtype=np.float32) * _CV_TO_GL)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals.

    Args:
        vertices: (V, 3) positions.
        faces: (F, 3) vertex indices, counter-clockwise seen from outside.
    Returns:
        (V, 3) float32 unit normals (zero for unused vertices).
    """
    verts = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    corners = verts[faces]  # (F, 3, 3)
    face_normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])  # (F, 3)
    n_verts = verts.shape[0]
    # bincount is several times faster than np.add.at for scattering into vertices.
    normals = np.stack(
        [
            sum(np.bincount(faces[:, k], weights=face_normals[:, axis], minlength=n_verts) for k in range(3))
            for axis in range(3)
        ],
        axis=1,
    )
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return (normals / np.where(length > 0, length, 1.0)).astype(np.float32)


def srgb_to_linear(rgb: np.ndarray | Sequence[float]) -> np.ndarray:
    """Display (sRGB) colours in [0, 1] -> linear values, the space pyrender shades in."""
    c = np.clip(np.asarray(rgb, dtype=np.float64), 0.0, 1.0)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)


@dataclass(frozen=True)
class SurfaceMesh:
    """A triangle mesh to draw, in the OpenCV camera frame.

    Give exactly one of ``rgb`` (one display colour), ``vertex_rgb`` ((V, 3) display colours) or
    ``uv`` with ``texture`` ((V, 2) texture coordinates, v up, repeating; (h, w, 3) uint8 sRGB).

    Attributes:
        vertices: (V, 3) metres.
        faces: (F, 3) vertex indices, counter-clockwise seen from the lit side.
    """

    vertices: np.ndarray
    faces: np.ndarray
    rgb: tuple[float, float, float] | None = None
    vertex_rgb: np.ndarray | None = None
    uv: np.ndarray | None = None
    texture: np.ndarray | None = None

    def __post_init__(self) -> None:
        given = [self.rgb is not None, self.vertex_rgb is not None, self.uv is not None or self.texture is not None]
        if sum(given) != 1:
            raise ValueError("give exactly one of rgb, vertex_rgb or uv+texture")
        if (self.uv is None) != (self.texture is None):
            raise ValueError("uv and texture go together")


@dataclass(frozen=True)
class SceneLight:
    """A directional light.

    Attributes:
        direction: (3,) direction the light travels, OpenCV camera frame (``(0, 0, 1)`` shines
            from the camera into the scene).
        strength: share of a surface's colour this light adds where it hits the surface head on.
    """

    direction: tuple[float, float, float]
    strength: float


@dataclass(frozen=True)
class RenderedFrame:
    """One rendered frame.

    Attributes:
        color: (H, W, 3) uint8 RGB.
        depth: (H, W) float32 z of the nearest surface in metres, 0 where nothing was drawn.
    """

    color: np.ndarray
    depth: np.ndarray


def _light_pose(direction_cv: Sequence[float]) -> np.ndarray:
    """(4, 4) pose whose -z axis points along ``direction_cv`` (given in the OpenCV frame)."""
    d = opencv_to_opengl(np.asarray(direction_cv, dtype=np.float64)[None])[0].astype(np.float64)
    d /= np.linalg.norm(d)
    z = -d
    helper = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2] = x, np.cross(z, x), z
    return pose


def _release(offscreen) -> None:
    """Free one pyrender ``OffscreenRenderer`` without breaking the others alive in the process.

    pyrender's EGL platform calls ``eglTerminate`` when a renderer is deleted, and an EGL device
    display is shared by every context of the process, so deleting one renderer would kill the
    contexts of all others. Here only this renderer's GL objects and context are destroyed and
    the display stays initialised. (This reaches into pyrender2 0.2.2, which the project pins.)
    """
    platform = offscreen._platform
    if platform is None:
        return
    if type(platform).__name__ != "EGLPlatform":
        offscreen.delete()
        return
    from OpenGL.EGL import EGL_NO_CONTEXT, EGL_NO_SURFACE, eglDestroyContext, eglMakeCurrent

    platform.make_current()
    offscreen._renderer.delete()
    eglMakeCurrent(platform._egl_display, EGL_NO_SURFACE, EGL_NO_SURFACE, EGL_NO_CONTEXT)
    eglDestroyContext(platform._egl_display, platform._egl_context)
    platform._egl_context = platform._egl_display = None
    # pyrender's __del__ then finds nothing to delete.
    offscreen._renderer = offscreen._platform = None


class SceneRenderer:
    """One offscreen GL context and pyrender scene seen through a pinhole camera.

    Static meshes (:meth:`add_static`) stay in the scene and on the GPU; the meshes passed to
    :meth:`render` replace those of the previous frame. Shading is pyrender's metallic-roughness
    model with a fully rough, non-metallic material, directional lights and ambient light.

    Args:
        camera: intrinsics and image size; the camera sits at the origin of the OpenCV frame.
        backend: see :func:`select_backend`.
        background_rgb: display colour of pixels no mesh covers.
        ambient: share of a surface's colour lit by ambient light.
        lights: directional lights; by default one from the camera adding ``1 - ambient``.
    """

    def __init__(
        self,
        camera: Camera,
        *,
        backend: Literal["auto", "egl", "osmesa"] = "auto",
        background_rgb: tuple[float, float, float] = (0.92, 0.92, 0.92),
        ambient: float = 0.35,
        lights: Sequence[SceneLight] | None = None,
    ):
        self.backend = select_backend(backend)
        import pyrender  # only now: OpenGL reads $PYOPENGL_PLATFORM on first import

        self._pyrender = pyrender
        self.camera = camera
        # The clear colour is written to the framebuffer as is, without gamma.
        self._scene = pyrender.Scene(bg_color=[*background_rgb, 1.0], ambient_light=np.full(3, ambient))
        gl_camera = pyrender.IntrinsicsCamera(
            fx=camera.fx, fy=camera.fy, cx=camera.cx + 0.5, cy=camera.cy + 0.5, znear=Z_NEAR_M, zfar=Z_FAR_M
        )
        self._scene.add(gl_camera, pose=np.eye(4))
        if lights is None:
            lights = (SceneLight((0.0, 0.0, 1.0), 1.0 - ambient),)
        for light in lights:
            # pyrender's diffuse term is albedo / pi * intensity * cos(angle).
            gl_light = pyrender.DirectionalLight(color=np.ones(3), intensity=math.pi * light.strength)
            self._scene.add(gl_light, pose=_light_pose(light.direction))
        self._dynamic: list = []
        try:
            self._renderer = pyrender.OffscreenRenderer(camera.width, camera.height)
        except Exception as exc:  # pyrender raises bare GL/EGL errors
            raise RenderBackendError(f"cannot open an offscreen {self.backend} context: {exc}") from exc
        logger.debug("offscreen %s renderer %dx%d ready", self.backend, camera.width, camera.height)

    def _to_pyrender(self, mesh: SurfaceMesh):
        pyrender = self._pyrender
        positions = opencv_to_opengl(mesh.vertices)
        faces = np.ascontiguousarray(mesh.faces, dtype=np.uint32)
        base = np.ones(4, dtype=np.float32)
        vertex_colours = texcoords = texture = None
        if mesh.rgb is not None:
            base[:3] = srgb_to_linear(mesh.rgb)
        elif mesh.vertex_rgb is not None:
            vertex_colours = srgb_to_linear(mesh.vertex_rgb)
        else:
            texcoords = np.ascontiguousarray(mesh.uv, dtype=np.float32)
            texture = pyrender.Texture(source=np.ascontiguousarray(mesh.texture, dtype=np.uint8), source_channels="RGB")
        material = pyrender.MetallicRoughnessMaterial(
            baseColorFactor=base, metallicFactor=0.0, roughnessFactor=1.0, baseColorTexture=texture
        )
        primitive = pyrender.Primitive(
            positions=positions,
            normals=vertex_normals(positions, faces),
            indices=faces,
            color_0=vertex_colours,
            texcoord_0=texcoords,
            material=material,
        )
        return pyrender.Mesh([primitive])

    def add_static(self, mesh: SurfaceMesh) -> None:
        """Add scenery drawn in every later frame."""
        self._scene.add(self._to_pyrender(mesh))

    def _set_dynamic(self, meshes: Sequence[SurfaceMesh]) -> None:
        for node in self._dynamic:
            self._scene.remove_node(node)
        self._dynamic = [self._scene.add(self._to_pyrender(mesh)) for mesh in meshes]

    def render(self, meshes: Sequence[SurfaceMesh] = ()) -> RenderedFrame:
        """Draw the static scenery and ``meshes``; the next call replaces ``meshes``."""
        self._set_dynamic(meshes)
        color, depth = self._renderer.render(self._scene)
        # Copies: pyrender returns flipped views of its read-only buffer, which ascontiguousarray
        # leaves as they are when the frame is one row high (a 1x1 video).
        return RenderedFrame(color=np.array(color), depth=np.array(depth))

    def render_coverage(self, meshes: Sequence[SurfaceMesh] = ()) -> tuple[np.ndarray, np.ndarray]:
        """Like :meth:`render`, for a caller that needs no depth in metres.

        Returns:
            (H, W, 3) uint8 RGB (a read-only view) and (H, W) bool, True where nothing was drawn:
            the pixels :meth:`render` gives depth 0. pyrender turns the whole depth buffer into
            metres with several full-frame numpy passes; here the raw buffer is only compared
            with the far plane (1.0), which is where pyrender writes 0.
        """
        self._set_dynamic(meshes)
        inner = self._renderer._renderer
        # With framebuffers (EGL) pyrender reads both buffers in _read_main_framebuffer; OSMesa
        # draws into its own buffer, which pyrender reads with read_depth_buf.
        name = "_read_main_framebuffer" if self._renderer._platform.supports_framebuffers() else "read_depth_buf"
        setattr(inner, name, self._read_colour_and_coverage if name == "_read_main_framebuffer" else self._read_coverage)
        try:
            color, uncovered = self._renderer.render(self._scene)
        finally:
            delattr(inner, name)  # back to pyrender's own method
        return color, uncovered

    def _read_coverage(self) -> np.ndarray:
        """pyrender's ``Renderer.read_depth_buf`` (pyrender2 0.2.2) without converting depth:
        (H, W) bool, True at the far plane (where pyrender writes depth 0)."""
        from OpenGL import GL

        inner = self._renderer._renderer
        width, height = inner.viewport_width, inner.viewport_height
        GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, 0)
        GL.glReadBuffer(GL.GL_FRONT)
        depth = np.frombuffer(GL.glReadPixels(0, 0, width, height, GL.GL_DEPTH_COMPONENT, GL.GL_FLOAT), dtype=np.float32)
        return depth.reshape(height, width)[::-1] == 1.0

    def _read_colour_and_coverage(self, scene, flags) -> tuple[np.ndarray, np.ndarray]:
        """pyrender's ``Renderer._read_main_framebuffer`` (pyrender2 0.2.2) without converting depth."""
        from OpenGL import GL

        inner = self._renderer._renderer
        width, height = inner._main_fb_dims
        GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, inner._main_fb_ms)
        GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, inner._main_fb)
        GL.glBlitFramebuffer(0, 0, width, height, 0, 0, width, height, GL.GL_COLOR_BUFFER_BIT, GL.GL_LINEAR)
        GL.glBlitFramebuffer(0, 0, width, height, 0, 0, width, height, GL.GL_DEPTH_BUFFER_BIT, GL.GL_NEAREST)
        GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, inner._main_fb)
        depth = np.frombuffer(GL.glReadPixels(0, 0, width, height, GL.GL_DEPTH_COMPONENT, GL.GL_FLOAT), dtype=np.float32)
        color = np.frombuffer(GL.glReadPixels(0, 0, width, height, GL.GL_RGB, GL.GL_UNSIGNED_BYTE), dtype=np.uint8)
        uncovered = depth.reshape(height, width)[::-1] == 1.0
        return color.reshape(height, width, 3)[::-1], uncovered

    def close(self) -> None:
        """Free the GL context (idempotent)."""
        renderer, self._renderer = getattr(self, "_renderer", None), None
        if renderer is not None:
            _release(renderer)

    def __enter__(self) -> "SceneRenderer":
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()


MeshSpec = tuple[np.ndarray, np.ndarray, tuple[float, float, float]]


class MeshRenderer:
    """Solid-coloured meshes over a constant background: the only thing a mesh video shows.

    One GL context serves every frame. Pixels no mesh covers are set to exactly
    :attr:`background_rgb8`, whatever the GL driver rounds the clear colour to.

    Args:
        camera: intrinsics and image size, OpenCV convention.
        config: backend, background, ambient share, key light (a fill from the camera adds 0.25).
    """

    def __init__(self, camera: Camera, config: RenderConfig | None = None):
        config = config or RenderConfig()
        self.config = config
        self.background_rgb8 = np.round(np.asarray(config.background_rgb) * 255.0).astype(np.uint8)  # (3,)
        self._scene = SceneRenderer(
            camera,
            backend=config.backend,
            background_rgb=config.background_rgb,
            ambient=config.ambient,
            lights=(SceneLight(config.key_light_direction, config.key_light), SceneLight((0.0, 0.0, 1.0), 0.25)),
        )

    @property
    def backend(self) -> str:
        return self._scene.backend

    def render(self, meshes: Sequence[MeshSpec]) -> np.ndarray:
        """Draw one frame.

        Args:
            meshes: (vertices (V, 3) metres in the OpenCV camera frame, faces (F, 3),
                display rgb in [0, 1], either (3,) for the whole mesh or (V, 3) per vertex) per
                mesh; may be empty.
        Returns:
            (H, W, 3) uint8 RGB at the camera's width and height.
        """
        surfaces = []
        for verts, faces, rgb in meshes:
            colour = np.asarray(rgb, dtype=np.float32)
            if colour.ndim == 2:
                surfaces.append(SurfaceMesh(verts, faces, vertex_rgb=colour))
            else:
                surfaces.append(SurfaceMesh(verts, faces, rgb=tuple(float(c) for c in colour)))
        color, uncovered = self._scene.render_coverage(surfaces)
        # One masked copy per channel: a boolean-mask assignment of a (3,) colour into a 720p
        # frame (``color[uncovered] = rgb``) took longer than the drawing (measured 145 ms
        # against 10 ms for this, same pixels).
        color = np.array(color)  # a writable copy, whatever the view (one row high: already contiguous)
        for channel in range(3):
            np.copyto(color[..., channel], self.background_rgb8[channel], where=uncovered)
        return color

    def close(self) -> None:
        self._scene.close()

    def __enter__(self) -> "MeshRenderer":
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()
