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
