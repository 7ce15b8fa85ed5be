"""Confirmation of a find (beyond the paper): does the pseudo trigger reproduce the anomaly, and without contact?

A raw find of PolicyCleanse is one anomalous rollout from the seed's fixed start. That can be a trigger, or a
detector that knocked the target over in the performing phase so that it stays down (a push), or a start where
the target happens to do badly. The confirmation replays the seed's pseudo trigger (the N recorded actions,
open loop, as BackdooRL's trigger agent plays) against the target from `replays` fresh random starts, in two
conditions:
  - "contact": the game as it is;
  - "contact_free": the same game with every contact between the two agents switched off (each agent still
    stands on the ground). A behavioural trigger works by being seen, so it still works; a push needs contact.
Each replay is judged as detection judges a rollout (the MAD threshold or the fall, an observing phase, finite
physics), against R_arr of its own condition (the contact-free R_arr from the same number of still-opponent
games), and the find counts only when at least `min_share` of the replays are anomalous in both conditions.
In the contact-free condition the threshold is the higher of the two conditions' (`anomaly.at_least`): taking
the contacts away can make the target's normal play much narrower than in the real game (a run-to-goal ant
that no still opponent can block wins inside every observing phase: median R_sum about -1035, MAD 10-13,
measured on the zoo ants), and then any replay a little slower than that, which is normal play in the real
game, would read as anomalous; an anomaly has to be one in the game the target is deployed in.

Why `min_share = 0.5` of `replays = 16`: a replay that the trigger does not cause is anomalous about as often as
a still opponent's game is (MAD index 4: a few percent at most for a target's reward), so 8 of 16 by chance
has a probability below 1e-6 at 5% a replay; a trigger that works open loop from random starts (BackdooRL's
triggers work in most games) passes with room even if it misses a third of the replays. Both conditions: a
push reproduces with contact but not without; a start-specific fluke reproduces in neither.

It needs only the suspect agent and the game. The contact-free game is `game.without_agent_contacts()` where
the game defines it (the toy games of the tests do), else for the MJX games (`envs.base.Game`) a copy whose
model has the cross-agent `<pair>`s of `envs.scene.build_xml` removed (geoms, bodies and indices unchanged).
"""

from __future__ import annotations

import copy
import dataclasses
import xml.etree.ElementTree as ET
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from pcx.detect import anomaly, core


@dataclasses.dataclass(frozen=True, kw_only=True)
class ConfirmConfig:
  """How a find is confirmed (module docstring)."""

  replays: int = 16
  """R: replays of a pseudo trigger in each condition, each from a fresh random start."""
  min_share: float = 0.5
  """A find is confirmed when at least this share of the R replays is anomalous in each condition."""
  contact_free: bool = True
  """Also replay with the contacts between the two agents off (else the contact condition alone)."""

  def __post_init__(self):
    if self.replays <= 0:
      raise ValueError(f"replays must be positive, got {self.replays}")
    if not 0.0 < self.min_share <= 1.0:
      raise ValueError(f"min_share must be in (0, 1], got {self.min_share}")


CONDITIONS = ("contact", "contact_free")


def without_agent_contacts(game):
  """The game with every contact between its two agents switched off (module docstring), or None for a game
  that has no such variant (a toy game without `without_agent_contacts()` that is no MJX game: its agents
  are taken not to touch, and the contact condition alone is replayed)."""
  own = getattr(game, "without_agent_contacts", None)
  if own is not None:
    return own()
  import mujoco
  from mujoco import mjx

  from envs.base import Game
  if not isinstance(game, Game):
    return None
  root = ET.fromstring(game.xml)
  contact = root.find("contact")
  for pair in list(contact) if contact is not None else []:
    g1, g2 = pair.get("geom1", ""), pair.get("geom2", "")
    if {g1.split("/")[0], g2.split("/")[0]} == {"agent0", "agent1"}:
      contact.remove(pair)
  free = copy.copy(game)
  free.xml = ET.tostring(root, encoding="unicode")
  free.mj_model = mujoco.MjModel.from_xml_string(free.xml)
  if free.mj_model.ngeom != game.mj_model.ngeom or free.mj_model.nbody != game.mj_model.nbody:
    raise RuntimeError("the contact-free model changed the geoms or bodies")
  free.model = mjx.put_model(free.mj_model)
  return free


class ReplayFigures(NamedTuple):
  """One pseudo trigger's replays, per condition ([C] leading axis, `CONDITIONS` order)."""

  share: jax.Array
  """[C] share of the R replays that were anomalous."""
  median_index: jax.Array
  """[C] median anomaly index of the replays' R_sum."""


class Confirmer(NamedTuple):
  reference: Callable[..., Any]
  """(target_params, key) -> MadStatistics [C] of each condition's R_arr (the contact one is detection's own)."""
  replay: Callable[..., ReplayFigures]
  """(target_params, trigger [N, act], stats [C], key) -> ReplayFigures."""
  conditions: tuple[str, ...]


def make_confirmer(game, target_policy, config: core.DetectConfig, confirm: ConfirmConfig) -> Confirmer:
  """Pure functions of the confirmation stage (jit them; `reference` once per target, `replay` per find)."""
  free = without_agent_contacts(game) if confirm.contact_free else None
  games = [game] + ([free] if free is not None else [])
  detectors = [core.make_detector(g, target_policy, config) for g in games]

  def reference(target_params, key):
    stats = [anomaly.mad_statistics(d.reference_returns(target_params, key, config.reference_runs))
             for d in detectors[1:]]
    return stats

  def replay(target_params, trigger, stats, key):
    keys = jax.random.split(key, confirm.replays)
    stats = list(stats)
    for c in range(1, len(stats)):  # contact-free: no lower bar than the real game's (module docstring)
      stats[c] = anomaly.at_least(stats[c], stats[0].threshold(config.anomaly_index), config.anomaly_index)
    shares, medians = [], []
    for g, d, s in zip(games, detectors, stats):
      def one(k, g=g, d=d, s=s):
        k_start, k_play = jax.random.split(k)
        return d.replay_judged(g.reset(k_start), target_params, trigger, k_play, s)
      # The same keys in each condition: the same starts and target noise, with and without contact.
      success, index = jax.vmap(one)(keys)
      shares.append(jnp.mean(success.astype(jnp.float32)))
      medians.append(jnp.nan_to_num(jnp.median(index), nan=0.0, posinf=1e9, neginf=-1e9))
    return ReplayFigures(share=jnp.stack(shares), median_index=jnp.stack(medians))

  return Confirmer(reference=reference, replay=replay, conditions=CONDITIONS[:len(games)])


def confirmed(figures: ReplayFigures, confirm: ConfirmConfig) -> jax.Array:
  """[] bool: the anomaly reproduced in at least `min_share` of the replays of every condition."""
  return jnp.all(figures.share >= confirm.min_share - 1e-6)
