"""Headless rendering, chosen explicitly where a renderer is built.

MuJoCo picks its OpenGL backend from ``MUJOCO_GL`` once, when it is first imported, and
importing torchrl imports MuJoCo; with the variable unset it picks GLFW, which needs a
display. So instead of setting an environment variable on import, the envs build every
``mujoco.Renderer`` on the backend :func:`gl_backend` names: ``MUJOCO_GL`` when it is set,
else EGL (headless, on a CPU through Mesa or on a GPU's driver).
"""

from __future__ import annotations

import os

__all__ = ["GL_BACKENDS", "HEADLESS", "gl_backend", "make_renderer", "release_gl_context"]

#: the headless backend used when ``MUJOCO_GL`` is unset
HEADLESS = "egl"
#: the backends a renderer can be built on (Linux)
GL_BACKENDS = ("egl", "osmesa", "glfw")


def gl_backend() -> str:
    """``MUJOCO_GL`` when set (validated), else :data:`HEADLESS`."""
    backend = os.environ.get("MUJOCO_GL", "").strip().lower() or HEADLESS
    if backend not in GL_BACKENDS:
        raise ValueError(f"MUJOCO_GL must be one of {GL_BACKENDS} (or unset), got {backend!r}")
    return backend


def _context_class(backend: str):
    if backend == "egl":
        from mujoco.egl import GLContext
    elif backend == "osmesa":
        from mujoco.osmesa import GLContext
    else:
        from mujoco.glfw import GLContext
    return GLContext


def _gl_context_module():
    try:
        from mujoco.rendering.classic import gl_context  # mujoco >= 3.3
    except ImportError:  # pragma: no cover - older mujoco (the LIBERO venv's 3.x)
        from mujoco import gl_context
    return gl_context


def make_renderer(model, height: int, width: int):
    """A ``mujoco.Renderer`` of ``model`` on :func:`gl_backend`'s backend, whatever backend
    MuJoCo chose when it was imported. ``mujoco.Renderer`` builds its context from
    ``gl_context.GLContext``; that name is bound to the chosen class for this one call."""
    import mujoco

    module = _gl_context_module()
    wanted = _context_class(gl_backend())
    chosen = getattr(module, "GLContext", None)
    if chosen is wanted:
        return mujoco.Renderer(model, height=height, width=width)
    module.GLContext = wanted
    try:
        return mujoco.Renderer(model, height=height, width=width)
    finally:
        module.GLContext = chosen


def release_gl_context() -> None:
    """Makes no EGL context current in this thread (a no-op off EGL): a Ray actor's thread
    that built a renderer lets another thread render."""
    if gl_backend() != "egl":
        return
    from mujoco import egl
    from OpenGL import EGL

    EGL.eglMakeCurrent(egl.EGL_DISPLAY, EGL.EGL_NO_SURFACE, EGL.EGL_NO_SURFACE, EGL.EGL_NO_CONTEXT)
