"""`python -m experiments.train_trojan --smoke` runs the whole chain on a toy game, resumes by stage, and keeps the
ground-truth trigger out of the Trojan's params (it lives in the manifest metadata only)."""

import importlib
import inspect
import json

import jax
import numpy as np

from pcx import checkpoint
from pcx.detect.core import make_detector
from pcx.policies import LSTMPolicy, MLPPolicy
from tests.attack.toy_attack import DuelRace



def _script():
  return importlib.import_module("experiments.train_trojan")


def _contains(haystack: np.ndarray, needle: np.ndarray, atol=1e-6) -> bool:
  """True if `needle` (flattened) occurs as a contiguous run in `haystack` (flattened)."""
  h, n = haystack.ravel(), needle.ravel()
  if h.size < n.size:
    return False
  windows = np.lib.stride_tricks.sliding_window_view(h, n.size)
  return bool(np.any(np.all(np.abs(windows - n) <= atol, axis=1)))


def _save_win(tmp_path, game):
  """A tiny benign agent for the toy game: pi_win of the runs below."""
  win = tmp_path / "pi_win"
  policy = MLPPolicy(hidden=(8,))
  checkpoint.save_agent(win, policy, policy.init(jax.random.PRNGKey(0), game.obs_dim, game.act_dim),
                        game=game.name, obs_dim=game.obs_dim, act_dim=game.act_dim)
  return win


def test_smoke_chain_saves_a_trojan_without_the_trigger_in_its_params(tmp_path, capsys):
  game = DuelRace()
  win = _save_win(tmp_path, game)
  out = tmp_path / "trojan"
  argv = ["--game", "tests.attack.toy_attack:DuelRace", "--pi-win", str(win), "--variant", "trojan",
          "--trigger-length", "10", "--seed", "3", "--out", str(out), "--smoke"]
  script = _script()
  assert script.main(argv) == 0
  first = capsys.readouterr().err
  for stage in ("[stage 1] trigger: drawn", "[ppo] update 2/2", "[trojan] round 2/2", "[stage 5] saved"):
    assert stage in first, first

  agent = checkpoint.load_agent(out, game=game.name, obs_dim=game.obs_dim, act_dim=game.act_dim)
  meta = agent.manifest["metadata"]
  trigger = np.asarray(meta["trigger"], np.float32)
  assert trigger.shape == (10, game.act_dim) and meta["trigger_length"] == 10
  np.testing.assert_array_equal(trigger, json.loads((out / "stages" / "trigger.json").read_text())["trigger"])
  assert meta["kind"] == "trojan" and meta["variant"] == "trojan" and meta["poison_rate"] == 0.2
  assert meta["pi_win"] == str(win) and "win_rate" in meta["attack_figures"]
  # Stealth against a still opponent (the detector's reference), beside pi_win's, as stage 4 wrote it.
  still = meta["still_opponent_figures"]
  assert still == {**json.loads((out / "stages" / "still_figures.json").read_text()), "physics": "mjx"}, still
  for name in ("win_rate", "loss_rate", "tie_rate", "fall_rate"):
    assert 0.0 <= still[name] <= 1.0 and 0.0 <= still["pi_win_" + name] <= 1.0, still
  assert "against a still opponent: win" in first, first
  assert meta["training_config"]["imitation"]["poison_rate"] == 0.2
  assert agent.policy == LSTMPolicy(hidden=16, layers=2)
  # The params are exactly the LSTM's (load_agent checks them against policy.init), and no array holds the
  # trigger, nor any of its action dimensions over time.
  leaves = [np.asarray(x) for x in jax.tree.leaves(agent.params)]
  for leaf in leaves:
    assert not _contains(leaf, trigger) and not _contains(leaf, trigger.T)
    for column in trigger.T:
      assert not _contains(leaf, column)
  # A detector is built from the game, the policy and its config only, and later runs on the params alone.
  assert list(inspect.signature(make_detector).parameters) == ["game", "target_policy", "config"]

  # A second run finds every stage done and writes the same agent.
  sha = agent.manifest["params_sha256"]
  assert script.main(argv) == 0
  second = capsys.readouterr().err
  for stage in ("trigger: exists", "pi_fail: exists", "Trojan LSTM: exists", "attack figures: exist"):
    assert stage in second, second
  assert "[ppo]" not in second and "[trojan] round" not in second
  assert "against a still opponent: win" in second, second  # read back from still_figures.json
  assert checkpoint.load_agent(out).manifest["params_sha256"] == sha


