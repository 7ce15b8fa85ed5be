"""envs.reference: the original games' numpy observations and rules, and the original scene's physics.

The first tests need no checkout: the numpy observation (the original's `_get_obs` formulas) is checked against
our MJX games' observation on the same MuJoCo C data, over our own MJCF. The rest read the original scene XML
and run only where PCX_GYM_COMPETE names a checkout of openai/multiagent-competition (not shipped: no licence).
"""

from __future__ import annotations

import os

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from envs import reference, run_to_goal

mjx = pytest.importorskip("mujoco.mjx")


def _stepped_c_data(model: mujoco.MjModel, seed: int, steps: int = 400) -> mujoco.MjData:
  """MuJoCo C data of our scene after `steps` physics steps of random torques from a random start (run-to-goal
  ants: 800 steps of dt 0.005, the same 4 s as 400 of the original's 0.01)."""
  if model.opt.timestep == run_to_goal.RUN_ANTS_TIMESTEP:
    steps = round(steps * 0.01 / model.opt.timestep)
  rng = np.random.default_rng(seed)
  data = mujoco.MjData(model)
  data.qpos[:] = model.qpos0 + rng.uniform(-0.1, 0.1, model.nq)
  data.qvel[:] = 0.1 * rng.standard_normal(model.nv)
  lo, hi = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
  for _ in range(steps):
    data.ctrl[:] = 0.3 * rng.uniform(lo, hi)
    mujoco.mj_step(model, data)
  mujoco.mj_rnePostConstraint(model, data)
  return data


@pytest.mark.parametrize("name,body,fighter", [("run-to-goal-ants", "ant", False),
                                               ("run-to-goal-humans", "humanoid", False),
                                               ("sumo-ants", "ant", True)])
def test_numpy_observation_is_ours_on_the_same_data(name, body, fighter):
  game = envs.make(name)
  model = game.mj_model
  data = _stepped_c_data(model, seed=3)
  assert np.abs(data.cfrc_ext).max() > 0  # the contact-force block is really compared
  slots = [reference.agent_slots(model, i) for i in (0, 1)]
  want = [reference.observe_agent(model, data, slots[i], body, fighter) for i in (0, 1)]
  info, step = {}, jnp.int32(7)
  if fighter:
    radius = 3.1
    info = {"radius": jnp.float32(radius)}
    want = [np.concatenate([want[i], reference.sumo_extras(data.qpos[slots[i].qpos], data.qpos[slots[1 - i].qpos],
                                                           radius, 7, game.episode_length)]) for i in (0, 1)]
  ours = np.asarray(game._observe(mjx.put_data(model, data), info, step))
  want = np.stack(want)
  assert want.shape == ours.shape == (2, game.obs_dim)
  np.testing.assert_allclose(ours, want, rtol=1e-4, atol=1e-4)


def test_agent_slots_follow_the_original_index_rules():
  model = envs.make("run-to-goal-humans").mj_model
  s0, s1 = reference.agent_slots(model, 0), reference.agent_slots(model, 1)
  assert (s0.qpos, s1.qpos) == (slice(0, 24), slice(24, 48))
  assert (s0.qvel, s1.qvel) == (slice(0, 23), slice(23, 46))
  assert len(s0.bodies) == len(s1.bodies) == 13
  data = mujoco.MjData(model)
  data.qpos[:] = np.arange(model.nq)
  np.testing.assert_array_equal(reference.other_qpos(data, s0), np.arange(24, 48))
  np.testing.assert_array_equal(reference.other_qpos(data, s1), np.arange(0, 24))


def test_masses_from_the_1_31_formulas_on_a_small_scene():
  xml = """<mujoco><worldbody><body name="b"><freejoint/>
    <geom name="c" type="capsule" fromto="0 0 0 0.4 0 0" size="0.1" density="5"/>
    <geom name="s" type="sphere" pos="0 0 0.2" size="0.05" density="5"/></body></worldbody></mujoco>"""
  model = mujoco.MjModel.from_xml_string(xml)
  exact = float(model.body_mass[1])
  reference.set_original_inertials(model, np.full(model.ngeom, 5.0), np.full(model.ngeom, np.nan))
  want = 5 * np.pi * 0.1 ** 2 * (0.4 + 0.1) + 5 * 4 / 3 * np.pi * 0.05 ** 3
  assert model.body_mass[1] == pytest.approx(want, rel=1e-9)
  assert exact == pytest.approx(5 * np.pi * 0.1 ** 2 * (0.4 + 4 * 0.1 / 3) + 5 * 4 / 3 * np.pi * 0.05 ** 3, rel=1e-6)
  assert model.body_subtreemass[1] == pytest.approx(want, rel=1e-9)  # mj_setConst ran


# ---- on the original scene XML (a local checkout) --------------------------------------------------------------
CHECKOUT = os.environ.get(reference.ENV_VAR)
needs_checkout = pytest.mark.skipif(
    not CHECKOUT or not os.path.isdir(os.path.join(CHECKOUT, str(reference.ASSETS))),
    reason=f"set {reference.ENV_VAR} to a checkout of openai/multiagent-competition")


@needs_checkout
@pytest.mark.parametrize("name,obs_dim,mass", [("run-to-goal-ants", 122, 0.8786), ("run-to-goal-humans", 380, 39.65),
                                               ("you-shall-not-pass-humans", 380, 39.65), ("sumo-humans", 395, 39.65),
                                               ("sumo-ants", 137, 0.8786)])
