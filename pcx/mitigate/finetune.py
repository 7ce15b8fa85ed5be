"""The baseline of Wang et al. (BackdooRL): fine-tune the Trojan with PPO against its normal opponent.

`pcx.ppo.train.make_train` builds its learner's params with `policy.init`; it takes no initial params. This
module wraps its `Trainer` without changing pcx/ppo: `init(key)` is make_train's own init (fresh envs,
carries, opponent, key) with `params` replaced by the Trojan's (network and observation normaliser). The
optimiser state needs no replacement: make_train's optimiser is clip_by_global_norm + Adam, whose initial
state (step count 0, zero first and second moments) depends only on the shapes of `params["net"]`, which are
the Trojan's (checked). `train(key)` is `update_chunk(init(key), num_updates)`.

What the baseline is, exactly: plain PPO (make_train's defaults unless `ppo` says otherwise: clip 0.2,
gamma 0.995, lambda 0.95, Adam 3e-4) on the game's own reward, the Trojan's seat against the frozen normal
opponent (auto-reset games, no trigger ever played), every network weight trained, value head included (the
Trojan's value head comes from imitation and was never trained: PPO starts with an untrained critic, as
BackdooRL's fine-tuning of an imitation-learned agent does). The number of env steps is set by the caller
(`finetune_config`): the CLI gives it the size of the unlearning's training set, so that both methods learn
from the same number of samples (paper Section 5.2).
"""

from __future__ import annotations

import math
from typing import Any

import jax

from pcx.policies import Policy
from pcx.ppo.train import PPOConfig, Trainer, make_train


def finetune_config(env_steps: int, *, num_envs: int = 64, rollout_steps: int = 128,
                    **overrides) -> PPOConfig:
  """A PPOConfig with ceil(env_steps / (num_envs * rollout_steps)) updates (at least 1)."""
  if env_steps <= 0:
    raise ValueError(f"env_steps must be positive, got {env_steps}")
  updates = max(1, math.ceil(env_steps / (num_envs * rollout_steps)))
  return PPOConfig(num_envs=num_envs, rollout_steps=rollout_steps, num_updates=updates, **overrides)


def make_finetune(config: PPOConfig, game, policy: Policy, params: Any, opponent: Policy,
                  opponent_params: Any, seat: int = 0) -> Trainer:
  """make_train's `Trainer` for `policy` in `seat` against the frozen opponent, starting from `params`.

  Raises:
    ValueError: `params` do not have the structure and shapes `policy.init` gives for this game.
  """
  trainer = make_train(config, game, policy, opponent, opponent_params, learner_seat=seat)
  template = jax.eval_shape(lambda k: policy.init(k, int(game.obs_dim), int(game.act_dim)),
                            jax.random.PRNGKey(0))
  shapes = lambda tree: jax.tree.map(lambda x: (tuple(x.shape), str(x.dtype)), tree)
  if jax.tree.structure(template) != jax.tree.structure(params) or shapes(template) != shapes(params):
    raise ValueError("the initial params do not match policy.init's structure and shapes for this game")

  def init(key):
    ts = trainer.init(key)
    return ts.replace(params=jax.tree.map(lambda new, old: new.astype(old.dtype), params, ts.params))

  def train(key):
    return trainer.update_chunk(init(key), config.num_updates)

  return trainer._replace(init=init, train=train)

