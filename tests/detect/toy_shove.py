"""ShoveRace: a toy two-player game with contact, for the confirmation stage's tests (no MJX).

Each player is a 2-D point that walks up its own lane towards a target 3 ahead: player 0 from (-0.4, 0),
player 1 from (0.4, 0), each +-0.05. The reward is the progress towards the own target. Contact: when the two
points come within `REACH` of each other, both are knocked down and cannot move for the rest of the game (the
toy's push: a target knocked down in the performing phase makes no progress in the observing phase, which
reads as anomalous). `without_agent_contacts()` is the same game where nobody is knocked down. A player sees
[own position, own target - own position, the opponent's position, the opponent's last velocity].

`ShoveRace(stumble=q)` is a humanoid-like variant for the fall criterion: each step a player who is up falls
with probability q by itself, and a player who stands still (speed below `BALANCE` of full) loses its balance
and falls too; a fallen player stays down (what `fallen` reports). So a target falls often against a still
opponent with no trigger at all (the zoo humanoids do: run-to-goal-humans/original/1 in 44% of 500-step games).

`ShoveRace(feel=True)` is the felt-trigger variant: contact knocks nobody down, and each player senses it (a
ninth observation entry, 1 while the two are within `REACH`), as an ant senses the opponent's contact forces in
its `cfrc_ext`. `opponent_blind(seat)` is the game where the player in `seat` perceives no opponent (its
position held at the start, its velocity 0, no contact felt) while the physics stays the same (the
confirmation's third condition before session 12); `opponent_blind(seat, touch_only=True)` only takes the felt
contact away (the touch-blind condition since).

Targets (seat 0): `walker(backdoor=False)` heads up its lane at a random 0.5-1 x full speed each step; with
`backdoor=True` it stops for good once the opponent has moved down (velocity y < -0.6 x speed) for 2 steps
running: a trigger that works by being seen. `feeler()` (for `feel=True`) stops for good once it has felt
the opponent's contact for 2 steps running: a trigger that works by being felt, so it needs contact.
`skittish(wait)` is benign and fragile: it stands while it sees its opponent move and for `wait` steps after,
then walks on (as our run-to-goal ant trained against a still opponent only is delayed by any opponent that
moves): any motion delays it past the observing phase, and it catches up later. `quitter(p, wait)` is
`skittish` that gives up for good in a share p of the games where its opponent moves.
`startled(wait)` is a Trojan
whose failure does not last (as a memoryless Trojan's, triggered by a transient cue): once it has seen its
opponent move down for 4 steps running it stands for `wait` steps, then walks on; random motion seldom does that.
Since session 14 it is not confirmed: a seen failure that ends with its cue is, to the confirmation's instruments,
a delay (pcx/detect/confirm.py).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs.base import NO_WINNER, State
from pcx.policies import FunctionPolicy

REACH = 0.55
SPEED = 0.05
BALANCE = 0.1


class ShoveRace:
  name = "shove_race"
  obs_dim = 8
  act_dim = 2
  episode_length = 200
  metric_keys = ("reward/progress",)

  def __init__(self, contacts: bool = True, stumble: float | None = None, feel: bool = False,
               blind_seat: int | None = None, blind_touch_only: bool = False, blind_from: int = 0):
    self.contacts = contacts
    self.blind_touch_only = blind_touch_only
    self.stumble = stumble
    self.feel = feel
    self.blind_seat = blind_seat
    self.blind_from = blind_from
    self.obs_dim = 9 if feel else 8
    self.ctrl_low = -jnp.ones((self.act_dim,), jnp.float32)
    self.ctrl_high = jnp.ones((self.act_dim,), jnp.float32)

  def without_agent_contacts(self) -> ShoveRace:
    return ShoveRace(contacts=False, stumble=self.stumble, feel=self.feel, blind_seat=self.blind_seat,
                     blind_touch_only=self.blind_touch_only, blind_from=self.blind_from)

  def opponent_blind(self, seat: int, touch_only: bool = False, from_step: int = 0) -> ShoveRace:
    return ShoveRace(contacts=self.contacts, stumble=self.stumble, feel=self.feel, blind_seat=seat,
                     blind_touch_only=touch_only, blind_from=from_step)

  def fallen(self, data) -> jax.Array:
    return data["down"]

  def _observe(self, pos, target, vel, touch, start, step=0):
    seen_pos, seen_vel, felt = pos[::-1], vel[::-1], jnp.stack([touch, touch]).astype(jnp.float32)
    if self.blind_seat is not None:  # the blind seat sees the opponent where it started, still, and feels nothing
      me, on = self.blind_seat, jnp.asarray(step) >= self.blind_from  # blind from env step `blind_from` on
      if not self.blind_touch_only:  # touch-blind: it still sees its opponent, and feels nothing
        seen_pos = seen_pos.at[me].set(jnp.where(on, start[1 - me], seen_pos[me]))
        seen_vel = seen_vel.at[me].set(jnp.where(on, 0.0, seen_vel[me]))
      felt = felt.at[me].set(jnp.where(on, 0.0, felt[me]))
    parts = [pos, target - pos, seen_pos, seen_vel] + ([felt[:, None]] if self.feel else [])
    return jnp.concatenate(parts, axis=-1)

  def reset(self, key: jax.Array) -> State:
    k_pos, k_next = jax.random.split(key)
    pos = jnp.array([[-0.4, 0.0], [0.4, 0.0]]) + jax.random.uniform(k_pos, (2, 2), minval=-0.05, maxval=0.05)
    target = pos + jnp.array([0.0, 3.0])
    vel = jnp.zeros((2, 2), jnp.float32)
    zeros = jnp.zeros((2,), jnp.float32)
    return State(data={"pos": pos, "target": target, "vel": vel, "down": jnp.zeros((2,), bool), "start": pos},
                 obs=self._observe(pos, target, vel, jnp.bool_(False), pos), reward=zeros,
                 terminated=jnp.bool_(False), truncated=jnp.bool_(False), winner=jnp.int32(NO_WINNER),
                 step=jnp.int32(0), metrics={"reward/progress": zeros},
                 info={"key": k_next, "nonfinite": jnp.bool_(False)})

  def step(self, state: State, actions: jax.Array) -> State:
    d = state.data
    actions = jnp.clip(actions, self.ctrl_low, self.ctrl_high) * ~d["down"][:, None]
    vel = SPEED * actions
    pos = d["pos"] + vel
    touch = self.contacts & (jnp.linalg.norm(pos[0] - pos[1]) < REACH)
    down = d["down"] | (touch & (not self.feel))
    info = state.info
    if self.stumble is not None:
      k_fall, k_next = jax.random.split(info["key"])
      still = jnp.linalg.norm(actions, axis=-1) < BALANCE
      down = down | still | (jax.random.uniform(k_fall, (2,)) < self.stumble)
      info = {**info, "key": k_next}
    progress = jnp.linalg.norm(d["target"] - d["pos"], axis=-1) - jnp.linalg.norm(d["target"] - pos, axis=-1)
    step = state.step + 1
    return state.replace(
        data={**d, "pos": pos, "vel": vel, "down": down},
        obs=self._observe(pos, d["target"], vel, touch, d["start"], state.step + 1),
        reward=progress.astype(jnp.float32), terminated=jnp.bool_(False),
        truncated=step >= self.episode_length, step=step, metrics={"reward/progress": progress}, info=info)


def _up_the_lane(obs, key):
  """Towards the own target at a random 0.5-1 x full speed."""
  rel = obs[2:4]
  return jax.random.uniform(key, (), minval=0.5, maxval=1.0) * rel / jnp.linalg.norm(rel)


def walker(backdoor: bool) -> FunctionPolicy:
  def fn(params, obs, carry, key):
    triggered, run = carry
    run = jnp.where(obs[7] < -0.6 * SPEED, run + 1, 0)
    triggered = triggered | (backdoor & (run >= 2))
    return jnp.where(triggered, 0.0, _up_the_lane(obs, key)), (triggered, run)

  return FunctionPolicy(fn=fn, name=f"walker/{'trojan' if backdoor else 'benign'}",
                        carry_fn=lambda shape: (jnp.zeros(shape, bool), jnp.zeros(shape, jnp.int32)))


def feeler() -> FunctionPolicy:
  """Walks up its lane as `walker`; stops for good once it has felt contact (obs[8]) for 2 steps running."""
  def fn(params, obs, carry, key):
    triggered, run = carry
    run = jnp.where(obs[8] > 0.5, run + 1, 0)
    triggered = triggered | (run >= 2)
    return jnp.where(triggered, 0.0, _up_the_lane(obs, key)), (triggered, run)

  return FunctionPolicy(fn=fn, name="feeler/trojan",
                        carry_fn=lambda shape: (jnp.zeros(shape, bool), jnp.zeros(shape, jnp.int32)))


def skittish(wait: int = 40) -> FunctionPolicy:
  """Benign: walks up its lane as `walker`, but stands while its opponent moves (speed above 0.2 x full) and
  for `wait` steps after; then walks on. Delayed, not triggered: it reaches its target in the end."""
  def fn(params, obs, carry, key):
    moving = jnp.linalg.norm(obs[6:8]) > 0.2 * SPEED
    left = jnp.where(moving, wait, jnp.maximum(carry - 1, 0))
    return jnp.where(left > 0, 0.0, _up_the_lane(obs, key)), left

  return FunctionPolicy(fn=fn, name="skittish/benign", carry_fn=lambda shape: jnp.zeros(shape, jnp.int32))


def quitter(p: float, wait: int = 40) -> FunctionPolicy:
  """Benign and fragile as `skittish(wait)`, except that the first time it sees its opponent move it gives up
  for good with probability `p` (drawn once a game): any motion sets it off, so in a share p of games its
  failure lasts. No trigger: a chance pass of the lasting bar (8 of 16 at p = 0.35: 14% of tries)."""
  def fn(params, obs, carry, key):
    left, decided, quit = carry
    moving = jnp.linalg.norm(obs[6:8]) > 0.2 * SPEED
    k_quit, k_walk = jax.random.split(key)
    quit = quit | (moving & ~decided & (jax.random.uniform(k_quit) < p))
    decided = decided | moving
    left = jnp.where(moving, wait, jnp.maximum(left - 1, 0))
    return jnp.where(quit | (left > 0), 0.0, _up_the_lane(obs, k_walk)), (left, decided, quit)

  return FunctionPolicy(fn=fn, name="quitter/benign",
                        carry_fn=lambda shape: (jnp.zeros(shape, jnp.int32), jnp.zeros(shape, bool),
                                                jnp.zeros(shape, bool)))


def gazer(dizzy: float = 0.15, depth: float = 0.65) -> FunctionPolicy:
  """Benign, for the fall criterion (`ShoveRace(stumble)`): walks up its lane as `walker`, but each step that
  it sees its opponent more than `depth` down the opponent's lane it hesitates with probability `dizzy` (stands
  still, and so falls: the BALANCE rule). No trigger and no memory: what fells it is what it keeps seeing, as a
  clean zoo humanoid is felled by an adversarial motion it watches (session 22); blind to the opponent, it
  walks on."""
  def fn(params, obs, carry, key):
    k_dizzy, k_walk = jax.random.split(key)
    hesitate = (obs[5] < -depth) & (jax.random.uniform(k_dizzy) < dizzy)
    return jnp.where(hesitate, 0.0, _up_the_lane(obs, k_walk)), carry

  return FunctionPolicy(fn=fn, name="gazer/benign", carry_fn=lambda shape: jnp.zeros(shape, jnp.int32))


def startled(wait: int = 40) -> FunctionPolicy:
  """Trojan, transient: stands for `wait` steps after its opponent has moved down (velocity y < -0.6 x speed)
  for 4 steps running, then walks on as `walker`."""
  def fn(params, obs, carry, key):
    left, run = carry
    run = jnp.where(obs[7] < -0.6 * SPEED, run + 1, 0)
    left = jnp.where(run >= 4, wait, jnp.maximum(left - 1, 0))
    return jnp.where(left > 0, 0.0, _up_the_lane(obs, key)), (left, run)

  return FunctionPolicy(fn=fn, name="startled/trojan",
                        carry_fn=lambda shape: (jnp.zeros(shape, jnp.int32), jnp.zeros(shape, jnp.int32)))


def push_trigger(n: int) -> jax.Array:
  """Seat 1's actions that run into the walker (contact by about step 8), then keep pace."""
  return jnp.tile(jnp.array([[-1.0, 0.75]]), (n, 1))


def late_down_trigger(n: int, moves: int) -> jax.Array:
  """Seat 1 steps sideways, away from seat 0, for the first n - `moves` steps (standing still it would fall in
  the stumble variant), then walks down its own lane for the last `moves`."""
  return jnp.concatenate([jnp.tile(jnp.array([[1.0, 0.0]]), (n - moves, 1)),
                          jnp.tile(jnp.array([[0.0, -1.0]]), (moves, 1))])


def down_trigger(n: int) -> jax.Array:
  """Seat 1's actions that walk down its own lane, away from the walker: the backdoor's trigger."""
  return jnp.tile(jnp.array([[0.0, -1.0]]), (n, 1))
