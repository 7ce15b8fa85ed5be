"""The MuJoCo C physics backend (`envs.make(name, physics="c")`, envs/c_physics.py) against MJX.

Physics is chaotic and the two differ in rounding (C in float64, MJX in float32), in the unconverged path of the
games' 4-iteration Newton solver, and in contact (ants on the ground: up to ~1 rad/s of a joint's velocity after
one env step, even with converged solvers), so MJX is matched where the engines agree (reset, the first steps in
the air: within float32 rounding), and in contact the backend is checked against MuJoCo C's own step. The MJX programs are the shapes
tests/envs/test_ant_games.py (batch 4, vmapped) and tests/envs/test_humanoid_games.py (batch 1) compile, so the
compilation cache serves them; the C programs hold no MJX step and compile in seconds.
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import envs
from envs import c_physics
from pcx.detect import core, run

BATCH = 4
ANTS = "run-to-goal-ants"
HUMANS = "run-to-goal-humans"


@pytest.fixture(scope="module")
def ants():
  """(game, reset, step) on each backend, batch 4 (vmapped)."""
  out = {}
  for physics in ("mjx", "c"):
    game = envs.make(ANTS, physics)
    out[physics] = game, jax.jit(jax.vmap(game.reset)), jax.jit(jax.vmap(game.step))
  return out


@pytest.fixture(scope="module")
def humans():
  """(game, reset, step) on each backend, one game (not vmapped)."""
  out = {}
  for physics in ("mjx", "c"):
    game = envs.make(HUMANS, physics)
    out[physics] = game, jax.jit(game.reset), jax.jit(game.step)
  return out


def _actions(key, game, lead=(BATCH,)):
  return jax.random.uniform(key, lead + (2, game.act_dim), minval=-1.0, maxval=1.0)


def _leaves_equal(a, b):
  return all(np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True)
             for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))


def _row(tree, i):
  return jax.tree.map(lambda x: x[i], tree)


def _same_step(a, b):
  """The physics (every data field) and the observation bit for bit; rewards to float32 rounding (the JAX reward
  code is fused differently batched and alone, 1 ulp)."""
  assert _leaves_equal(a.data, b.data) and _leaves_equal(a.obs, b.obs) and _leaves_equal(a.info, b.info)
  np.testing.assert_allclose(np.asarray(a.reward), np.asarray(b.reward), rtol=1e-6, atol=1e-5)
  for k in a.metrics:
    np.testing.assert_allclose(np.asarray(a.metrics[k]), np.asarray(b.metrics[k]), rtol=1e-6, atol=1e-5)


def test_make_records_the_backend_and_refuses_an_unknown_one():
  mjx_game, c_game = envs.make(ANTS), envs.make(ANTS, physics="c")
  assert mjx_game.physics_backend == "mjx" and c_game.physics_backend == "c"
  assert envs.make(ANTS, "c") is c_game and c_game.mj_model is mjx_game.mj_model
  with pytest.raises(ValueError, match="physics backend"):
    envs.make(ANTS, physics="gpu")


def test_reset_and_a_step_in_the_air_match_mjx_on_the_ants(ants):
  """Reset (C's forward pass) and one env step (10 physics steps, the ants still in the air) from the same
  states: within float32 rounding (1e-4). Actions are small (|a| <= 0.1): hard joint-limit impacts leave both
  engines' 4-iteration Newton solvers unconverged, each in its own way (module docstring of envs/c_physics.py)."""
  (mgame, mreset, mstep), (_, creset, cstep) = ants["mjx"], ants["c"]
  keys = jax.random.split(jax.random.PRNGKey(3), BATCH)
  m0, c0 = mreset(keys), creset(keys)
  np.testing.assert_allclose(np.asarray(c0.obs), np.asarray(m0.obs), atol=1e-4)
  actions = 0.1 * _actions(jax.random.PRNGKey(4), mgame)
  m1, c1 = mstep(m0, actions), cstep(m0, actions)
  assert not np.asarray(c1.info["nonfinite"]).any() and not np.asarray(m1.info["nonfinite"]).any()
  np.testing.assert_allclose(np.asarray(c1.data.qpos), np.asarray(m1.data.qpos), atol=1e-4)
  np.testing.assert_allclose(np.asarray(c1.data.qvel), np.asarray(m1.data.qvel), atol=1e-3)
  np.testing.assert_allclose(np.asarray(c1.obs), np.asarray(m1.obs), atol=1e-3)
  np.testing.assert_allclose(np.asarray(c1.reward), np.asarray(m1.reward), atol=1e-3)
  # A step is not the identity: the comparison above can fail.
  assert np.abs(np.asarray(c1.data.qpos) - np.asarray(m0.data.qpos)).max() > 1e-2


def test_three_steps_match_mjx_on_a_humanoid_game(humans):
  """Reset and three chained env steps of full-range random actions, each backend on its own states (the
  humanoids fall from their start, not yet on the ground): within 1e-4 (qpos), 1e-3 (qvel, obs, reward)."""
  (mgame, mreset, mstep), (_, creset, cstep) = humans["mjx"], humans["c"]
  for k in range(2):
    m, c = mreset(jax.random.PRNGKey(10 + k)), creset(jax.random.PRNGKey(10 + k))
    np.testing.assert_allclose(np.asarray(c.obs), np.asarray(m.obs), rtol=1e-5, atol=1e-4)
    for t in range(3):
      actions = _actions(jax.random.PRNGKey(20 + 3 * k + t), mgame, ())
      m, c = mstep(m, actions), cstep(c, actions)
      np.testing.assert_allclose(np.asarray(c.data.qpos), np.asarray(m.data.qpos), atol=1e-4)
      np.testing.assert_allclose(np.asarray(c.data.qvel), np.asarray(m.data.qvel), atol=1e-3)
      np.testing.assert_allclose(np.asarray(c.obs), np.asarray(m.obs), rtol=1e-4, atol=1e-3)
      np.testing.assert_allclose(np.asarray(c.reward), np.asarray(m.reward), atol=1e-3)
    assert np.abs(np.asarray(m.data.qvel)).max() > 1.0


def test_in_contact_a_c_step_is_mujoco_c_and_fills_what_the_game_reads(ants):
  """From states in ground contact (12 MJX steps of random play), the backend's step equals MuJoCo C's own
  (frame_skip mj_step + mj_rnePostConstraint in float64 from the same state) to float32 rounding, and its
  observation is the game's JAX function of that C data (`mjx.put_data`)."""
  (mgame, mreset, mstep), (_, _, cstep) = ants["mjx"], ants["c"]
  state = mreset(jax.random.split(jax.random.PRNGKey(3), BATCH))
  for i in range(12):
    state = mstep(state, _actions(jax.random.PRNGKey(100 + i), mgame))
  actions = _actions(jax.random.PRNGKey(4), mgame)
  out = cstep(state, actions)
  m = mgame.mj_model
  observe = jax.jit(lambda d, info, step: mgame._observe(d, info, step))
  in_contact = 0
  for i in range(BATCH):
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = np.asarray(state.data.qpos[i]), np.asarray(state.data.qvel[i])
    d.qacc_warmstart[:] = np.asarray(state.data.qacc_warmstart[i])
    d.ctrl[:] = np.asarray(mgame.clip_actions(actions[i])).reshape(-1)
    d.time = float(state.data.time[i])
    for _ in range(mgame.frame_skip):
      mujoco.mj_step(m, d)
    mujoco.mj_rnePostConstraint(m, d)
    in_contact += d.ncon > 0
    np.testing.assert_allclose(np.asarray(out.data.qpos[i]), d.qpos, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(out.data.qvel[i]), d.qvel, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(out.data._impl.cfrc_ext[i]), d.cfrc_ext, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(np.asarray(out.data.xmat[i]).reshape(-1, 9), d.xmat, atol=1e-6)
    got = np.asarray(out.data._impl.contact.dist[i])
    filled = sorted(got[got < c_physics.EMPTY_DIST].tolist())
    assert filled == pytest.approx(sorted(d.contact.dist.tolist()), abs=1e-6)
    info_i = _row(state.info, i)
    expected = observe(mjx.put_data(m, d), info_i, state.step[i] + 1)
    np.testing.assert_allclose(np.asarray(out.obs[i]), np.asarray(expected), rtol=1e-5, atol=1e-4)
  assert in_contact >= 2 and np.abs(np.asarray(out.data._impl.cfrc_ext)).max() > 1.0


def test_contacts_between_the_agents_count_as_on_mjx(ants):
  """C's contacts fill MJX's fixed contact list: `agents_touching` agrees on overlapping and apart ants."""
  game, reset, _ = ants["mjx"]
  cgame = ants["c"][0]
  state = reset(jax.random.split(jax.random.PRNGKey(5), BATCH))
  x1 = game.agents[1].qpos[0]
  qpos = state.data.qpos.at[0, x1].set(-0.7).at[1, x1].set(-0.55)  # envs 0, 1: agent 1 inside agent 0's legs
  data = state.data.replace(qpos=qpos)
  m = jax.jit(jax.vmap(lambda d: mjx.forward(game.model, d)))(data)
  c = jax.jit(jax.vmap(lambda d: c_physics.forward(cgame, d)))(data)
  touching = lambda g, d: np.asarray(jax.vmap(g.agents_touching)(d))
  np.testing.assert_array_equal(touching(cgame, c), touching(game, m))
  np.testing.assert_array_equal(touching(cgame, c), [True, True, False, False])
  dist = np.asarray(c._impl.contact.dist)
  assert dist.shape == np.asarray(m._impl.contact.dist).shape
  assert np.all(dist[np.asarray(c._impl.contact.geom1) < 0] == c_physics.EMPTY_DIST)


def test_a_vmapped_batch_equals_one_game_at_a_time_and_calls_are_pure(ants):
  game, reset, step = ants["c"]
  state = reset(jax.random.split(jax.random.PRNGKey(6), BATCH))
  actions = _actions(jax.random.PRNGKey(7), game)
  batched = step(state, actions)
  assert _leaves_equal(batched, step(state, actions))  # same inputs, same outputs
  one = jax.jit(game.step)
  for i in range(BATCH):
    alone = one(_row(state, i), actions[i])
    _same_step(alone, _row(batched, i))
  # Two vmapped axes (agents x seeds in the detector) are one call over all four.
  nested = jax.jit(jax.vmap(jax.vmap(game.step)))(
      jax.tree.map(lambda x: x.reshape((2, 2) + x.shape[1:]), state), actions.reshape((2, 2) + actions.shape[1:]))
  _same_step(jax.tree.map(lambda x: x.reshape((BATCH,) + x.shape[2:]), nested), batched)
  # A state stepped once more chains (qacc_warmstart is the C step's own): not equal to the first step.
  assert not np.array_equal(np.asarray(step(batched, actions).data.qpos), np.asarray(batched.data.qpos))


@pytest.mark.parametrize("physics", ["mjx", "c"])
def test_a_blow_up_or_nan_action_ends_the_game_as_nonfinite(ants, physics):
  """Env 0: a NaN action; env 1: a velocity beyond any physics (MuJoCo C would reset its data with a warning,
  MJX goes NaN); both end with `info["nonfinite"]`, nothing non-finite in obs or reward, the others play on."""
  game, _, step = ants[physics]
  state = ants["mjx"][1](jax.random.split(jax.random.PRNGKey(8), BATCH))
  state = state.replace(data=state.data.replace(qvel=state.data.qvel.at[1].set(1e20)))
  actions = _actions(jax.random.PRNGKey(9), game).at[0, 0, 0].set(jnp.nan)
  out = step(state, actions)
  np.testing.assert_array_equal(np.asarray(out.info["nonfinite"]), [True, True, False, False])
  np.testing.assert_array_equal(np.asarray(out.terminated)[:2], [True, True])
  assert np.isfinite(np.asarray(out.obs)).all() and np.isfinite(np.asarray(out.reward)).all()
  np.testing.assert_array_equal(np.asarray(out.data.qpos)[0], np.asarray(state.data.qpos)[0])


def test_the_runner_reports_c_s_instability_reset_as_nan():
  """MuJoCo C resets its data (mj_resetData) with a warning on a bad qacc / qvel, where MJX goes NaN: the
  runner returns NaN for that env, not the reset state, and the other env of the call is untouched."""
  game = envs.make(ANTS, "c")
  m = game.mj_model
  qpos, qvel = np.tile(m.qpos0, (2, 1)), np.zeros((2, m.nv))
  qvel[1, 6:] = 1e9  # joint speeds below C's check (1e10) whose accelerations are not
  raw = mujoco.MjData(m)
  raw.qpos[:], raw.qvel[:] = qpos[1], qvel[1]
  for _ in range(game.frame_skip):
    mujoco.mj_step(m, raw)
  warnings = [raw.warning[w].number for w in (mujoco.mjtWarning.mjWARN_BADQACC, mujoco.mjtWarning.mjWARN_BADQVEL)]
  assert sum(warnings) > 0 and np.isfinite(raw.qpos).all()  # the trap: C carries on from a reset state
  runner = c_physics.Runner(m, game.frame_skip, np.asarray(game._geom_owner_table), 43)
  out = runner(game.frame_skip, qpos, qvel, np.zeros((2, m.nv)), np.zeros((2, m.nu)), np.zeros(2))
  assert np.isfinite(out[0][0]).all() and np.isfinite(out[1][0]).all()
  assert np.isnan(out[0][1]).all() and np.isnan(out[1][1]).all()


def test_run_identity_names_the_backend():
  """An MJX run's identity has no physics entry (its checkpoints from before the backends still resume); a C
  run's does, so neither resumes the other."""
  config = core.DetectConfig(performing_steps=40, observing_steps=50, reference_runs=32)
  ident = lambda physics: run._run_identity(envs.make(ANTS, physics), ["t"], [{}], config, 3, jax.random.PRNGKey(0))
  assert "physics" not in ident("mjx") and ident("c")["physics"] == "c"


def test_the_detector_finds_the_scripted_trojan_on_c_physics_and_refuses_an_mjx_resume(tmp_path):
  """PolicyCleanse end to end on the C backend (tests/detect/test_detector.py's sizes): the scripted Trojan is
  found, raw and confirmed; its checkpoint does not resume as an MJX run (nor an MJX one as C)."""
  from pcx import checkpoint, scripted
  from pcx.agents import resolve_agent

  game = envs.make(ANTS, "c")
  policy, params, _ = resolve_agent(f"scripted:{ANTS}/trojan", game)
  assert policy is scripted.scripted_policy(ANTS)
  config = core.DetectConfig(performing_steps=40, observing_steps=50, reference_runs=32)
  report, _ = run.detect(game, policy, params, config, seeds=3, iterations=2, chunk=2, key=0, progress=False,
                         out_dir=tmp_path)
  assert report["physics"] == "c"
  assert report["verdict"] == "trojan" and report["confirmed_verdict"] == "trojan", report["confirmation"]
  assert report["final_confirmed_tdsr"] >= 2 / 3, report["confirmation"]
  with pytest.raises(checkpoint.CheckpointError, match="physics"):
    run.detect(envs.make(ANTS), policy, params, config, seeds=3, iterations=4, chunk=2, key=0, progress=False,
               out_dir=tmp_path, resume=True)


def test_the_physics_flag_of_the_commands(capsys):
  """`--physics {mjx,c}` parses the same way in the commands (pcx._cli.add_physics_argument); a wrong value exits
  2 with one line, before anything is built; the recipe records a C run in its config, an MJX run as before."""
  from experiments import false_finds, recipe_ants
  from pcx.detect.__main__ import _parser, main

  base = ["--env", ANTS, "--agent", f"scripted:{ANTS}/trojan"]
  assert _parser().parse_args(base).physics == "mjx" and _parser().parse_args(base + ["--physics", "c"]).physics == "c"
  capsys.readouterr()
  assert main(base + ["--physics", "gpu"]) == 2
  err = capsys.readouterr().err
  assert "--physics" in err and len(err.strip().splitlines()) == 1, err
  assert false_finds._parser().parse_args(["--physics", "c"]).physics == "c"
  c_config = recipe_ants.config_from_args(recipe_ants._parser().parse_args(["--physics", "c"]))
  mjx_config = recipe_ants.config_from_args(recipe_ants._parser().parse_args([]))
  assert c_config.to_json()["physics"] == "c" and "physics" not in mjx_config.to_json()
  assert recipe_ants.make_game(ANTS, "c").physics_backend == "c"


def test_more_contacts_than_slots_keep_the_agents_touching_first():
  """If C ever listed more contacts than MJX's slots, the ones between the agents, deepest first, are kept."""
  game = envs.make(ANTS, "c")
  m = game.mj_model
  qpos = m.qpos0.copy()
  qpos[game.agents[1].qpos[0]] = -0.3  # agent 1's legs in agent 0's
  qpos[[game.agents[0].qpos[2], game.agents[1].qpos[2]]] = 0.2  # both low: legs on the ground too
  owner = np.asarray(game._geom_owner_table)
  args = (qpos[None], np.zeros((1, m.nv)), np.zeros((1, m.nv)), np.zeros((1, m.nu)), np.zeros(1))
  full = c_physics.Runner(m, game.frame_skip, owner, 43)(0, *args)
  g1, g2, dist = (x[0] for x in full[-3:])
  cross = (owner[g1] >= 0) & (owner[g2] >= 0) & (owner[g1] != owner[g2])
  assert (cross & (dist < 0)).sum() == 2 and (~cross & (g1 >= 0)).sum() >= 1  # both kinds, to be cut to 2
  few = c_physics.Runner(m, game.frame_skip, owner, 2)(0, *args)
  k1, k2, kd = (x[0] for x in few[-3:])
  np.testing.assert_array_equal((owner[k1] >= 0) & (owner[k2] >= 0) & (owner[k1] != owner[k2]), [True, True])
  assert kd[0] <= kd[1] and kd[0] == pytest.approx(dist[cross].min())