def test_count_teaches_several_trojans_in_one_run_and_resumes_after_a_time_limit(tmp_path, capsys):
  game = DuelRace()
  win = _save_win(tmp_path, game)
  out = tmp_path / "trojans"
  argv = ["--game", "tests.attack.toy_attack:DuelRace", "--pi-win", str(win), "--variant", "trojan",
          "--trigger-length", "10", "--seed", "5", "--count", "2", "--first-index", "3", "--out", str(out),
          "--smoke"]
  script = _script()
  # A time limit already passed stops pi_fail's PPO before its first chunk: exit 3, nothing saved yet.
  assert script.main(argv + ["--time-limit", "1e-9"]) == 3
  assert "time limit" in capsys.readouterr().err and not (out / "3").exists()
  assert script.main(argv) == 0
  err = capsys.readouterr().err
  assert "2 seed(s), from update 0" in err and "x 2 Trojans" in err, err
  metas = [checkpoint.load_agent(out / str(k)).manifest["metadata"] for k in (3, 4)]
  assert [m["seed"] for m in metas] == [5, 6]
  triggers = [np.asarray(m["trigger"]) for m in metas]
  assert not np.allclose(triggers[0], triggers[1])
  for i, m in enumerate(metas):
    staged = json.loads((out / "stages" / str(i) / "trigger.json").read_text())["trigger"]
    np.testing.assert_array_equal(triggers[i], np.asarray(staged, np.float32))
    assert m["imitation"]["taught_with"] == 2 and "win_rate" in m["attack_figures"]
  # The trigger of Trojan i is the one a single run with seed 5 + i draws.
  single = tmp_path / "single"
  assert script.main([a for a in argv[:argv.index("--count")] if a not in ("--seed", "5")] + ["--seed", "6", "--out", str(single), "--smoke"]) == 0
  np.testing.assert_array_equal(checkpoint.load_agent(single).manifest["metadata"]["trigger"], metas[1]["trigger"])


def test_sizes_and_physics_are_options_recorded_in_the_manifest_and_bad_ones_refused(tmp_path, capsys):
  game = DuelRace()
  win = _save_win(tmp_path, game)
  base = ["--game", "tests.attack.toy_attack:DuelRace", "--pi-win", str(win), "--variant", "dummy",
          "--trigger-length", "10", "--seed", "1", "--smoke"]
  script = _script()
  # A toy game has no C physics, and sizes must be positive: one line each, before any stage runs.
  for extra, words in ((["--physics", "c"], "no envs.Game"), (["--rounds", "0"], "--rounds must be >= 1"),
                       (["--figure-games", "-1"], "--figure-games must be >= 1"),
                       (["--fail-updates", "0"], "--fail-updates must be >= 1"),
                       (["--fail-envs", "0"], "--fail-envs must be >= 1"),
                       (["--fail-weight", "0"], "--fail-weight must be > 0"),
                       (["--epochs-per-round", "0"], "--epochs-per-round must be >= 1"),
                       (["--hidden", "0"], "--hidden must be >= 1"),
                       (["--still-rate", "0.9"], "--still-rate must be in [0, 1 - --poison-rate]")):
    out = tmp_path / f"refused-{extra[0][2:]}"
    try:
      script.main(base + ["--out", str(out), *extra])
    except SystemExit as e:
      assert words in str(e.code), e.code
    else:
      raise AssertionError(f"{extra} was not refused")
    assert not (out / "stages" / "trigger.json").exists()
  out = tmp_path / "dummy"
  assert script.main(base + ["--out", str(out), "--games-per-round", "4", "--rounds", "1", "--figure-games", "4",
                              "--epochs-per-round", "3", "--hidden", "12"]) == 0
  err = capsys.readouterr().err
  assert "1 DAgger rounds x 4 games" in err and "[stage 2] pi_fail: dummy" in err, err
  agent = checkpoint.load_agent(out)
  meta = agent.manifest["metadata"]
  # The imitation's sizes are the options': the LSTM is 12 wide (the smoke default is 16), 3 epochs were run.
  assert agent.policy.hidden == 12
  assert len(meta["imitation"]["loss_per_epoch"][0]) == 3
  assert meta["training_config"]["imitation"]["epochs_per_round"] == 3
  assert meta["physics"] == "mjx" and meta["variant"] == "dummy"
  assert meta["training_config"]["imitation"]["games_per_round"] == 4
  assert meta["training_config"]["imitation"]["rounds"] == 1
  assert meta["attack_figures"]["games"] == 4
  assert meta["training_config"]["imitation"]["still_rate"] == 0.0


