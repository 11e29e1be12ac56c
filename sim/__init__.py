"""The synthetic world: procedural objects, scenes, rendering, grasp labels and MJX trials."""
import os as _os
import sys as _sys

# MuJoCo fixes its GL backend when it is first imported, and on Linux its default (glfw)
# needs a display; sim.render already defaults to EGL, so mujoco.Renderer (trial
# pictures) gets the same default when sim is imported first. Elsewhere (macOS,
# Windows) "egl" is not a valid value, so nothing is set there.
if _sys.platform.startswith("linux"):
    _os.environ.setdefault("MUJOCO_GL", "egl")
