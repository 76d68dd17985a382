"""Choose the headless OpenGL platform, in exactly one place.

``PYOPENGL_PLATFORM`` must be set before anything imports ``OpenGL``; :func:`ensure_platform` does that
and every module that touches pyrender calls it first. Order of preference:

1. ``COVPR_GL_PLATFORM`` (``egl`` or ``osmesa``) or an already-set ``PYOPENGL_PLATFORM``: used as given.
2. EGL, when ``libEGL`` loads and its default display initialises (Mesa's llvmpipe on a CPU machine,
   the vendor driver on a GPU machine).
3. OSMesa, when ``libOSMesa`` loads.
4. Otherwise :class:`GLUnavailableError` naming the Debian packages to install.

The probe uses ctypes only, so choosing never imports OpenGL. A GL context belongs to the thread and
process that made it: use one :class:`~covpr_sim.render.renderer.Renderer` per worker process (spawn).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

PLATFORMS = ("egl", "osmesa")
INSTALL_HINT = (
    "install the headless GL libraries: apt-get install -y libegl1 libegl-mesa0 libgl1-mesa-dri "
    "(EGL) or libosmesa6 (OSMesa fallback)"
)


class GLUnavailableError(RuntimeError):
    """No headless OpenGL platform could be found or started."""


def _load(names: tuple[str, ...]) -> ctypes.CDLL | None:
    for name in names:
        path = ctypes.util.find_library(name) or None
        for candidate in filter(None, (path, f"lib{name}.so.1", f"lib{name}.so.8", f"lib{name}.so")):
            try:
                return ctypes.CDLL(candidate)
            except OSError:
                continue
    return None


def _egl_works() -> bool:
    """Initialise an EGL display the way pyrender does (device platform), else the default display."""
    lib = _load(("EGL",))
    if lib is None:
        return False
    try:
        vp, i32 = ctypes.c_void_p, ctypes.c_int
        lib.eglGetProcAddress.restype = vp
        lib.eglGetProcAddress.argtypes = [ctypes.c_char_p]
        lib.eglGetDisplay.restype = vp
        lib.eglGetDisplay.argtypes = [vp]
        lib.eglInitialize.argtypes = [vp, ctypes.POINTER(i32), ctypes.POINTER(i32)]
        lib.eglTerminate.argtypes = [vp]
        displays = []
        query = lib.eglGetProcAddress(b"eglQueryDevicesEXT")
        get_platform_display = lib.eglGetProcAddress(b"eglGetPlatformDisplayEXT")
        if query and get_platform_display:
            query_fn = ctypes.CFUNCTYPE(i32, i32, ctypes.POINTER(vp), ctypes.POINTER(i32))(query)
            display_fn = ctypes.CFUNCTYPE(vp, i32, vp, ctypes.POINTER(i32))(get_platform_display)
            devices = (vp * 8)()
            n = i32()
            if query_fn(8, devices, ctypes.byref(n)) and n.value > 0:
                displays.append(display_fn(0x313F, devices[0], None))  # EGL_PLATFORM_DEVICE_EXT
        displays.append(lib.eglGetDisplay(None))
        for display in displays:
            major, minor = i32(), i32()
            if display and lib.eglInitialize(display, ctypes.byref(major), ctypes.byref(minor)):
                lib.eglTerminate(display)
                return True
        return False
    except (AttributeError, OSError):
        return False


def _osmesa_works() -> bool:
    return _load(("OSMesa",)) is not None


def choose_platform() -> str:
    """Return ``"egl"`` or ``"osmesa"`` without importing OpenGL; raise GLUnavailableError otherwise."""
    forced = os.environ.get("COVPR_GL_PLATFORM") or os.environ.get("PYOPENGL_PLATFORM")
    if forced:
        forced = forced.lower()
        if forced not in PLATFORMS:
            raise GLUnavailableError(
                f"COVPR_GL_PLATFORM/PYOPENGL_PLATFORM={forced!r} is not supported; allowed: {', '.join(PLATFORMS)}"
            )
        return forced
    if _egl_works():
        return "egl"
    if _osmesa_works():
        return "osmesa"
    raise GLUnavailableError(f"no headless OpenGL found (neither EGL nor OSMesa); {INSTALL_HINT}")


def ensure_platform() -> str:
    """Set ``PYOPENGL_PLATFORM`` once per process, before OpenGL is imported; return the platform."""
    current = os.environ.get("PYOPENGL_PLATFORM")
    if current and "OpenGL" in sys.modules:
        return current
    if "OpenGL" in sys.modules and not current:
        raise GLUnavailableError("OpenGL was imported before covpr_sim chose a platform; import covpr_sim.render first")
    platform = choose_platform()
    os.environ["PYOPENGL_PLATFORM"] = platform
    return platform
