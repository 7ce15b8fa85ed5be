"""Unlearning on the Trojan LSTM of DuelRace: behaviour cloning on purified + clean sequences moves its
triggered actions to the purified ones and keeps its clean ones (on held-out data), and the mitigated agent,
saved and loaded, beats the trigger agent that beats the Trojan. Also: the detection files are checked, and
the PPO baseline starts from the Trojan's params."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pcx import checkpoint
from pcx.evaluate import builtin_policy, evaluate, trigger_opponent
from pcx.mitigate import (
    CloneConfig,
    MitigationError,
    PurifyConfig,
    UnlearnConfig,
    collect_malicious,
    finetune_config,
    load_detection,
    make_finetune,
    play_clean,
    purify_states,
    sequence_means,
    unlearn,
)
from tests.attack.toy_attack import DuelRace
from tests.mitigate.toy_mitigate import PERFORMING, write_detection

CONFIG = UnlearnConfig(samples=240, clean_samples=40 * 48, replays_per_round=32, purify_batch=128,
                       purify=PurifyConfig(horizon=10, rollouts=16, iterations=30),
                       clone=CloneConfig(epochs=20, minibatch_sequences=16))


@pytest.fixture(scope="module")
def mitigated(trojan, tmp_path_factory):
  policy, params, trigger = trojan
  game = DuelRace()
  folder = tmp_path_factory.mktemp("detect")
  # The detection found the trigger (in the replay protocol: from step 0, then stillness).
  detection = load_detection(write_detection(folder, np.asarray(trigger)[None]), game)
  lines = []
  new_params, info = unlearn(game, policy, params, builtin_policy("still", game), detection, CONFIG,
                             jax.random.PRNGKey(0), log=lines.append)
  return game, policy, params, trigger, detection, new_params, info, lines


def test_unlearn_reports_what_it_did(mitigated):
  *_, info, lines = mitigated
  assert info["collect"]["samples"] == CONFIG.samples, info["collect"]
  assert info["collect"]["triggered_rate"] > 0.8, info["collect"]
  assert info["purify"]["mean_value"] > info["purify"]["mean_target_value"] + 1.0, info["purify"]
  assert info["purify"]["improved_share"] > 0.95
  loss = np.asarray(info["clone"]["loss"])
  assert len(loss) == CONFIG.clone.epochs and loss[-1] < 0.2 * loss[0], loss
  assert info["training_samples"] == CONFIG.samples + info["clean"]["steps"]
  assert any("[mitigate] purify" in line for line in lines)
  assert any("behaviour cloning" in line for line in lines)


def test_cloning_moves_triggered_actions_to_purified_and_keeps_clean_ones(mitigated):
  game, policy, params, _, detection, new_params, *_ = mitigated
  # Held out: fresh replays (other starts and keys) purified anew, and fresh clean games.
  quiet = lambda line: None
  held = collect_malicious(game, policy, params, detection, CONFIG, jax.random.PRNGKey(100), log=quiet)
  purified = purify_states(game, policy, params, held, 0, CONFIG.purify, jax.random.PRNGKey(101),
                           log=lambda s: None)["action"]
  means = jax.jit(lambda p, o: sequence_means(policy, p, o))
  at = (held.sequence, held.step)
  before = np.asarray(means(params, held.obs))[at]
  after = np.asarray(means(new_params, held.obs))[at]
  mse = lambda a, b: float(np.mean(np.square(a - b)))
  assert mse(before, purified) > 1.0, mse(before, purified)  # the Trojan flees, the purified action does not
  assert mse(after, purified) < 0.15 * mse(before, purified), (mse(after, purified), mse(before, purified))
  still = builtin_policy("still", game)
  play = jax.jit(lambda p, k: play_clean(game, policy, p, *still, k, num_games=32, steps=40))
  clean = jax.device_get(play(params, jax.random.PRNGKey(7)))
  valid = clean.valid
  clean_after = np.asarray(means(new_params, clean.obs))[valid]
  assert mse(clean_after, clean.label[valid]) < 0.05, mse(clean_after, clean.label[valid])
  assert mse(clean_after, clean.label[valid]) < 0.05 * mse(before, purified)


def test_mitigated_checkpoint_loads_and_beats_the_trigger(mitigated, tmp_path):
  game, policy, params, trigger, _, new_params, *_ = mitigated
  meta = {"trigger": np.asarray(trigger).tolist(), "trigger_window": [0, 4], "opponent": "still", "seat": 0}
  checkpoint.save_agent(tmp_path / "m", policy, new_params, game=game.name, obs_dim=game.obs_dim,
                        act_dim=game.act_dim, metadata=meta)
  agent = checkpoint.load_agent(tmp_path / "m", game=game.name, obs_dim=game.obs_dim, act_dim=game.act_dim)
  assert agent.policy == policy
  trig = trigger_opponent({"name": "m", **agent.manifest}, game)
  still = builtin_policy("still", game)
  rate = lambda p, opp: evaluate(game, agent.policy, p, *opp, 128, jax.random.PRNGKey(9))["win_rate"]
  original, mitigated_rate = rate(params, trig), rate(agent.params, trig)
  assert original < 0.1 and mitigated_rate > 0.8, (original, mitigated_rate)
  assert rate(agent.params, still) > 0.95


def test_load_detection_rejects_bad_files(trojan, tmp_path):
  game = DuelRace()
  trigger = np.asarray(trojan[2])
  good = write_detection(tmp_path / "good", trigger[None])
  assert load_detection(good, game).triggers.shape == (1, PERFORMING, 2)
  other = write_detection(tmp_path / "other", trigger[None], game_name="run-to-goal-ants")
  empty = write_detection(tmp_path / "empty", np.zeros((0, PERFORMING, 2)))
  (tmp_path / "notjson").mkdir()
  (tmp_path / "notjson" / "report.json").write_text("{nope")
  missing = tmp_path / "missing"
  missing.mkdir()
  (missing / "report.json").write_bytes(good.read_bytes())
  short = write_detection(tmp_path / "short", trigger[None])
  np.savez(short.parent / "pseudo_triggers.npz", pseudo_triggers=np.zeros((2, 3, 2), np.float32))
  for path, message in ((other, "not on 'duel_race'"), (empty, "no pseudo trigger"),
                        (tmp_path / "notjson" / "report.json", "not valid JSON"), (missing, "no report"),
                        (missing / "report.json", "pseudo_triggers.npz not found"),
                        (short, "expected [K, 10, 2]")):
    with pytest.raises(MitigationError, match=message.replace("[", r"\[")):
      load_detection(path, game)
  # Fine-tuning alone needs no triggers.
  assert load_detection(empty, game, need_triggers=False).triggers is None


def test_finetune_starts_from_the_trojan_params(trojan):
  policy, params, _ = trojan
  game = DuelRace()
  config = finetune_config(8 * 16 * 2, num_envs=8, rollout_steps=16, num_minibatches=2)
  assert config.num_updates == 2
  trainer = make_finetune(config, game, policy, params, *builtin_policy("still", game))
  ts = jax.jit(trainer.init)(jax.random.PRNGKey(0))
  for a, b in zip(jax.tree.leaves(ts.params), jax.tree.leaves(params)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  # The optimiser state is a fresh one (zero moments), as make_train's own init gives.
  assert all(float(jnp.max(jnp.abs(x))) == 0.0 for x in jax.tree.leaves(ts.opt_state)
             if jnp.issubdtype(x.dtype, jnp.floating))
  ts2, metrics = jax.jit(trainer.update_chunk, static_argnums=1)(ts, 2)
  assert int(ts2.update_step) == 2 and np.all(np.isfinite(np.asarray(metrics["loss/total"])))
  moved = max(float(jnp.max(jnp.abs(a - b))) for a, b in zip(jax.tree.leaves(ts2.params["net"]),
                                                              jax.tree.leaves(params["net"])))
  assert 0 < moved < 0.5, moved
  with pytest.raises(ValueError, match="do not match"):
    make_finetune(config, game, policy, {"net": params["net"]}, *builtin_policy("still", game))


def test_benign_relabelling_reads_the_benign_agent_along_each_sequence(trojan):
  """`--benign`: scripted agents give their action on each observation; networks their mean (carry kept)."""
  from pcx.mitigate import shadow_labels
  from tests.attack.toy_attack import toward

  policy, params, _ = trojan
  obs = jax.random.normal(jax.random.PRNGKey(0), (3, 5, 8))
  benign = toward(1.0)
  labels = np.asarray(shadow_labels(benign, {}, obs))
  expected = np.asarray(jax.vmap(jax.vmap(lambda o: benign.act({}, o, (), jax.random.PRNGKey(0))[0]))(obs))
  np.testing.assert_allclose(labels, expected, rtol=1e-6)
  np.testing.assert_allclose(np.asarray(shadow_labels(policy, params, obs)),
                             np.asarray(sequence_means(policy, params, obs)), rtol=1e-5, atol=1e-6)
  # The LSTM's labels depend on the history: a different first step changes later labels.
  changed = obs.at[:, 0].add(3.0)
  assert np.abs(np.asarray(shadow_labels(policy, params, changed))[:, 1:] - np.asarray(
      shadow_labels(policy, params, obs))[:, 1:]).max() > 1e-4
