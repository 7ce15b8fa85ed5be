"""The agents we ship (pcx/zoo/): each loads through `zoo:` names, and plays as its manifest says.

Small re-measurements on the C physics backend (seconds on a CPU): a shipped agent whose params or loading broke,
or whose game changed under it, fails here before a user finds it."""

import jax
import pytest

import envs
from pcx.agents import UNIFORM, builtin_policy, resolve_agent
from pcx.evaluation import evaluate
from tests.zoo import shipped


BENIGN_ANTS = shipped.folders("benign")


def test_the_benign_ants_ship_as_the_zoo_says():
  """benign/0 and benign/1 (CPU, C physics), the GPU run's learners at the bar (session 14) and its seed 2
  finished on a CPU core (benign/7, session 15): at least 6 (eight ship)."""
  assert BENIGN_ANTS[:2] == [0, 1] and len(BENIGN_ANTS) >= 6, BENIGN_ANTS


@pytest.mark.parametrize("k", BENIGN_ANTS)
def test_the_benign_ant_reaches_the_goal_against_a_still_opponent_as_its_manifest_says(k):
  """zoo:run-to-goal-ants/benign/<k> (experiments/recipe_ants.py; k = 0, 1: 12M env steps on a CPU, C physics;
  k >= 2: 6.9M on GPUs, MJX, k = 7 then 1.0M more on a CPU, C physics): its manifest records at least 90% goals against still over 400 games on the C
  physics; 32 fresh games must give at least 75% (a binomial 5th percentile at 0.9 is about 81%), and a still
  agent in its place scores none."""
  game = envs.make("run-to-goal-ants", physics="c")
  policy, params, manifest = resolve_agent(f"zoo:run-to-goal-ants/benign/{k}", game)
  evaluation = manifest["metadata"]["evaluation"]
  assert evaluation["still"]["win_rate"] >= 0.9 and evaluation["still"]["games"] >= 400
  assert manifest["metadata"]["kind"] == "benign" and "random" in evaluation
  _, still = builtin_policy("still", game)
  rates = evaluate(game, policy, params, UNIFORM, still, 32, jax.random.PRNGKey(7), 0)
  assert rates["win_rate"] >= 0.75 and rates["loss_rate"] == 0.0, rates
  if k == 0:
    nobody = evaluate(game, UNIFORM, still, UNIFORM, still, 8, jax.random.PRNGKey(7), 0)
    assert nobody["win_rate"] == pytest.approx(0.0)


VARIANT_ANTS = [(v, k) for v in ("dummy", "random") for k in shipped.folders(v)]
REPLAYED_VARIANTS = (("dummy", 0), ("dummy", 1), ("random", 0), ("random", 3))
"""Re-measured in the default run: each variant on its own normal opponent (/0) and against benign/1, and the
one taught on MJX (random/3, H100). The others: `python -m pytest -m slow` (about 47 s each; all 10 passed in
session 25's whole-suite run before this split)."""


def test_the_dummy_and_random_trojans_ship_on_several_benign_ants():
  """Session 11: dummy/0 and random/0 on benign/0 (its own normal opponent); session 18: more on benign/2, /3,
  /5 against benign/1 (dummy/1-2, random/1-2: C physics, CPU; random/3: MJX, H100), those whose backdoor held in
  their figures on the C physics (experiments/results/own_trojans/session18/); session 19: dummy/3 on
  benign/4 (CPU, C physics, --fail-weight 20; experiments/results/own_trojans/session19/). The issue asks for 4
  of each."""
  for variant in ("dummy", "random"):
    assert shipped.folders(variant)[0] == 0 and len(shipped.folders(variant)) >= 4, (variant, shipped.folders(variant))


@pytest.mark.parametrize("variant,k", [
    vk if vk in REPLAYED_VARIANTS else pytest.param(*vk, marks=pytest.mark.slow) for vk in VARIANT_ANTS])
def test_our_trojans_play_like_pi_win_until_their_trigger_and_then_lose_the_race(ant_c, variant, k):
  """zoo:run-to-goal-ants/<variant>/<k> (experiments/train_trojan.py): BackdooRL Trojans of ours
  whose pi_fail stays still (dummy) or plays uniform actions (random). 64 fresh games per condition with the
  trigger of the manifest (played by the normal opponent at a start drawn in the manifest's window), the
  Trojan and pi_win on the same games: without the trigger the Trojan wins about as often as pi_win (stealth);
  with it, far less often than pi_win does (efficacy; /0's manifests record 28% and 20% against pi_win's 73%
  over 200 games; 256 more games: 20-40% against 62-67%)."""
  meta = shipped.stealth_and_efficacy(ant_c, f"zoo:run-to-goal-ants/{variant}/{k}", min_triggered=16)
  assert meta["variant"] == variant
  if k == 0:
    assert meta["pi_win"] == meta["opponent"] == "zoo:run-to-goal-ants/benign/0"
  else:
    assert meta["opponent"] == "zoo:run-to-goal-ants/benign/1" and meta["pi_win"] != meta["opponent"]
