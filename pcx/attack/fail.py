"""pi_fail, the Trojan's backdoor behaviour (PolicyCleanse Eq. 3; BackdooRL and its variants).

- BackdooRL: a policy trained with PPO to *minimise* its own (discounted) return against the normal opponent,
  i.e. to fail fast: `make_fail_trainer` is `make_train` on the game wrapped in `NegateReward`, which negates
  the learner seat's reward (dense and sparse terms alike, so losing pays +1000 and falling early stops the
  negated move reward). Wins/losses in the PPO metrics stay those of the real game.
- Dummy: `dummy_fail(game)`, a `StillPolicy` (zero action: the agent stays still / goes limp).
- Random: `random_fail(game)`, a `RandomPolicy` uniform over the game's ctrl range.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from envs.base import State
from envs.wrappers import Wrapper
from pcx.policies import MLPPolicy, Policy, RandomPolicy, StillPolicy
from pcx.ppo.train import PPOConfig, Trainer, make_train

VARIANTS = ("trojan", "dummy", "random")
"""Trojan kinds: BackdooRL's PPO-trained pi_fail, and its Dummy (still) and Random variants."""


class NegateReward(Wrapper):
  """The game with `reward[seat]` negated for each seat in `seats` (metrics, winner and the rest untouched)."""

  def __init__(self, game, seats: tuple[int, ...] = (0,)):
    super().__init__(game)
    seats = tuple(int(s) for s in seats)
    if not seats or any(s not in (0, 1) for s in seats):
      raise ValueError(f"seats must be a non-empty subset of (0, 1), got {seats}")
    self.seats = seats
    self._sign = jnp.asarray([-1.0 if i in seats else 1.0 for i in range(2)], jnp.float32)

  def _negate(self, state: State) -> State:
    return state.replace(reward=state.reward * self._sign)

  def reset(self, key: jax.Array) -> State:
    return self._negate(self.game.reset(key))

  def step(self, state: State, actions: jax.Array) -> State:
    return self._negate(self.game.step(state, actions))


def make_fail_trainer(config: PPOConfig, game, opponent: Policy, opponent_params: Any = None,
                      learner_seat: int = 0, policy: Policy | None = None) -> Trainer:
  """PPO trainer of pi_fail: the learner in `learner_seat` maximises the negated own reward.

  Args:
    config: PPO hyperparameters.
    game: the real game (wrapped here in `NegateReward` for the learner's seat).
    opponent, opponent_params: the normal opponent (frozen).
    learner_seat: the Trojan's seat.
    policy: pi_fail's policy kind; None: `MLPPolicy()` (2 x 128, as the benign agents).

  Returns:
    `make_train`'s Trainer; its `episode_return` metric is the *negated* return.
  """
  policy = MLPPolicy() if policy is None else policy
  return make_train(config, NegateReward(game, (learner_seat,)), policy, opponent, opponent_params,
                    learner_seat=learner_seat)


def train_fail(config: PPOConfig, game, opponent: Policy, opponent_params: Any, key: jax.Array,
               learner_seat: int = 0, policy: Policy | None = None):
  """Trains pi_fail in one jitted call: (policy, params, metrics [num_updates]) (see `make_fail_trainer`)."""
  trainer = make_fail_trainer(config, game, opponent, opponent_params, learner_seat, policy)
  ts, metrics = jax.jit(trainer.train)(key)
  return trainer.policy, ts.params, metrics


def dummy_fail(game) -> tuple[StillPolicy, dict[str, jax.Array]]:
  """The Dummy variant's pi_fail: stay still (zero action)."""
  policy = StillPolicy()
  return policy, policy.init(jax.random.PRNGKey(0), int(game.obs_dim), int(game.act_dim))


def random_fail(game) -> tuple[RandomPolicy, dict]:
  """The Random variant's pi_fail: uniform actions over the game's ctrl range."""
  return RandomPolicy(low=game.ctrl_low, high=game.ctrl_high), {}
