"""Purification (Eq. 8) raises the Trojan's return from its triggered states: a scripted Trojan on DuelRace
heads away from its target (and falls) once it has seen the pose; from the same states, the purified
sequence heads for the target."""

import jax
import numpy as np
import pytest

from pcx.mitigate import PurifyConfig, ReplayConfig, discounted_rewards_to_go, make_purifier, make_replayer
from tests.attack.toy_attack import DuelRace
from tests.mitigate.toy_mitigate import OBSERVING, PERFORMING, POSE_TRIGGER, scripted_trojan

CONFIG = PurifyConfig(horizon=10, rollouts=16, iterations=30)


def test_rewards_to_go_match_a_python_loop():
  rewards = np.random.default_rng(0).normal(size=(3, 7)).astype(np.float32)
  gamma = 0.9
  expected = np.zeros_like(rewards)
  for b in range(3):
    for t in range(7):
      expected[b, t] = sum(gamma**k * rewards[b, k] for k in range(t, 7))
  got = np.asarray(discounted_rewards_to_go(rewards, gamma))
  np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-6)


@pytest.fixture(scope="module")
def triggered_states():
  game = DuelRace()
  policy = scripted_trojan()
  replayer = make_replayer(game, policy, ReplayConfig(performing_steps=PERFORMING, observing_steps=OBSERVING,
                                                      criterion="fall"))
  num = 24
  out = jax.jit(jax.vmap(replayer.replay_with_states, in_axes=(None, 0, None, 0)))(
      {}, jax.random.split(jax.random.PRNGKey(1), num), POSE_TRIGGER,
      jax.random.split(jax.random.PRNGKey(2), num))
  triggered = np.asarray(out.triggered)
  valid = np.asarray(out.valid)[:, PERFORMING:] & triggered[:, None]
  rows, cols = np.nonzero(valid)
  states = jax.tree.map(lambda x: x[rows, cols], out.states)
  carries = jax.tree.map(lambda x: x[rows, cols], out.carries)
  return game, policy, out, triggered, states, carries


def test_replay_follows_the_detection_protocol(triggered_states):
  _, _, out, triggered, states, carries = triggered_states
  # Some replays trigger the Trojan (it falls while observed: its loss shows in R_sum); in the others the pose
  # makes the trigger player itself fall (DuelRace), the game ends before the observing phase, nothing counts.
  assert 4 <= triggered.sum() < len(triggered)
  fell = np.asarray(out.fell)
  assert np.all(fell[triggered, PERFORMING:].any(axis=1)) and not fell[~triggered].any()
  assert np.all(np.asarray(out.r_sum)[triggered] > 0.9)  # -(reward), the fall costs 1
  assert not np.asarray(out.valid)[~triggered, PERFORMING].any()
  # The kept carries say the scripted Trojan is triggered at every kept state.
  assert np.all(np.asarray(carries[1]))
  assert len(states.obs) >= 4 * triggered.sum()


def test_purification_raises_the_return_from_triggered_states(triggered_states):
  game, policy, _, _, states, carries = triggered_states
  purifier = make_purifier(game, 0, CONFIG)
  keys = jax.random.split(jax.random.PRNGKey(3), len(states.obs))

  @jax.jit
  def both(states, carries, keys):
    def one(s, c, k):
      return purifier.purify(s, k), purifier.target_return(policy, {}, s, c, k)
    return jax.vmap(one)(states, carries, keys)

  res, own = jax.device_get(both(states, carries, keys))
  # Same states, same horizon: the Trojan's own play loses (retreat, then the fall's -1); the purified
  # sequence makes progress, on every state.
  assert np.mean(own) < -0.5, own
  assert np.mean(res.value) > np.mean(own) + 1.0, (res.value, own)
  assert np.all(res.value > own)
  assert np.all(res.value > res.initial_value + 0.2)  # better than standing still (the initial guess)
  # The search improves over its iterations.
  assert res.sample_return[:, -5:].mean() > res.sample_return[:, :5].mean() + 0.3
  # The purified action heads for the own target (obs[2:4]: target minus position), unlike the Trojan's.
  rel = np.asarray(states.obs)[:, 0, 2:4]
  cos = np.sum(res.action * rel, -1) / (np.linalg.norm(res.action, axis=-1) * np.linalg.norm(rel, axis=-1))
  assert np.percentile(cos, 10) > 0.7, cos
  # The reported value is the return of the reported sequence.
  check = jax.jit(jax.vmap(purifier.sequence_return))(states, res.sequence)
  np.testing.assert_allclose(np.asarray(check), res.value, rtol=1e-5, atol=1e-5)
