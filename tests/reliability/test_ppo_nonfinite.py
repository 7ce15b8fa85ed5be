"""PPO under numerical faults: gradient steps and normaliser updates that would make the params non-finite are
skipped and counted; the driver's progress line reports them; learning goes on in the finite updates."""

import jax
import jax.numpy as jnp
import numpy as np

from pcx.policies import LSTMPolicy, MLPPolicy, RandomPolicy
from pcx.ppo.driver import progress_line, run_training
from pcx.ppo.train import PPOConfig, all_finite, keep_if_finite, make_train
from tests.ppo.toy_game import PointRace

POISONED_STEP = 3
"""The env step whose reward (NaN) or observation (inf) is poisoned; episodes last 30 steps."""


class NanRewardRace(PointRace):
  """PointRace whose reward is NaN at step POISONED_STEP of every episode: its GAE, loss and gradients too."""

  name = "nan_reward_race"

  def step(self, state, actions):
    nxt = super().step(state, actions)
    return nxt.replace(reward=jnp.where(nxt.step == POISONED_STEP, jnp.nan, nxt.reward))


class InfObsRace(PointRace):
  """PointRace whose observation is +inf at step POISONED_STEP: the normaliser statistics would turn NaN."""

  name = "inf_obs_race"

  def step(self, state, actions):
    nxt = super().step(state, actions)
    return nxt.replace(obs=jnp.where(nxt.step == POISONED_STEP, jnp.inf, nxt.obs))


# Rollouts of 8 steps: an update sees step 3 of an episode only now and then (episodes start in step with the
# first update and drift apart as runners reach their targets), so both poisoned and clean updates happen.
CONFIG = PPOConfig(num_envs=4, rollout_steps=8, num_epochs=2, num_minibatches=2, num_updates=8,
                   learning_rate=3e-3)


def _train(game, policy=None):
  opponent = RandomPolicy(low=game.ctrl_low, high=game.ctrl_high)
  trainer = make_train(CONFIG, game, policy or MLPPolicy(hidden=(8,)), opponent)
  init = jax.jit(trainer.init)(jax.random.PRNGKey(0))
  state, metrics = jax.jit(trainer.train)(jax.random.PRNGKey(0))
  return trainer, init, state, jax.tree.map(np.asarray, metrics)


def test_keep_if_finite_keeps_the_old_tree_on_any_nan_or_inf():
  old = {"w": jnp.ones((2, 2)), "count": jnp.int32(3)}
  for bad in (jnp.nan, jnp.inf, -jnp.inf):
    kept, finite = keep_if_finite({"w": jnp.ones((2, 2)).at[1, 0].set(bad), "count": jnp.int32(4)}, old)
    assert not bool(finite)
    jax.tree.map(np.testing.assert_array_equal, kept, old)
  new = {"w": jnp.full((2, 2), 2.0), "count": jnp.int32(4)}
  kept, finite = keep_if_finite(new, old)
  assert bool(finite) and bool(all_finite(kept)) and int(kept["count"]) == 4


def test_nan_rewards_skip_the_poisoned_gradient_steps_and_params_stay_finite():
  _, init, state, metrics = _train(NanRewardRace())
  skipped = metrics["nonfinite_updates"]
  steps_per_update = CONFIG.num_epochs * CONFIG.num_minibatches
  assert skipped.shape == (CONFIG.num_updates,) and skipped.dtype == np.int32
  assert skipped[0] == steps_per_update  # the first rollout holds step 3 of every episode: all steps skipped
  assert skipped.sum() > 0 and (skipped < steps_per_update).any(), skipped  # and some updates are clean
  assert bool(all_finite(state.params)) and bool(all_finite(state.opt_state))
  # The clean updates learned: the policy moved from its initial params.
  kernel = lambda p: np.asarray(p["net"]["params"]["pi_mean"]["kernel"])
  assert np.abs(kernel(state.params) - kernel(init.params)).max() > 1e-4
  assert np.all(metrics["nonfinite_obs_norm"] == 0)


def test_inf_observations_skip_the_normaliser_update():
  _, init, state, metrics = _train(InfObsRace())
  assert metrics["nonfinite_obs_norm"].sum() > 0, metrics["nonfinite_obs_norm"]
  assert bool(all_finite(state.params)) and bool(all_finite(state.opt_state))
  # Without the inf rows the normaliser still learns from the clean updates.
  assert not np.allclose(state.params["obs_norm"]["mean"], init.params["obs_norm"]["mean"])


def test_recurrent_policy_is_guarded_too():
  _, _, state, metrics = _train(NanRewardRace(), LSTMPolicy(hidden=4, layers=1))
  assert metrics["nonfinite_updates"].sum() > 0 and bool(all_finite(state.params))


def test_driver_reports_skipped_updates():
  game = NanRewardRace()
  opponent = RandomPolicy(low=game.ctrl_low, high=game.ctrl_high)
  trainer = make_train(CONFIG, game, MLPPolicy(hidden=(8,)), opponent)
  lines = []
  state, metrics = run_training(trainer, key=jax.random.PRNGKey(0), chunk_updates=4, log=lines.append)
  assert len(lines) == 2 and bool(all_finite(state.params))
  per_chunk = [int(metrics["nonfinite_updates"][i:i + 4].sum()) for i in (0, 4)]
  assert per_chunk[0] > 0
  assert f"SKIPPED non-finite: {per_chunk[0]} gradient step(s), 0 normaliser update(s)" in lines[0], lines[0]
  # A clean chunk's line is the usual one.
  counts = ("wins", "losses", "ties", "nonfinite_updates", "nonfinite_obs_norm")
  clean = {k: np.zeros(2, np.int32) for k in counts}
  line = progress_line(2, 4, {**clean, "episode_return": np.ones(2), "approx_kl": np.zeros(2)}, 1.0, 1.0)
  assert "SKIPPED" not in line and line.startswith("[ppo] update 2/4")
