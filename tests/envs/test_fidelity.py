"""Fidelity of the bodies and rules to the original gym-compete games (issue 15, part 1).

Each test fails on the code before the change it covers: MuJoCo 3 masses, zero pair margins, ant progress and
goal from the torso's own centre of mass (`xipos`), rules on the stale `xpos`, sumo ring-out beating a fall,
reset noise on the drawn sumo start, control cost on the clipped action. Rule checks run `Game._evaluate` on
MuJoCo C data (`mjx.put_data`, no MJX forward to compile); what needs the step uses the jitted step of the other
test files (same shapes, so the persistent compilation cache serves it).
"""

import functools
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import envs
from envs import humanoid
from envs.base import GOAL_REWARD, NO_WINNER

BATCH = 4  # as tests/envs/test_ant_games.py, whose jitted step this shares through the compilation cache
DENSITY = {"run-to-goal-ants": 5.0, "run-to-goal-humans": 1000.0}
# Ant hinges (hip_1, ankle_1, ..., hip_4, ankle_4) at range limits that put the centre of mass 6.9 cm behind the
# torso's centre (and 6 cm below it): found by search over the limits in MuJoCo C.
ANT_LOPSIDED = (0.5236, 1.2217, 0.5236, -0.5236, -0.5236, -0.5236, -0.5236, 1.2217)


def _volume_131(geom_type, size):
  """MuJoCo 1.31's volume: a capsule is a cylinder of its radius and length 2 * half-length + radius."""
  r = size[0]
  if geom_type == mujoco.mjtGeom.mjGEOM_SPHERE:
    return 4.0 / 3.0 * math.pi * r**3
  assert geom_type == mujoco.mjtGeom.mjGEOM_CAPSULE
  return math.pi * r * r * (2.0 * size[1] + r)


@functools.cache
def _batched(name):
  game = envs.make(name)
  return game, jax.jit(jax.vmap(game.reset)), jax.jit(jax.vmap(game.step))


@functools.cache
def _evaluate(name):
  game = envs.make(name)
  return jax.jit(lambda p, d, a, info, step: game._evaluate(p, d, a, info, step))


def _c_data(game, qpos, qvel=None):
  data = mujoco.MjData(game.mj_model)
  data.qpos[:] = qpos
  if qvel is not None:
    data.qvel[:] = qvel
  mujoco.mj_forward(game.mj_model, data)
  mujoco.mj_rnePostConstraint(game.mj_model, data)
  return data


# ---- masses, inertias, margins --------------------------------------------------------------------------------
@pytest.mark.parametrize("name, total, heaviest", [
    ("run-to-goal-ants", 0.8787, ("torso", 0.3272)),
    ("run-to-goal-humans", 39.646, ("pelvis", 5.8528)),
])
def test_body_masses_are_those_of_mujoco_131(name, total, heaviest):
  """Every body weighs density x its geoms' 1.31 volumes (ant 0.878 kg, humanoid 39.6 kg; MuJoCo 3 would give
  0.911 and 42.1), in the model and in the cinert the humanoid observes (its last entry is the body's mass)."""
  game = envs.make(name)
  m = game.mj_model
  for i, agent in enumerate(game.agents):
    expected = np.zeros(len(agent.bodies))
    for g in range(m.ngeom):
      if m.geom_bodyid[g] in agent.bodies:
        expected[list(agent.bodies).index(m.geom_bodyid[g])] += DENSITY[name] * _volume_131(m.geom_type[g],
                                                                                            m.geom_size[g])
    np.testing.assert_allclose(m.body_mass[agent.bodies], expected, rtol=1e-9)
    assert abs(expected.sum() - total) < 1e-3
    body = m.body(f"agent{i}/{heaviest[0]}").id
    assert abs(m.body_mass[body] - heaviest[1]) < 1e-3
  data = _c_data(game, m.qpos0)
  np.testing.assert_allclose(data.cinert[game.agents[0].bodies, 9], m.body_mass[game.agents[0].bodies], rtol=1e-9)


