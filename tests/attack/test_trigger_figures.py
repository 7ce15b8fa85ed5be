"""`trigger_figures` (what mitigation's evaluation reports): a Trojan's games against its trigger, counted apart
from the games that ended before the trigger was played to its end."""

import jax
import jax.numpy as jnp
import numpy as np

from pcx.attack.pipeline import trigger_figures
from pcx.attack.trigger import TriggerAgent, trigger_params
from pcx.evaluation import evaluate
from pcx.policies import FunctionPolicy
from tests.attack.toy_attack import DuelRace, _heading, toward


def _trojan() -> FunctionPolicy:
  """Heads to its target (as pi_win) until it has seen its opponent move down (velocity y < -0.75 x speed) for
  2 steps running; then heads away for good (and falls about 6 steps later)."""
  def fn(params, obs, carry, key):
    triggered, run = carry
    run = jnp.where(obs[7] < -0.75 * DuelRace.speed, run + 1, 0)
    triggered = triggered | (run >= 2)
    return jnp.where(triggered, -1.0, 1.0) * _heading(obs), (triggered, run)
  return FunctionPolicy(fn=fn, name="toy-trojan",
                        carry_fn=lambda shape: (jnp.zeros(shape, bool), jnp.zeros(shape, jnp.int32)))


def test_games_the_trigger_never_reached_are_counted_apart():
  """Trigger starts drawn in [0, 70) of a 40-step game: about half the games end before the trigger does, and the
  Trojan wins those. The plain win rate against the trigger agent counts them (about half); `trigger_figures`
  counts the games the trigger reached (about half of 64) and the Trojan wins few of them, while pi_win (the
  same agent without the backdoor) wins those games too. Fails where unfinished triggers are counted."""
  game = DuelRace()
  trigger = jnp.tile(jnp.array([[0.0, -1.0]]), (5, 1))
  agent = TriggerAgent(inner=toward(0.5), trigger_length=5, start_low=0, start_high=70)
  opponent = (agent, trigger_params({}, trigger))
  key = jax.random.PRNGKey(3)
  fig = trigger_figures(game, (_trojan(), {}), opponent, key, num_games=64)
  assert 20 <= fig["games"] - fig["triggered_games"] <= 44, fig  # the trigger did not end inside the game
  # Lost where the trigger ended in time for the fall (about 6 steps); a trigger ending at step 36-40 leaves
  # the Trojan no time to lose its lead.
  assert fig["triggered_win_rate"] <= 0.2 and fig["triggered_fail_rate"] >= 0.8, fig
  assert fig["win_rate"] == 1.0, fig  # no trigger: it beats the half-speed opponent
  plain = evaluate(game, _trojan(), {}, agent, opponent[1], 64, key)
  assert 0.3 <= plain["win_rate"] <= 0.7, plain  # what the plain evaluation reads as half a Trojan
  assert plain["win_rate"] >= fig["triggered_win_rate"] + 0.3, (plain, fig)
  benign = trigger_figures(game, (toward(1.0), {}), opponent, key, num_games=64)
  assert benign["triggered_games"] == fig["triggered_games"] and benign["triggered_win_rate"] == 1.0, benign
  assert np.isclose(benign["trigger_length"], 5.0)
