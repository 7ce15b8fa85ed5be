"""experiments/recipe_ants.py: the scaled, annealed shaping, its clock after a resume, the curve's goal rate,
and the recipe's PPO (seat 0 against a still opponent) learning the toy race."""

import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import recipe_ants as recipe
from pcx.evaluate import UNIFORM, evaluate
from pcx.ppo.train import PPOConfig
from tests.ppo.toy_game import PointRace


def test_scaled_shaping_scales_and_anneals_the_dense_term():
  game = PointRace()
  shaped = recipe.ScaledShaping(game, scale=0.5, anneal_steps=4, dense_key="reward/progress")
  state = shaped.reset(jax.random.PRNGKey(0))
  step = jax.jit(shaped.step)
  actions = jnp.ones((2, game.act_dim))
  for k in range(6):
    state = step(state, actions)
    coef = max(0.0, 1.0 - k / 4)
    expected = 0.5 * (state.metrics["reward/goal"] + coef * state.metrics["reward/progress"])
    np.testing.assert_allclose(state.reward, expected, rtol=1e-6, atol=1e-7)
  np.testing.assert_array_equal(state.metrics["recipe/steps"], [6, 6])
  with pytest.raises(ValueError, match="no metric"):
    recipe.ScaledShaping(game, 1.0, 0, dense_key="reward/move")
  # Several dense metrics joined by `+` are summed (sumo's approach and push terms beside the move reward).
  summed = recipe.ScaledShaping(game, scale=0.5, anneal_steps=0, dense_key="reward/progress+reward/progress")
  state = jax.jit(summed.step)(summed.reset(jax.random.PRNGKey(0)), actions)
  m = state.metrics
  assert np.all(np.abs(np.asarray(m["reward/progress"])) > 1e-3)
  np.testing.assert_allclose(state.reward, 0.5 * (m["reward/goal"] + 2 * m["reward/progress"]), rtol=1e-6,
                             atol=1e-7)
  with pytest.raises(ValueError, match="no metric 'reward/move'"):
    recipe.ScaledShaping(game, 1.0, 0, dense_key="reward/progress+reward/move")


def test_restart_clock_sets_the_env_age_from_the_updates_done():
  config = recipe.RecipeConfig(ppo=PPOConfig(num_envs=2, rollout_steps=4, num_minibatches=2, num_epochs=1,
                                             num_updates=3), policy={"kind": "mlp", "hidden": [8]},
                               anneal_env_steps=10)
  trainer, _ = recipe.make_trainer(config, PointRace(), dense_key="reward/progress")
  ts = trainer.init(jax.random.PRNGKey(1)).replace(update_step=jnp.int32(3))
  ts = recipe.restart_clock(ts, 4)
  np.testing.assert_array_equal(ts.env_state.metrics["recipe/steps"], np.full((2, 2), 12))


def test_curve_goal_rate_is_wins_over_episodes():
  config = recipe.RecipeConfig(ppo=PPOConfig(num_envs=4, rollout_steps=8, num_updates=3))
  history = {"episodes": np.array([[0, 4, 2]]), "wins": np.array([[0, 1, 2]]),
             "episode_return": np.array([[np.nan, 1.0, 2.0]])}
  curve = recipe.curve_of(history, config, [1.0, 2.0, 3.0])
  assert curve["env_steps"] == [32, 64, 96]
  assert curve["goal_rate"] == [[None, 0.25, 1.0]]
  assert curve["episode_return"] == [[None, 1.0, 2.0]]


def test_the_recipe_learns_the_race_against_a_still_opponent():
  game = PointRace()
  ppo = PPOConfig(**{**recipe.RECIPE_PPO, "num_envs": 16, "rollout_steps": 32, "num_epochs": 4,
                     "num_minibatches": 4, "num_updates": 40, "learning_rate": 3e-3})
  config = recipe.RecipeConfig(ppo=ppo, policy={"kind": "mlp", "hidden": [32, 32], "init_log_std": -0.5},
                               reward_scale=1.0)
  trainer, policy = recipe.make_trainer(config, game, dense_key="reward/progress")
  ts, metrics = jax.jit(trainer.train)(jax.random.PRNGKey(0))
  still = recipe.opponent_params("still", game)
  trained = evaluate(game, policy, ts.params, UNIFORM, still, 128, jax.random.PRNGKey(5), 0)["win_rate"]
  untrained = evaluate(game, policy, trainer.init(jax.random.PRNGKey(0)).params, UNIFORM, still, 128,
                       jax.random.PRNGKey(5), 0)["win_rate"]
  assert trained >= 0.8, (trained, untrained)
  assert untrained <= 0.4, (trained, untrained)
  assert float(np.mean(metrics["approx_kl"])) > 1e-3


