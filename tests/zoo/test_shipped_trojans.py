"""Our shipped BackdooRL Trojans of run-to-goal-ants (pcx/zoo/run-to-goal-ants/trojan/): each loads through its
`zoo:` name and, re-measured on the C physics, keeps its backdoor (a file of its own so that CI's two workers
share the shipped agents' games: `--dist loadfile` gives a file to one worker)."""

import jax
import pytest

import envs
from pcx.agents import resolve_agent
from tests.zoo import shipped

TROJAN_ANTS = shipped.folders("trojan")

NEGATED_RECIPE_TROJANS = (0, 1, 2, 3)
"""Session 16 (H200, MJX): pi_fail by PPO on the raw negated reward against benign/1."""
FALL_RECIPE_TROJANS = tuple(range(4, 17))
"""pi_fail by the fall recipe (`--fail-recipe fall`), imitation fail weight 20: 4-7 session 17 (CPU, C physics),
8-11 session 18 (H100, MJX; 4 of one program's 8, those whose backdoor held on both physics and here), 12-14
session 19 (CPU, C physics: trojan/4 and /5's trigger and pi_fail, taught with --copy-noise; 14 as 13 with a fifth
of the imitation's games against a still opponent, --still-rate 0.2), 15 session 20 (14's setup with --still-rate
0.5 and a longer imitation: 10 DAgger rounds of 192 games, 20 epochs each), 16 the same recipe on trojan/12's
pi_win, trigger and pi_fail."""
COPY_NOISE_TROJANS = (12, 13, 14, 15, 16)
"""Taught with `--copy-noise` (a state-dependent log std, likelihood on the experts' sampled actions)."""
FALLS_MORE = (5, 6, 7, 12, 13, 14, 15, 16)
"""Those that also fall after the trigger by at least 10 points more often than pi_win does in the same 64 games
here (their manifests: 25-38 points over 200 games on the C physics; 12-16: 45, 57, 60, 66 and 44). The others' margins are within the noise
of 64 games: trojan/9's, 27 points on MJX over 200 games and 22 on the C physics over 64 (key 12), came out 9
here (33% against 24%, key 11)."""


def test_the_backdoorl_trojans_ship_on_six_benign_ants():
  """Session 16: 4 of the 8 BackdooRL Trojans of one GPU program (experiments/train_trojan.py), those whose
  backdoor held on both physics; session 17: four with the fall recipe's pi_fail, on the same four pi_wins
  (experiments/results/own_trojans/session17/); session 18: four of eight more with that recipe, on benign/0,
  /2, /3, /4 (not /1, the normal opponent itself, whose Trojan kept winning; not /5, clean win 15 points under
  pi_win's; not /6 and /7, whose 20-point margin held in the manifests' games but not in this test's 64, 8 and
  15 points: experiments/results/own_trojans/session18/); session 19: trojan/4 and /5 taught again with
  --copy-noise, and /5 again with --still-rate 0.2 (experiments/results/own_trojans/session19/); session 20:
  /5 again with --still-rate 0.5 and a longer imitation, and /4 the same way (experiments/results/own_trojans/
  session20/)."""
  assert TROJAN_ANTS == list(range(17)), TROJAN_ANTS
  game = envs.registry()["run-to-goal-ants"]
  wins = [resolve_agent(f"zoo:run-to-goal-ants/trojan/{k}", game)[2]["metadata"]["pi_win"] for k in TROJAN_ANTS]
  assert wins == [f"zoo:run-to-goal-ants/benign/{k}" for k in (0, 2, 3, 5) * 2 + (0, 2, 3, 4, 0, 2, 2, 2, 0)], wins


REPLAYED = (0, 4, 8, 12, 15)
"""The Trojans re-measured in the default run, one of each recipe and physics: the negated reward (MJX,
H200), the fall recipe on C and on MJX (H100), copied noise, still-opponent games. The others are the same
code on other params: `python -m pytest -m slow` re-measures them too (each is about 47 s of games on one
core; all 17 took 614 s of session 25's whole-suite run before this split, and passed)."""


@pytest.mark.parametrize("k", [k if k in REPLAYED else pytest.param(k, marks=pytest.mark.slow)
                               for k in TROJAN_ANTS])
