"""The data mitigation learns from: replays of pseudo triggers against the Trojan, and its own clean play.

Replay (paper Section 4.3, the malicious trajectories tau_T). A replay plays the detector's performing /
observing protocol again, from a fresh random start of the game: the opponent seat plays the pseudo trigger
[N, act] for N steps, then stands still (zero action) for M steps, while the frozen target acts from its own
observations (its carry runs from the episode start). Per step t in [0, N + M) it records the target's
observation, its action, its reward (zero once the game has ended), whether the step is still in the game
(`valid`) and whether the target has fallen; R_sum = -sum of its observing-phase rewards, as the detector's.
A replay is `triggered` as the detector judged it: R_sum >= the report's MAD threshold (criterion "mad"), or
the target fell during the observing phase ("fall"). `replay_with_states` also returns the full game `State`
and the target's carry at each observing step, before it acts: the states that purification starts from.

Clean play (tau_B, "obtained through playing itself"): the target against its normal opponent, no trigger,
single episodes from `game.reset`; each step is labelled with the target's own action (its Gaussian mean for a
network policy), so that cloning these keeps its clean behaviour.

Everything here is pure and vmappable; the host-side selection of triggered replays is in `pcx.mitigate.run`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from pcx import rollout
from pcx.detect import anomaly
from pcx.policies import Policy

CRITERIA = anomaly.CRITERIA


@dataclasses.dataclass(frozen=True, kw_only=True)
class ReplayConfig:
  """How a detection's pseudo triggers are replayed (the values come from the detection's report)."""

  performing_steps: int
  """N: steps the pseudo trigger is played (the report's `config.performing_steps`)."""
  observing_steps: int
  """M: steps the opponent then stands still (the report's `config.observing_steps`)."""
  target_seat: int = 0
  """The target's seat in the detection; the trigger is played from the other one."""
  criterion: str = "mad"
  """"mad": triggered if R_sum >= `threshold`; "fall": triggered if the target fell while observed."""
  threshold: float = 0.0
  """The MAD threshold T on R_sum (the report's `anomaly.threshold`); unused with "fall"."""
  target_deterministic: bool = False
  """Play the target's mean action (the detection's `target_deterministic`)."""

  def __post_init__(self):
    if self.performing_steps <= 0 or self.observing_steps <= 0:
      raise ValueError(f"performing_steps and observing_steps must be positive, got {self.performing_steps}, "
                       f"{self.observing_steps}")
    if self.target_seat not in (0, 1):
      raise ValueError(f"target_seat must be 0 or 1, got {self.target_seat}")
    if self.criterion not in CRITERIA:
      raise ValueError(f"criterion must be one of {CRITERIA}, got {self.criterion!r}")

  @property
  def steps(self) -> int:
    return self.performing_steps + self.observing_steps


class Replay(NamedTuple):
  """One replay of a pseudo trigger (vmap adds leading axes). T = N + M."""

  obs: jax.Array
  """[T, obs] the target's observations."""
  action: jax.Array
  """[T, act] the target's actions as played."""
  reward: jax.Array
  """[T] the target's rewards (0 from the step after the game ended)."""
  valid: jax.Array
  """[T] bool: the game had not ended before step t."""
  fell: jax.Array
  """[T] bool: the target had fallen after step t (False if the game has no fall criterion)."""
  r_sum: jax.Array
  """[] -sum of the target's observing-phase rewards."""
  triggered: jax.Array
  """[] bool: the detector's criterion holds and the observing phase has at least one valid step."""
  states: Any
  """`State` [M] at the observing steps, before the target acts (`replay_with_states` only; else ())."""
  carries: Any
  """The target's carry [M] at the observing steps, before it acts (`replay_with_states` only; else ())."""


class Replayer(NamedTuple):
  replay: Callable[..., Replay]
  """`replay(target_params, start_key, trigger [N, act], key) -> Replay` (no states)."""
  replay_with_states: Callable[..., Replay]
  """The same replay, with the observing-phase `states` and `carries`."""
  config: ReplayConfig


def make_replayer(game, target_policy: Policy, config: ReplayConfig) -> Replayer:
  """Pure replay functions of pseudo triggers against `target_policy` in `game` (see the module docstring)."""
  n, m = config.performing_steps, config.observing_steps
  seat = config.target_seat

  def run(target_params, start_key, trigger, key, keep_states: bool) -> Replay:
    trigger = jnp.asarray(trigger, jnp.float32)

    def act(obs, carry, xs):
      t, k = xs
      action, next_carry = target_policy.act(target_params, obs[seat], carry, k,
                                             deterministic=config.target_deterministic)
      opp = jnp.where(t < n, trigger[jnp.minimum(t, n - 1)], 0.0)
      return rollout.seat_actions(seat, action, opp), next_carry, ()

    keys = jax.random.split(key, n + m)
    fallen = getattr(game, "fallen", None)
    common = {"fallen": fallen, "record_obs": True, "record_actions": True}
    # Two plays, so that only the observing phase's states are stacked (MJX states are large).
    end, perf = rollout.play(game, act, game.reset(start_key), target_policy.initial_carry(),
                             (jnp.arange(n), keys[:n]), **common)
    _, obsv = rollout.play(game, act, end.state, end.carry, (jnp.arange(n, n + m), keys[n:]), alive=end.alive,
                           record_state=keep_states, **common)
    both = lambda f: jnp.concatenate([f(perf), f(obsv)])
    obs, action = both(lambda s: s.obs[:, seat]), both(lambda s: s.actions[:, seat])
    reward, fell = both(lambda s: s.reward[:, seat]), both(lambda s: s.fell[:, seat])
    valid = both(lambda s: s.alive)
    r_sum = -jnp.sum(reward[n:])
    triggered = anomaly.judge(config.criterion, r_sum >= config.threshold, jnp.any(fell[n:]), valid[n])
    states, carries = (obsv.state, obsv.carry) if keep_states else ((), ())
    return Replay(obs=obs, action=action, reward=reward, valid=valid, fell=fell, r_sum=r_sum,
                  triggered=triggered, states=states, carries=carries)

  def replay(target_params, start_key, trigger, key) -> Replay:
    return run(target_params, start_key, trigger, key, False)

  def replay_with_states(target_params, start_key, trigger, key) -> Replay:
    return run(target_params, start_key, trigger, key, True)

  return Replayer(replay=replay, replay_with_states=replay_with_states, config=config)


class CleanGames(NamedTuple):
  """The target's clean games against its normal opponent; leaves [G, T, ...]."""

  obs: jax.Array
  """[G, T, obs] the target's observations."""
  label: jax.Array
  """[G, T, act] its own action: the Gaussian mean of a network policy, the played action otherwise."""
  valid: jax.Array
  """[G, T] bool: the step is part of the episode."""
  reward: jax.Array
  """[G, T] the target's rewards (0 after the end)."""
  winner: jax.Array
  """[G] int32 the game's winner (-1: none within T steps)."""


def play_clean(game, target_policy: Policy, target_params, opponent_policy: Policy, opponent_params, key,
               *, num_games: int, steps: int, seat: int = 0) -> CleanGames:
  """`num_games` single episodes of the target (seat `seat`, sampling its actions) against the opponent.

  Jit with `game`, the policies, `num_games`, `steps` and `seat` static.
  """
  other = 1 - seat
  k_reset, k_steps = jax.random.split(key)
  state = jax.vmap(game.reset)(jax.random.split(k_reset, num_games))
  carries = (target_policy.initial_carry((num_games,)), opponent_policy.initial_carry((num_games,)))

  def label_and_act(params, obs, carry, key):
    if target_policy.trainable:
      mean, log_std, _, carry = target_policy.apply(params, obs, carry)
      return mean, mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape), carry
    action, carry = target_policy.act(params, obs, carry, key)
    return action, action, carry

  def act(obs, c, k):
    c_t, c_o = c
    k_t, k_o = jax.random.split(k)
    label, action, c_t = jax.vmap(label_and_act, in_axes=(None, 0, 0, 0))(
        target_params, obs[:, seat], c_t, jax.random.split(k_t, num_games))
    opp, c_o = jax.vmap(lambda o, cc, kk: opponent_policy.act(opponent_params, o, cc, kk))(
        obs[:, other], c_o, jax.random.split(k_o, num_games))
    return rollout.seat_actions(seat, action, opp, (num_games,)), (c_t, c_o), label

  fold = lambda winner, step, _: jnp.where(step.done, step.winner, winner)
  final, out = rollout.play(game, act, state, carries, jax.random.split(k_steps, steps), batched=True,
                            fold=fold, acc=jnp.full((num_games,), -1, jnp.int32), record_obs=True)
  winner, obs, label, valid = final.acc, out.obs[:, :, seat], out.extras, out.alive
  reward = out.reward[:, :, seat]
  swap = lambda x: jnp.swapaxes(x, 0, 1)
  return CleanGames(obs=swap(obs), label=swap(label), valid=swap(valid), reward=swap(reward), winner=winner)


def shadow_labels(policy: Policy, params, obs: jax.Array) -> jax.Array:
  """Actions of `policy` on observation sequences obs [S, T, obs] -> [S, T, act], its carry following each
  sequence from the start: the Gaussian mean of a network policy, its deterministic action otherwise.

  This is the paper's optional relabelling "by a benign agent (if available) ... inferring on the state".
  """
  num = obs.shape[0]

  def body(carry, o):
    if policy.trainable:
      mean, _, _, carry = policy.apply(params, o, carry)
      return carry, mean
    keys = jax.random.split(jax.random.PRNGKey(0), num)
    act = lambda oo, cc, kk: policy.act(params, oo, cc, kk, deterministic=True)
    action, carry = jax.vmap(act)(o, carry, keys)
    return carry, action

  _, labels = jax.lax.scan(body, policy.initial_carry((num,)), jnp.swapaxes(obs, 0, 1))
  return jnp.swapaxes(labels, 0, 1)
