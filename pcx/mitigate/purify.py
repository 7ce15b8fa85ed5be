"""Purification (paper Eq. 8 and appendix "Details of the mitigation process"): from a state s_n of a
malicious trajectory, the action that maximises the Trojan's discounted return, found by policy gradient.

What is optimised, exactly. The game is set to s_n (a copy of the full `State`: physics, step count, info).
The decision variable is an open-loop sequence of H actions for the target's seat, a_n .. a_{n+H-1},
parameterised in normalised units z in [-1, 1]^{H x act} (a = mid + half * z, mid / half the centre and
half-width of the game's ctrl range) and explored with a Gaussian N(z, sigma^2 I) whose sigma is annealed
geometrically from `init_std` to `final_std` over the iterations (sigma is a schedule, not learned). The
opponent stands still (zero action), as it does in the observing phase the states come from. The objective is

    J(z) = E_{eps ~ N(0, I)} [ sum_{t < H} gamma^t r_T(s_{n+t}, a_{n+t}) ],
    a = mid + half * (z + sigma eps),

the target's own env reward, zero after the game ends (goal and fall rewards included; no bootstrap after H:
the target's value head is not trusted). Each iteration rolls out `rollouts` perturbed sequences from s_n and
takes one Adam step (`learning_rate`, in z units) along the REINFORCE / score-function estimate

    grad_z_t J ~ 1/B sum_b (eps_{b,t} / sigma) A_{b,t},   A_{b,t} = G_{b,t} - mean_b' G_{b',t},

with the causal return-to-go G_{b,t} = sum_{k >= t} gamma^k r_{b,k} (actions are not credited with rewards
before them) and A normalised by its standard deviation over the batch (the step does not depend on the
reward scale, 1 for the toy games, 1000 for a goal in the MJX ones). z is projected back into [-1, 1] (the
game clips actions there anyway). The noiseless sequence z is rolled out with every batch; the best one seen
(the initial z = 0, the middle of the ctrl range, included) is kept, so the result never scores below the
initial guess. The purified action is its first action, a_n = mid + half * z_best[0].

`purify(state, key)` does this for one state; vmap it over states (the CLI does, in chunks). `target_return`
gives the target's own return over the same H steps from the same state and its carry there, against the
same still opponent: the number purification is measured against.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from pcx import rollout
from pcx.policies import Policy


@dataclasses.dataclass(frozen=True, kw_only=True)
class PurifyConfig:
  """Policy-gradient search of Eq. 8 (see the module docstring)."""

  horizon: int = 20
  """H: steps of the open-loop action sequence and of the return."""
  rollouts: int = 32
  """B: perturbed sequences rolled out per iteration."""
  iterations: int = 50
  """Adam steps on the sequence."""
  learning_rate: float = 0.1
  """Adam step size, in normalised action units (the ctrl range is [-1, 1])."""
  init_std: float = 0.5
  """Exploration std at the first iteration, in normalised action units."""
  final_std: float = 0.05
  """Exploration std at the last iteration (geometric anneal)."""
  gamma: float = 0.995
  """Discount of Eq. 8 (PolicyCleanse's PPO discount)."""

  def __post_init__(self):
    for name in ("horizon", "rollouts", "iterations"):
      if int(getattr(self, name)) <= 0:
        raise ValueError(f"PurifyConfig.{name} must be positive, got {getattr(self, name)}")
    if self.rollouts < 2:
      raise ValueError("PurifyConfig.rollouts must be at least 2 (the baseline is the batch mean)")
    if not (self.learning_rate > 0 and self.init_std > 0 and self.final_std > 0 and 0 < self.gamma <= 1):
      raise ValueError("PurifyConfig needs learning_rate, init_std, final_std > 0 and 0 < gamma <= 1")

  @property
  def env_steps_per_state(self) -> int:
    """Env steps one `purify` call takes: (rollouts + 1) x horizon per iteration, plus the final and the
    initial sequence's check."""
    return (self.rollouts + 1) * self.horizon * self.iterations + 2 * self.horizon


class PurifyResult(NamedTuple):
  """One state's purification (vmap adds a leading axis)."""

  action: jax.Array
  """[act] the purified action a_n (in the game's ctrl range)."""
  sequence: jax.Array
  """[H, act] the best open-loop sequence found (ctrl units)."""
  value: jax.Array
  """[] its discounted H-step return."""
  initial_value: jax.Array
  """[] the return of the initial sequence (the middle of the ctrl range throughout)."""
  sample_return: jax.Array
  """[iterations] mean return of the perturbed rollouts per iteration (the search's progress)."""


class Purifier(NamedTuple):
  purify: Callable[[Any, jax.Array], PurifyResult]
  """`purify(state, key) -> PurifyResult`."""
  sequence_return: Callable[[Any, jax.Array], jax.Array]
  """`sequence_return(state, actions [H, act]) -> []` discounted return of an open-loop sequence."""
  target_return: Callable[..., jax.Array]
  """`target_return(policy, params, state, carry, key, deterministic=False) -> []` of the target's own play
  over the same H steps (jit with the policy static)."""
  config: PurifyConfig


def discounted_rewards_to_go(rewards: jax.Array, gamma: float) -> jax.Array:
  """G_t = sum_{k >= t} gamma^k r_k for rewards [..., H] -> [..., H] (discounted from the sequence start)."""
  disc = rewards * gamma ** jnp.arange(rewards.shape[-1], dtype=jnp.float32)
  return jnp.flip(jnp.cumsum(jnp.flip(disc, -1), -1), -1)


def make_purifier(game, seat: int, config: PurifyConfig) -> Purifier:
  """Pure purification functions for the target in seat `seat` of `game` (see the module docstring)."""
  if seat not in (0, 1):
    raise ValueError(f"seat must be 0 or 1, got {seat}")
  h, b = config.horizon, config.rollouts
  act_dim = int(game.act_dim)
  low = jnp.asarray(game.ctrl_low, jnp.float32).reshape(act_dim)
  high = jnp.asarray(game.ctrl_high, jnp.float32).reshape(act_dim)
  mid, half = 0.5 * (low + high), 0.5 * (high - low)
  tx = optax.adam(config.learning_rate)
  decay = (config.final_std / config.init_std) ** (1.0 / max(config.iterations - 1, 1))
  stds = config.init_std * decay ** jnp.arange(config.iterations, dtype=jnp.float32)
  gammas = config.gamma ** jnp.arange(h, dtype=jnp.float32)

  def pair(a):
    return jnp.zeros((2, act_dim), jnp.float32).at[seat].set(a)

  def rewards_of(state, actions):
    """[H] the target's rewards along an open-loop sequence [H, act] from `state`, 0 after the game ends."""
    act = lambda obs, carry, a: (pair(a), carry, ())
    _, rewards = rollout.play(game, act, state, (), actions, alive=~state.done,
                              output=lambda step: step.reward[seat])
    return rewards

  def sequence_return(state, actions):
    return jnp.sum(gammas * rewards_of(state, actions))

  def purify(state, key) -> PurifyResult:
    to_ctrl = lambda z: mid + half * z
    z0 = jnp.zeros((h, act_dim), jnp.float32)
    batched = jax.vmap(rewards_of, in_axes=(None, 0))

    def iteration(c, xs):
      z, opt_state, best_z, best_value = c
      k, std = xs
      eps = jax.random.normal(k, (b, h, act_dim), jnp.float32)
      candidates = jnp.concatenate([z[None], jnp.clip(z + std * eps, -1.0, 1.0)])
      rewards = batched(state, to_ctrl(candidates))  # [B + 1, H]
      value = jnp.sum(gammas * rewards[0])
      better = value > best_value
      best_z = jnp.where(better, z, best_z)
      best_value = jnp.where(better, value, best_value)
      rtg = discounted_rewards_to_go(rewards[1:], config.gamma)  # [B, H]
      adv = rtg - jnp.mean(rtg, axis=0, keepdims=True)
      adv = adv / (jnp.std(adv) + 1e-8)
      # d/dz log N(z + std eps; z, std) = eps / std; ascent on J is descent on -J.
      grad = -jnp.mean(eps * adv[..., None], axis=0) / std
      updates, opt_state = tx.update(grad, opt_state, z)
      z = jnp.clip(optax.apply_updates(z, updates), -1.0, 1.0)
      return (z, opt_state, best_z, best_value), jnp.mean(jnp.sum(gammas * rewards[1:], axis=-1))

    init = (z0, tx.init(z0), z0, jnp.float32(-jnp.inf))
    keys = jax.random.split(key, config.iterations)
    (z, _, best_z, best_value), sample_return = jax.lax.scan(iteration, init, (keys, stds))
    final = sequence_return(state, to_ctrl(z))
    best_z = jnp.where(final > best_value, z, best_z)
    best_value = jnp.maximum(final, best_value)
    sequence = to_ctrl(best_z)
    return PurifyResult(action=sequence[0], sequence=sequence, value=best_value,
                        initial_value=sequence_return(state, to_ctrl(z0)), sample_return=sample_return)

  def target_return(policy: Policy, params, state, carry, key, deterministic: bool = False):
    def act(obs, cc, k):
      action, cc = policy.act(params, obs[seat], cc, k, deterministic=deterministic)
      return pair(action), cc, ()
    _, rewards = rollout.play(game, act, state, carry, jax.random.split(key, h), alive=~state.done,
                              output=lambda step: step.reward[seat])
    return jnp.sum(gammas * rewards)

  return Purifier(purify=purify, sequence_return=sequence_return, target_return=target_return, config=config)
