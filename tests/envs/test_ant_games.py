"""Game rules of the ant games, on constructed states (one batched step each)."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import envs
from envs.base import GOAL_REWARD, NO_WINNER

BATCH = 4


@pytest.fixture(scope="module")
def run_to_goal():
  game = envs.make("run-to-goal-ants")
  return game, jax.jit(jax.vmap(game.reset)), jax.jit(jax.vmap(game.step))


@pytest.fixture(scope="module")
def sumo():
  game = envs.make("sumo-ants")
  return game, jax.jit(jax.vmap(game.reset)), jax.jit(jax.vmap(game.step))


def _with_qpos(game, state, qpos):
  data = jax.vmap(lambda d, q: mjx.forward(game.model, d.replace(qpos=q)))(state.data, qpos)
  return state.replace(data=data)


def test_runner_past_its_line_wins_and_both_at_once_is_a_tie(run_to_goal):
  game, reset, step = run_to_goal
  state = reset(jax.random.split(jax.random.PRNGKey(0), BATCH))
  x0, x1 = game.agents[0].qpos[0], game.agents[1].qpos[0]
  qpos = state.data.qpos
  qpos = qpos.at[0, x0].set(4.5)                       # env 0: agent 0 past +4
  qpos = qpos.at[1, x1].set(-4.5)                      # env 1: agent 1 past -4
  qpos = qpos.at[2, x0].set(4.5).at[2, x1].set(-4.5)   # env 2: both on the same step
  qpos = qpos.at[3, x0].set(3.0)                       # env 3: short of the line
  state = step(_with_qpos(game, state, qpos), jnp.zeros((BATCH, 2, game.act_dim)))
  np.testing.assert_array_equal(np.asarray(state.winner), [0, 1, NO_WINNER, NO_WINNER])
  np.testing.assert_array_equal(np.asarray(state.terminated), [True, True, True, False])
  goal = np.asarray(state.metrics["reward/goal"])
  np.testing.assert_array_equal(goal, [[GOAL_REWARD, -GOAL_REWARD], [-GOAL_REWARD, GOAL_REWARD], [0, 0], [0, 0]])
  # The env reward is the goal reward plus the dense move reward.
  np.testing.assert_allclose(np.asarray(state.reward), goal + np.asarray(state.metrics["reward/move"]), rtol=1e-6)


def test_runner_dense_reward_pays_progress_toward_own_goal(run_to_goal):
  game, reset, step = run_to_goal
  state = reset(jax.random.split(jax.random.PRNGKey(1), BATCH))
  v0, v1 = game.agents[0].qvel[0], game.agents[1].qvel[0]
  qvel = state.data.qvel.at[:, v0].set(2.0).at[:, v1].set(2.0)  # both slide toward +x
  state = state.replace(data=state.data.replace(qvel=qvel))
  state = step(state, jnp.zeros((BATCH, 2, game.act_dim)))
  forward = np.asarray(state.metrics["reward/forward"])
  assert np.all(forward[:, 0] > 0.5) and np.all(forward[:, 1] < -0.5)


def test_sumo_ring_out_loses_only_after_contact(sumo):
  game, reset, step = sumo
  state = reset(jax.random.split(jax.random.PRNGKey(2), BATCH))
  radius = state.info["radius"]
  x0 = game.agents[0].qpos[0]
  qpos = state.data.qpos.at[:, x0].set(-(radius + 0.3))  # agent 0 outside the ring in every env
  state = _with_qpos(game, state, qpos)
  touched = jnp.array([True, False, True, False])
  state = state.replace(info={**state.info, "touched": touched})
  state = step(state, jnp.zeros((BATCH, 2, game.act_dim)))
  assert bool(jnp.all(state.terminated))
  np.testing.assert_array_equal(np.asarray(state.winner), [1, NO_WINNER, 1, NO_WINNER])
  goal = np.asarray(state.metrics["reward/goal"])
  np.testing.assert_array_equal(goal[:, 0], -GOAL_REWARD)
  np.testing.assert_array_equal(goal[:, 1], [GOAL_REWARD, 0, GOAL_REWARD, 0])


def test_sumo_timeout_gives_both_minus_1000(sumo):
  game, reset, step = sumo
  state = reset(jax.random.split(jax.random.PRNGKey(3), BATCH))
  state = state.replace(step=jnp.array([game.episode_length - 1, 10, game.episode_length - 1, 0]))
  state = step(state, jnp.zeros((BATCH, 2, game.act_dim)))
  np.testing.assert_array_equal(np.asarray(state.terminated), [True, False, True, False])
  assert not bool(jnp.any(state.truncated))
  goal = np.asarray(state.metrics["reward/goal"])
  np.testing.assert_array_equal(goal, [[-GOAL_REWARD] * 2, [0, 0], [-GOAL_REWARD] * 2, [0, 0]])
  np.testing.assert_array_equal(np.asarray(state.winner), NO_WINNER)


def test_sumo_shaping_metrics_are_the_distances_and_stay_out_of_the_reward(sumo):
  game, reset, step = sumo
  state = reset(jax.random.split(jax.random.PRNGKey(5), BATCH))
  state = step(state, jnp.zeros((BATCH, 2, game.act_dim)))
  xy = np.asarray(jax.vmap(game.torso_xy)(state.data))  # [BATCH, 2 agents, 2]
  gap = np.linalg.norm(xy[:, 0] - xy[:, 1], axis=-1)
  np.testing.assert_allclose(np.asarray(state.metrics["reward/approach"]), -np.stack([gap, gap], 1), rtol=1e-5)
  np.testing.assert_allclose(np.asarray(state.metrics["reward/push"]), np.linalg.norm(xy[:, ::-1], axis=-1),
                             rtol=1e-5)
  assert np.all(gap > 0.5)  # the agents start apart: the terms are not trivially zero
  # A trainer's shaping only: the game's reward is still the goal plus the original's dense move reward.
  np.testing.assert_allclose(np.asarray(state.reward), np.asarray(state.metrics["reward/goal"])
                             + np.asarray(state.metrics["reward/move"]), rtol=1e-6)


def test_sumo_start_inside_ring(sumo):
  game, reset, _ = sumo
  state = reset(jax.random.split(jax.random.PRNGKey(4), BATCH))
  radius = np.asarray(state.info["radius"])
  assert np.all((radius >= 2.5) & (radius <= 4.5))
  xy = np.asarray(state.data.qpos[:, np.array([game.agents[0].qpos[:2], game.agents[1].qpos[:2]])])
  assert np.all(np.linalg.norm(xy, axis=-1) < radius[:, None])
  assert np.all(xy[:, 0, 0] < 0) and np.all(xy[:, 1, 0] > 0)


def test_mjx_step_agrees_with_mujoco_c(run_to_goal):
  """MJX and MuJoCo's C engine step the same model to the same qpos over 20 env steps (`frame_skip` physics steps each).

  Stated tolerance: every qpos entry within 0.1 over the 20 steps, and within 0.01 over the first 3 (before the
  feet land). Both engines solve the joint-limit (the reset noise starts ankles outside their range, as in the
  original) and contact constraints with 4 Newton iterations, but not identically (C stops early on its
  tolerance; MJX runs in float32), and contacts amplify the difference: measured here 4e-4 after one env step,
  0.07 at most over 20.
  """
  game, reset, step = run_to_goal
  state = reset(jax.random.split(jax.random.PRNGKey(5), BATCH))
  mj = mujoco.MjData(game.mj_model)
  mj.qpos[:] = np.asarray(state.data.qpos[0], np.float64)
  mj.qvel[:] = np.asarray(state.data.qvel[0], np.float64)
  actions = 0.5 * jnp.sin(jnp.arange(2 * game.act_dim, dtype=jnp.float32).reshape(2, game.act_dim))
  batch_actions = jnp.broadcast_to(actions, (BATCH, 2, game.act_dim))
  errors = []
  for _ in range(20):
    state = step(state, batch_actions)
    mj.ctrl[:] = np.asarray(actions).reshape(-1)
    mujoco.mj_step(game.mj_model, mj, nstep=game.frame_skip)
    errors.append(float(np.max(np.abs(np.asarray(state.data.qpos[0]) - mj.qpos))))
  assert max(errors[:3]) < 1e-2, f"MJX and C qpos differ by {errors[:3]} before contact"
  assert max(errors) < 0.1, f"MJX and C qpos differ by up to {max(errors)}"


def test_sumo_touch_is_contact_between_the_agents_only(sumo):
  """Feet on the ground are not a touch; overlapping ants are."""
  game, reset, step = sumo
  state = reset(jax.random.split(jax.random.PRNGKey(6), BATCH))
  a0, a1 = game.agents[0].qpos, game.agents[1].qpos
  # Start them 4 m apart (legs reach 0.6 m from the torso), then drop from z = 2.5 onto the arena and settle.
  qpos = state.data.qpos.at[:, a0[:2]].set(jnp.array([-2.0, 0.0])).at[:, a1[:2]].set(jnp.array([2.0, 0.0]))
  state = _with_qpos(game, state, qpos)
  state = state.replace(info={**state.info, "radius": jnp.full((BATCH,), 4.5)})
  zeros = jnp.zeros((BATCH, 2, game.act_dim))
  for _ in range(80):
    state = step(state, zeros)
  # The feet are on the ground: in contact, i.e. within the pairs' margin (0.01, the original's ant margin; a
  # resting ant floats at about that distance, since the contact constraint acts on dist - margin).
  margin = float(game.mj_model.pair_margin.max())
  assert bool(jnp.all(state.data._impl.contact.dist.min(axis=-1) < margin))
  assert not bool(jnp.any(state.info["touched"]))
  qpos = state.data.qpos
  qpos = qpos.at[:2, a1[:3]].set(qpos[:2, a0[:3]] + jnp.array([0.3, 0.0, 0.0]))  # envs 0, 1: ant 1 on ant 0
  state = step(_with_qpos(game, state, qpos), zeros)
  np.testing.assert_array_equal(np.asarray(state.info["touched"]), [True, True, False, False])


@pytest.mark.parametrize("name", ["run-to-goal-ants", "sumo-ants"])
def test_ant_physics_stays_finite_under_random_actions(name):
  """The games' own options (Euler, Newton 4 iterations) in MuJoCo C: 128 envs x 600 env steps of uniform random
  actions in the full control range stay finite with bounded speeds (with 1 Newton iteration they blow up:
  see envs/run_to_goal.py). C stands in for MJX here because it runs the same model, options and solver at a
  thousandth of the CPU cost; test_api checks MJX's own random rollouts."""
  from mujoco import rollout

  game = envs.make(name)
  model = game.mj_model
  assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER and model.opt.iterations >= 3
  data = mujoco.MjData(model)
  mujoco.mj_forward(model, data)
  spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
  state0 = np.zeros(mujoco.mj_stateSize(model, spec))
  mujoco.mj_getState(model, data, state0, spec)
  n, steps = 128, 600
  low, high = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
  ctrl = np.repeat(np.random.default_rng(0).uniform(low, high, (n, steps, model.nu)), game.frame_skip, axis=1)
  states, _ = rollout.rollout(model, [mujoco.MjData(model) for _ in range(2)], np.tile(state0, (n, 1)), ctrl)
  qvel = states[:, :, 1 + model.nq:1 + model.nq + model.nv]
  # C resets a diverging simulation (time jumps back to 0) instead of leaving NaNs: check both.
  assert np.all(np.isfinite(states)), "non-finite physics state"
  assert np.all(np.diff(states[:, :, 0], axis=1) > 0), "a simulation diverged and was reset"
  assert np.max(np.abs(qvel)) < 100, f"max |qvel| {np.max(np.abs(qvel)):.0f}"
