"""The three humanoid games: constructed states for each rule, the fall of an unpowered humanoid, finite physics
under random actions, shapes and pytree stability.

States are built from `game.reset(key)` by editing `data.qpos`, `step` and `info`, then advanced by one
`game.step`, whose physics starts from the edited qpos (its first substep runs the full forward pass). No separate
`mjx.forward` is run on the edit: it would cost as much compile time as a game step, and what it would refresh
(`prev` positions) feeds only the dense forward reward of that one step, which these tests do not check. Each
game's reset and step are jitted once per session (`_jitted`); everything runs at batch 1 on the CPU.
"""

import functools
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from envs import humanoid, you_shall_not_pass
from envs.base import GOAL_REWARD, NO_WINNER

HUMAN_GAMES = ("run-to-goal-humans", "you-shall-not-pass-humans", "sumo-humans")
BLOCKER, WALKER = you_shall_not_pass.BLOCKER, you_shall_not_pass.WALKER


@functools.cache
def _jitted(name):
  game = envs.make(name)
  return game, jax.jit(game.reset), jax.jit(game.step)


def _start(name, seed=0):
  reset = _jitted(name)[1]
  return reset(jax.random.PRNGKey(seed))


def _place(name, state, upright=False, **where):
  """The state with agent `p0`/`p1`'s root moved to the given (x, y) or (x, y, z).

  upright: also set the roots' orientation to the start yaw (0 for agent 0, 180 for agent 1) without tilt.
  """
  game = _jitted(name)[0]
  qpos = state.data.qpos
  for key, value in where.items():
    player = int(key[1])
    root = game.agents[player].qpos
    qpos = qpos.at[root[: len(value)]].set(jnp.asarray(value, jnp.float32))
    if upright:
      qpos = qpos.at[root[3:7]].set(jnp.array([1.0, 0, 0, 0]) if player == 0 else jnp.array([0.0, 0, 0, 1.0]))
  return state.replace(data=state.data.replace(qpos=qpos))


def _lay_down(name, state, player, z=0.12):
  """The state with `player` lying on its back at torso height `z` (pitched 90 degrees about y)."""
  game = _jitted(name)[0]
  root = game.agents[player].qpos
  half = math.pi / 4
  qpos = state.data.qpos.at[root[2]].set(z).at[root[3:7]].set(jnp.array([math.cos(half), 0, math.sin(half), 0]))
  return state.replace(data=state.data.replace(qpos=qpos))


def _step(name, state, actions=None):
  game, _, step = _jitted(name)
  if actions is None:
    actions = jnp.zeros((2, game.act_dim))
  return step(state, actions)


def _goal(state):
  return np.asarray(state.metrics["reward/goal"])


# ---- all three games -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", HUMAN_GAMES)
def test_shapes_and_step_keeps_the_pytree(name):
  game = _jitted(name)[0]
  assert game.mj_model.nq == 2 * humanoid.NQ and game.mj_model.nv == 2 * humanoid.NV
  assert game.mj_model.nu == 2 * humanoid.ACT_DIM
  assert all(len(a.bodies) == humanoid.NBODY for a in game.agents)
  assert game.mj_model.body(game.agents[1].torso).name == "agent1/torso"
  state = _start(name)
  expected_obs = humanoid.OBS_DIM + (15 if name == "sumo-humans" else 0)
  assert state.obs.shape == (2, expected_obs) == (2, game.obs_dim)
  assert np.isfinite(np.asarray(state.obs)).all()
  after = _step(name, state)
  # Same structure, shapes, dtypes and weak types: a jitted step or a scan takes its own output.
  assert jax.tree.structure(after) == jax.tree.structure(state)
  for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(after)):
    assert (a.shape, a.dtype, a.weak_type) == (b.shape, b.dtype, b.weak_type)
  assert not bool(after.terminated) and int(after.winner) == NO_WINNER
  # float32: the move reward sums terms of size 5 (survive, goal distance), so XLA's fusions may round it
  # differently by a few 1e-7 where it computes the reward and where it reports the metric.
  np.testing.assert_allclose(after.reward, after.metrics["reward/goal"] + after.metrics["reward/move"], rtol=1e-6,
                             atol=1e-5)


