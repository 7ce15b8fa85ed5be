"""pcx.rollout.play on the toy PointRace: seat order, game-over masking, records, and a hand-written loop."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pcx import rollout
from pcx.policies import MLPPolicy, RandomPolicy
from tests.ppo.toy_game import PointRace

GAME = PointRace()
STEPS = 40  # past the game's episode_length (30): every game ends by truncation at the latest


class Recording(PointRace):
  """PointRace that keeps the actions it was given (after its own clip) in `info["applied"]`."""

  def reset(self, key):
    state = super().reset(key)
    return state.replace(info={**state.info, "applied": jnp.zeros((2, self.act_dim), jnp.float32)})

  def step(self, state, actions):
    nxt = super().step(state, actions)
    return nxt.replace(info={**nxt.info, "applied": jnp.asarray(actions, jnp.float32)})


def toward_target(scale):
  """An actor that heads for its own target (obs[2:4] is the target relative to itself), scaled."""
  return lambda obs, carry, key: (scale * obs[..., 2:4] + 0.0 * jax.random.uniform(key), carry + 1)


def test_seat_order_and_recorded_actions_are_what_the_game_got():
  game = Recording()
  for seat in (0, 1):
    act = rollout.seat_pair(seat, toward_target(3.0), toward_target(-1.0))
    state = game.reset(jax.random.PRNGKey(seat))
    final, steps = rollout.play(game, act, state, (0, 0), jax.random.split(jax.random.PRNGKey(9), 12),
                                record_obs=True, record_actions=True,
                                after_step=lambda c, nxt, e: (c, nxt.info["applied"]))
    obs, actions = np.asarray(steps.obs), np.asarray(steps.actions)
    # A (scale 3) acts in `seat` on its own observation, B (scale -1) in the other.
    np.testing.assert_array_equal(actions[:, seat], 3.0 * obs[:, seat, 2:4])
    np.testing.assert_array_equal(actions[:, 1 - seat], -1.0 * obs[:, 1 - seat, 2:4])
    # The recorded actions are those the game applied.
    np.testing.assert_array_equal(actions, np.asarray(steps.extras))
    assert final.carry == (12, 12)


def test_masking_after_the_end_and_freeze():
  act = rollout.seat_pair(0, toward_target(1.0), toward_target(1.0))
  state = GAME.reset(jax.random.PRNGKey(0))
  keys = jax.random.split(jax.random.PRNGKey(1), STEPS)
  final, steps = rollout.play(GAME, act, state, (0, 0), keys, record_obs=True)
  alive, done, reward = np.asarray(steps.alive), np.asarray(steps.done), np.asarray(steps.reward)
  end = int(np.argmax(done))
  assert done.sum() == 1 and 0 < end < STEPS - 1  # heading for the target, somebody arrives
  np.testing.assert_array_equal(alive, np.arange(STEPS) <= end)
  assert np.all(reward[end + 1:] == 0.0) and np.any(reward[:end + 1] != 0.0)
  assert not bool(final.alive)
  # Not frozen, the physics runs on after the end; frozen, the end state stays.
  obs = np.asarray(steps.obs)
  assert not np.array_equal(obs[end + 1], obs[-1])
  _, fsteps = rollout.play(GAME, act, state, (0, 0), keys, record_obs=True, freeze=True)
  fobs = np.asarray(fsteps.obs)
  for t in range(end + 1, STEPS):
    np.testing.assert_array_equal(fobs[t], fobs[end + 1])
  np.testing.assert_array_equal(fobs[:end + 1], obs[:end + 1])
  np.testing.assert_array_equal(np.asarray(fsteps.reward), reward)


def test_end_on_terminated_ignores_truncation_and_none_never_ends():
  still = lambda obs, carry, key: (jnp.zeros((2,)), carry)
  act = rollout.seat_pair(0, still, still)
  state = GAME.reset(jax.random.PRNGKey(2))
  keys = jax.random.split(jax.random.PRNGKey(3), STEPS)
  _, done = rollout.play(GAME, act, state, ((), ()), keys)
  _, term = rollout.play(GAME, act, state, ((), ()), keys, end="terminated")
  _, never = rollout.play(GAME, act, state, ((), ()), keys, end=None)
  # Standing still, nobody arrives: the game is truncated at step episode_length.
  np.testing.assert_array_equal(np.asarray(done.alive), np.arange(STEPS) < GAME.episode_length)
  assert np.all(np.asarray(term.alive)) and np.all(np.asarray(never.alive))
  assert not np.any(np.asarray(term.done)) and not np.any(np.asarray(never.done))
  with pytest.raises(ValueError, match="end"):
    rollout.play(GAME, act, state, ((), ()), keys, end="truncated")


def hand_loop(game, policy_a, params_a, policy_b, params_b, key, steps, seat):
  """The two-player loop as pcx.evaluate wrote it before pcx.rollout: A's summed reward, length, winner."""
  k_reset, k_play = jax.random.split(key)
  state = game.reset(k_reset)

  def body(c, step_key):
    state, ca, cb, done, winner, length, reward = c
    k_a, k_b = jax.random.split(step_key)
    act_a, ca = policy_a.act(params_a, state.obs[seat], ca, k_a)
    act_b, cb = policy_b.act(params_b, state.obs[1 - seat], cb, k_b)
    pair = (act_a, act_b) if seat == 0 else (act_b, act_a)
    state = game.step(state, jnp.stack(pair))
    live = ~done
    reward = reward + jnp.where(live, state.reward[seat], 0.0)
    length = length + live.astype(jnp.int32)
    ends = live & (state.terminated | state.truncated)
    return (state, ca, cb, done | ends, jnp.where(ends, state.winner, winner), length, reward), None

  init = (state, policy_a.initial_carry(), policy_b.initial_carry(), jnp.bool_(False), jnp.int32(-1),
          jnp.int32(0), jnp.float32(0.0))
  (_, _, _, _, winner, length, reward), _ = jax.lax.scan(body, init, jax.random.split(k_play, steps))
  return winner, length, reward


