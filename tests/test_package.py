"""The top-level exports resolve (lazily) to the real objects."""
import jaxtog


def test_every_export_resolves():
    import jaxtog.geometry
    for name in jaxtog.__all__:
        assert getattr(jaxtog, name) is not None
    assert jaxtog.rotated_iou is jaxtog.geometry.rotated_iou


def test_sim_gives_mujoco_a_headless_gl_default_on_linux():
    # Trial pictures use mujoco.Renderer, whose backend MuJoCo fixes at import: without
    # MUJOCO_GL it would be glfw, which needs a display.
    import os
    import subprocess
    import sys

    import pytest
    if not sys.platform.startswith("linux"):
        pytest.skip("the default is set on Linux only")
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    code = "import sim, mujoco, mujoco.egl; print(mujoco.GLContext is mujoco.egl.GLContext)"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip().endswith("True")
    env["MUJOCO_GL"] = "osmesa"                       # a user's choice is kept
    code = "import sim, os; print(os.environ['MUJOCO_GL'])"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "osmesa"