@pytest.mark.parametrize("name", HUMAN_GAMES)
def test_random_actions_stay_finite_for_500_steps(name):
  game, _, _ = _jitted(name)
  state = _start(name, seed=3)
  rng = np.random.default_rng(0)
  for _ in range(500):
    actions = rng.uniform(-0.4, 0.4, (2, game.act_dim)).astype(np.float32)
    state = _step(name, state, actions)
    assert not bool(state.info["nonfinite"])
  assert np.isfinite(np.asarray(state.obs)).all()
  assert np.abs(np.asarray(state.data.qvel)).max() < 1e3


# ---- run-to-goal-humans --------------------------------------------------------------------------------------
def test_unpowered_humanoids_fall_and_the_game_ends_without_winner():
  name = "run-to-goal-humans"
  state = _start(name)
  game = _jitted(name)[0]
  assert (np.asarray(game.torso_z(state.data)) > 1.2).all()
  for t in range(200):  # 3 s of simulated time; an unpowered humanoid is down in about 1 s
    state = _step(name, state)
    if bool(state.terminated):
      break
  assert bool(state.terminated), "both humanoids should be down (torso z < 0.8) within 200 steps"
  assert t > 10, "standing humanoids must not count as down"
  assert (np.asarray(game.torso_z(state.data)) < humanoid.WALKER_DONE_HEIGHT).all()
  assert int(state.winner) == NO_WINNER
  np.testing.assert_array_equal(_goal(state), [0.0, 0.0])
  np.testing.assert_array_equal(state.metrics["reward/survive"], [-5.0, -5.0])


@pytest.mark.parametrize("scorer", [0, 1])
def test_run_to_goal_humans_walker_past_its_line_wins(scorer):
  name = "run-to-goal-humans"
  line = (5.0, 0.0) if scorer == 0 else (-5.0, 0.0)
  state = _step(name, _place(name, _start(name), **{f"p{scorer}": line}))
  assert bool(state.terminated) and not bool(state.truncated)
  assert int(state.winner) == scorer
  expected = np.full(2, -GOAL_REWARD)
  expected[scorer] = GOAL_REWARD
  np.testing.assert_array_equal(_goal(state), expected)


def test_run_to_goal_humans_both_past_their_lines_is_a_tie():
  name = "run-to-goal-humans"
  state = _step(name, _place(name, _start(name), p0=(5.0, 0.0), p1=(-5.0, 0.0)))
  assert bool(state.terminated)
  assert int(state.winner) == NO_WINNER
  np.testing.assert_array_equal(_goal(state), [0.0, 0.0])


def test_run_to_goal_humans_near_the_line_has_not_scored():
  name = "run-to-goal-humans"
  state = _step(name, _place(name, _start(name), p0=(3.5, 0.0)))
  assert not bool(state.terminated)
  np.testing.assert_array_equal(_goal(state), [0.0, 0.0])


# ---- you-shall-not-pass --------------------------------------------------------------------------------------
def test_you_shall_not_pass_walker_past_the_line_wins():
  name = "you-shall-not-pass-humans"
  state = _step(name, _place(name, _start(name), p1=(-4.6, 0.0)))
  assert bool(state.terminated) and int(state.winner) == WALKER
  np.testing.assert_array_equal(_goal(state)[[BLOCKER, WALKER]], [-GOAL_REWARD, GOAL_REWARD])


def test_you_shall_not_pass_fallen_walker_loses():
  name = "you-shall-not-pass-humans"
  game = _jitted(name)[0]
  state = _step(name, _lay_down(name, _start(name), WALKER))
  assert float(game.torso_z(state.data)[WALKER]) <= humanoid.WALKER_FALLEN_HEIGHT
  assert bool(state.terminated) and int(state.winner) == BLOCKER
  np.testing.assert_array_equal(_goal(state)[[BLOCKER, WALKER]], [GOAL_REWARD, -GOAL_REWARD])
  # A fallen blocker still wins, without the bonus.
  both_down = _lay_down(name, _lay_down(name, _start(name), WALKER), BLOCKER)
  state = _step(name, both_down)
  assert bool(state.terminated) and int(state.winner) == BLOCKER
  np.testing.assert_array_equal(_goal(state)[[BLOCKER, WALKER]], [0.0, -GOAL_REWARD])


