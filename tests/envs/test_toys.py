"""The toy games of tests/toys.py: each builds as `--env module:Class` does and plays a step of the game API,
and every toy `module:Class` game named in the code and docs is registered there (or is a bad-input case)."""

import pathlib
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tests import toys

ROOT = pathlib.Path(__file__).resolve().parents[2]
SOURCES = ("envs", "pcx", "experiments", "benchmarks", "tests")
"""The folders whose code and docs may name a toy game (results and runs are not searched)."""


@pytest.mark.parametrize("name", sorted(toys.TOY_GAMES))
def test_toy_game_builds_by_its_spec_and_plays_a_step(name):
  game = toys.toy_game(name)
  assert game.name == name and isinstance(game, toys.CLASSES[name])
  state = jax.jit(game.reset)(jax.random.PRNGKey(0))
  assert state.obs.shape == (2, game.obs_dim)
  actions = jnp.zeros((2, game.act_dim), jnp.float32)
  state = jax.jit(game.step)(state, actions)
  assert state.obs.shape == (2, game.obs_dim) and np.shape(state.reward) == (2,)
  assert np.all(np.isfinite(np.asarray(state.obs)))


def test_every_toy_game_named_in_code_and_docs_is_registered():
  files = [ROOT / "README.md"] + [f for folder in SOURCES for f in sorted((ROOT / folder).rglob("*"))
                                  if f.suffix in (".py", ".md") and "results" not in f.parts]
  named = set()
  for f in files:
    named |= set(re.findall(r"\btests(?:\.[a-z_]+)+:[A-Z][A-Za-z]*", f.read_text(errors="replace")))
  assert named, "no toy game named anywhere: the pattern is wrong"
  unknown = named - set(toys.TOY_GAMES.values()) - set(toys.NOT_GAMES)
  assert not unknown, f"toy games named but not in tests/toys.py: {sorted(unknown)}"
