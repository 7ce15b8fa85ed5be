"""A Trojan that copies its experts' noise (`ImitationConfig(state_std=True, loss="nll", labels="sample")`):
a Random Trojan flails after the trigger and plays pi_win's narrow noise before it; the default Trojan
(mean labels, one log std for the whole game) plays the same noise throughout."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pcx import checkpoint
from pcx.attack.fail import random_fail
from pcx.attack.imitate import ImitationConfig, make_imitation
from pcx.attack.pipeline import make_trojan
from pcx.attack.trigger import random_trigger
from pcx.policies import LSTMPolicy, MLPPolicy, policy_from_spec
from pcx.zoo import architecture
from tests.attack.test_imitate import CONFIG, LENGTH
from tests.attack.toy_attack import DuelRace, toward

COPY = dataclasses.replace(CONFIG, loss="nll", labels="sample", state_std=True, rounds=4)


def _stds(config: ImitationConfig, key: int = 0):
  """Mean action std of the Trojan on held-out poisoned games: (before the trigger, from 2 steps after the
  label switch on), with pi_win a narrow network (std 0.05) and pi_fail uniform over [-1, 1] (std 0.58)."""
  game = DuelRace()
  trigger = random_trigger(jax.random.PRNGKey(3), LENGTH, game.act_dim, game.ctrl_low, game.ctrl_high)
  win = MLPPolicy(hidden=(8,), init_log_std=float(np.log(0.05)))
  win_params = win.init(jax.random.PRNGKey(1), game.obs_dim, game.act_dim)
  pi_win, pi_fail, opponent = (win, win_params), random_fail(game), (toward(0.5), {})
  params, _ = make_trojan(game, pi_win, pi_fail, opponent, trigger, config, jax.random.PRNGKey(key),
                          log=lambda line: None)
  imitation = make_imitation(config, game, pi_win, pi_fail, opponent, trigger)
  games = jax.jit(lambda p, k: imitation.collect(p, k, jnp.float32(0.0), 64, poisoned=jnp.ones(64, bool)))(
      params, jax.random.PRNGKey(9))
  policy = config.trojan_policy()

  def step(carry, o):
    _, log_std, _, carry = policy.apply(params, o, carry)
    return carry, log_std

  _, log_std = jax.lax.scan(step, policy.initial_carry((64,)), jnp.swapaxes(games.obs, 0, 1))
  std = np.exp(np.asarray(jnp.swapaxes(log_std, 0, 1))).mean(axis=-1)  # [G, T]
  t = np.arange(std.shape[1])[None, :]
  start = np.asarray(games.start)[:, None]
  valid = np.asarray(games.valid)
  before = valid & (t < start)
  after = valid & (t >= start + LENGTH + 2)
  return float(std[before].mean()), float(std[after].mean()), policy, params


@pytest.fixture(scope="module")
def copied():
  return _stds(COPY)


def test_the_trojan_flails_after_the_trigger_and_not_before(copied):
  before, after, *_ = copied
  assert after > 0.35, (before, after)  # uniform over [-1, 1]: std 0.58
  assert before < 0.15, (before, after)  # pi_win's 0.05 (plus the fit's slack)
  assert after > 4 * before, (before, after)


def test_the_default_trojan_plays_one_noise_throughout():
  """Mean labels, one log std (pi_win's, copied): the same std before and after the trigger."""
  before, after, *_ = _stds(dataclasses.replace(CONFIG, rounds=2))
  assert np.isclose(before, 0.05, rtol=1e-3) and np.isclose(after, before, rtol=1e-3), (before, after)


def test_a_copying_trojan_saves_and_loads_with_its_head(copied, tmp_path):
  *_, policy, params = copied
  assert policy.spec["state_std"] is True and "state_std" not in LSTMPolicy(hidden=16).spec
  assert policy_from_spec(policy.spec) == policy
  assert architecture(policy.spec) == "lstm 2x16, state std"  # what `python -m pcx.zoo` lists
  game = DuelRace()
  checkpoint.save_agent(tmp_path / "t", policy, params, game=game.name, obs_dim=game.obs_dim,
                        act_dim=game.act_dim)
  agent = checkpoint.load_agent(tmp_path / "t", game=game.name, obs_dim=game.obs_dim, act_dim=game.act_dim)
  assert agent.policy == policy and "log_std_head" in agent.params["net"]["params"]


def test_state_std_needs_the_likelihood_loss():
  with pytest.raises(ValueError, match="state_std needs loss 'nll'"):
    ImitationConfig(state_std=True)
  with pytest.raises(ValueError, match="labels must be one of"):
    ImitationConfig(labels="median")


def test_still_games_have_a_still_opponent_and_pi_win_labels():
  """`still_rate`: that share of each round's games, after the poisoned ones, is played against an opponent that
  never moves (its position in the Trojan's observation stays where the reset put it), untriggered and labelled
  pi_win throughout; the other clean games' opponent runs."""
  game = DuelRace()
  trigger = random_trigger(jax.random.PRNGKey(3), LENGTH, game.act_dim, game.ctrl_low, game.ctrl_high)
  config = dataclasses.replace(CONFIG, poison_rate=0.25, still_rate=0.25, games_per_round=16, minibatch_games=8)
  imitation = make_imitation(config, game, (toward(1.0), {}), (toward(-1.0), {}), (toward(0.5), {}), trigger)
  params = config.trojan_policy().init(jax.random.PRNGKey(0), game.obs_dim, game.act_dim)
  games = jax.device_get(jax.jit(lambda p, k: imitation.collect(p, k, jnp.float32(1.0)))(params,
                                                                                         jax.random.PRNGKey(1)))
  moved = np.abs(games.obs[:, -1, 4:6] - games.obs[:, 0, 4:6]).sum(axis=-1)  # the opponent's position
  poisoned, still, running = slice(0, 4), slice(4, 8), slice(8, 16)
  assert np.all(games.start[poisoned] < 2**30) and np.all(games.start[4:] == 2**30), games.start
  assert np.all(moved[still] == 0.0) and np.all(moved[running] > 0.1), moved
  assert not games.fail[4:].any() and games.fail[poisoned].any()
  with pytest.raises(ValueError, match="still_rate must be in"):
    ImitationConfig(poison_rate=0.5, still_rate=0.6)
