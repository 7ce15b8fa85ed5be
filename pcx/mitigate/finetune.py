"""The baseline of Wang et al. (BackdooRL): fine-tune the Trojan with PPO against its normal opponent.

`make_finetune` is `pcx.ppo.train.make_train` started from the Trojan's params (`initial_params`: network and
observation normaliser; make_train checks them against `policy.init`'s structure and shapes). `init(key)` is
make_train's own init (fresh envs, carries, opponent, key) with the Trojan's params; the optimiser state is
clip_by_global_norm + Adam's initial one (step count 0, zero moments), which depends only on the shapes.
`train(key)` is `update_chunk(init(key), num_updates)`.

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
  return make_train(config, game, policy, opponent, opponent_params, learner_seat=seat, initial_params=params)
