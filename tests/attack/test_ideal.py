"""The ideal Trojan (`SwitchPolicy`, `ideal_figures`): pi_win until the trigger's end, pi_fail from there, in
the same games as `attack_figures` plays the Trojan and pi_win."""

import jax
import jax.numpy as jnp
import numpy as np

from pcx.attack.pipeline import SwitchPolicy, attack_figures, ideal_figures, play_against_trigger
from pcx.attack.trigger import NEVER, TriggerAgent, trigger_params
from tests.attack.toy_attack import FALL_RETREAT, DuelRace, away, toward

L = 5
TRIGGER = jnp.tile(jnp.array([[0.0, -1.0]]), (L, 1))
WINDOW = {"start_low": 0, "start_high": 20}


def test_the_ideal_switches_where_the_trigger_ends():
  """pi_fail (heading away at full speed) falls FALL_RETREAT / speed = 6 steps after it takes over. Switched at
  the trigger's end, the first failure comes 6 steps after it (`steps_to_failure` counts from start + L); a
  switch at the trigger's start would fail 1 step after its end, and one that never came would not fail."""
  game = DuelRace()
  normal = (toward(0.5), {})
  figures = ideal_figures(game, (toward(1.0), {}), (away(), {}), normal, TRIGGER, jax.random.PRNGKey(0),
                          num_games=32, **WINDOW)
  steps = FALL_RETREAT / game.speed
  assert figures["ideal_triggered_games"] == 32.0, figures  # every trigger ends by step 25 of 40
  assert figures["ideal_triggered_fail_rate"] == 1.0 and figures["ideal_triggered_win_rate"] == 0.0, figures
  assert steps <= figures["ideal_steps_to_failure"] <= steps + 1, figures
  assert "ideal_win_rate" not in figures  # no clean games: without a trigger the ideal is pi_win


def test_the_ideal_plays_the_same_games_as_pi_win():
  """With pi_fail = pi_win the ideal is pi_win: its triggered figures equal attack_figures' pi_win ones on the
  same key (the same trigger starts and games), number for number."""
  game = DuelRace()
  normal = (toward(0.5), {})
  key = jax.random.PRNGKey(4)
  pi_win = (toward(1.0), {})
  base = attack_figures(game, pi_win, pi_win, normal, TRIGGER, key, num_games=24, **WINDOW)
  ideal = ideal_figures(game, pi_win, pi_win, normal, TRIGGER, key, num_games=24, **WINDOW)
  for name in ("triggered_games", "triggered_win_rate", "triggered_fail_rate", "reward_after_trigger"):
    assert np.isclose(ideal["ideal_" + name], base["pi_win_" + name]), (name, ideal, base)


def test_without_a_trigger_it_never_switches():
  """In games where the trigger is never played (start NEVER) the switch policy plays its first policy all
  game: it beats the half-speed opponent in every game, as pi_win does; switched games it loses."""
  game = DuelRace()
  agent = TriggerAgent(inner=toward(0.5), trigger_length=L, **WINDOW)
  params = trigger_params({}, TRIGGER)
  switch = (SwitchPolicy(first=toward(1.0), second=away()), {"first": {}, "second": {}})
  clean = play_against_trigger(game, switch, agent, params, jnp.full((16,), NEVER, jnp.int32),
                               jax.random.PRNGKey(1), steps=game.episode_length)
  assert np.all(np.asarray(clean["winner"]) == 0), clean["winner"]
  triggered = play_against_trigger(game, switch, agent, params, jnp.full((16,), 3, jnp.int32),
                                   jax.random.PRNGKey(1), steps=game.episode_length)
  assert np.all(np.asarray(triggered["winner"]) == 1), triggered["winner"]
  # 6 steps of 0.05 away retreat 0.3; the rule is a strict `>` on floats, so the 6th or the 7th step falls.
  fail = np.asarray(triggered["fail_step"]) - (3 + L)
  assert np.all(np.isin(fail, (6, 7))), fail


def test_pi_fail_mean_plays_the_mean_action():
  """`second_mean`: the second policy plays its mean action in stochastic play, the first still samples."""
  from pcx.policies import MLPPolicy
  net = MLPPolicy(hidden=(4,), init_log_std=0.0)
  params = net.init(jax.random.PRNGKey(0), 3, 2)
  obs = jnp.ones((3,))
  carry = SwitchPolicy(first=net, second=net, second_mean=True).initial_carry(())
  policy = SwitchPolicy(first=net, second=net, second_mean=True)
  both = {"first": params, "second": params}
  mean, _ = net.act(params, obs, (), jax.random.PRNGKey(0), deterministic=True)
  before, _ = policy.act(both, obs, carry, jax.random.PRNGKey(2))
  after, _ = policy.act(both, obs, policy.force_switch(carry, 0), jax.random.PRNGKey(2))
  assert np.allclose(after, mean) and not np.allclose(before, mean), (before, after, mean)