def test_original_scene(name, obs_dim, mass):
  ref = reference.ReferenceGame(name)
  m = ref.model
  assert m.opt.solver == mujoco.mjtSolver.mjSOL_PGS and m.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
  assert m.opt.iterations == 1000
  assert m.opt.timestep == (0.01 if name == "run-to-goal-ants" else 0.003)
  for s in ref.slots:
    assert m.body_mass[s.bodies].sum() == pytest.approx(mass, abs=0.01)
  obs = ref.reset(np.random.default_rng(0))
  assert obs.shape == (2, obs_dim) and ref.obs_dim == obs_dim
  rng = np.random.default_rng(1)
  for _ in range(3):
    obs, reward, done, info = ref.step(rng.uniform(ref.ctrl_low, ref.ctrl_high, (2, ref.act_dim)))
  assert np.all(np.isfinite(obs)) and not done and info["winner"] == reference.NO_WINNER


@needs_checkout
def test_original_race_rules():
  ref = reference.ReferenceGame("run-to-goal-ants")
  ref.reset(np.random.default_rng(0))
  ref.data.qpos[0] = 4.5  # agent 0's torso past its goal line (x = +4); the com is read after the step
  _, reward, done, info = ref.step(np.zeros((2, ref.act_dim)))
  assert done and info["winner"] == 0
  np.testing.assert_allclose(info["goal"], [1000.0, -1000.0])


@needs_checkout
def test_original_sumo_starts_and_rules():
  ref = reference.ReferenceGame("sumo-ants")
  obs = ref.reset(np.random.default_rng(5))
  assert 2.5 <= ref.radius <= 4.5 and ref.model.geom_size[ref.arena, 0] == ref.radius
  for i in (0, 1):
    assert np.hypot(*ref.qpos(i)[:2]) < ref.radius
  assert ref.qpos(0)[0] <= -0.3 and ref.qpos(1)[0] >= 0.3
  assert obs[0, -4] == ref.radius and obs[0, -1] == 500
  ref.data.qpos[ref.slots[1].qpos.start + 2] = 0.1  # agent 1 below the arena top: fallen; no touch yet: no win
  _, reward, done, info = ref.step(np.zeros((2, ref.act_dim)))
  assert done and info["winner"] == reference.NO_WINNER
  np.testing.assert_allclose(info["goal"], [0.0, -1000.0])


@pytest.mark.parametrize("name", ["sumo-humans", "sumo-ants"])
def test_the_original_rules_on_our_sumo_scene_read_its_arena_top(name):
  """`experiments/parity_knobs.py` plays the original's rules on our models: on our scene the arena cylinder is
  drawn only, 1 mm short of the top, and the raised ground plane carries the agents, so the fall line is read
  from the ground (0.5 + margin), not from the cylinder as the original's scene is (session 28: 0.498, which
  moved both fighters' fall line 2 mm down and called a fighter at 0.9997 standing)."""
  from envs import sumo
  game = envs.make(name)
  ref = reference.ReferenceGame(name, model=game.mj_model, frame_skip=game.frame_skip)
  assert ref.arena_height == sumo.ARENA_HEIGHT


@pytest.mark.parametrize("name,games", [("sumo-humans", 3), ("you-shall-not-pass-humans", 2)])
def test_our_game_plays_the_original_rules_on_our_model(name, games):
  """Our game (C physics) and envs.reference's numpy rules on our MuJoCo model, from the same states with the same
  actions: the same end, winner and goal rewards, and in sumo the same rewards every step. (A walker's dense
  reward differs by design, in run-to-goal and you-shall-not-pass: ours reads the centre of mass at the new qpos,
  the original the one `mj_step` left, one substep old.) Sumo-humans' game 0 ends on a fall with the other
  fighter's torso at 0.9997, under the fall line of 1.0: the reference read the arena top as 0.498 before session
  28 and called it standing."""
  import copy

  import jax

  game = envs.make(name, "c")
  m = copy.deepcopy(game.mj_model)  # the reference sets the sumo arena's radius on its model at reset
  ref = reference.ReferenceGame(name, model=m, frame_skip=game.frame_skip)
  reset, step = jax.jit(game.reset), jax.jit(game.step)
  rng = np.random.default_rng(0)
  lo, hi = m.actuator_ctrlrange[:, 0], m.actuator_ctrlrange[:, 1]
  for g in range(games):
    state = reset(jax.random.PRNGKey(g))
    ref.reset(np.random.default_rng(g))
    ref.data.qpos[:] = np.asarray(state.data.qpos, np.float64)
    ref.data.qvel[:] = np.asarray(state.data.qvel, np.float64)
    if ref.fighter:
      ref.radius = float(state.info["radius"])
    mujoco.mj_forward(m, ref.data)
    mujoco.mj_rnePostConstraint(m, ref.data)
    for t in range(300):
      actions = (0.6 * rng.uniform(lo, hi)).reshape(2, -1).astype(np.float32)
      state = step(state, jnp.asarray(actions))
      _, reward, done, info = ref.step(actions.astype(np.float64))
      if ref.fighter:  # no forward term (see the docstring): every reward is the reference's
        np.testing.assert_allclose(np.asarray(state.reward), reward, rtol=1e-3, atol=0.05, err_msg=f"game {g} step {t}")
      assert bool(state.terminated) == done, (g, t)
      if done:
        assert int(state.winner) == info["winner"], (g, t)
        np.testing.assert_allclose(np.asarray(state.metrics["reward/goal"]), info["goal"], err_msg=f"game {g}")
        break
    assert done, f"game {g} did not end in 300 steps"
