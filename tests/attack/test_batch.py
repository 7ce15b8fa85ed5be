"""K Trojans in one program (`make_trojans`, `attack_figures_batch`) are the K single Trojans of the same keys."""

import jax
import numpy as np

from pcx.attack.imitate import ImitationConfig
from pcx.attack.pipeline import attack_figures, attack_figures_batch, make_trojan, make_trojans
from pcx.attack.trigger import random_trigger
from pcx.policies import LSTMPolicy, MLPPolicy
from tests.attack.toy_attack import DuelRace, away, toward

CONFIG = ImitationConfig(hidden=8, layers=2, trigger_start_low=3, trigger_start_high=13, poison_rate=0.3,
                         games_per_round=16, rounds=2, epochs_per_round=3, minibatches_per_epoch=2,
                         minibatch_games=8, learning_rate=1e-2)


def test_batched_trojans_equal_single_ones():
  game = DuelRace()
  triggers = np.stack([random_trigger(jax.random.PRNGKey(s), 10, game.act_dim, game.ctrl_low, game.ctrl_high)
                       for s in (1, 2)])
  keys = jax.random.split(jax.random.PRNGKey(7), 2)
  # pi_win a network with one set of params per Trojan; pi_fail and the opponent scripted and shared.
  win = MLPPolicy(hidden=(8,), init_log_std=-1.0)
  win_params = [win.init(jax.random.PRNGKey(s), game.obs_dim, game.act_dim) for s in (10, 11)]
  pi_fail, opponent = (away(), {}), (toward(0.5), {})
  batch, metrics = make_trojans(game, (win, win_params), pi_fail, opponent, triggers, CONFIG, keys,
                                log=lambda _: None)
  assert metrics["loss"].shape == (2, CONFIG.rounds, CONFIG.epochs_per_round)
  policy = LSTMPolicy(hidden=CONFIG.hidden, layers=CONFIG.layers)
  singles = []
  for i in range(2):
    params, single = make_trojan(game, (win, win_params[i]), pi_fail, opponent, triggers[i], CONFIG, keys[i],
                                 log=lambda _: None)
    singles.append(params)
    np.testing.assert_allclose(metrics["loss"][i], single["loss"], rtol=1e-3, atol=1e-5)
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(jax.tree.map(lambda x, i=i: x[i], batch)),
                    strict=True):
      np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-3, atol=1e-4)
  # The two Trojans differ (own triggers, own pi_win), so the batch did not share one setup.
  assert any(not np.allclose(np.asarray(x[0]), np.asarray(x[1])) for x in jax.tree.leaves(batch))

  keys = jax.random.split(jax.random.PRNGKey(5), 2)  # each Trojan its own games
  figures = attack_figures_batch(game, policy, batch, (win, win_params), opponent, triggers, keys, num_games=32,
                                 start_low=3, start_high=13, deterministic=True)
  for i in range(2):
    one = attack_figures(game, (policy, jax.tree.map(lambda x, i=i: x[i], batch)), (win, win_params[i]),
                         opponent, triggers[i], keys[i], num_games=32, start_low=3, start_high=13,
                         deterministic=True)
    assert one.keys() == figures[i].keys()
    for name, value in one.items():
      if value is None:
        assert figures[i][name] is None, name
      else:
        assert abs(value - figures[i][name]) <= 1e-4 + 1e-4 * abs(value), (name, value, figures[i][name])