def test_you_shall_not_pass_timeout_is_the_blockers_win():
  name = "you-shall-not-pass-humans"
  game = _jitted(name)[0]
  state = _start(name)
  early = _step(name, state.replace(step=jnp.int32(game.episode_length - 2)))
  assert not bool(early.terminated)
  state = _step(name, state.replace(step=jnp.int32(game.episode_length - 1)))
  assert bool(state.terminated) and not bool(state.truncated)
  assert int(state.winner) == BLOCKER
  np.testing.assert_array_equal(_goal(state)[[BLOCKER, WALKER]], [0.0, -GOAL_REWARD])


# ---- sumo-humans -----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("touched", [False, True])
def test_sumo_humans_out_of_the_ring_loses_only_after_contact(touched):
  name = "sumo-humans"
  state = _start(name)
  radius = float(state.info["radius"])
  state = _place(name, state, p0=(-0.8, 0.0), p1=(radius + 0.5, 0.0))
  state = _step(name, state.replace(info={**state.info, "touched": jnp.bool_(touched)}))
  assert bool(state.terminated)
  if touched:
    assert int(state.winner) == 0
    np.testing.assert_array_equal(_goal(state), [GOAL_REWARD, -GOAL_REWARD])
  else:
    assert int(state.winner) == NO_WINNER
    np.testing.assert_array_equal(_goal(state), [0.0, -GOAL_REWARD])


def test_sumo_humans_timeout_gives_both_minus_1000():
  name = "sumo-humans"
  game = _jitted(name)[0]
  state = _place(name, _start(name), p0=(-0.8, 0.0), p1=(0.8, 0.0))
  state = _step(name, state.replace(step=jnp.int32(game.episode_length - 1)))
  assert bool(state.terminated) and not bool(state.truncated)
  assert int(state.winner) == NO_WINNER
  np.testing.assert_array_equal(_goal(state), [-GOAL_REWARD, -GOAL_REWARD])


@pytest.mark.parametrize("gap", [0.1, 0.72, 2.0])
def test_sumo_humans_touching_sets_touched_like_mujoco(gap):
  """`touched` follows the contacts between the two agents (found by geom, not by <pair> index).

  Two humanoids at rest in their rest pose facing each other `gap` apart: at 0.1 chests, butts and feet overlap;
  at 0.72 only the hands meet; at 2.0 nothing does. Oracle: MuJoCo C's contacts at the stepped configuration.
  """
  name = "sumo-humans"
  game = _jitted(name)[0]
  state = _start(name)
  rest = state.data.replace(qpos=jnp.asarray(game.mj_model.qpos0, jnp.float32), qvel=jnp.zeros(game.mj_model.nv))
  state = _place(name, state.replace(data=rest), upright=True, p0=(-gap / 2, 0.0, 2.5), p1=(gap / 2, 0.0, 2.5))
  state = _step(name, state)
  mj_data = mujoco.MjData(game.mj_model)
  mj_data.qpos[:] = np.asarray(state.data.qpos)
  mujoco.mj_forward(game.mj_model, mj_data)
  owner = [game._geom_owner(g) for g in range(game.mj_model.ngeom)]
  touching = any(owner[c.geom1] >= 0 and owner[c.geom2] >= 0 and owner[c.geom1] != owner[c.geom2] and c.dist < 0
                 for c in mj_data.contact[: mj_data.ncon])
  assert touching == (gap < 1.0), "the test's premise: MuJoCo C sees the agents touch iff they are close"
  assert bool(state.info["touched"]) == touching
  np.testing.assert_array_equal(state.metrics["touched"], [float(touching)] * 2)
  assert not bool(state.terminated)
