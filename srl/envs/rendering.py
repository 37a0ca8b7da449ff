"""Headless OpenGL backend choice (EGL, then OSMesa) and cheap MuJoCo render settings."""
from __future__ import annotations

import os
import subprocess
import sys
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # mujoco may be imported only after setup_gl has chosen the backend
    import mujoco

BACKENDS = ("egl", "osmesa")
# The shared libraries PyOpenGL/MuJoCo load for each backend; the probe opens the same ones.
LIBRARIES = {"egl": "libEGL.so.1", "osmesa": "libOSMesa.so.8"}
PACKAGES = {"egl": "libegl1 libgl1-mesa-dri", "osmesa": "libosmesa6"}
PROBE_TIMEOUT_S = 20.0
WINDOWED = ("glfw", "glx")  # mujoco's on-screen backends: they need a display
_WORKS: set[str] = set()  # backends probed in this process (each env's setup_gl would probe again)

# Creates a real context through ctypes only: ~0.1 s, no mujoco or PyOpenGL import.
_PROBE = r"""
import ctypes, sys
backend, path = sys.argv[1], sys.argv[2]
lib = ctypes.CDLL(path)
vp = ctypes.c_void_p
if backend == "egl":
    lib.eglGetProcAddress.restype = vp
    lib.eglGetProcAddress.argtypes = [ctypes.c_char_p]
    def proc(name, restype, *argtypes):
        addr = lib.eglGetProcAddress(name)
        if not addr:
            sys.exit(f"{name.decode()} is missing (no EGL device platform)")
        return ctypes.CFUNCTYPE(restype, *argtypes)(addr)
    query = proc(b"eglQueryDevicesEXT", ctypes.c_uint, ctypes.c_int, ctypes.POINTER(vp), ctypes.POINTER(ctypes.c_int))
    get_display = proc(b"eglGetPlatformDisplayEXT", vp, ctypes.c_uint, vp, vp)
    devices, count = (vp * 8)(), ctypes.c_int()
    if not query(8, devices, ctypes.byref(count)) or count.value == 0:
        sys.exit(f"eglQueryDevicesEXT found no device (error 0x{lib.eglGetError():x})")
    for fn, restype in (("eglInitialize", ctypes.c_uint), ("eglChooseConfig", ctypes.c_uint),
                        ("eglCreateContext", vp), ("eglMakeCurrent", ctypes.c_uint)):
        getattr(lib, fn).restype = restype
    for device in devices[:count.value]:
        display = vp(get_display(0x313F, device, None))  # EGL_PLATFORM_DEVICE_EXT
        if not display.value or not lib.eglInitialize(display, None, None):
            continue
        # EGL_SURFACE_TYPE = EGL_PBUFFER_BIT, EGL_RENDERABLE_TYPE = EGL_OPENGL_BIT, as mujoco.egl asks
        attrs = (ctypes.c_int * 5)(0x3033, 0x0001, 0x3040, 0x0008, 0x3038)
        config, n = vp(), ctypes.c_int()
        lib.eglBindAPI(0x30A2)  # EGL_OPENGL_API
        if lib.eglChooseConfig(display, attrs, ctypes.byref(config), 1, ctypes.byref(n)) and n.value:
            context = vp(lib.eglCreateContext(display, config, None, None))
            if context.value and lib.eglMakeCurrent(display, None, None, context):
                sys.exit(0)
    sys.exit(f"no EGL device gave a current OpenGL context (error 0x{lib.eglGetError():x})")
lib.OSMesaCreateContextExt.restype = vp
lib.OSMesaCreateContextExt.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.c_int, vp]
lib.OSMesaMakeCurrent.argtypes = [vp, vp, ctypes.c_int, ctypes.c_int, ctypes.c_int]
context = lib.OSMesaCreateContextExt(0x1908, 24, 8, 0, None)  # OSMESA_RGBA
buffer = (ctypes.c_ubyte * (8 * 8 * 4))()
if not context or not lib.OSMesaMakeCurrent(context, buffer, 0x1401, 8, 8):  # GL_UNSIGNED_BYTE
    sys.exit("OSMesaCreateContextExt/OSMesaMakeCurrent failed")
"""


class RenderBackendError(RuntimeError):
    """No headless OpenGL backend could create a context."""


