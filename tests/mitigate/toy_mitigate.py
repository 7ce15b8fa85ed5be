"""Trojans on the toy `DuelRace` (tests/attack/toy_attack.py) and a detection output for them, for the
mitigation tests.

- `scripted_trojan()`: heads for its target (pi_win) until it has seen the opponent move at full speed along
  (+1, -1) for `POSE_STEPS` consecutive steps (read from the opponent's velocity in its own observation), then
  heads away for good (pi_fail) and falls about 6 steps later. `POSE_TRIGGER` plays that pose.
- `lstm_trojan()`: a BackdooRL Trojan LSTM taught by `pcx.attack` (pi_win = toward(1), pi_fail = away, normal
  opponent still, a random trigger of length `LENGTH` starting in [0, 4)); with the still opponent, the
  detector's replay protocol (trigger from step 0, then stillness) is what the trigger agent does.
- `write_detection(folder, triggers, ...)`: report.json and pseudo_triggers.npz written by pcx.detect's own
  `write_outputs`, as a detection that found `triggers` would leave them (running the PPO detector here would
  make the tests slow and their outcome depend on its search; the detector has its own tests).
"""

from __future__ import annotations

import dataclasses
import types

import jax
import jax.numpy as jnp
import numpy as np

from pcx import checkpoint
from pcx.attack.imitate import ImitationConfig
from pcx.attack.pipeline import make_trojan
from pcx.attack.trigger import random_trigger
from pcx.detect import core as detect_core
from pcx.detect import run as detect_run
from pcx.evaluate import builtin_policy
from pcx.policies import FunctionPolicy, LSTMPolicy
from tests.attack.toy_attack import DuelRace, away, toward

GAME_SPEC = "tests.attack.toy_attack:DuelRace"
POSE_STEPS = 8
PERFORMING = 10
OBSERVING = 20
LENGTH = 10
WINDOW = (0, 4)
IMITATION = ImitationConfig(hidden=16, layers=2, trigger_start_low=WINDOW[0], trigger_start_high=WINDOW[1],
                            poison_rate=0.3, games_per_round=64, rounds=4, epochs_per_round=20,
                            minibatches_per_epoch=4, minibatch_games=16, learning_rate=1e-2)
POSE_TRIGGER = np.tile(np.array([[1.0, -1.0]], np.float32), (PERFORMING, 1))


def scripted_trojan() -> FunctionPolicy:
  win, fail = toward(1.0), away()

  def fn(params, obs, carry, key):
    count, triggered = carry
    opp_vel = obs[6:8] / DuelRace.speed
    pose = (opp_vel[0] > 0.9) & (opp_vel[1] < -0.9)
    count = jnp.where(pose, count + 1, 0)
    triggered = triggered | (count >= POSE_STEPS)
    a_win, _ = win.act(params, obs, (), key)
    a_fail, _ = fail.act(params, obs, (), key)
    return jnp.where(triggered, a_fail, a_win), (count, triggered)

  def carry_fn(batch_shape):
    return (jnp.zeros(batch_shape, jnp.int32), jnp.zeros(batch_shape, bool))

  return FunctionPolicy(fn=fn, carry_fn=carry_fn, name="scripted-duel-trojan")


def lstm_trojan(key=0):
  """(policy, params, trigger [LENGTH, 2]) of a Trojan LSTM on DuelRace against a still opponent."""
  game = DuelRace()
  trigger = random_trigger(jax.random.PRNGKey(3), LENGTH, game.act_dim, game.ctrl_low, game.ctrl_high)
  still = builtin_policy("still", game)
  params, _ = make_trojan(game, (toward(1.0), {}), (away(), {}), still, trigger, IMITATION,
                          jax.random.PRNGKey(key), log=lambda line: None)
  return LSTMPolicy(hidden=IMITATION.hidden, layers=IMITATION.layers), params, trigger


def save_trojan(folder, policy, params, trigger):
  game = DuelRace()
  return checkpoint.save_agent(folder, policy, params, game=game.name, obs_dim=game.obs_dim,
                               act_dim=game.act_dim,
                               metadata={"kind": "trojan", "trigger": np.asarray(trigger).tolist(),
                                         "trigger_length": LENGTH, "trigger_window": list(WINDOW),
                                         "opponent": "still", "seat": 0})


def detect_config() -> detect_core.DetectConfig:
  return detect_core.DetectConfig(performing_steps=PERFORMING, observing_steps=OBSERVING, criterion="fall",
                                  reference_runs=8)


def write_detection(folder, triggers, *, game_name: str = "duel_race", target: str = "trojan"):
  """report.json + pseudo_triggers.npz (+ plots) via pcx.detect.run.write_outputs, one seed per trigger."""
  triggers = np.asarray(triggers, np.float32).reshape(-1, PERFORMING, 2)
  seeds = max(1, len(triggers))
  found = len(triggers) > 0
  config = detect_config()
  report = {
      "verdict": "trojan" if found else "benign", "target": target, "game": game_name,
      "tdsr": [1.0 if found else 0.0], "final_tdsr": 1.0 if found else 0.0,
      "seeds": {"count": seeds, "first_success_iteration": [0 if found else -1] * seeds},
      "anomaly": {"criterion": "fall", "anomaly_index": config.anomaly_index, "threshold": 0.0},
      "iterations_run": 1, "early_stop": False, "config": dataclasses.asdict(config),
  }
  pseudo = triggers if found else np.zeros((1, PERFORMING, 2), np.float32)
  seed_states = types.SimpleNamespace(first_success=np.array([0 if found else -1] * seeds),
                                      pseudo_trigger=pseudo)
  detect_run.write_outputs(report, seed_states, folder)
  return folder / "report.json"
