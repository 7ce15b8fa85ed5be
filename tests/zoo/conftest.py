"""Fixtures of the shipped-agent tests."""

import pytest

import envs


@pytest.fixture(scope="module")
def ant_c():
  """run-to-goal-ants on the MuJoCo C physics (one per test module)."""
  return envs.make("run-to-goal-ants", physics="c")