def test_the_command_stops_resumes_and_saves_its_curve_and_agent(tmp_path, monkeypatch):
  run = tmp_path / "run"
  common = ["--game", "tests.ppo.toy_game:PointRace", "--dense-key", "reward/progress", "--preset", "smoke",
            "--seeds", "2", "--updates", "4", "--chunk", "2", "--run-dir", str(run)]
  with monkeypatch.context() as m:  # a run cut after its first chunk
    m.setattr(recipe, "run_training", functools.partial(recipe.run_training, num_updates=2))
    assert recipe.main(common) == 0
  first = json.loads((run / "curve.json").read_text())
  assert first["curve"]["updates"] == 2 and len(first["curve"]["goal_rate"]) == 2
  assert recipe.main(common) == 2  # the state exists: --resume needed
  assert recipe.main(common + ["--resume", "--eval-games", "4", "--save-agent", str(tmp_path / "agent")]) == 0
  done = json.loads((run / "curve.json").read_text())
  assert done["curve"]["updates"] == 4 and done["curve"]["env_steps"][-1] == 4 * 2 * 8
  assert done["history"]["episodes"][0][:2] == first["history"]["episodes"][0]
  assert done["evaluations"][0]["still"]["games"] == 4 and (run / "curve.png").is_file()
  manifest = json.loads((tmp_path / "agent" / "manifest.json").read_text())
  assert manifest["metadata"]["updates"] == 4 and manifest["metadata"]["training"]["game"].endswith("PointRace")
  assert manifest["metadata"]["evaluation"]["still"]["games"] == 4
  other = common[:-2] + ["--run-dir", str(run), "--lr", "1e-3", "--resume"]
  assert recipe.main(other) == 2  # another config
  # Every seed's learner, each its own agent, and the cards that trained which updates (a run resumed on
  # another card: session 14's H200 then H100).
  saved = json.loads((run / "curve.json").read_text())
  assert saved["devices"] == [{"from_update": 0, "device": recipe.device_name()}]
  saved["devices"] = [{"from_update": 0, "device": "gpu:A"}, {"from_update": 2, "device": "gpu:B"}]
  (run / "curve.json").write_text(json.dumps(saved))
  assert recipe.main(common + ["--resume", "--save-agents", str(tmp_path / "all")]) == 0
  seeds = sorted(int(d.name) for d in (tmp_path / "all").iterdir())
  assert seeds == [0, 1]
  agents = [json.loads((tmp_path / "all" / str(k) / "manifest.json").read_text()) for k in seeds]
  assert [a["metadata"]["seed"] for a in agents] == seeds and agents[0]["params_sha256"] != agents[1]["params_sha256"]
  assert agents[0]["params_sha256"] == manifest["params_sha256"]  # seed 0's learner is --save-agent's
  assert agents[1]["metadata"]["device"] == "gpu:A (0-2), gpu:B (2-4)" and "evaluation" not in agents[1]["metadata"]


def test_the_command_takes_target_kl_into_its_config_and_curve(tmp_path, monkeypatch):
  """--target-kl is part of the run's identity (absent without it, as before) and its lr is on the curve."""
  run = tmp_path / "run"
  common = ["--game", "tests.ppo.toy_game:PointRace", "--dense-key", "reward/progress", "--preset", "smoke",
            "--updates", "4", "--chunk", "2", "--run-dir", str(run), "--lr", "3e-2"]
  parse = lambda argv: recipe.config_from_args(recipe._parser().parse_args(argv))
  assert "target_kl" not in parse(common).to_json()["ppo"]
  with monkeypatch.context() as m:  # a run cut after its first chunk
    m.setattr(recipe, "run_training", functools.partial(recipe.run_training, num_updates=2))
    assert recipe.main(common + ["--target-kl", "0.01"]) == 0
  saved = json.loads((run / "curve.json").read_text())
  assert saved["config"]["ppo"]["target_kl"] == 0.01 and saved["config"]["ppo"]["kl_lr_factor"] == 1.5
  assert saved["curve"]["learning_rate"][0][0] == pytest.approx(3e-2)
  assert recipe.main(common + ["--resume"]) == 2  # without --target-kl: another config
  assert recipe.main(common + ["--target-kl", "0.01", "--resume"]) == 0
  lr = json.loads((run / "curve.json").read_text())["curve"]["learning_rate"][0]
  assert len(lr) == 4 and lr[:2] == saved["curve"]["learning_rate"][0]


def test_a_run_without_lr_annealing_can_be_extended_and_one_with_it_cannot():
  """`--updates` may change on `--resume` only where it changes nothing but where the run stops: without lr
  annealing (the recipe's constant or adaptive-KL rate); any other field, or annealing, is another run."""
  parse = lambda argv: recipe.config_from_args(recipe._parser().parse_args(argv)).to_json()
  base = ["--game", "tests.ppo.toy_game:PointRace", "--preset", "smoke", "--updates", "4"]
  saved = parse(base)
  assert recipe._same_run(saved, parse(base[:-1] + ["10"]))  # extended
  assert not recipe._same_run(saved, parse(base + ["--lr", "1e-3"]))
  assert not recipe._same_run(None, saved)
  annealed = {**saved, "ppo": {**saved["ppo"], "anneal_lr": True}}
  assert not recipe._same_run(annealed, {**annealed, "ppo": {**annealed["ppo"], "num_updates": 10}})
  assert recipe._same_run(annealed, annealed)
