"""Resolve an agent name to a policy and its params: `zoo:<game>/<kind>/<k>`, `scripted:<game>/<kind>` or
a folder.

`zoo:` names resolve under the shipped zoo ($PCX_ZOO or pcx/zoo) first, then under the local zoo
($PCX_LOCAL_ZOO or ~/.cache/pcx/zoo, where `python -m pcx.zoo import` writes the published agents).

Agents are data (params.npz + manifest.json, read without pickle by `pcx.checkpoint`); scripted agents are
code that ships with pcx. Nothing is ever executed from an agent file.
"""

from __future__ import annotations

import os
import pathlib

import numpy as np

from pcx import checkpoint, scripted, zoo
from pcx.checkpoint import AgentLoadError

ZOO = pathlib.Path(__file__).parent / "zoo"
"""The shipped agents; the env var PCX_ZOO names another zoo root."""


def zoo_root() -> pathlib.Path:
  return pathlib.Path(os.environ["PCX_ZOO"]) if os.environ.get("PCX_ZOO") else ZOO


def find_zoo_agent(name: str) -> pathlib.Path | None:
  """The folder of `zoo:<game>/<kind>/<k>`: under the shipped zoo (or $PCX_ZOO) first, then the local zoo
  (`pcx.zoo.local_zoo_root()`, where `python -m pcx.zoo import` puts the published agents); None if neither
  has it."""
  rest = name[len("zoo:"):] if name.startswith("zoo:") else name
  parts = rest.split("/")
  if len(parts) != 3 or any(p in ("", ".", "..") or "\x00" in p or "\\" in p for p in parts):
    return None
  for root in (zoo_root(), zoo.local_zoo_root()):
    path = root.joinpath(*parts)
    if path.is_dir():
      return path
  return None


def resolve_agent(name: str, game):
  """(policy, params, manifest) of the agent called `name`, checked against `game`'s spaces.

  `game` is a Game or its class: only `name`, `obs_dim` and `act_dim` are read, so the commands check an agent
  before they build the game.

  Raises:
    AgentLoadError: unknown name, a folder that is not an agent, or an agent made for other spaces.
  """
  if name.startswith("scripted:"):
    rest = name[len("scripted:"):]
    game_name, _, kind = rest.partition("/")
    if game_name != game.name:
      raise AgentLoadError(f"{name}: made for {game_name!r}, not for {game.name!r}")
    if kind not in ("trojan", "benign"):
      raise AgentLoadError(f"{name}: scripted agents are 'trojan' or 'benign'")
    try:
      policy = scripted.scripted_policy(game_name)
    except ValueError as e:
      raise AgentLoadError(str(e)) from None
    params = {"backdoor": np.asarray(kind == "trojan")}
    return policy, params, {"name": name, "game": game_name, "kind": f"scripted-{kind}"}
  if name.startswith("zoo:"):
    path = find_zoo_agent(name)
    if path is None:
      raise AgentLoadError(f"{name}: no such zoo agent (list them with `python -m pcx.zoo`; the published "
                           "agents come with `python -m pcx.zoo import`)")
  else:
    path = pathlib.Path(name)
  agent = checkpoint.load_agent(path, game=game.name, obs_dim=game.obs_dim, act_dim=game.act_dim)
  return agent.policy, agent.params, {"name": name, **agent.manifest}
