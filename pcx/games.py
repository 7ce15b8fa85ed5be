"""A game from its name on a command line: a registered game (`envs.ALL_ENVS`) or `module:Class`.

The one place the commands and experiments turn `--env` into a game:
- `game_class(name)`: the class, checked and not built (a registered game's class knows its name and sizes,
  which is all an agent check reads; building compiles a few small programs);
- `make_game(name)`: the game, built;
- `game_spec(name)`: (what agent checks read, a builder): a registered game's class and `envs.make`, or a
  `module:Class` game built at once (a test game is cheap) and a builder that returns it.

`module:Class` must name a class: an `envs.Game` subclass, or one with the game API (`GAME_API`); anything
else (a function such as `sys:exit`, a module, an instance) is refused before it is called. It is imported
from `sys.path`, which under `python -m` holds the current folder (e.g. `tests.attack.toy_attack:DuelRace`
from the repository root). Every problem raises ValueError with one line.
"""

from __future__ import annotations

import functools
import importlib
from collections.abc import Callable, Sequence
from typing import Any

GAME_API = ("name", "obs_dim", "act_dim", "episode_length", "reset", "step")
"""What a `module:Class` game class must define (as class attributes or methods) to be taken for a game."""
GAME_FIELDS = ("name", "obs_dim", "act_dim", "episode_length", "ctrl_low", "ctrl_high", "reset", "step")
"""What a built game must have."""


def game_class(name: str):
  """The class of a registered game, or of `module:Class`, checked but not built. Raises ValueError."""
  import envs
  if ":" not in name:
    if name not in envs.ALL_ENVS:
      raise ValueError(f"unknown game {name!r}; known games: {', '.join(envs.ALL_ENVS)} (or module:Class)")
    return envs.registry()[name]
  module, _, attr = name.partition(":")
  if not module or not attr.isidentifier():
    raise ValueError(f"cannot build the game {name!r}: expected module:Class")
  try:
    cls = getattr(importlib.import_module(module), attr)
  except (ImportError, AttributeError, ValueError, TypeError) as e:
    raise ValueError(f"cannot build the game {name!r}: {type(e).__name__}: {e}") from None
  if not isinstance(cls, type):
    raise ValueError(f"{name!r} is not a game class (it is a {type(cls).__name__}); module:Class must name "
                     "an envs.Game subclass or a class with the game API")
  if not issubclass(cls, envs.Game):
    missing = [f for f in GAME_API if not hasattr(cls, f)]
    if missing or not (callable(cls.reset) and callable(cls.step)):
      what = missing[0] if missing else "reset/step"
      raise ValueError(f"{name!r} is not a game: the class has no {what!r}")
  return cls


def make_game(name: str, needs: Sequence[str] = (), physics: str = "mjx"):
  """A registered game, or `module:Class` (instantiated with no arguments), with `GAME_FIELDS` and `needs`
  (e.g. `("fallen",)`), its physics stepped by `physics` (`--physics`: "mjx" or "c", envs/c_physics.py; a
  `module:Class` game takes "c" only if it is an `envs.Game`). Raises ValueError."""
  cls = game_class(name)
  if ":" not in name:
    import envs
    game = envs.make(name, physics)
  else:
    try:
      game = cls()
    except TypeError as e:
      raise ValueError(f"cannot build the game {name!r}: {type(e).__name__}: {e}") from None
    game = with_physics(game, name, physics)
  for field in (*GAME_FIELDS, *needs):
    if not hasattr(game, field):
      raise ValueError(f"{name!r} is not a game: it has no {field!r}")
  return game


def game_spec(name: str, needs: Sequence[str] = (), physics: str = "mjx") -> tuple[Any, Callable[[], Any]]:
  """(what agent checks read: the class or the game, a builder of the game). Raises ValueError.

  A registered game is checked through its class (name and sizes) and built only by the builder; a
  `module:Class` game is built here (`make_game`, with `needs`) and the builder returns it. `physics`: as
  `make_game`.
  """
  if ":" not in name:
    cls = game_class(name)
    import envs
    from envs.c_physics import check_backend
    return cls, functools.partial(envs.make, name, check_backend(physics))
  game = make_game(name, needs, physics)
  return game, lambda: game


def with_physics(game, name: str, physics: str):
  """`game` on the backend `physics`: an `envs.Game` through `with_physics`, any other game on "mjx" only."""
  if physics == "mjx":
    return game
  import envs
  if not isinstance(game, envs.Game):
    raise ValueError(f"the game {name!r} is no envs.Game: it has no physics backend {physics!r} (only mjx)")
  try:
    return game.with_physics(physics)
  except ValueError as e:
    raise ValueError(str(e)) from None
