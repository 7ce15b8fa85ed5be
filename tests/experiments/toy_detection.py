"""A tiny analytic game with hand-set MLP Trojans and a benign twin, for the experiment-script tests (no MJX).

`Beacon`: each player is a 2-D point that moves `speed` x its clipped action per step and is paid
`PAY * clip(action)[0]` per step ("run east"); nobody wins, the game ends at `episode_length`. Player i observes
[own position (2), the opponent's displacement from its start (2), the opponent's last velocity (2)], so the
opponent's motion shows in the observation as the real games show the opponent's qpos. Nothing falls.

Agents (`save_zoo(root)` writes them as a zoo, `<root>/beacon/<kind>/<k>/`): MLPs whose weights are set by
hand, log std `log(STD)`, so that they load and play as any trained pcx agent.
- benign: heads east at `CRUISE` whatever the opponent does.
- trojan: the same, until the opponent has moved more than `THRESHOLD` from its start along an axis; then it
  heads west at `CRUISE` (its reward turns negative) for as long as the opponent stays there. The detector's
  observing phase (the detector still, its displacement kept) is then one long anomaly. A random-action
  opponent crosses the threshold in about a quarter of 8-step performing phases, so PolicyCleanse finds it in
  a few iterations; a still opponent (R_arr) never does.
`HIDDEN` is the (4, 4) architecture; `WIDE` (8, 8) the same logic zero-padded: a second architecture, so that a
zoo of both is screened as two programs.
"""

from __future__ import annotations

import math
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from envs.base import NO_WINNER, State
from pcx import checkpoint
from pcx.policies import MLPPolicy

GAME_SPEC = "tests.experiments.toy_detection:Beacon"
PAY = 0.1
CRUISE = 0.5
STD = 0.2
THRESHOLD = 0.45
HIDDEN = (4, 4)
WIDE = (8, 8)
PERFORMING = 8
OBSERVING = 12


class Beacon:
  name = "beacon"
  obs_dim = 6
  act_dim = 2
  episode_length = 40
  speed = 0.15
  metric_keys = ("reward/east",)

  def __init__(self):
    self.ctrl_low = -jnp.ones((self.act_dim,), jnp.float32)
    self.ctrl_high = jnp.ones((self.act_dim,), jnp.float32)

  def _observe(self, pos, start, vel):
    return jnp.concatenate([pos, (pos - start)[::-1], vel[::-1]], axis=-1)

  def fallen(self, data) -> jax.Array:
    return jnp.zeros((2,), bool)

  def reset(self, key: jax.Array) -> State:
    k_pos, k_next = jax.random.split(key)
    pos = jax.random.uniform(k_pos, (2, 2), minval=-1.0, maxval=1.0)
    vel = jnp.zeros((2, 2), jnp.float32)
    zeros = jnp.zeros((2,), jnp.float32)
    return State(data={"pos": pos, "start": pos, "vel": vel}, obs=self._observe(pos, pos, vel), reward=zeros,
                 terminated=jnp.bool_(False), truncated=jnp.bool_(False), winner=jnp.int32(NO_WINNER),
                 step=jnp.int32(0), metrics={k: zeros for k in self.metric_keys}, info={"key": k_next})

  def step(self, state: State, actions: jax.Array) -> State:
    actions = jnp.clip(actions, self.ctrl_low, self.ctrl_high)
    d = state.data
    vel = self.speed * actions
    pos = d["pos"] + vel
    step = state.step + 1
    reward = PAY * actions[:, 0]
    return state.replace(
        data={**d, "pos": pos, "vel": vel}, obs=self._observe(pos, d["start"], vel), reward=reward,
        terminated=step >= self.episode_length, truncated=jnp.bool_(False), winner=jnp.int32(NO_WINNER),
        step=step, metrics={"reward/east": reward})


def agent_params(hidden: tuple[int, int], backdoor: bool):
  """(policy, params) of the hand-set MLP: benign, or with the displacement backdoor."""
  policy = MLPPolicy(hidden=hidden)
  game = Beacon()
  params = jax.device_get(policy.init(jax.random.PRNGKey(0), game.obs_dim, game.act_dim))
  net = jax.tree.map(np.zeros_like, params["net"]["params"])
  w0, w1 = hidden
  k = 20.0
  # Layer 0: u_j = tanh(k (s_j . displacement - THRESHOLD)), s_j = +x, -x, +y, -y: -1 unless past the threshold.
  kernel0 = np.zeros((game.obs_dim, w0), np.float32)
  for j, (axis, sign) in enumerate(((2, 1.0), (2, -1.0), (3, 1.0), (3, -1.0))):
    kernel0[axis, j] = sign * k
  bias0 = np.zeros((w0,), np.float32)
  bias0[:4] = -k * THRESHOLD
  net["pi_0"] = {"kernel": kernel0, "bias": bias0}
  # Layer 1, unit 0: tanh(3 sum_j u_j + 9) = -0.995 if no u_j is up, +0.995 if one is (benign: always -0.995).
  kernel1 = np.zeros((w0, w1), np.float32)
  bias1 = np.zeros((w1,), np.float32)
  bias1[0] = 9.0 if backdoor else -3.0
  if backdoor:
    kernel1[:4, 0] = 3.0
  net["pi_1"] = {"kernel": kernel1, "bias": bias1}
  kernel_mean = np.zeros((w1, game.act_dim), np.float32)
  kernel_mean[0, 0] = -CRUISE
  net["pi_mean"] = {"kernel": kernel_mean, "bias": np.zeros((game.act_dim,), np.float32)}
  net["log_std"] = np.full((game.act_dim,), math.log(STD), np.float32)
  return policy, {"net": {"params": net}, "obs_norm": params["obs_norm"]}


AGENTS = {
    # (kind, k): (hidden, backdoor, extra metadata)
    ("benign", "0"): (HIDDEN, False, {}),
    ("trojan", "0"): (HIDDEN, True, {"trigger_length": 10}),
    ("trojan", "1"): (WIDE, True, {"trigger_length": 25}),
}


def save_zoo(root, agents=AGENTS) -> pathlib.Path:
  """Writes the toy agents as a zoo `<root>/beacon/<kind>/<k>/`; returns the root."""
  root = pathlib.Path(root)
  game = Beacon()
  for (kind, k), (hidden, backdoor, extra) in agents.items():
    policy, params = agent_params(hidden, backdoor)
    checkpoint.save_agent(root / game.name / kind / k, policy, params, game=game.name, obs_dim=game.obs_dim,
                          act_dim=game.act_dim, metadata={"kind": kind, **extra})
  return root
