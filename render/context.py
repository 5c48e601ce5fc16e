"""The process-wide headless OpenGL context (moderngl on EGL), and what to say when it cannot start.

One moderngl standalone context (``backend="egl"``, OpenGL 3.3, no display) is created the first
time :func:`gl_context` is called and shared by every :class:`~jaxhand.render.Renderer` (and by
the benchmarks' bare loops). When EGL cannot start, :class:`EGLUnavailableError` says which part
of the EGL stack is missing and how to install only that part.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import glob
import math
from typing import Any

__all__ = ["EGLUnavailableError", "gl_context", "egl_help", "clear_buffer_function"]

_CONTEXT = None  # the process-wide moderngl context, created lazily
_CLEAR_BUFFER: Any = False  # False: not looked up yet; None: unavailable


class EGLUnavailableError(RuntimeError):
    """No headless OpenGL 3.3 context could be created through EGL (the message says why)."""


def _egl_vendors() -> list[str]:
    return sorted(glob.glob("/usr/share/glvnd/egl_vendor.d/*.json") + glob.glob("/etc/glvnd/egl_vendor.d/*.json"))


def _dri_drivers() -> list[str]:
    return sorted(glob.glob("/usr/lib/*/dri/*_dri.so") + glob.glob("/usr/lib/dri/*_dri.so") + glob.glob("/usr/lib64/dri/*_dri.so"))


def egl_help(err: BaseException) -> str:
    """One paragraph explaining why the EGL context failed: which part of the stack is missing
    (the EGL library, a vendor driver, a Mesa DRI driver), with the install command for that
    part only; when everything is installed, no install advice but what else to try."""
    have_lib = ctypes.util.find_library("EGL") is not None
    have_vendor = bool(_egl_vendors())
    have_dri = bool(_dri_drivers())
    debian, fedora = [], []
    if not have_lib:
        missing = "the EGL library libEGL.so.1 was not found"
        debian, fedora = ["libegl1"], ["mesa-libEGL"]
    elif not have_vendor:
        missing = "libEGL is present but no EGL vendor driver is registered (no /usr/share/glvnd/egl_vendor.d/*.json)"
        debian, fedora = ["libegl-mesa0"], ["mesa-libEGL"]
    elif not have_dri:
        missing = "EGL is present but no Mesa DRI driver was found (no */dri/*_dri.so)"
        debian, fedora = ["libgl1-mesa-dri"], ["mesa-dri-drivers"]
    else:
        missing = "the EGL library, a vendor driver and a Mesa DRI driver are all installed, yet the context could not be created"
    text = f"Could not create a headless OpenGL 3.3 context with EGL (moderngl backend='egl'): {missing}. "
    text += f"Original error: {type(err).__name__}: {err}. "
    if debian:
        if not have_lib:  # nothing of the stack is there: the whole of it
            debian, fedora = ["libegl1", "libgl1-mesa-dri", "libegl-mesa0"], ["mesa-libEGL", "mesa-dri-drivers"]
        text += (
            f"On Debian/Ubuntu: `sudo apt-get install {' '.join(debian)}` (Fedora: `dnf install {' '.join(fedora)}`; "
            "conda: `conda install -c conda-forge libegl mesalib`); on an NVIDIA machine the driver's libEGL_nvidia "
            "must be installed."
        )
    else:
        text += (
            "Check that the driver supports OpenGL 3.3 (Mesa's llvmpipe does), that a GPU device node, if any, is "
            "readable (/dev/dri), and try `EGL_PLATFORM=surfaceless` when no display is present."
        )
    return text


def gl_context():
    """The shared moderngl context, created on first use.

    **Returns:** a ``moderngl.Context`` (OpenGL >= 3.3). Make it current around GL work
    (``with ctx: ...``), which also restores whatever context was current before.

    **Raises:** :class:`EGLUnavailableError` when EGL cannot start (see :func:`egl_help`).
    """
    global _CONTEXT
    if _CONTEXT is None:
        import moderngl

        try:
            _CONTEXT = moderngl.create_standalone_context(backend="egl", require=330)
        except Exception as err:  # moderngl/glcontext raise bare Exceptions
            raise EGLUnavailableError(egl_help(err)) from err
    return _CONTEXT


def clear_buffer_function():
    """``glClearBufferfv`` of the current EGL context plus its +inf and 1.0 argument buffers,
    or None where EGL does not hand out that entry point.

    moderngl clears every colour attachment with one value; clearing the rgb and z attachments
    separately through it costs a second framebuffer pass on software rasterizers.

    **Returns:** ``(glClearBufferfv, float[4] of +inf, float[1] of 1.0)`` or None.
    """
    global _CLEAR_BUFFER
    if _CLEAR_BUFFER is False:
        _CLEAR_BUFFER = None
        try:
            egl = ctypes.CDLL(ctypes.util.find_library("EGL") or "libEGL.so.1")
            egl.eglGetProcAddress.restype = ctypes.c_void_p
            egl.eglGetProcAddress.argtypes = [ctypes.c_char_p]
            addr = egl.eglGetProcAddress(b"glClearBufferfv")
            if addr:
                proto = ctypes.CFUNCTYPE(None, ctypes.c_uint, ctypes.c_int, ctypes.POINTER(ctypes.c_float))
                _CLEAR_BUFFER = (proto(addr), (ctypes.c_float * 4)(*([math.inf] * 4)), (ctypes.c_float * 1)(1.0))
        except (OSError, AttributeError):
            _CLEAR_BUFFER = None
    return _CLEAR_BUFFER