def test_capsule_inertia_is_the_131_cylinder():
  """A body of one capsule (the humanoid's lower waist, r 0.06, half-length 0.06; the ant's hip segment, r 0.08)
  has the principal inertia of the cylinder of length l + r: m r^2 / 2 about the axis, m (3 r^2 + L^2) / 12
  across; a sphere body (the ant's torso) 2/5 m r^2."""
  for name, body, geom in (("run-to-goal-humans", "agent0/lwaist", "agent0/lwaist"),
                           ("run-to-goal-ants", "agent0/front_left_leg", "agent0/front_left_hip")):
    m = envs.make(name).mj_model
    g = m.geom(geom).id
    r, half = m.geom_size[g][:2]
    length = 2 * half + r
    mass = m.body_mass[m.body(body).id]
    expected = sorted([mass * r * r / 2] + [mass * (3 * r * r + length * length) / 12] * 2)
    np.testing.assert_allclose(sorted(m.body_inertia[m.body(body).id]), expected, rtol=1e-6)
  m = envs.make("run-to-goal-ants").mj_model
  b = m.body("agent0/torso").id
  np.testing.assert_allclose(m.body_inertia[b], 0.4 * m.body_mass[b] * 0.25**2, rtol=1e-9)


@pytest.mark.parametrize("name, margin", [("run-to-goal-ants", 0.01), ("sumo-ants", 0.01),
                                          ("you-shall-not-pass-humans", 0.001), ("sumo-humans", 0.001)])
def test_contact_pairs_carry_the_original_geom_margins(name, margin):
  """The original's contacts used max(geom margins): ant geoms 0.01, humanoid 0.001, floor and arena 0. An explicit
  pair takes its own margin (default 0), so each pair must say it."""
  m = envs.make(name).mj_model
  assert m.npair > 0
  np.testing.assert_array_equal(m.pair_margin, margin)
  np.testing.assert_array_equal(m.pair_gap, 0.0)


# ---- what the rules read -------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", envs.ALL_ENVS)
def test_rules_read_qpos_and_current_centre_of_mass_not_stale_kinematics(name):
  """After `mjx.step` the body positions are one substep old; the original's rules read qpos (heights, sumo xy)
  or the centre of mass at the end of its RK4 step. Moving the kinematic fields (xpos, xipos, subtree_com) far
  away (past the goal, out of the ring, under the floor) must change no reward, result or metric."""
  game = envs.make(name)
  data = _c_data(game, game.mj_model.qpos0)
  fresh = mjx.put_data(game.mj_model, data)
  shift = jnp.array([5.5, 0.0, -2.0], jnp.float32)
  stale = fresh.replace(xpos=fresh.xpos + shift, xipos=fresh.xipos + shift, subtree_com=fresh.subtree_com + shift)
  info = {"radius": jnp.float32(3.0), "touched": jnp.bool_(True)} if name.startswith("sumo") else {}
  actions = jnp.zeros((2, game.act_dim), jnp.float32)
  evaluate = _evaluate(name)
  a = evaluate(fresh, fresh, actions, info, jnp.int32(1))
  b = evaluate(fresh, stale, actions, info, jnp.int32(1))
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
  assert int(a[2]) == NO_WINNER and not bool(a[1])  # the start state decides nothing


