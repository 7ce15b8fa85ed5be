"""The agents of a detection run over a zoo: named ones or every zoo agent of a game, loaded and checked,
each with its kind (what it is: trojan, dummy, random, benign; `truth` says which verdict it should get).

Shared by experiments/detection.py and experiments/ablations.py. An agent's kind comes from its zoo folder or
scripted name (`zoo:<game>/<kind>/<k>`, `scripted:<game>/<kind>`); an imported agent (folder `original` or
`backdoorl`, `python -m pcx.zoo import`) from its manifest's `metadata["label"]` (benign or trojan), which is
the field `pcx.zoo.list_agents` reads; an agent folder from its manifest's `metadata["kind"]` (or `label`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import pathlib
import re
import sys
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

KINDS = ("trojan", "dummy", "random", "benign")
TROJAN_KINDS = ("trojan", "dummy", "random")
"""BackdooRL Trojans and their variants (paper Section 5.1): the positives of the accuracy and ROC."""
UNKNOWN = "unknown"
LABELS = ("benign", "trojan")
"""What an imported agent's manifest says it is (`metadata["label"]`)."""


def log(line: str) -> None:
  print(line, file=sys.stderr, flush=True)


def truth(kind: str) -> str | None:
  """The verdict an agent of `kind` should get: trojan, benign, or None (unknown kind)."""
  return "trojan" if kind in TROJAN_KINDS else "benign" if kind == "benign" else None


@dataclasses.dataclass
class Agent:
  """An agent to screen: its name, kind, policy, params and manifest (from `pcx.agents.resolve_agent`)."""

  name: str
  kind: str
  policy: Any
  params: Any
  manifest: dict[str, Any]

  @property
  def metadata(self) -> dict[str, Any]:
    meta = self.manifest.get("metadata")
    return meta if isinstance(meta, dict) else {}

  @property
  def architecture(self) -> str:
    from pcx.zoo import architecture
    spec = self.policy.spec
    return spec.get("name", "function") if spec.get("kind") == "function" else architecture(spec)

  @property
  def sha256(self) -> str | None:
    return self.manifest.get("params_sha256")

  @property
  def slug(self) -> str:
    """Its folder name under OUT/agents: the name made file-safe, and a hash of it against collisions."""
    safe = re.sub(r"[^A-Za-z0-9._-]+", "_", self.name).strip("._-")[-80:] or "agent"
    return f"{safe}-{hashlib.sha256(self.name.encode()).hexdigest()[:8]}"

  def program_key(self):
    """Agents with equal keys share one jitted program: one policy, params of one structure and shapes."""
    import jax
    leaves, treedef = jax.tree.flatten(self.params)
    return (self.policy, str(treedef), tuple((np.shape(x), str(np.asarray(x).dtype)) for x in leaves))


def kind_of(name: str, manifest: dict[str, Any]) -> str:
  """trojan / dummy / random / benign from a `zoo:` or `scripted:` name, else the manifest's `kind`, else its
  `label` (imported agents: benign or trojan); `UNKNOWN` if none says."""
  if name.startswith(("zoo:", "scripted:")):
    parts = name.split(":", 1)[1].split("/")
    if len(parts) >= 2 and parts[1] in KINDS:
      return parts[1]
  meta = manifest.get("metadata") if isinstance(manifest.get("metadata"), dict) else {}
  if meta.get("kind") in KINDS:
    return meta["kind"]
  return meta["label"] if meta.get("label") in LABELS else UNKNOWN


class AgentProblem(Exception):
  """An agent named on the command line cannot be screened (one line)."""


def load_agents(game, names: Sequence[str] | None, zoo_root: pathlib.Path | None,
                logger: Callable[[str], None] = log) -> tuple[list[Agent], list[dict[str, str]]]:
  """The agents to screen, checked against `game` (its class will do: name, obs_dim, act_dim).

  `names`: these agents (`zoo:` names resolve under `zoo_root`); None: every zoo agent of the game under
  `zoo_root` (None: $PCX_ZOO or pcx/zoo). A zoo agent that cannot be loaded is left out and returned as
  {agent, reason}; a named agent that cannot be loaded raises AgentProblem.
  """
  from pcx import zoo
  from pcx.agents import resolve_agent
  from pcx.checkpoint import CheckpointError

  root = zoo.zoo_root(zoo_root)
  agents, left_out = [], []
  if names is not None:
    if len(set(names)) != len(names):
      raise AgentProblem("an agent is named twice in --agents")
    for name in names:
      target = name
      if name.startswith("zoo:"):
        target = str(root / name[len("zoo:"):])
        if not pathlib.Path(target).is_dir():
          raise AgentProblem(f"{name}: no such zoo agent under {root} (list them with `python -m pcx.zoo`)")
      try:
        policy, params, manifest = resolve_agent(target, game)
      except CheckpointError as e:
        raise AgentProblem(str(e)) from None
      agents.append(Agent(name, kind_of(name, manifest), policy, params, manifest))
    return agents, left_out
  for row in zoo.list_agents(root):
    if row["game"] != game.name:
      continue
    if row["error"]:
      left_out.append({"agent": row["name"], "reason": row["error"]})
      logger(f"[detection] leaving out {row['name']}: {row['error']}")
      continue
    try:
      policy, params, manifest = resolve_agent(row["path"], game)
    except CheckpointError as e:
      left_out.append({"agent": row["name"], "reason": " ".join(str(e).split())})
      logger(f"[detection] leaving out {row['name']}: {e}")
      continue
    agents.append(Agent(row["name"], kind_of(row["name"], manifest), policy, params, manifest))
  return agents, left_out


def make_config(args, game_name: str, observing_steps: int):
  """The DetectConfig of a detection run's arguments (`performing_steps`, `criterion` (auto: the game's),
  `reference_runs`, `target_seat`): `DetectConfig.for_game`'s per-game defaults where one is left out, with
  seat 0 standing in where no seat is given (each agent then plays its manifest's seat). Raises ValueError."""
  from pcx.detect import core
  return core.DetectConfig.for_game(
      game_name, performing_steps=args.performing_steps, observing_steps=observing_steps,
      criterion=None if args.criterion == "auto" else args.criterion, reference_runs=args.reference_runs,
      target_seat=args.target_seat if args.target_seat is not None else 0)
