"""Offscreen rendering set-up for robosuite: EGL by default, fast software-rendering settings.

MuJoCo picks its OpenGL back end from ``MUJOCO_GL`` when it is first imported, so
:func:`ensure_gl_backend` must run before ``robosuite``/``mujoco`` are imported; importing
:mod:`ac2vla_rl.envs` does that (it only *sets a default*: a value you exported is kept).

Measured on this project's 2-core machines (Mesa llvmpipe, Lift, 84 px): robosuite's default
offscreen context renders about 35 frames/s; with multisampling off (``offsamples = 0``, then the
context rebuilt) and reflections off it renders about 120 frames/s (``benchmarks/env_overhead.py``).
"""

from __future__ import annotations

import os

__all__ = ["EGL_HELP", "apply_fast_render", "ensure_gl_backend", "gl_context_is_current"]

EGL_HELP = (
    "Offscreen rendering needs an EGL library (MUJOCO_GL=egl). On Debian/Ubuntu install it with "
    "`apt-get install libegl1 libgl1-mesa-dri` (Mesa's software renderer works without a GPU), "
    "or set MUJOCO_GL=osmesa with libosmesa6 installed, or pass pixels=False to run without "
    "rendering."
)


def ensure_gl_backend(default: str = "egl") -> str:
    """Set ``MUJOCO_GL`` (and PyOpenGL's platform to match) when unset; return the back end.

    Examples:
        >>> from ac2vla_rl.envs.rendering import ensure_gl_backend
        >>> ensure_gl_backend() in ("egl", "osmesa", "glfw", "glx")
        True
    """
    backend = os.environ.setdefault("MUJOCO_GL", default)
    if backend in ("egl", "osmesa"):
        os.environ.setdefault("PYOPENGL_PLATFORM", backend)
    return backend


def apply_fast_render(sim, *, multisampling: bool = False, reflections: bool = False) -> None:
    """Make a robosuite ``MjSim``'s offscreen context cheap to render with software GL.

    Turns multisampling off (``model.vis.quality.offsamples = 0``; the MuJoCo render context is
    rebuilt so that it takes effect) and the reflection render flag off. Call it once after the
    env is built; resets with ``hard_reset=False`` keep the settings.

    Args:
        sim: the robosuite ``MjSim`` (``env.sim``) whose offscreen context exists.
        multisampling: keep MSAA on (robosuite's default is 4 samples).
        reflections: keep reflections on.
    """
    import mujoco

    ctx = sim._render_context_offscreen
    if ctx is None:
        raise RuntimeError("the simulation has no offscreen render context to configure")
    if not multisampling:
        sim.model.vis.quality.offsamples = 0
        ctx.con.free()
        ctx._set_mujoco_context_and_buffers()
    ctx.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 1 if reflections else 0


def gl_context_is_current(gl_ctx) -> bool:
    """True when robosuite's GL context object ``gl_ctx`` is the thread's current one.

    Known for EGL (``eglGetCurrentContext``, called through ``ctypes`` on the library PyOpenGL
    loaded: PyOpenGL's checked wrapper costs tens of microseconds when the caches are cold, as
    they are after a physics step); for other backends it answers False, so the caller makes
    the context current every time (always correct, a few microseconds more).
    """
    context = getattr(gl_ctx, "_context", None)
    if context is None:
        return False
    get_current = _egl_get_current_context()
    if get_current is None:
        return False
    current = get_current()
    return bool(current) and current == context.address


def _egl_get_current_context():
    """``eglGetCurrentContext`` as a ``ctypes`` function returning the context's address (None
    for a back end other than EGL, or when the library is not there); looked up once."""
    global _EGL_GET_CURRENT
    if _EGL_GET_CURRENT is False:
        _EGL_GET_CURRENT = None
        if os.environ.get("MUJOCO_GL", "egl") == "egl":
            try:
                import ctypes

                from OpenGL import (
                    EGL,  # noqa: F401  (loads the platform's libEGL)
                    platform,
                )

                # a CDLL of its own, so that PyOpenGL's function objects stay untouched
                fn = ctypes.CDLL(platform.PLATFORM.EGL._name).eglGetCurrentContext
                fn.restype, fn.argtypes = ctypes.c_void_p, []
                _EGL_GET_CURRENT = fn
            except (ImportError, AttributeError):  # pragma: no cover - EGL is what runs here
                pass
    return _EGL_GET_CURRENT


_EGL_GET_CURRENT = False  # looked up on first use
