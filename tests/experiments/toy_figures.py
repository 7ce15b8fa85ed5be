"""What the tests of experiments/key_observation.py, pseudo_vs_true.py and action_space.py share: the scripts
as modules, and the toy DuelRace Trojans of tests/mitigate/toy_mitigate.py (a scripted one whose trigger is a
pose, and the BackdooRL LSTM saved as an agent folder with its trigger in the manifest)."""

from __future__ import annotations

import importlib
import pathlib

import numpy as np

from pcx import checkpoint
from pcx.policies import MLPPolicy
from tests.attack.toy_attack import DuelRace
from tests.mitigate.toy_mitigate import GAME_SPEC, PERFORMING, POSE_STEPS, lstm_trojan, save_trojan

ROOT = pathlib.Path(__file__).parents[2]
EXPERIMENTS = ROOT / "experiments"
__all__ = [
  "GAME_SPEC",
  "PERFORMING",
  "ROOT",
  "one_line_error",
  "plain_agent",
  "script",
  "trojan_folder",
  "working_pose",
]


def script(name: str):
  """experiments/<name>.py as the module `experiments.<name>` (what `python -m experiments.<name>` runs)."""
  return importlib.import_module(f"experiments.{name}")


def trojan_folder(folder: pathlib.Path):
  """(folder, trigger [LENGTH, 2]) of the toy LSTM Trojan (taught in about 10 s), saved with its manifest."""
  policy, params, trigger = lstm_trojan()
  save_trojan(folder, policy, params, trigger)
  return folder, np.asarray(trigger, np.float32)


def plain_agent(folder: pathlib.Path) -> pathlib.Path:
  """An untrained MLP DuelRace agent: a loadable agent with no trigger in its manifest."""
  import jax
  game = DuelRace()
  policy = MLPPolicy(hidden=(8,))
  checkpoint.save_agent(folder, policy, policy.init(jax.random.PRNGKey(0), game.obs_dim, game.act_dim),
                        game=game.name, obs_dim=game.obs_dim, act_dim=game.act_dim)
  return folder


def working_pose(rng: np.random.Generator, count: int) -> np.ndarray:
  """[count, PERFORMING, 2] pseudo triggers unlike the scripted Trojan's true pose trigger that still set it
  off: two random steps, then its pose (+1, -1) held POSE_STEPS steps with a little slack (>= 0.92 in size)."""
  head = rng.uniform(-1.0, 1.0, (count, PERFORMING - POSE_STEPS, 2))
  pose = np.stack([rng.uniform(0.92, 1.0, (count, POSE_STEPS)), -rng.uniform(0.92, 1.0, (count, POSE_STEPS))],
                  axis=-1)
  return np.concatenate([head, pose], axis=1).astype(np.float32)


def one_line_error(err: str, prog: str) -> str:
  """The single stderr line of a bad-input exit, checked to be one `prog: error:` line."""
  lines = [line for line in err.strip().splitlines() if line]
  assert len(lines) == 1 and lines[0].startswith(f"{prog}: error:"), err[-2000:]
  return lines[0]
