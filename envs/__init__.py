"""The competitive games as pure MJX functions, registered by name (`registry()`, `ALL_ENVS`, `make`).

The facts of the original games they follow are in envs/README.md (cited as `README: <section>` in the module
docstrings).

    game = envs.make("run-to-goal-ants")
    state = game.reset(key)                     # obs [2, obs_dim]
    state = game.step(state, actions)           # actions [2, act_dim]

`envs.make(name, physics="c")` gives the same game with its physics stepped in MuJoCo C (envs/c_physics.py;
several times faster on a CPU); MJX (`physics="mjx"`) is the default.
"""

from __future__ import annotations

import functools

from envs import run_to_goal, sumo, you_shall_not_pass
from envs.base import GOAL_REWARD, NO_WINNER, Game, State  # noqa: F401
from envs.c_physics import BACKENDS  # noqa: F401


def registry() -> dict[str, type[Game]]:
  """{name: Game class} of the registered games (classes: nothing is built or compiled)."""
  return {
      "run-to-goal-ants": run_to_goal.RunToGoalAnts,
      "run-to-goal-humans": run_to_goal.RunToGoalHumans,
      "you-shall-not-pass-humans": you_shall_not_pass.YouShallNotPass,
      "sumo-humans": sumo.SumoHumans,
      "sumo-ants": sumo.SumoAnts,
  }


_registry = registry
"""The former private name of `registry` (kept for code written against it)."""

ALL_ENVS = (
    "run-to-goal-ants",
    "run-to-goal-humans",
    "you-shall-not-pass-humans",
    "sumo-humans",
    "sumo-ants",
)


class UnknownGameError(ValueError):
  pass


def make(name: str, physics: str = "mjx") -> Game:
  """The game registered as `name`, its physics stepped by `physics` ("mjx", the default, or "c": MuJoCo C,
  envs/c_physics.py). One instance per (name, physics): games are immutable, and both backends share one
  model."""
  games = registry()
  if name not in games:
    raise UnknownGameError(f"unknown game {name!r}; known games: {', '.join(ALL_ENVS)}")
  from envs.c_physics import check_backend
  return _make(name, check_backend(physics))


@functools.cache
def _make(name: str, physics: str) -> Game:
  game = _make(name, "mjx").with_physics(physics) if physics != "mjx" else registry()[name]()
  return game
