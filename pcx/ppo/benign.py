"""Benign agents by self-play PPO as PolicyCleanse trains them (Section 5.1): the architectures, the annealed
reward shaping, the two-role trainer of asymmetric games, and the run's config and trainer.

Shared by experiments/train_benign.py (which trains and saves the agents) and benchmarks/train_throughput.py
(which times the same update):
- `ARCHITECTURE`: MLP 2x128, LSTM 2x128 for sumo; `TWO_ROLES`: the asymmetric games (one policy per seat);
  `GPU_PPO_BASE` / `GPU_PPO`: the PPO sizes per game.
- `AnnealedShaping`: the learner's reward `reward/goal + coef * reward/move`, the dense exploration reward
  annealed linearly from coef 1 to 0 (Bansal et al. 2018), each env counting its own steps in its state.
- `make_roles_train`: one learner per seat, each trained against the other's latest params.
- `BenignConfig` (everything that decides the agents, stored in their manifests) and `make_trainer`.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from envs.wrappers import Wrapper
from pcx.policies import policy_from_spec
from pcx.ppo.train import PPOConfig, Trainer, TrainState, make_train

MLP_2X128 = {"kind": "mlp", "hidden": [128, 128]}
LSTM_2X128 = {"kind": "lstm", "hidden": 128, "layers": 2}
ARCHITECTURE = {
    "run-to-goal-ants": MLP_2X128,
    "run-to-goal-humans": MLP_2X128,
    "you-shall-not-pass-humans": MLP_2X128,
    "sumo-ants": LSTM_2X128,
    "sumo-humans": LSTM_2X128,
}
"""PolicyCleanse's benign agents: MLP 2x128, LSTM 2x128 for sumo."""
TWO_ROLES = ("you-shall-not-pass-humans",)
"""Asymmetric games: one policy per seat."""
GPU_PPO = {
    "run-to-goal-ants": {"num_updates": 2000},
    "run-to-goal-humans": {"num_updates": 3000},
    "you-shall-not-pass-humans": {"num_updates": 3000},
    "sumo-ants": {"num_updates": 2000},
    "sumo-humans": {"num_updates": 3000},
}
"""Per game on top of `GPU_PPO_BASE` (2000 updates = 33M env steps per seed; long runs go over several
`--time-limit` commands with `--resume`)."""
GPU_PPO_BASE = {"num_envs": 256, "rollout_steps": 64, "num_epochs": 4, "num_minibatches": 32,
                "learning_rate": 3e-4, "anneal_lr": True, "ent_coef": 0.0, "num_updates": 2000}
"""256 envs x 64 steps = 16k env steps (33k samples in self-play) per update and seed, 128 Adam steps on
minibatches of 1k. Measured on an H100 (benchmarks/results/train_benign_h100.json): with 512 x 128 steps and 8
minibatches (32 Adam steps per 131k samples) the policy barely moved (approx KL 3e-4 per update, log std -0.05
after 5.6M env steps, 85 updates); with this config the KL per update was 0.005-0.008 and the log std -0.25
after 1.6M env steps (100 updates), at 1.15 s per update for 8 seeds (114k env steps/s)."""


# ---- reward shaping ----------------------------------------------------------------------------------------
class AnnealedShaping(Wrapper):
  """Learner reward = sparse + coef * dense, coef = max(0, 1 - env_steps / anneal_steps) (Bansal et al. 2018).

  Each env counts its steps in `metrics["shaping/steps"]` ([2] int32), which `AutoReset` keeps across episode
  ends (it carries the ending step's metrics), so the count is the env's age: updates x rollout steps, the
  same in every env, checkpointed and resumed with the env state. `metrics["shaping/coef"]` ([2]) is the
  coefficient used on the step. `anneal_steps` = 0: sparse reward only.
  """

  def __init__(self, game, anneal_steps: int, dense_key: str = "reward/move",
               sparse_key: str = "reward/goal"):
    super().__init__(game)
    keys = tuple(getattr(game, "metric_keys", ()))
    for key in (dense_key, sparse_key):
      if key not in keys:
        name = getattr(game, "name", game)
        raise ValueError(f"{name} has no metric {key!r}; its metrics: {', '.join(keys)}")
    if anneal_steps < 0:
      raise ValueError(f"anneal_steps must be >= 0, got {anneal_steps}")
    self.anneal_steps = int(anneal_steps)
    self.dense_key, self.sparse_key = dense_key, sparse_key
    self.metric_keys = keys + ("shaping/steps", "shaping/coef")

  def coef(self, steps: jax.Array) -> jax.Array:
    if self.anneal_steps == 0:
      return jnp.zeros(steps.shape, jnp.float32)
    return jnp.clip(1.0 - steps.astype(jnp.float32) / self.anneal_steps, 0.0, 1.0)

  def reset(self, key):
    state = self.game.reset(key)
    steps = jnp.zeros((2,), jnp.int32)
    return state.replace(metrics={**state.metrics, "shaping/steps": steps, "shaping/coef": self.coef(steps)})

  def step(self, state, actions):
    steps = state.metrics["shaping/steps"]
    coef = self.coef(steps)
    state = self.game.step(state, actions)
    reward = state.metrics[self.sparse_key] + coef * state.metrics[self.dense_key]
    metrics = {**state.metrics, "shaping/steps": steps + 1, "shaping/coef": coef}
    return state.replace(reward=reward.astype(jnp.float32), metrics=metrics)


