"""MJX's line search is cut to 4 iterations (envs.base.MJX_LS_ITERATIONS, issue 20): cheaper on a GPU, and the
games step bit for bit as at 8, while the MJCF that MuJoCo C reads keeps 8."""

import copy

import jax
import numpy as np
import pytest

import envs
from envs import base
from envs.base import put_mjx_model


@pytest.mark.parametrize("name", envs.ALL_ENVS)
def test_mjx_model_has_the_short_line_search_and_the_mjcf_keeps_its_own(name):
  game = envs.make(name)
  assert game.model.opt.ls_iterations == base.MJX_LS_ITERATIONS == 4
  assert game.mj_model.opt.ls_iterations == game.scene_spec.ls_iterations == 8
  # the C backend steps the MJCF's model: its line search is another algorithm, not converged in 4 here
  assert envs.make(name, physics="c").mj_model.opt.ls_iterations == 8


def test_put_mjx_model_never_lengthens_a_shorter_line_search():
  game = envs.make("run-to-goal-ants")
  m = copy.copy(game.mj_model)
  m.opt.ls_iterations = 2
  assert put_mjx_model(m).opt.ls_iterations == 2


def test_ants_step_bit_for_bit_as_with_line_search_8():
  """4 random starts x 6 env steps (30 physics steps) of uniform random actions: the same qpos, to the bit."""
  game = envs.make("run-to-goal-ants")
  long = game.model.replace(opt=game.model.opt.replace(ls_iterations=8))
  s0 = jax.vmap(game.reset)(jax.random.split(jax.random.PRNGKey(3), 4))
  acts = jax.random.uniform(jax.random.PRNGKey(4), (6, 4, 2, game.act_dim), minval=-1.0, maxval=1.0)

  def roll(model):
    g = copy.copy(game)
    g.model = model

    @jax.jit
    def run(s):
      return jax.lax.scan(lambda s, a: (jax.vmap(g.step)(s, a), None), s, acts)[0].data.qpos
    return np.asarray(run(s0))

  short, ref = roll(game.model), roll(long)
  assert np.all(np.isfinite(short))
  assert np.max(np.abs(ref - np.asarray(s0.data.qpos))) > 0.05  # the ants moved
  np.testing.assert_array_equal(short, ref)