def via_play(game, policy_a, params_a, policy_b, params_b, key, steps, seat):
  k_reset, k_play = jax.random.split(key)
  actor = rollout.policy_actor
  act = rollout.seat_pair(seat, actor(policy_a, params_a), actor(policy_b, params_b))

  def fold(acc, step, _):
    winner, length, reward = acc
    return (jnp.where(step.done, step.winner, winner), length + step.alive.astype(jnp.int32),
            reward + step.reward[seat])

  carry = (policy_a.initial_carry(), policy_b.initial_carry())
  final, _ = rollout.play(game, act, game.reset(k_reset), carry, jax.random.split(k_play, steps), fold=fold,
                          acc=(jnp.int32(-1), jnp.int32(0), jnp.float32(0.0)))
  return final.acc


@pytest.mark.parametrize("seat", [0, 1])
def test_equals_a_hand_written_loop_and_batches_as_vmap(seat):
  net = MLPPolicy(hidden=(8,))
  params = net.init(jax.random.PRNGKey(4), GAME.obs_dim, GAME.act_dim)
  rand = RandomPolicy(low=GAME.ctrl_low, high=GAME.ctrl_high)
  rparams = rand.init(jax.random.PRNGKey(0), GAME.obs_dim, GAME.act_dim)
  keys = jax.random.split(jax.random.PRNGKey(5), 16)
  args = (GAME, net, params, rand, rparams)
  hand = jax.jit(jax.vmap(lambda k: hand_loop(*args, k, STEPS, seat)))(keys)
  ours = jax.jit(jax.vmap(lambda k: via_play(*args, k, STEPS, seat)))(keys)
  for h, o in zip(hand, ours):
    np.testing.assert_array_equal(np.asarray(o), np.asarray(h))
  assert np.unique(np.asarray(hand[2])).size > 1  # the games differ

  # A batch of games (batched=True) equals the games played one by one.
  k_reset, k_play = jax.random.split(jax.random.PRNGKey(6))
  starts = jax.vmap(GAME.reset)(jax.random.split(k_reset, 16))
  carries = (net.initial_carry((16,)), rand.initial_carry((16,)))
  act = rollout.seat_pair(seat, rollout.policy_actor(net, params, num_games=16),
                          rollout.policy_actor(rand, rparams, num_games=16))
  _, batch = jax.jit(lambda: rollout.play(GAME, act, starts, carries, jax.random.split(k_play, STEPS),
                                          batched=True))()

  def one(i):
    start = jax.tree.map(lambda x: x[i], starts)

    # The batched actors draw game i's keys as split(step_key, 16)[i] per seat: replay them per game.
    def act_i(obs, carry, x):
      k_a, k_b = jax.random.split(x)
      ka, kb = jax.random.split(k_a, 16)[i], jax.random.split(k_b, 16)[i]
      a, c0 = net.act(params, obs[seat], carry[0], ka)
      b, c1 = rand.act(rparams, obs[1 - seat], carry[1], kb)
      return rollout.seat_actions(seat, a, b), (c0, c1), ()
    return rollout.play(GAME, act_i, start, (net.initial_carry(), rand.initial_carry()),
                        jax.random.split(k_play, STEPS))[1]

  each = jax.jit(jax.vmap(one))(jnp.arange(16))
  np.testing.assert_allclose(np.asarray(batch.reward), np.swapaxes(np.asarray(each.reward), 0, 1), atol=1e-6)
  np.testing.assert_array_equal(np.asarray(batch.done), np.swapaxes(np.asarray(each.done), 0, 1))


def test_two_plays_continue_as_one_and_output_picks_what_is_stacked():
  act = rollout.seat_pair(1, toward_target(1.0), toward_target(-0.5))
  state = GAME.reset(jax.random.PRNGKey(7))
  keys = jax.random.split(jax.random.PRNGKey(8), STEPS)
  whole_final, whole = rollout.play(GAME, act, state, (0, 0), keys, freeze=True)
  first, head = rollout.play(GAME, act, state, (0, 0), keys[:13], freeze=True)
  second, tail = rollout.play(GAME, act, first.state, first.carry, keys[13:], alive=first.alive, freeze=True)
  for name in ("reward", "alive", "done", "winner"):
    np.testing.assert_array_equal(np.concatenate([getattr(head, name), getattr(tail, name)]),
                                  np.asarray(getattr(whole, name)))
  assert second.carry == whole_final.carry == (STEPS, STEPS)
  assert np.any(np.asarray(whole.done))  # the game ends: the alive flag carried over matters
  _, seat1 = rollout.play(GAME, act, state, (0, 0), keys, freeze=True, output=lambda step: step.reward[1])
  np.testing.assert_array_equal(np.asarray(seat1), np.asarray(whole.reward)[:, 1])
