"""experiments/train_benign.py: the annealed shaping; --smoke end to end on a toy game (resume, reproduce)."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.wrappers import AutoReset
from pcx import checkpoint
from tests.ppo.toy_game import PointRace

from experiments import train_benign as tb

TOY = ["--env", "tests.ppo.toy_game:PointRace", "--dense-key", "reward/progress"]


def test_shaping_anneals_the_dense_reward_across_episode_ends():
  game = PointRace()
  shaped = AutoReset(tb.AnnealedShaping(game, anneal_steps=40, dense_key="reward/progress"))
  state = shaped.reset(jax.random.PRNGKey(0))
  step = jax.jit(shaped.step)
  action = jnp.ones((2, 2))
  ended = 0
  for t in range(60):  # episodes end (arrival or the 30-step limit) and restart inside these steps
    state = step(state, action)
    coef = max(0.0, 1.0 - t / 40)
    np.testing.assert_allclose(state.metrics["shaping/coef"], coef, atol=1e-6)
    expected = state.metrics["reward/goal"] + coef * state.metrics["reward/progress"]
    np.testing.assert_allclose(state.reward, expected, rtol=1e-6, atol=1e-7)
    ended += int(state.done)
  assert ended >= 1 and int(state.metrics["shaping/steps"][0]) == 60
  with pytest.raises(ValueError, match="no metric 'reward/move'"):
    tb.AnnealedShaping(game, 10)


def test_smoke_trains_saves_resumes_and_reproduces(tmp_path):
  out, run = tmp_path / "zoo", tmp_path / "run"
  args = TOY + ["--smoke", "--out", str(out), "--run-dir", str(run)]
  assert tb.main(args) == 0
  agents = [checkpoint.load_agent(out / k, game="point_race") for k in ("0", "1")]
  for seed, agent in enumerate(agents):
    meta = agent.manifest["metadata"]
    assert meta["kind"] == "benign" and meta["seed"] == seed and meta["updates"] == tb.SMOKE_PPO.num_updates
    assert meta["training"]["policy"] == tb.SMOKE_POLICY["mlp"] and meta["steps"] > 0
    for opponent in ("still", "random"):
      rates = meta["evaluation"][opponent]
      assert rates["games"] == tb.SMOKE_EVAL["eval_games"]
      assert rates["win_rate"] + rates["tie_rate"] + rates["loss_rate"] == pytest.approx(1.0)
      assert "fall_rate" in rates
  kernel = lambda a: np.asarray(a.params["net"]["params"]["pi_mean"]["kernel"])
  assert not np.allclose(kernel(agents[0]), kernel(agents[1]))

  # Agents are not overwritten, and a finished run resumes straight to saving.
  assert tb.main(args) == tb.EXIT_BAD_INPUT
  assert tb.main(args + ["--resume", "--overwrite"]) == 0
  np.testing.assert_array_equal(kernel(checkpoint.load_agent(out / "1")), kernel(agents[1]))

  # Seed 1 trained alone from its manifest gives the same agent as in the batch of two.
  again = tmp_path / "again"
  argv = ["--from-manifest", str(out / "1"), "--out", str(again), "--run-dir", str(tmp_path / "r2")]
  assert tb.main(argv) == 0
  reproduced = checkpoint.load_agent(again)
  assert reproduced.manifest["metadata"]["seed"] == 1
  np.testing.assert_allclose(kernel(reproduced), kernel(agents[1]), rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("argv, message", [
    (["--env", "no-such-game", "--smoke"], "unknown game"),
    (TOY[:2] + ["--smoke"], "no metric 'reward/move'"),
    (TOY + ["--smoke", "--seeds", "0"], "--seeds must be positive"),
    (["--from-manifest", "/no/such/agent"], "cannot read the manifest"),
])
def test_bad_input_exits_2(argv, message, capsys, tmp_path):
  assert tb.main(argv + ["--out", str(tmp_path / "o"), "--run-dir", str(tmp_path / "r")]) == tb.EXIT_BAD_INPUT
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and message in err[0], err


@pytest.mark.slow
def test_smoke_on_the_ant_game(tmp_path):
  out = tmp_path / "zoo"
  argv = ["--env", "run-to-goal-ants", "--smoke", "--out", str(out), "--run-dir", str(tmp_path / "r")]
  assert tb.main(argv) == 0
  meta = checkpoint.load_agent(out / "0", game="run-to-goal-ants").manifest["metadata"]
  assert meta["training"]["policy"] == tb.SMOKE_POLICY["mlp"]
  assert 0.0 <= meta["evaluation"]["random"]["fall_rate"] <= 1.0
