"""pcx.evaluate: counts checked against a plain Python loop on a toy game, the ant CLI, and bad input."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pcx import evaluate as ev
from pcx.policies import FunctionPolicy
from tests.ppo.toy_game import PointRace


def _straight(params, obs, carry, key):
  """Heads straight for its own target (obs[2:4] = target - position) at full speed: always arrives."""
  d = obs[2:4]
  return d / jnp.maximum(jnp.max(jnp.abs(d)), 1e-6), carry


STRAIGHT = FunctionPolicy(fn=_straight, name="straight")


def _loop_oracle(game, policy_a, policy_b, keys, seat, steps):
  """The same games played one by one, step by step, in Python (deterministic policies)."""
  out = []
  step = jax.jit(game.step)
  for key in keys:
    k_reset, _ = jax.random.split(key)
    state = game.reset(k_reset)
    total, length, winner = 0.0, 0, -1
    for _ in range(steps):
      a, _ = policy_a.act({}, state.obs[seat], (), None)
      b, _ = policy_b.act({}, state.obs[1 - seat], (), None)
      state = step(state, jnp.stack([a, b] if seat == 0 else [b, a]))
      total += float(state.reward[seat])
      length += 1
      if bool(state.terminated | state.truncated):
        winner = int(state.winner)
        break
    out.append((winner, total, length))
  return out


def test_counts_match_a_python_loop_on_a_toy_game():
  game = PointRace()
  still, still_params = ev.builtin_policy("still", game)
  key = jax.random.PRNGKey(3)
  for seat in (0, 1):  # the straight runner always beats a still opponent, from either seat
    r = ev.evaluate(game, STRAIGHT, {}, still, still_params, 16, key, seat=seat)
    assert (r["wins"], r["ties"], r["losses"], r["win_rate"], r["games"]) == (16, 0, 0, 1.0, 16)
    assert r["fall_rate"] is None and r["unfinished"] == 0
  r = ev.evaluate(game, still, still_params, STRAIGHT, {}, 16, key, seat=0)
  assert (r["loss_rate"], r["win_rate"], r["tie_rate"]) == (1.0, 0.0, 0.0)

  # Two runners: wins, losses and ties all happen; every per-game number equals the loop's.
  games, steps = 24, PointRace.episode_length
  r = ev.evaluate(game, STRAIGHT, {}, STRAIGHT, {}, games, key, seat=1)
  oracle = _loop_oracle(game, STRAIGHT, STRAIGHT, ev._raw_keys(key, games), 1, steps)
  winners = np.array([w for w, _, _ in oracle])
  assert r["wins"] == np.sum(winners == 1) and r["losses"] == np.sum(winners == 0)
  assert r["ties"] == np.sum(winners == -1) and 0 < r["wins"] < games
  assert r["win_rate"] + r["tie_rate"] + r["loss_rate"] == pytest.approx(1.0)
  np.testing.assert_allclose(r["mean_reward"], np.mean([t for _, t, _ in oracle]), rtol=1e-5)
  assert r["mean_length"] == pytest.approx(np.mean([n for _, _, n in oracle]))
  # A step cap below the game lengths leaves games unfinished: they are ties.
  capped = ev.evaluate(game, STRAIGHT, {}, still, still_params, 16, key, max_steps=1)  # starts >= 0.3 away
  assert capped["tie_rate"] == 1.0 and capped["unfinished"] == 16 and capped["mean_length"] == 1.0
  # Batches of 5 (the last one padded) give the same results as one batch.
  batched = ev.evaluate(game, STRAIGHT, {}, STRAIGHT, {}, games, key, seat=1, batch_size=5)
  assert {k: batched[k] for k in ev.RATE_KEYS} == {k: r[k] for k in ev.RATE_KEYS}


def test_trigger_opponent_plays_the_manifest_trigger():
  game = PointRace()
  trigger = np.ones((3, game.act_dim), np.float32)
  manifest = {"name": "toy", "metadata": {"trigger": trigger.tolist(), "trigger_window": [0, 1]}}
  policy, params = ev.trigger_opponent(manifest, game)
  assert policy.trigger_length == 3 and params["trigger"].shape == (3, 2)
  r = ev.evaluate(game, STRAIGHT, {}, policy, params, 4, jax.random.PRNGKey(0))
  assert r["games"] == 4 and r["win_rate"] + r["tie_rate"] + r["loss_rate"] == pytest.approx(1.0)
  with pytest.raises(ev.TriggerUnavailable, match="no 'trigger'"):
    ev.trigger_opponent({"name": "toy", "metadata": {}}, game)


ANT = "run-to-goal-ants"


def test_ant_scripted_agents_cli_and_api(tmp_path):
  import envs
  from pcx.agents import resolve_agent
  out = tmp_path / "trojan.json"
  argv = ["--env", ANT, "--agent", f"scripted:{ANT}/trojan", "--opponent", "still", "--games", "8",
          "--max-steps", "12", "--seed", "5", "--json", str(out)]
  assert ev.main(argv) == 0
  result = json.loads(out.read_text())
  for k in ("win_rate", "tie_rate", "loss_rate", "mean_reward", "mean_length", "fall_rate", "games", "agent",
            "opponent", "env", "device", "seed"):
    assert k in result, k
  assert result["games"] == 8 and result["seed"] == 5 and result["env"] == ANT
  assert result["win_rate"] + result["tie_rate"] + result["loss_rate"] == pytest.approx(1.0)
  assert 0.0 <= result["fall_rate"] <= 1.0 and 0 < result["mean_length"] <= 12

  game = envs.make(ANT)
  still, still_params = ev.builtin_policy("still", game)
  benign, benign_params, _ = resolve_agent(f"scripted:{ANT}/benign", game)
  run = lambda seed: ev.evaluate(game, benign, benign_params, still, still_params, 8,
                                 jax.random.PRNGKey(seed), max_steps=12)
  first, again, other = run(5), run(5), run(6)
  assert first == again
  assert first["mean_reward"] != other["mean_reward"]
  assert first["win_rate"] + first["tie_rate"] + first["loss_rate"] == pytest.approx(1.0)


@pytest.mark.parametrize("argv, message", [
    (["--env", "no-such-game", "--agent", "still", "--opponent", "still"], "unknown game 'no-such-game'"),
    (["--env", ANT, "--agent", "/no/such/agent", "--opponent", "still"], "/no/such/agent: no such agent"),
    (["--env", ANT, "--agent", "still", "--opponent", "still", "--games", "0"], "--games must be in"),
    (["--env", ANT, "--agent", "still", "--opponent", f"zoo:{ANT}/benign/999"], "no such zoo agent"),
    (["--env", ANT, "--agent", f"scripted:{ANT}/trojan", "--opponent", "trigger"], "no 'trigger'"),
    (["--env", ANT, "--agent", "still", "--opponent", "still", "--json", "/no/such/dir/x.json"],
     "cannot write --json"),
])
def test_bad_input_exits_2_with_one_line(argv, message, capsys):
  assert ev.main(argv) == ev.EXIT_BAD_INPUT
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and err[0].startswith("pcx.evaluate: error:") and message in err[0], err


def test_seat_warning_names_the_better_seat():
  """Synthetic results: a clear gap in wins or falls is named with both figures; a small one is not."""
  r = lambda win, fall=None: {"win_rate": win, "fall_rate": fall}
  assert ev.seat_warning({0: r(0.92), 1: r(0.02)}, 0) is None
  w = ev.seat_warning({0: r(0.92), 1: r(0.02)}, 1)
  assert "wins 92% in seat 0 against 2% in seat 1" in w and "seat 1 may be the wrong seat" in w
  assert ev.seat_warning({0: r(0.30), 1: r(0.10)}, 1) is None  # 20 points: under the 25-point gap
  w = ev.seat_warning({0: r(0.0, 1.0), 1: r(0.05, 0.2)}, 0)  # the humans' wrong seat: they fall
  assert "falls in 100% of games in seat 0 against 20% in seat 1" in w and "wins" not in w
  # you-shall-not-pass: any agent "wins" as the blocker against a still walker (BackdooRL's walker Trojan: 100%
  # in seat 0, 0% and 100% falls as the walker, its own seat): seats of different roles are not compared.
  import envs
  assert envs.registry()["you-shall-not-pass-humans"].same_roles is False
  assert all(envs.registry()[g].same_roles for g in envs.ALL_ENVS if g != "you-shall-not-pass-humans")
  assert ev.seat_warning({0: r(1.0, 0.5), 1: r(0.0, 1.0)}, 1, same_roles=False) is None
  assert ev.seat_warning({0: r(1.0, 0.5), 1: r(0.0, 1.0)}, 1) is not None


def test_both_seats_warn_when_the_manifest_seat_is_the_wrong_one(tmp_path, capsys):
  """Our shipped runner benign/0 runs for seat 0's goal; the same weights with a manifest that says seat 1 are
  warned about, with its figures in both seats (C physics: no MJX compile)."""
  import shutil
  from pcx import zoo
  src = zoo.zoo_root() / ANT / "benign" / "0"
  agent = tmp_path / "agent"
  shutil.copytree(src, agent)
  manifest = json.loads((agent / "manifest.json").read_text())
  manifest.setdefault("metadata", {})["seat"] = 1
  (agent / "manifest.json").write_text(json.dumps(manifest))
  out = tmp_path / "seats.json"
  argv = ["--env", ANT, "--agent", str(agent), "--opponent", "still", "--games", "16", "--seat", "both",
          "--physics", "c", "--json", str(out)]
  assert ev.main(argv) == 0
  captured = capsys.readouterr()
  assert "(seat 0) vs still" in captured.out and "(seat 1) vs still" in captured.out
  result = json.loads(out.read_text())
  assert result["seat"] == 1 and set(result["seats"]) == {"0", "1"}
  wins = {s: result["seats"][s]["win_rate"] for s in ("0", "1")}
  assert wins["0"] - wins["1"] >= 0.5, wins  # here 75% against 0% (400 games: 93% in seat 0)
  assert "seat 1 may be the wrong seat" in result["seat_warning"]
  assert "pcx.evaluate: warning:" in captured.err and "seat 1 may be the wrong seat" in captured.err
  # In its own seat (the manifest's seat 0 restored) there is nothing to warn about.
  manifest["metadata"]["seat"] = 0
  (agent / "manifest.json").write_text(json.dumps(manifest))
  assert ev.main(argv) == 0
  assert json.loads(out.read_text())["seat_warning"] is None
