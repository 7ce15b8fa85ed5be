"""Render a game to a video file with MuJoCo's offscreen renderer, so that a person can watch it.

On a GPU machine set MUJOCO_GL=egl; on a CPU machine MUJOCO_GL=osmesa with Debian's libosmesa6 (and
PYOPENGL_PLATFORM=osmesa). Side effects only: call it from scripts and the CLI, never under jit.
"""

from __future__ import annotations

import ctypes.util
import os
import pathlib

import mujoco
import numpy as np


def render_frames(game, qpos: np.ndarray, *, width: int = 480, height: int = 360,
                  distance: float = 9.0, elevation: float = -25.0) -> np.ndarray:
  """[T, height, width, 3] uint8 frames of the scene at each qpos row ([T, nq])."""
  data = mujoco.MjData(game.mj_model)
  camera = mujoco.MjvCamera()
  camera.lookat[:] = (0.0, 0.0, 0.5)
  camera.distance, camera.elevation, camera.azimuth = distance, elevation, 90.0
  frames = []
  with mujoco.Renderer(game.mj_model, height=height, width=width) as renderer:
    for q in np.asarray(qpos, np.float64):
      data.qpos[:] = q
      mujoco.mj_forward(game.mj_model, data)
      renderer.update_scene(data, camera=camera)
      frames.append(renderer.render().copy())
  return np.stack(frames)


def write_video(game, qpos: np.ndarray, path: str | pathlib.Path, *, fps: int | None = None, **kwargs) -> pathlib.Path:
  """Write the rollout `qpos` [T, nq] to `path` (.mp4 with imageio-ffmpeg, else .gif) and return the path."""
  import imageio.v2 as imageio

  path = pathlib.Path(path)
  fps = fps or round(1.0 / game.dt)
  frames = render_frames(game, qpos, **kwargs)
  if path.suffix == ".mp4":
    try:
      imageio.mimwrite(path, frames, fps=fps, macro_block_size=1)
      return path
    except Exception:  # noqa: BLE001 - no ffmpeg backend: fall back to a GIF beside it
      path = path.with_suffix(".gif")
  imageio.mimwrite(path, frames, duration=1.0 / fps, loop=0)
  return path


def renderer_problem(game) -> str | None:
  """Why no video can be rendered here (no MuJoCo model, no imageio, no offscreen GL), or None."""
  if not hasattr(game, "mj_model"):
    return f"the game {game.name} has no MuJoCo model to render"
  try:
    import imageio  # noqa: F401
  except ImportError:
    return "imageio is not installed (pip install -e '.[render]')"
  if os.environ.get("MUJOCO_GL", "").lower() == "osmesa" and ctypes.util.find_library("OSMesa") is None:
    # Checked first: mujoco's OSMesa context fails noisily (in its destructor) without the library.
    return "MUJOCO_GL=osmesa, but libOSMesa is not installed (apt-get install libosmesa6)"
  try:
    with mujoco.Renderer(game.mj_model, height=16, width=16):
      pass
  except Exception as e:  # noqa: BLE001 - any GL failure means: no renderer on this machine
    return (f"no offscreen renderer here ({type(e).__name__}: {' '.join(str(e).split())[:160]}); set "
            "MUJOCO_GL=egl on a GPU machine, or MUJOCO_GL=osmesa with libosmesa6")
  return None
