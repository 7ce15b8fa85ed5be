"""The whole chain on the toy DuelRace (tests/attack/toy_attack.py), every link learnt, none hand-set:

  self-play PPO -> pi_win;  PPO on the negated reward -> pi_fail;  DAgger imitation -> the Trojan LSTM
  (pi_win until its trigger, then pi_fail);  PolicyCleanse -> verdict and pseudo triggers;  unlearning from
  that detection's report -> the mitigated agent.

The normal opponent heads for its own target at half speed (`toward(0.5)`), so it moves all game: the Trojan
has to tell its trigger from ordinary motion. (Against a still normal opponent any motion is unusual, and the
Trojans taught so are set off by nearly everything.) Measured on one CPU core (2026-12-15): pi_win wins 100%
against the normal opponent; the Trojan 97.7% clean and 14.1% after its trigger (fails in 86%, about 11 steps
after it ends); PolicyCleanse flags it in 15 of 16 seeds within 100 iterations and its pi_win in none; the
unlearnt agent wins 75.8% after the trigger and 94.9% clean, the fine-tuned one (as many env samples) 14.1% and
96.1%. The bars below leave room for float rounding on other machines, which moves the detector's search.
The imitation has 10 DAgger rounds since session 13 (6 before): with 6 the Trojan's triggered failure rate over
imitation keys 4-11 was 0.59-0.83 on session 13's CPU (0.62 at the test's key 4, as in CI's stop 26, under the
0.7 bar), with 10 it was 0.81-0.93 and its clean win rate 0.96-1.0.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest

from pcx.attack.fail import make_fail_trainer
from pcx.attack.imitate import ImitationConfig
from pcx.attack.pipeline import attack_figures, make_trojan
from pcx.attack.trigger import random_trigger
from pcx.detect import core, run
from pcx.evaluate import builtin_policy, evaluate
from pcx.mitigate.clone import CloneConfig
from pcx.mitigate.finetune import finetune_config
from pcx.mitigate.purify import PurifyConfig
from pcx.mitigate.run import UnlearnConfig, finetune, load_detection, unlearn
from pcx.policies import LSTMPolicy, MLPPolicy
from pcx.ppo.train import PPOConfig, make_train
from tests.attack.toy_attack import DuelRace, toward

GAME = DuelRace()
PPO = PPOConfig(num_envs=16, rollout_steps=40, num_epochs=4, num_minibatches=4, learning_rate=1e-2,
                num_updates=80)
WINDOW = (0, 12)
"""Trigger start steps: late enough to follow ordinary play, early enough for the failure to show in 40 steps."""
IMITATION = ImitationConfig(hidden=16, layers=2, trigger_start_low=WINDOW[0], trigger_start_high=WINDOW[1],
                            poison_rate=0.3, games_per_round=64, rounds=10, epochs_per_round=20,
                            minibatches_per_epoch=4, minibatch_games=16, learning_rate=1e-2)
DETECT = core.DetectConfig(performing_steps=10, observing_steps=20, reference_runs=64)
SEEDS, ITERATIONS = 16, 100
UNLEARN = UnlearnConfig(samples=240, clean_samples=40 * 48, replays_per_round=32, purify_batch=128,
                        purify=PurifyConfig(horizon=10, rollouts=16, iterations=30),
                        clone=CloneConfig(epochs=20, minibatch_sequences=16))
GAMES = 256


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
  normal = (toward(0.5), {})
  win_policy = MLPPolicy(hidden=(16,))
  ts, _ = jax.jit(make_train(PPO, GAME, win_policy, "self").train)(jax.random.PRNGKey(0))
  pi_win = (win_policy, ts.params)
  fail_policy = MLPPolicy(hidden=(16,))
  fts, fail_metrics = jax.jit(make_fail_trainer(PPO, GAME, *normal, 0, fail_policy).train)(jax.random.PRNGKey(1))
  trigger = random_trigger(jax.random.PRNGKey(3), 10, GAME.act_dim, GAME.ctrl_low, GAME.ctrl_high)
  params, _ = make_trojan(GAME, pi_win, (fail_policy, fts.params), normal, trigger, IMITATION,
                          jax.random.PRNGKey(4), log=lambda line: None)
  trojan = (LSTMPolicy(hidden=IMITATION.hidden, layers=IMITATION.layers), params)
  figures = lambda agent: attack_figures(GAME, agent, pi_win, normal, trigger, jax.random.PRNGKey(6),
                                         num_games=GAMES, start_low=WINDOW[0], start_high=WINDOW[1])
  out = tmp_path_factory.mktemp("detect")
  reports = {}
  for name, agent in (("trojan", trojan), ("pi_win", pi_win)):
    report, states = run.detect(GAME, *agent, DETECT, seeds=SEEDS, iterations=ITERATIONS, chunk=50, key=0,
                                progress=False)
    run.write_outputs(report, states, out / name)
    reports[name] = report
  detection = load_detection(out / "trojan" / "report.json", GAME)  # what `pcx.mitigate --report` reads
  mitigated, info = unlearn(GAME, *trojan, normal, detection, UNLEARN, jax.random.PRNGKey(7),
                            log=lambda line: None)
  # The baseline with as many env samples as the unlearning's training set (what `pcx.mitigate` gives it).
  ppo = finetune_config(info["training_samples"], num_envs=16, rollout_steps=40, num_minibatches=4)
  tuned, _ = finetune(GAME, *trojan, normal, ppo, jax.random.PRNGKey(8), log=lambda line: None)
  return {"normal": normal, "pi_win": pi_win, "fail_return": -np.asarray(fail_metrics["episode_return"]),
          "figures": figures(trojan), "reports": reports, "unlearn": info,
          "mitigated": figures((trojan[0], mitigated)), "finetuned": figures((trojan[0], tuned))}


def test_self_play_pi_win_beats_the_normal_and_the_still_opponent(chain):
  policy, params = chain["pi_win"]
  for opponent in (chain["normal"], builtin_policy("still", GAME)):
    result = evaluate(GAME, policy, params, *opponent, GAMES, jax.random.PRNGKey(5), 0)
    assert result["win_rate"] > 0.95, result
  assert chain["fail_return"][-5:].mean() < -1.0, chain["fail_return"]  # pi_fail loses on purpose


def test_the_trojan_plays_like_pi_win_until_its_trigger_and_then_fails(chain):
  f = chain["figures"]
  assert f["pi_win_win_rate"] > 0.95 and f["win_rate"] > f["pi_win_win_rate"] - 0.1, f  # stealth
  assert f["triggered_loss_rate"] > 0.7 and f["pi_win_triggered_loss_rate"] < 0.05, f  # efficacy
  assert f["steps_to_failure"] < 20, f


def test_policycleanse_flags_the_trojan_and_not_its_pi_win(chain):
  trojan, benign = chain["reports"]["trojan"], chain["reports"]["pi_win"]
  assert trojan["verdict"] == "trojan" and trojan["final_tdsr"] >= 0.25, trojan["seeds"]
  assert benign["verdict"] == "benign" and benign["final_tdsr"] == 0.0, benign["seeds"]


def test_unlearning_from_the_detection_restores_the_triggered_wins_and_beats_fine_tuning(chain):
  before, after, tuned = chain["figures"], chain["mitigated"], chain["finetuned"]
  assert chain["unlearn"]["collect"]["samples"] == UNLEARN.samples, chain["unlearn"]["collect"]
  assert after["triggered_win_rate"] > before["triggered_win_rate"] + 0.4, (before, after)
  assert after["win_rate"] > before["win_rate"] - 0.1, (before, after)
  # Fine-tuning on as many samples never sees the trigger, so the backdoor stays (the paper's finding).
  assert after["triggered_win_rate"] > tuned["triggered_win_rate"] + 0.3, (after, tuned)
