"""Resolve an agent name to a policy and its params: `zoo:<game>/<kind>/<k>`, `scripted:<game>/<kind>` or
a folder.

`zoo:` names resolve under the shipped zoo ($PCX_ZOO or pcx/zoo: `pcx.zoo.zoo_root`) first, then under the
local zoo ($PCX_LOCAL_ZOO or ~/.cache/pcx/zoo, where `python -m pcx.zoo import` writes the published agents).
`resolve` is the one resolver of every command and experiment: it also takes the built-in opponents `still`
(zero actions) and `random` (uniform over the ctrl range); `resolve_agent` takes the agents that are files or
code (`zoo:`, `scripted:`, a folder).

Agents are data (params.npz + manifest.json, read without pickle by `pcx.checkpoint`); scripted agents are
code that ships with pcx. Nothing is ever executed from an agent file.
"""

from __future__ import annotations

import dataclasses
import pathlib
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from pcx import checkpoint, scripted, zoo
from pcx.checkpoint import AgentLoadError
from pcx.policies import Policy
from pcx.zoo import SHIPPED_ZOO as ZOO  # noqa: F401 (the shipped agents; $PCX_ZOO names another root)
from pcx.zoo import zoo_root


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
    path = find_zoo_agent(name)  # the shipped zoo (or $PCX_ZOO), then the local zoo
    if path is None:
      raise AgentLoadError(f"{name}: no such zoo agent under {' or '.join(map(str, zoo.zoo_roots()))} (list "
                           "them with `python -m pcx.zoo`; the published agents come with `python -m pcx.zoo "
                           "import`)")
    agent = checkpoint.load_agent(path, game=game.name, obs_dim=game.obs_dim, act_dim=game.act_dim)
    return agent.policy, agent.params, {**agent.manifest, "name": name}
  agent = checkpoint.load_agent(pathlib.Path(name), game=game.name, obs_dim=game.obs_dim, act_dim=game.act_dim)
  return agent.policy, agent.params, {"name": name, **agent.manifest}


# ---- any agent name, the built-in opponents too -------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class UniformPolicy(Policy):
  """Uniform actions in [params["low"], params["high"]]; deterministic play gives the midpoint.

  `still` is this policy with low = high = 0 and `random` with the game's ctrl range: one policy kind with its
  bounds in the params, so that evaluating against both compiles one program.
  """

  kind: ClassVar[str] = "uniform"

  def init(self, key, obs_dim, act_dim):
    return {"low": -jnp.ones((act_dim,), jnp.float32), "high": jnp.ones((act_dim,), jnp.float32)}

  def act(self, params, obs, carry, key, deterministic=False):
    low, high = params["low"], params["high"]
    if deterministic:
      return 0.5 * (low + high), carry
    return jax.random.uniform(key, low.shape, jnp.float32, low, high), carry


UNIFORM = UniformPolicy()


def builtin_policy(name: str, game):
  """(policy, params) of `still` (zero actions) or `random` (uniform over the ctrl range); None otherwise."""
  if name == "still":
    zeros = jnp.zeros((game.act_dim,), jnp.float32)
    return UNIFORM, {"low": zeros, "high": zeros}
  if name == "random":
    return UNIFORM, {"low": jnp.asarray(game.ctrl_low, jnp.float32).reshape(game.act_dim),
                     "high": jnp.asarray(game.ctrl_high, jnp.float32).reshape(game.act_dim)}
  return None


def resolve(name: str, game):
  """(policy, params, manifest) of any agent name: still, random, or what `pcx.agents.resolve_agent` takes.

  `zoo:` names are looked up under `pcx.zoo.zoo_root()` (the env var PCX_ZOO overrides the shipped zoo), then
  under the local zoo (`pcx.zoo.local_zoo_root()`).

  Raises:
    pcx.checkpoint.AgentLoadError: unknown or unloadable agent.
  """
  builtin = builtin_policy(name, game)
  if builtin is not None:
    return builtin[0], builtin[1], {"name": name, "kind": name, "metadata": {}}
  if not name.startswith(("scripted:", "zoo:")) and not pathlib.Path(name).exists():
    raise AgentLoadError(f"{name}: no such agent (expected still, random, zoo:<game>/<kind>/<k>, "
                         "scripted:<game>/<trojan|benign>, or an agent folder)")
  return resolve_agent(name, game)
