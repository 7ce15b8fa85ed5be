"""A short game rendered to a video file on the CPU, when MuJoCo's offscreen renderer works here."""

import numpy as np
import pytest

import envs


def _renderer_available(game):
  import mujoco
  try:
    with mujoco.Renderer(game.mj_model, height=32, width=32):
      return True
  except Exception:  # noqa: BLE001 - no GL backend on this machine
    return False


def test_writes_a_video_of_a_game(tmp_path):
  pytest.importorskip("imageio")
  from envs import render

  game = envs.make("run-to-goal-ants")
  if not _renderer_available(game):
    pytest.skip("no offscreen GL here (install libosmesa6 and set MUJOCO_GL=osmesa)")
  qpos = np.tile(game.mj_model.qpos0, (12, 1))
  qpos[:, game.agents[0].qpos[0]] = np.linspace(-1.0, 3.0, 12)  # agent 0 runs toward its goal
  frames = render.render_frames(game, qpos, width=96, height=64)
  assert frames.shape == (12, 64, 96, 3) and frames.dtype == np.uint8
  # The picture changes as the ant moves, and is not blank.
  assert frames.std() > 5 and np.abs(frames[0].astype(int) - frames[-1].astype(int)).mean() > 0.5
  path = render.write_video(game, qpos, tmp_path / "game.mp4", width=96, height=64)
  assert path.exists() and path.stat().st_size > 1000