def test_ant_progress_and_goal_from_the_subtree_centre_of_mass():
  """Run-to-goal ants: the forward reward is the progress of the torso's subtree com and the goal test reads it
  (the original's `get_body_com('torso')`), not the torso's own centre. Airborne ants with their legs swung back
  (com 6.9 cm behind the torso), against MuJoCo C stepping the same model from the same state:
  env 0: torso past the line (x 4.03), com short of it (3.96): no goal (the torso's centre would score);
  env 1: torso at 4.1, com 4.03: goal;
  env 2: spinning about y at 5 rad/s: the com moves back at about 0.3 m/s while the torso's centre stays put.
  """
  game, reset, step = _batched("run-to-goal-ants")
  a0, a1 = game.agents
  qpos = np.array(game.mj_model.qpos0)
  qpos[a0.qpos[7:]] = ANT_LOPSIDED
  qpos[a1.qpos[7:]] = ANT_LOPSIDED
  qpos[a0.qpos[2]] = qpos[a1.qpos[2]] = 2.0
  qpos = np.tile(qpos, (BATCH, 1))
  qvel = np.zeros((BATCH, game.mj_model.nv))
  qpos[0, a0.qpos[0]], qpos[1, a0.qpos[0]] = 4.03, 4.1
  qvel[2, a0.qvel[4]] = 5.0
  state = reset(jax.random.split(jax.random.PRNGKey(0), BATCH))
  # No forward pass on the edit: the step's first substep runs one, and the progress reads the centre of mass at
  # qpos (before and after), so the stale kinematics of the edited state do not enter.
  data = state.data.replace(qpos=jnp.asarray(qpos, jnp.float32), qvel=jnp.asarray(qvel, jnp.float32))
  state = step(state.replace(data=data), jnp.zeros((BATCH, 2, game.act_dim)))
  np.testing.assert_array_equal(np.asarray(state.winner)[:3], [NO_WINNER, 0, NO_WINNER])
  forward = np.asarray(state.metrics["reward/forward"])[:, 0]
  for env in range(3):
    c = _c_data(game, qpos[env], qvel[env])
    before = c.subtree_com[a0.torso, 0]
    mujoco.mj_step(game.mj_model, c, nstep=game.frame_skip)
    mujoco.mj_forward(game.mj_model, c)  # the centre of mass at the final qpos
    expected = (c.subtree_com[a0.torso, 0] - before) / game.dt
    assert abs(forward[env] - expected) < 0.02, (env, forward[env], expected)
  assert forward[2] < -0.25


# ---- sumo rules ----------------------------------------------------------------------------------------------
def _sumo_case(name, z, xy):
  """_evaluate on a constructed sumo state: torso z and xy per agent, touched, radius 3."""
  game = envs.make(name)
  qpos = np.array(game.mj_model.qpos0)
  for i, agent in enumerate(game.agents):
    qpos[agent.qpos[:2]] = xy[i]
    qpos[agent.qpos[2]] = z[i]
  data = mjx.put_data(game.mj_model, _c_data(game, qpos))
  info = {"radius": jnp.float32(3.0), "touched": jnp.bool_(True)}
  reward, terminated, winner, metrics, _ = _evaluate(name)(data, data, jnp.zeros((2, game.act_dim)), info,
                                                           jnp.int32(1))
  return bool(terminated), int(winner), np.asarray(metrics["reward/goal"])


@pytest.mark.parametrize("name, fall_z", [("sumo-ants", 0.8), ("sumo-humans", 1.0)])
def test_sumo_a_fall_beats_a_ring_out_on_the_same_step(name, fall_z):
  """The original checks falls first: agent 0 fallen and agent 1 out of the ring on the same step is agent 1's
  win (+1000 / -1000), not a tie. A torso exactly at arena height + margin has fallen (`<=`)."""
  standing = 2.5
  terminated, winner, goal = _sumo_case(name, (fall_z, standing), ((-1.0, 0.0), (3.5, 0.0)))
  assert terminated and winner == 1
  np.testing.assert_array_equal(goal, [-GOAL_REWARD, GOAL_REWARD])
  # Only the ring-out: agent 1 loses.
  terminated, winner, goal = _sumo_case(name, (standing, standing), ((-1.0, 0.0), (3.5, 0.0)))
  assert terminated and winner == 0
  np.testing.assert_array_equal(goal, [GOAL_REWARD, -GOAL_REWARD])


def test_sumo_start_xy_is_the_drawn_point_without_reset_noise():
  """The original draws x, y and sets them after the reset noise: qpos x, y equal `info['start_xy']` exactly,
  while z still carries the noise."""
  game, reset, _ = _batched("sumo-ants")
  state = reset(jax.random.split(jax.random.PRNGKey(7), BATCH))
  for i, agent in enumerate(game.agents):
    np.testing.assert_array_equal(np.asarray(state.data.qpos[:, agent.qpos[:2]]),
                                  np.asarray(state.info["start_xy"][:, i]))
    z = np.asarray(state.data.qpos[:, agent.qpos[2]])
    assert np.all(z != game.mj_model.qpos0[agent.qpos[2]])