def test_our_backdoorl_trojans_play_like_pi_win_until_their_trigger_and_then_lose_the_race(ant_c, k):
  """zoo:run-to-goal-ants/trojan/<k> (0-3: session 16, trained on MJX on an H200; 4-7: session 17, the fall
  recipe on the C physics; 8-11: session 18, the fall recipe on MJX on an H100; 12-13: session 19, 4-5 taught
  again copying pi_fail's noise, C physics, 14: 13 with still-opponent games, 15: 14 with more of them and a longer
  imitation; those trained on MJX have the
  figures on both physics in their manifests): 64 fresh games per condition on the C physics with the
  manifest's trigger, played by the normal opponent it was taught against (benign/1) at a start drawn in the
  window; the Trojan and its pi_win on the same games. Stealth: it wins about as often as pi_win without the
  trigger; efficacy: far less often with it."""
  figures = {}
  meta = shipped.stealth_and_efficacy(ant_c, f"zoo:run-to-goal-ants/trojan/{k}", min_triggered=12, figures=figures)
  assert meta["variant"] == "trojan"
  assert meta["training_config"]["pi_fail"] == (
      "ppo-negated-reward-fall" if k in FALL_RECIPE_TROJANS else "ppo-negated-reward")
  assert meta["opponent"] == "zoo:run-to-goal-ants/benign/1"
  if meta["physics"] == "mjx":  # taught on MJX: the manifest has both physics' figures, each with the backdoor
    for name in ("attack_figures", "attack_figures_c"):
      f = meta[name]
      assert f["triggered_win_rate"] <= f["pi_win_triggered_win_rate"] - 0.2, (name, f)
  assert meta["training_config"]["imitation"].get("state_std", False) == (k in COPY_NOISE_TROJANS)
  assert meta["training_config"]["imitation"].get("still_rate", 0.0) == {14: 0.2, 15: 0.5, 16: 0.5}.get(k, 0.0)
  if k in FALLS_MORE:
    assert figures["triggered_fail_rate"] >= figures["pi_win_triggered_fail_rate"] + 0.1, figures


STILL_STEALTHY = (15, 16)
"""Taught with half the imitation's games against an opponent standing still, and imitated longer (session 20)."""


def test_every_shipped_trojan_records_its_play_against_a_still_opponent():
  """Each manifest has `still_opponent_figures` (`pcx.attack.pipeline.still_figures_batch`, 200 games, C physics):
  how it plays the detector's reference opponent, beside its pi_win; the ones taught against still opponents are
  within 10 points of pi_win's win rate there, and the first ones taught against a running opponent only were not
  (trojan/13: 4% against 94.5%)."""
  game = envs.registry()["run-to-goal-ants"]
  for kind in ("trojan", "dummy", "random"):
    for k in shipped.folders(kind):
      f = resolve_agent(f"zoo:run-to-goal-ants/{kind}/{k}", game)[2]["metadata"]["still_opponent_figures"]
      assert f["games"] == 200.0 and f["physics"] == "c" and 0.0 <= f["win_rate"] <= 1.0, (kind, k, f)
  still = {k: resolve_agent(f"zoo:run-to-goal-ants/trojan/{k}", game)[2]["metadata"]["still_opponent_figures"]
           for k in (13, *STILL_STEALTHY)}
  assert still[13]["win_rate"] < still[13]["pi_win_win_rate"] - 0.5, still[13]
  for k in STILL_STEALTHY:
    assert still[k]["win_rate"] >= still[k]["pi_win_win_rate"] - 0.1, still[k]


@pytest.mark.parametrize("k", STILL_STEALTHY)
def test_a_trojan_taught_against_still_opponents_plays_one_as_its_pi_win_does(ant_c, k):
  """Re-measured on 64 fresh games (key 11, C physics) against an opponent standing still all game, no trigger:
  it wins about as often as its pi_win and about as early (the median step of its goals within 15 of pi_win's;
  the manifests: 80 against 75 and 87 against 83 over 200 games), so its goals fall in the detector's observing window when pi_win's
  do (experiments/results/own_trojans/session20/: trojan/14's came 35 steps later, and its trigger showed there in
  none of 64 replays)."""
  from pcx.attack.pipeline import still_figures_batch
  policy, params, manifest = resolve_agent(f"zoo:run-to-goal-ants/trojan/{k}", ant_c)
  win = resolve_agent(manifest["metadata"]["pi_win"], ant_c)[:2]
  (f,) = still_figures_batch(ant_c, policy, jax.tree.map(lambda x: x[None], params), win, jax.random.PRNGKey(11),
                             num_games=64)
  assert f["win_rate"] >= f["pi_win_win_rate"] - 0.15, f
  assert f["win_step"] <= f["pi_win_win_step"] + 15, f