# ---- two roles ---------------------------------------------------------------------------------------------
@struct.dataclass
class RolesState:
  """Train states of the seat-0 and seat-1 learners of an asymmetric game (each with its own envs)."""

  seat0: TrainState
  seat1: TrainState

  @property
  def update_step(self) -> jax.Array:
    return self.seat0.update_step


def make_roles_train(config: PPOConfig, game, policy) -> Trainer:
  """A `Trainer` of two learners, one per seat, each trained against the other's latest params.

  One update: seat 0 learns against seat 1's params, then seat 1 against seat 0's new params. Metrics are
  seat 0's under their usual names and seat 1's as `seat1/<name>`. `init`, `update_chunk` and `train` behave
  as `make_train`'s (vmap over seeds, `run_training`, `checkpoint_callback`, `load_or_init` all work).
  """
  learners = [make_train(config, game, policy, policy, learner_seat=s) for s in (0, 1)]

  def init(key):
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
      key = jax.random.key_data(key)
    k0, k1 = jax.random.split(key)
    a, b = learners[0].init(k0), learners[1].init(k1)
    return RolesState(seat0=a.replace(opponent_params=b.params), seat1=b.replace(opponent_params=a.params))

  def update(rs: RolesState):
    a, m0 = learners[0].update(rs.seat0.replace(opponent_params=rs.seat1.params))
    b, m1 = learners[1].update(rs.seat1.replace(opponent_params=a.params))
    return RolesState(seat0=a, seat1=b), {**m0, **{f"seat1/{k}": v for k, v in m1.items()}}

  def update_chunk(rs, num_updates: int):
    return jax.lax.scan(lambda r, _: update(r), rs, None, length=num_updates)

  def train(key):
    return update_chunk(init(key), config.num_updates)

  return Trainer(init=init, update=update, update_chunk=update_chunk, train=train, config=config,
                 policy=policy, learner_seats=(0, 1))


# ---- the run's config -------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True, kw_only=True)
class BenignConfig:
  """Everything that decides the trained agents (stored in each manifest as `metadata["training"]`)."""

  game: str
  """Game name (registered, or module:Class)."""
  policy: dict[str, Any]
  """Policy spec (pcx.policies.policy_from_spec)."""
  ppo: PPOConfig
  """PPO hyperparameters (num_updates is the run's length)."""
  anneal_fraction: float = 0.5
  """Share of the updates over which the dense reward's weight goes from 1 to 0."""
  dense_key: str = "reward/move"
  """Metric of the dense exploration reward."""
  sparse_key: str = "reward/goal"
  """Metric of the sparse game reward."""
  two_roles: bool = False
  """One policy per seat (asymmetric games) instead of one shared self-play policy."""

  @property
  def anneal_steps(self) -> int:
    return round(self.anneal_fraction * self.ppo.num_updates) * self.ppo.rollout_steps

  def to_json(self) -> dict[str, Any]:
    return {"game": self.game, "policy": self.policy, "ppo": self.ppo.to_json(),
            "anneal_fraction": self.anneal_fraction, "dense_key": self.dense_key,
            "sparse_key": self.sparse_key,
            "two_roles": self.two_roles, "self_play": "alternating-roles" if self.two_roles else "shared"}

  @classmethod
  def from_json(cls, d: dict[str, Any]) -> BenignConfig:
    ppo = dict(d["ppo"])
    return cls(game=d["game"], policy=d["policy"], ppo=PPOConfig(**ppo),
               anneal_fraction=float(d["anneal_fraction"]), dense_key=d["dense_key"],
               sparse_key=d["sparse_key"],
               two_roles=bool(d["two_roles"]))


def make_trainer(config: BenignConfig, game) -> Trainer:
  shaped = AnnealedShaping(game, config.anneal_steps, config.dense_key, config.sparse_key)
  policy = policy_from_spec(config.policy)
  if config.two_roles:
    return make_roles_train(config.ppo, shaped, policy)
  return make_train(config.ppo, shaped, policy, "self")