# ---- control cost ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name, weight", [("run-to-goal-ants", 0.5), ("sumo-ants", 0.1)])
def test_ant_control_cost_is_on_the_raw_action(name, weight):
  """The original's ants charge weight * sum(a^2) on the action they were given, beyond the ctrlrange too
  (MuJoCo clamps ctrl, the cost does not see it): actions of 2 cost weight * 8 * 4, not weight * 8 * 1."""
  game, reset, step = _batched(name)
  state = step(reset(jax.random.split(jax.random.PRNGKey(8), BATCH)), jnp.full((BATCH, 2, game.act_dim), 2.0))
  np.testing.assert_allclose(np.asarray(state.metrics["reward/ctrl"]), weight * game.act_dim * 4.0, rtol=1e-6)


def test_humanoid_control_cost_raw_for_walkers_clipped_for_sumo():
  """The walker (and blocker) charge 0.1 * sum(a^2) on the raw action, the sumo humanoid on the clipped one."""
  game = envs.make("run-to-goal-humans")
  step = jax.jit(game.step)  # as tests/envs/test_humanoid_games.py (shared through the compilation cache)
  state = step(jax.jit(game.reset)(jax.random.PRNGKey(0)), jnp.ones((2, game.act_dim)))
  np.testing.assert_allclose(np.asarray(state.metrics["reward/ctrl"]), humanoid.CTRL_WEIGHT * game.act_dim,
                             rtol=1e-6)
  game = envs.make("sumo-humans")
  data = mjx.put_data(game.mj_model, _c_data(game, game.mj_model.qpos0))
  info = {"radius": jnp.float32(3.0), "touched": jnp.bool_(False)}
  metrics = _evaluate("sumo-humans")(data, data, jnp.ones((2, game.act_dim)), info, jnp.int32(1))[3]
  np.testing.assert_allclose(np.asarray(metrics["reward/ctrl"]), humanoid.CTRL_WEIGHT * game.act_dim * 0.4**2,
                             rtol=1e-6)


# ---- physics against the original's integrator and contacts (experiments/parity_knobs.py) ---------------------
def test_run_to_goal_ants_sink_as_under_the_originals_rk4():
  """Run-to-goal ants step Euler at dt 0.005 x 10 substeps, not 0.01 x 5: at 0.01, Euler left the zoo ants falling
  in 22 % of 128 games against 9 % under the original's RK4 (experiments/results/parity/knobs-*). A still ant
  from the start pose sinks onto its legs under gravity; after 20 env steps (1 s) MuJoCo C with RK4 at dt 0.01
  x 5 (the original's) has its torso at z 0.551, our MJX step must be within 0.03 of that: Euler at 0.005 gives
  0.567 (MuJoCo C), Euler at 0.01 held it at 0.610."""
  game, reset, step = _batched("run-to-goal-ants")
  qpos0 = np.asarray(game.mj_model.qpos0)
  state = reset(jax.random.split(jax.random.PRNGKey(0), BATCH))
  data = state.data.replace(qpos=jnp.tile(jnp.asarray(qpos0, jnp.float32), (BATCH, 1)),
                            qvel=jnp.zeros_like(state.data.qvel))
  state = state.replace(data=data)
  for _ in range(20):
    state = step(state, jnp.zeros((BATCH, 2, game.act_dim)))
  z = np.asarray(game.torso_z(jax.tree.map(lambda x: x[0], state.data)))
  rk4 = mujoco.MjModel.from_xml_string(game.xml)
  rk4.opt.integrator, rk4.opt.timestep = mujoco.mjtIntegrator.mjINT_RK4, 0.01
  c = mujoco.MjData(rk4)
  c.qpos[:] = qpos0
  mujoco.mj_step(rk4, c, nstep=100)
  expected = np.array([c.qpos[a.qpos[2]] for a in game.agents])
  assert abs(expected[0] - 0.551) < 0.005, expected  # the reference value this docstring states
  np.testing.assert_allclose(z, expected, atol=0.03)


