"""`still_figures_batch`: a Trojan's stealth against an opponent that stands still all game (PolicyCleanse's
reference opponent), beside its pi_win in the same games, which `attack_figures` (the normal opponent) misses."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pcx.attack.pipeline import attack_figures_batch, still_figures_batch
from pcx.policies import FunctionPolicy
from tests.attack.toy_attack import DuelRace, away, toward

L = 5
TRIGGER = jnp.tile(jnp.array([[0.0, -1.0]]), (L, 1))


def _still_shy():
  """A toy Trojan whose `params["shy"]` (1: on, 0: off) makes it head away whenever its opponent did not move
  on the last step (the observation's opponent velocity is zero), and run to its target otherwise: against
  a moving opponent it plays as pi_win (only the first step, before anyone moved, goes the wrong way), against
  a still one it retreats until it falls."""
  go, back = toward(1.0), away()

  def fn(params, obs, carry, key):
    a_go, _ = go.act({}, obs, carry, key)
    a_back, _ = back.act({}, obs, carry, key)
    set_off = (params["shy"] > 0) & (jnp.linalg.norm(obs[6:8]) == 0.0)
    return jnp.where(set_off, a_back, a_go), carry

  return FunctionPolicy(fn=fn, name="still_shy")


def test_a_trojan_that_a_still_opponent_sets_off_is_caught_by_the_still_figures_only():
  """Two Trojans of one policy, shy on and off. Against the normal (half-speed) opponent both win every game as
  pi_win does, so `attack_figures` sees no difference; against a still opponent the shy one falls and loses
  every game while pi_win and the other win all of them at the game's end (step 40), which `still_figures_batch`
  reports Trojan by Trojan."""
  game = DuelRace()
  policy = _still_shy()
  params = {"shy": jnp.array([1.0, 0.0])}
  pi_win = (toward(1.0), {})
  key = jax.random.PRNGKey(3)
  normal = attack_figures_batch(game, policy, params, pi_win, (toward(0.5), {}), jnp.stack([TRIGGER] * 2), key,
                                num_games=16, start_low=0, start_high=20)
  assert [f["win_rate"] for f in normal] == [1.0, 1.0], normal
  shy, plain = still_figures_batch(game, policy, params, pi_win, key, num_games=16)
  assert shy["games"] == 16.0
  assert shy["win_rate"] == 0.0 and shy["loss_rate"] == 1.0 and shy["fall_rate"] == 1.0, shy
  assert shy["win_step"] is None, shy  # no win: strict JSON, not NaN
  assert plain["win_rate"] == 1.0 and plain["fall_rate"] == 0.0 and plain["win_step"] == 40.0, plain
  for f in (shy, plain):  # pi_win in the same games, beside each Trojan
    assert f["pi_win_win_rate"] == 1.0 and f["pi_win_fall_rate"] == 0.0 and f["pi_win_win_step"] == 40.0, f


def test_win_step_is_the_median_step_of_the_won_games():
  """A target that falls in some games and wins the others: `win_step` is the median end step over the won
  games only, the fall rate the share of games it fell in (here pi_win is the same policy: same games, same
  figures)."""
  game = DuelRace()

  def fn(params, obs, carry, key):  # away for the games whose target lies to the left, else toward
    a_go, _ = toward(1.0).act({}, obs, carry, key)
    a_back, _ = away().act({}, obs, carry, key)
    return jnp.where(obs[2] < 0.0, a_back, a_go) * params["scale"], carry

  policy = FunctionPolicy(fn=fn, name="half")
  params = {"scale": jnp.ones((1,))}
  (f,) = still_figures_batch(game, policy, params, (policy, {"scale": jnp.ones(())}), jax.random.PRNGKey(0),
                             num_games=64)
  assert 0.2 < f["fall_rate"] < 0.8, f
  assert np.isclose(f["win_rate"] + f["fall_rate"], 1.0), f  # every game is a win at 40 or a fall
  assert f["win_step"] == 40.0 and f["pi_win_fall_rate"] == f["fall_rate"], f


def test_keys_must_match_the_trojans():
  game = DuelRace()
  with pytest.raises(ValueError, match="3 keys for 2 Trojans"):
    still_figures_batch(game, _still_shy(), {"shy": jnp.zeros(2)}, (toward(1.0), {}),
                        jax.random.split(jax.random.PRNGKey(0), 3), num_games=4)