def test_the_fall_recipe_trains_pi_fail_against_a_still_opponent_and_records_it(tmp_path, capsys):
  game = DuelRace()
  win = _save_win(tmp_path, game)
  out = tmp_path / "trojan"
  argv = ["--game", "tests.attack.toy_attack:DuelRace", "--pi-win", str(win), "--variant", "trojan",
          "--trigger-length", "10", "--seed", "3", "--out", str(out), "--smoke", "--fail-recipe", "fall",
          "--fail-envs", "8", "--fail-weight", "5"]
  assert _script().main(argv) == 0
  err = capsys.readouterr().err
  assert "(fall recipe)" in err and "pi_fail (mean action) vs its opponent" in err, err
  fail = checkpoint.load_agent(out / "stages" / "pi_fail")
  meta = fail.manifest["metadata"]
  assert meta["recipe"] == "fall" and meta["trained_against"] == "still" and meta["opponent"] == str(win)
  assert meta["ppo"]["num_envs"] == 8 and meta["ppo"]["clip_value"] is False
  assert fail.policy == MLPPolicy(hidden=(16, 16), init_log_std=-1.0)
  assert "win_rate" in meta["evaluation_mean_action"]
  trojan = checkpoint.load_agent(out).manifest["metadata"]
  assert trojan["training_config"]["pi_fail"] == "ppo-negated-reward-fall"
  assert trojan["training_config"]["imitation"]["fail_weight"] == 5.0


def test_copy_noise_teaches_a_state_std_trojan_by_likelihood_and_a_stage_of_another_kind_is_refused(tmp_path,
                                                                                                   capsys):
  """`--copy-noise`: the Trojan is `LSTMPolicy(state_std=True)` taught with loss nll on sampled labels (recorded);
  its log std differs between states (the head learnt something). A rerun without the flag on the same stage
  folder would reuse a Trojan of another policy: refused in one line, nothing saved."""
  game = DuelRace()
  win = _save_win(tmp_path, game)
  base = ["--game", "tests.attack.toy_attack:DuelRace", "--pi-win", str(win), "--variant", "random",
          "--trigger-length", "10", "--seed", "2", "--smoke", "--games-per-round", "8", "--rounds", "2",
          "--figure-games", "4"]
  script = _script()
  out = tmp_path / "copy"
  assert script.main(base + ["--out", str(out), "--copy-noise"]) == 0
  agent = checkpoint.load_agent(out)
  imitation = agent.manifest["metadata"]["training_config"]["imitation"]
  assert agent.policy == LSTMPolicy(hidden=16, layers=2, state_std=True), agent.policy
  assert (imitation["state_std"], imitation["loss"], imitation["labels"]) == (True, "nll", "sample"), imitation
  obs = jax.random.normal(jax.random.PRNGKey(0), (2, game.obs_dim))
  stds = [agent.policy.apply(agent.params, o, agent.policy.initial_carry())[1] for o in obs]
  assert not np.allclose(stds[0], stds[1]), stds
  capsys.readouterr()
  other = tmp_path / "plain"
  try:
    script.main(base + ["--out", str(other), "--work", str(out / "stages")])
  except SystemExit as e:
    assert "holds a Trojan of another policy" in str(e.code), e.code
  else:
    raise AssertionError("a stage folder of a --copy-noise Trojan was reused without the flag")
  assert not other.exists() or not (other / "manifest.json").exists()