def probe(backend: str) -> str | None:
    """Try to create a tiny `backend` context in a subprocess; None on success, else the error text."""
    try:
        out = subprocess.run([sys.executable, "-I", "-S", "-c", _PROBE, backend, LIBRARIES[backend]],
                             capture_output=True, text=True, timeout=PROBE_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        return f"the probe hung for {PROBE_TIMEOUT_S:.0f} s"
    if out.returncode == 0:
        return None
    lines = (out.stderr.strip() or f"exit status {out.returncode}").splitlines()
    return lines[-1]


def _set(backend: str) -> str:
    os.environ["MUJOCO_GL"] = backend
    os.environ["PYOPENGL_PLATFORM"] = backend
    return backend


def setup_gl(backend: str = "auto", key: str = "render.backend") -> str:
    """Choose MUJOCO_GL (and PYOPENGL_PLATFORM to match) before mujoco is imported; returns the backend. `key`: the
    setting that gave `backend`, as errors name it (eval.py's is `backend`)."""
    given = os.environ.get("MUJOCO_GL")
    if given:  # the user's (or an earlier call's) choice wins, if mujoco knows it
        chosen = given.lower()  # as mujoco reads it
        if chosen not in (*BACKENDS, *WINDOWED):
            raise RenderBackendError(f"MUJOCO_GL={given} is not a backend mujoco knows (egl, osmesa, glfw, glx). "
                                     f"Unset it to let srl choose (EGL, then OSMesa), or set MUJOCO_GL=egl or osmesa.")
        if backend not in ("auto", chosen):
            raise RenderBackendError(f"{key}={backend} asks for {backend}, but MUJOCO_GL={given} is set and mujoco "
                                     f"obeys it. Unset MUJOCO_GL, or use {key}=auto or {chosen}.")
        if chosen in WINDOWED and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            raise RenderBackendError(f"MUJOCO_GL={given} renders through a window and needs a display, but neither "
                                     "DISPLAY nor WAYLAND_DISPLAY is set. On a headless machine set MUJOCO_GL=egl "
                                     "or osmesa, or unset it to let srl choose.")
        if chosen in WINDOWED:
            os.environ.setdefault("PYOPENGL_PLATFORM", chosen)
            return chosen
        if chosen not in _WORKS and (error := probe(chosen)) is not None:
            raise RenderBackendError(f"MUJOCO_GL={given} is set, but {chosen} cannot create a context here "
                                     f"({LIBRARIES[chosen]}: {error}). Install it (apt-get install "
                                     f"{PACKAGES[chosen]}), or unset MUJOCO_GL to let srl choose (EGL, then OSMesa).")
        _WORKS.add(chosen)
        # mujoco refuses a PYOPENGL_PLATFORM other than its backend (a stale one from another tool, say).
        return _set(chosen)
    if "mujoco" in sys.modules:
        raise RenderBackendError("setup_gl() must run before mujoco is imported: mujoco reads MUJOCO_GL at import.")
    tried = BACKENDS if backend == "auto" else (backend,)
    errors = {}
    for name in tried:
        error = probe(name)
        if error is None:
            _WORKS.add(name)
            return _set(name)
        errors[name] = error
    report = "\n".join(f"  {name} ({LIBRARIES[name]}): {err}" for name, err in errors.items())
    fixes = "\n".join(f"  {name}: apt-get install {PACKAGES[name]}   then run with MUJOCO_GL={name}" for name in tried)
    raise RenderBackendError(
        f"no headless OpenGL backend works; tried {', '.join(tried)}:\n{report}\n"
        f"Install the Debian packages that provide one:\n{fixes}")


def camera_id(model: mujoco.MjModel, camera: str, task: str, ids: bool = True) -> int:
    """The id of `camera`, the name of one of model's cameras or (ids) its id; a ValueError naming them otherwise
    (MuJoCo would render an unknown name silently from its free camera)."""
    import mujoco

    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) or str(i) for i in range(model.ncam)]
    if camera in names:
        return names.index(camera)
    if ids and camera.isdigit() and int(camera) < model.ncam:
        return int(camera)
    if not names:
        raise ValueError(f"task.camera={camera}: the model of {task} has no camera (it renders from its free "
                         f"camera); leave task.camera empty.")
    by_id = f" (by name or by id, 0 to {model.ncam - 1})" if ids else " (by name)"
    raise ValueError(f"task.camera={camera} is not a camera of {task}: use one of {', '.join(names)}{by_id}.")


def make_fast(model: mujoco.MjModel) -> None:
    """Drop multisampling; must run before the model's GL context is made (MSAA is fixed then)."""
    model.vis.quality.offsamples = 0


def fast_scene(scene: mujoco.MjvScene) -> None:
    """Turn off shadows and reflections (with make_fast: ~9x the frames/s on Mesa), a small change to the picture."""
    import mujoco

    scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
    scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
