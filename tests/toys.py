"""The toy games of the tests and of the docs' CPU examples, registered in one place.

Each is a tiny analytic two-player game with the game API (`pcx.games.GAME_API`: name, sizes, reset, step),
compiled in seconds, where a registered MuJoCo game would take minutes on a CPU. The commands take them as
`--env module:Class` (`TOY_GAMES` gives each one's spec, e.g. `tests.attack.toy_attack:DuelRace`); the tests
import the classes from here or from their modules. tests/envs/test_toys.py checks that every toy game built
here plays, and that every `tests.<module>:<Class>` game named in the code and docs is one of these.
"""

from __future__ import annotations

from tests.attack.toy_attack import DuelRace
from tests.detect.toy_shove import ShoveRace
from tests.experiments.toy_detection import Beacon
from tests.ppo.toy_game import CueRecall, PointRace

TOY_GAMES = {
    "point_race": "tests.ppo.toy_game:PointRace",
    "cue_recall": "tests.ppo.toy_game:CueRecall",
    "duel_race": "tests.attack.toy_attack:DuelRace",
    "shove_race": "tests.detect.toy_shove:ShoveRace",
    "beacon": "tests.experiments.toy_detection:Beacon",
}
"""{the game's `name`: its `--env` spec (module:Class)}."""
CLASSES = {"point_race": PointRace, "cue_recall": CueRecall, "duel_race": DuelRace, "shove_race": ShoveRace,
           "beacon": Beacon}
NOT_GAMES = ("tests.attack.toy_attack:Nope", "tests.experiments.toy_detection:Nope", "tests.nowhere:Game")
"""Specs the tests of bad input name on purpose: no such class or module."""


def toy_game(name: str):
  """The toy game called `name` (a key of `TOY_GAMES`), built through `pcx.games.make_game` as `--env` is."""
  from pcx.games import make_game
  return make_game(TOY_GAMES[name])
