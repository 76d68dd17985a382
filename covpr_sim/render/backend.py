"""Choose the headless OpenGL platform, in exactly one place.

``PYOPENGL_PLATFORM`` must be set before anything imports ``OpenGL``; :func:`ensure_platform` does that
and every module that touches pyrender calls it first. Order of preference:

1. ``COVPR_GL_PLATFORM`` (``egl`` or ``osmesa``) or an already-set ``PYOPENGL_PLATFORM``: used as given.
2. EGL, when ``libEGL`` loads and its default display initialises (Mesa's llvmpipe on a CPU machine,
   the vendor driver on a GPU machine).
3. OSMesa, when ``libOSMesa`` loads.
4. Otherwise :class:`GLUnavailableError` naming the Debian packages to install.

With EGL, the device is chosen too (:func:`select_egl_device`): on a GPU machine the NVIDIA device
(``EGL_NV_device_cuda``) whose CUDA ordinal is ``COVPR_CUDA_DEVICE`` (default 0), else the first NVIDIA
one, else the first hardware device, else Mesa's software device (llvmpipe); an ``EGL_DEVICE_ID`` already
set is respected. The choice is passed to pyrender through ``EGL_DEVICE_ID`` and described by
:func:`gl_device_description` (printed by the benchmarks).

Mesa's llvmpipe (CPU rendering) gets ``LP_NUM_THREADS=0`` unless it is set already: it rasterises in the
calling thread, so a process uses one core and the generator's worker processes (one per core) do not
compete with rasteriser threads. It is not measurably faster: in paired runs of the generator
(``benchmarks/generate_throughput.py --env "LP_NUM_THREADS=0;LP_NUM_THREADS=2"``,
docs/results/speed/generate_env_lp_*.json) two rasteriser threads gave 0.98 [0.90, 1.07] (1 worker) and
1.05 [0.99, 1.14] (2 workers) of the rate without. An earlier unpaired 42 s against 57 s was the shared
machine's noise. Pixels do not depend on it (tested).

The probe uses ctypes only, so choosing never imports OpenGL. A GL context belongs to the thread and
process that made it: use one :class:`~covpr_sim.render.renderer.Renderer` per worker process (spawn).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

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


EGL_EXTENSIONS = 0x3055
EGL_DRM_DEVICE_FILE_EXT = 0x3233
EGL_CUDA_DEVICE_NV = 0x323A


@dataclass(frozen=True)
class EGLDeviceInfo:
    """One EGL device as ``eglQueryDevicesEXT`` lists it: ``index`` (what ``EGL_DEVICE_ID`` selects),
    its extension names, the CUDA ordinal for an NVIDIA device (else None) and its DRM file (or None)."""

    index: int
    extensions: tuple[str, ...] = ()
    cuda_device: int | None = None
    drm_file: str | None = None

    @property
    def is_nvidia(self) -> bool:
        return "EGL_NV_device_cuda" in self.extensions

    @property
    def is_software(self) -> bool:
        return "EGL_MESA_device_software" in self.extensions

    def describe(self) -> str:
        kind = (f"NVIDIA GPU (CUDA device {self.cuda_device})" if self.is_nvidia else
                "Mesa software rasteriser (llvmpipe, CPU)" if self.is_software else
                f"hardware device {self.drm_file or '?'}")
        return f"EGL device {self.index}: {kind}"


def select_egl_device(devices: Sequence[EGLDeviceInfo], env: Mapping[str, str]) -> EGLDeviceInfo | None:
    """The device to render on (see the module docstring), or None to leave pyrender's default.

    Pure: ``devices`` as probed, ``env`` the environment (``EGL_DEVICE_ID``, ``COVPR_CUDA_DEVICE``).
    """
    if not devices:
        return None
    if env.get("EGL_DEVICE_ID"):
        want = int(env["EGL_DEVICE_ID"])
        return next((d for d in devices if d.index == want), None)
    nvidia = [d for d in devices if d.is_nvidia]
    if nvidia:
        cuda = int(env.get("COVPR_CUDA_DEVICE", "0") or 0)
        return next((d for d in nvidia if d.cuda_device == cuda), nvidia[0])
    hardware = [d for d in devices if not d.is_software]
    return hardware[0] if hardware else devices[0]


def probe_egl_devices() -> list[EGLDeviceInfo]:
    """Every EGL device with its extensions and CUDA ordinal (ctypes only; [] when EGL cannot list them)."""
    lib = _load(("EGL",))
    if lib is None:
        return []
    try:
        vp, i32 = ctypes.c_void_p, ctypes.c_int
        lib.eglGetProcAddress.restype = vp
        lib.eglGetProcAddress.argtypes = [ctypes.c_char_p]
        query = lib.eglGetProcAddress(b"eglQueryDevicesEXT")
        query_string = lib.eglGetProcAddress(b"eglQueryDeviceStringEXT")
        query_attrib = lib.eglGetProcAddress(b"eglQueryDeviceAttribEXT")
        if not query:
            return []
        query_fn = ctypes.CFUNCTYPE(i32, i32, ctypes.POINTER(vp), ctypes.POINTER(i32))(query)
        string_fn = ctypes.CFUNCTYPE(ctypes.c_char_p, vp, i32)(query_string) if query_string else None
        attrib_fn = ctypes.CFUNCTYPE(i32, vp, i32, ctypes.POINTER(ctypes.c_long))(query_attrib) if query_attrib else None
        n = i32()
        if not query_fn(0, None, ctypes.byref(n)) or n.value < 1:
            return []
        devices = (vp * n.value)()
        if not query_fn(n.value, devices, ctypes.byref(n)):
            return []
        out = []
        for i in range(n.value):
            ext = (string_fn(devices[i], EGL_EXTENSIONS) or b"").decode("ascii", "replace").split() if string_fn else []
            drm = string_fn(devices[i], EGL_DRM_DEVICE_FILE_EXT) if string_fn and "EGL_EXT_device_drm" in ext else None
            cuda = None
            if attrib_fn and "EGL_NV_device_cuda" in ext:
                v = ctypes.c_long()
                if attrib_fn(devices[i], EGL_CUDA_DEVICE_NV, ctypes.byref(v)):
                    cuda = int(v.value)
            out.append(EGLDeviceInfo(i, tuple(ext), cuda, drm.decode("ascii", "replace") if drm else None))
        return out
    except (AttributeError, OSError, ValueError):
        return []


_CHOSEN: list[str] = []


def gl_device_description() -> str:
    """One line naming the GL platform and device this process renders with (after :func:`ensure_platform`)."""
    return _CHOSEN[0] if _CHOSEN else f"GL platform {os.environ.get('PYOPENGL_PLATFORM', 'not chosen yet')}"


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
    os.environ.setdefault("LP_NUM_THREADS", "0")  # read by Mesa when the probe below opens a display
    platform = choose_platform()
    os.environ["PYOPENGL_PLATFORM"] = platform
    line = f"GL platform {platform}"
    if platform == "egl":
        dev = select_egl_device(probe_egl_devices(), os.environ)
        if dev is not None:
            os.environ["EGL_DEVICE_ID"] = str(dev.index)
            line += f", {dev.describe()}"
    else:
        line += " (software rendering on the CPU)"
    _CHOSEN[:] = [line]
    return platform
