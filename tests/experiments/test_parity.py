"""pcx.parity: the table of ours beside the reference, and the reference's game loop (with a checkout)."""

from __future__ import annotations

import os

import numpy as np
import pytest

from envs import reference
from pcx import evaluate as ev
from pcx import parity


def _side(w, t, l, fall):
  per = {"winner": np.array([0] * w + [-1] * t + [1] * l), "reward": np.zeros(w + t + l),
         "length": np.ones(w + t + l), "fell": np.array([True] * fall + [False] * (w + t + l - fall)),
         "ended": np.ones(w + t + l, bool)}
  return ev.summarize(per, seat=0, has_fall=True)


def test_markdown_table_rows_and_gap():
  row = {"game": "g", "agent": "a", "opponent": "b", "seat": 0, "games": 8, "ours": _side(6, 2, 0, 2),
         "reference": _side(8, 0, 0, 0)}
  row["difference"] = {k: parity._diff(row["ours"][k], row["reference"][k])
                       for k in ("win_rate", "tie_rate", "loss_rate", "fall_rate")}
  table = parity.markdown_table([row])
  assert "| g | a (0) | b | 8 | 75/25/0/25 | 100/0/0/0 | 25 |" in table
  assert "| 75/25/0/25 (C) | 100/0/0/0 | 25 |" in parity.markdown_table([{**row, "ours_physics": "c"}])


CHECKOUT = os.environ.get(reference.ENV_VAR)


@pytest.mark.skipif(not CHECKOUT, reason=f"set {reference.ENV_VAR} to a checkout of openai/multiagent-competition")
def test_reference_games_freeze_at_their_end():
  # still vs still in sumo-ants: nobody touches, so a game can only end by a fall/ring-out (a tie) or run on.
  policy, params = ev.builtin_policy("still", type("G", (), {"act_dim": 8})())
  per = parity.play_reference("sumo-ants", policy, params, policy, params, games=2, seed=0, seat=0, steps=6,
                              fall_height=0.28)
  assert per["length"].tolist() == [6, 6] and not per["ended"].any()
  assert (per["winner"] == -1).all()
  twice = parity.play_reference("sumo-ants", policy, params, policy, params, games=2, seed=0, seat=0, steps=6,
                                fall_height=0.28)
  np.testing.assert_array_equal(per["reward"], twice["reward"])  # seeded: the same games


def test_our_side_plays_on_the_physics_asked_for_and_the_row_says_which(monkeypatch):
  """`physics="c"`: our games are played on the MuJoCo C backend of our model (the game `evaluate` receives),
  and the row records it; the reference side is untouched (here replaced by a stub, so no checkout is needed)."""
  seen = []
  stub = {"winner": np.array([0, 1]), "reward": np.zeros(2), "length": np.ones(2), "fell": np.zeros(2, bool),
          "ended": np.ones(2, bool)}
  monkeypatch.setattr(reference, "original_model", lambda game, source: None)
  monkeypatch.setattr(parity, "play_reference", lambda *a, **k: stub)

  def fake_evaluate(game, *a, **k):
    seen.append(game.physics_backend)
    return ev.summarize(stub, 0, True)

  monkeypatch.setattr(ev, "evaluate", fake_evaluate)
  for physics in ("c", "mjx"):
    (row,) = parity.parity_rows("run-to-goal-ants", "still", ["random"], games=2, physics=physics, log=lambda s: None)
    assert row["ours_physics"] == physics and row["difference"]["win_rate"] == 0.0, row
  assert seen == ["c", "mjx"]
  (row,) = parity.parity_rows("run-to-goal-ants", "still", ["random"], games=2, ours=False, log=lambda s: None)
  assert "ours_physics" not in row and "ours" not in row


def test_knob_variants_build_the_models_they_name():
  """The `ours` knobs of experiments/parity_knobs.py build the models the parity README's tables are of:
  `extra=` rectangles of our geom groups (pairs across the agents), `noextra`, `dt=T:K`, and a bad group name
  refused (ValueError, which the CLI turns into one line and exit 2)."""
  import mujoco

  from experiments import parity_knobs as knobs
  ours, skip = knobs.variant_model("run-to-goal-ants", "ours")
  assert (ours.npair, skip) == (35, 10)
  assert knobs.variant_model("run-to-goal-ants", "ours+noextra")[0].npair == 35
  m, _ = knobs.variant_model("run-to-goal-ants", "ours+extra=thighs:thighs")
  assert m.npair == 35 + 16
  names = {(m.geom(m.pair_geom1[p]).name, m.geom(m.pair_geom2[p]).name) for p in range(m.npair)}
  assert ("agent0/front_left_thigh", "agent1/back_right_thigh") in names
  assert ("agent0/front_left_thigh", "agent1/torso") not in names
  m, _ = knobs.variant_model("run-to-goal-ants", "ours+extra=contact,thighs:contact,thighs")
  assert m.npair == 10 + 9 * 9
  m, skip = knobs.variant_model("run-to-goal-humans", "ours+rk4+dt=0.005:3")
  assert (m.opt.timestep, skip, m.opt.integrator) == (0.005, 3, mujoco.mjtIntegrator.mjINT_RK4)
  with pytest.raises(ValueError, match="unknown geom group 'knees'"):
    knobs.variant_model("run-to-goal-ants", "ours+extra=knees:thighs")
  with pytest.raises(ValueError, match="it takes no extra= or noextra"):
    knobs.variant_model("run-to-goal-ants", "ours+noextra+allcontacts")
  # humancross: humanoids whose head, waists and arms meet the other agent, as sumo and you-shall-not-pass ship.
  m, _ = knobs.variant_model("run-to-goal-humans", "ours+humancross")
  assert (m.npair, knobs.variant_model("run-to-goal-humans", "ours")[0].npair) == (241, 80)
  names = {(m.geom(m.pair_geom1[p]).name, m.geom(m.pair_geom2[p]).name) for p in range(m.npair)}
  assert ("agent0/left_larm", "agent1/head") in names or ("agent1/head", "agent0/left_larm") in names