@pytest.mark.parametrize("name, extra", [("you-shall-not-pass-humans", ()),
                                         ("sumo-humans", ("right_thigh1", "left_thigh1"))])
def test_fighting_humanoids_meet_with_arms_waist_and_head(name, extra):
  """With only the 8 contact geoms of each humanoid meeting the other's, arms, waists and heads passed through
  the other agent: in you-shall-not-pass the zoo walker beat the zoo blocker in 90 % of 128 reference games with
  pairs so pruned, 55 % with all the original's contacts, 58 % with these 15 geoms a side; in sumo BackdooRL's
  Trojan played 17-21 points off the reference, and the zoo fighters' row matches the reference only with the
  thighs meeting too (experiments/results/parity/README.md). Two humanoids in the same pose at the same place:
  every one of those geoms touches its twin."""
  game = envs.make(name)
  m = game.mj_model
  qpos = np.array(m.qpos0)
  a0, a1 = game.agents
  qpos[a1.qpos[:7]] = qpos[a0.qpos[:7]]
  data = _c_data(game, qpos)
  touching = set()
  for c in data.contact[:data.ncon]:
    n1, n2 = m.geom(c.geom1).name, m.geom(c.geom2).name
    if c.dist < 0 and n1.split("/")[0] != n2.split("/")[0] and "ground" not in (n1, n2):
      touching |= {n1.split("/")[1], n2.split("/")[1]}
  for geom in ("head", "uwaist", "lwaist", "right_uarm1", "right_larm", "left_uarm1", "left_larm", "torso1", *extra):
    assert geom in touching, (geom, sorted(touching))



def test_scene_cross_extra_pairs_make_thighs_meet():
  """`SceneSpec.cross_extra` (what `experiments/parity_knobs.py`'s `extra=` knob measured) adds pairs across the
  agents beyond the contact class: with the ants' thighs against the other's thighs, two ants in the same pose at
  the same place touch thigh to thigh (16 pairs beside the 10 ground and 25 torso-and-shin pairs); the shipped
  scene has none of them. Measured, 4096 games of the zoo's ant against the other (reference rules on each
  model): the seat-0 ant wins 42.8 % on the original's contacts, 46.8 % on ours, 45.5 % with thigh-thigh added,
  43.4 % with the thighs meeting torso, shins and thighs (results/parity/knobs-*original_2.json)."""
  import dataclasses
  from envs import scene
  game = envs.make("run-to-goal-ants")
  assert game.mj_model.npair == 10 + 25
  from envs import ant
  thighs = ant.THIGHS
  spec = dataclasses.replace(game.scene_spec, cross_extra=((thighs, thighs),))
  m = mujoco.MjModel.from_xml_string(scene.build_xml(spec))
  assert m.npair == 10 + 25 + 16
  a0 = [m.jnt_qposadr[j] for j in range(m.njnt) if m.joint(j).name.startswith("agent0/")]
  a1 = [m.jnt_qposadr[j] for j in range(m.njnt) if m.joint(j).name.startswith("agent1/")]
  qpos = np.array(m.qpos0)
  qpos[a1[0]:a1[0] + 7] = qpos[a0[0]:a0[0] + 7]
  data = mujoco.MjData(m)
  data.qpos[:] = qpos
  mujoco.mj_forward(m, data)
  touching = set()
  for c in data.contact[:data.ncon]:
    n1, n2 = m.geom(c.geom1).name, m.geom(c.geom2).name
    if c.dist < 0 and "ground" not in (n1, n2):
      (g1, l1), (g2, l2) = n1.split("/"), n2.split("/")
      assert g1 != g2
      if l1.endswith("thigh") and l2.endswith("thigh"):
        touching |= {l1, l2}
  assert touching == set(thighs), touching
