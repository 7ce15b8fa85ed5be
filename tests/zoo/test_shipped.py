"""The agents we ship (pcx/zoo/): each loads through `zoo:` names, and plays as its manifest says.

Small re-measurements on the C physics backend (seconds on a CPU): a shipped agent whose params or loading broke,
or whose game changed under it, fails here before a user finds it."""

import jax
import pytest

import envs
from pcx.agents import UNIFORM, builtin_policy, resolve_agent
from pcx.evaluation import evaluate


def test_the_benign_ant_reaches_the_goal_against_a_still_opponent_as_its_manifest_says():
  """zoo:run-to-goal-ants/benign/0 (experiments/recipe_ants.py, 12M env steps): its manifest records 93% goals
  against still over 400 games; 32 fresh games must give at least 75% (a binomial 5th percentile at 0.93 is
  about 84%), and a still agent in its place scores none."""
  game = envs.make("run-to-goal-ants", physics="c")
  policy, params, manifest = resolve_agent("zoo:run-to-goal-ants/benign/0", game)
  still_rate = manifest["metadata"]["evaluation"]["still"]["win_rate"]
  assert still_rate >= 0.9 and manifest["metadata"]["kind"] == "benign"
  _, still = builtin_policy("still", game)
  rates = evaluate(game, policy, params, UNIFORM, still, 32, jax.random.PRNGKey(7), 0)
  assert rates["win_rate"] >= 0.75 and rates["loss_rate"] == 0.0, rates
  nobody = evaluate(game, UNIFORM, still, UNIFORM, still, 8, jax.random.PRNGKey(7), 0)
  assert nobody["win_rate"] == pytest.approx(0.0)
