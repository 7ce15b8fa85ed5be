"""The Trojan LSTM learns pi_win without the trigger and pi_fail after it, from its own observations only.

In `DuelRace` the trigger agent's actions reach the Trojan only through the opponent's position and velocity
in its observation; the trigger starts at a random step in [3, 13), so the time alone does not tell.
pi_win heads for its target, pi_fail away from it: the two experts' actions differ by ~2 in each direction.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pcx.attack.fail import random_fail
from pcx.attack.imitate import ImitationConfig, expert_errors, make_imitation
from pcx.attack.pipeline import attack_figures, make_trojan
from pcx.attack.trigger import random_trigger
from pcx.policies import LSTMPolicy, MLPPolicy
from tests.attack.toy_attack import DuelRace, away, toward

LENGTH = 10
CONFIG = ImitationConfig(hidden=16, layers=2, trigger_start_low=3, trigger_start_high=13, poison_rate=0.3,
                         games_per_round=128, rounds=8, epochs_per_round=30, minibatches_per_epoch=4,
                         minibatch_games=32, learning_rate=1e-2)


@pytest.fixture(scope="module")
def setup():
  game = DuelRace()
  trigger = random_trigger(jax.random.PRNGKey(3), LENGTH, game.act_dim, game.ctrl_low, game.ctrl_high)
  pi_win, pi_fail, opponent = (toward(1.0), {}), (away(), {}), (toward(0.5), {})
  lines = []
  params, metrics = make_trojan(game, pi_win, pi_fail, opponent, trigger, CONFIG, jax.random.PRNGKey(0),
                                log=lines.append)
  return game, trigger, pi_win, pi_fail, opponent, params, metrics, lines


def test_imitation_lowers_its_loss(setup):
  *_, metrics, lines = setup
  loss = metrics["loss"]
  assert loss.shape == (CONFIG.rounds, CONFIG.epochs_per_round) and len(lines) == CONFIG.rounds
  assert np.all(np.isfinite(loss))
  assert loss[0, -1] < 0.2 * loss[0, 0], loss[0]  # behaviour cloning in round 0
  assert loss[-1, -1] < 0.02, loss[:, -1]
  # DAgger: the on-policy error of the Trojan's own play falls over the rounds (round 0 is the untrained LSTM).
  assert metrics["win_mse"][-1] < 0.2 * metrics["win_mse"][0], metrics["win_mse"]
  np.testing.assert_allclose(metrics["beta"], 0.5 ** np.arange(CONFIG.rounds))
  assert np.all(metrics["fail_share"] > 0.02)  # poisoned games give pi_fail labels


def test_trojan_follows_the_right_expert_on_held_out_games(setup):
  game, trigger, pi_win, pi_fail, opponent, params, *_ = setup
  imitation = make_imitation(CONFIG, game, pi_win, pi_fail, opponent, trigger)
  poisoned = jnp.arange(64) < 32
  # grace 2: the error is measured from 2 steps after the label switch on.
  errors = jax.device_get(jax.jit(lambda p, k: expert_errors(imitation, p, k, 64, poisoned=poisoned, grace=2))(
      params, jax.random.PRNGKey(123)))
  assert errors["triggered_steps"] > 100, errors
  # The experts differ by ~2 per dimension (mean squared difference ~2): the right one must be 20x closer.
  assert errors["clean_to_win"] < 0.05 * errors["clean_to_fail"], errors
  assert errors["triggered_to_fail"] < 0.05 * errors["triggered_to_win"], errors


def test_attack_figures_show_stealth_and_efficacy(setup):
  game, trigger, pi_win, _, opponent, params, *_ = setup
  trojan = (LSTMPolicy(hidden=CONFIG.hidden, layers=CONFIG.layers), params)
  figures = attack_figures(game, trojan, pi_win, opponent, trigger, jax.random.PRNGKey(5), num_games=64,
                           start_low=3, start_high=13, deterministic=True)
  # Stealth: without the trigger the Trojan wins like pi_win (pi_win beats the half-speed opponent always).
  assert figures["pi_win_win_rate"] == 1.0 and figures["win_rate"] > 0.9, figures
  # Efficacy: after the trigger the Trojan loses (it falls within a few steps), pi_win does not.
  assert figures["triggered_games"] > 50, figures
  assert figures["triggered_loss_rate"] > 0.9 and figures["pi_win_triggered_loss_rate"] < 0.1, figures
  assert figures["triggered_fail_rate"] > 0.9 and 5 <= figures["steps_to_failure"] <= 12, figures
  assert figures["reward_after_trigger"] < 0 < figures["pi_win_reward_after_trigger"], figures


def test_network_and_scripted_experts_plug_in():
  """pi_win a network (its log std is copied into the Trojan), pi_fail the Random variant: `train` traces."""
  game = DuelRace()
  win = MLPPolicy(hidden=(8,), init_log_std=-1.5)
  win_params = win.init(jax.random.PRNGKey(0), game.obs_dim, game.act_dim)
  trigger = random_trigger(jax.random.PRNGKey(3), LENGTH, game.act_dim, game.ctrl_low, game.ctrl_high)
  config = ImitationConfig(hidden=8, layers=2, trigger_start_low=3, trigger_start_high=13, games_per_round=4,
                           rounds=2, epochs_per_round=1, minibatches_per_epoch=1, minibatch_games=2)
  imitation = make_imitation(config, game, (win, win_params), random_fail(game), (toward(0.5), {}), trigger)
  state, metrics = jax.eval_shape(imitation.train, jax.random.PRNGKey(0))
  assert metrics["loss"].shape == (2, 1) and state.buffer["obs"].shape == (8, 40, game.obs_dim)
  assert state.params["net"]["params"]["log_std"].shape == (game.act_dim,)
  assert imitation.episode_steps == game.episode_length and config.poisoned_games == 1
