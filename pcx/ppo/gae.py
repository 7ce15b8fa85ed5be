"""Truncation-aware generalised advantage estimation (Schulman et al. 2016) as a reverse `lax.scan`."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def compute_gae(
    rewards: jax.Array,
    values: jax.Array,
    next_values: jax.Array,
    terminated: jax.Array,
    truncated: jax.Array,
    gamma: float | jax.Array,
    gae_lambda: float | jax.Array,
) -> tuple[jax.Array, jax.Array]:
  """Advantages and value targets of a rollout, time-major.

  With d_t = terminated_t or truncated_t:
    delta_t = r_t + gamma * (1 - terminated_t) * next_value_t - value_t
    A_t     = delta_t + gamma * lambda * (1 - d_t) * A_{t+1}
  A terminated step does not bootstrap; a truncated step bootstraps from the value of its final observation
  (`next_values`, taken before the auto-reset), and both cut the trace so that nothing leaks across episodes.
  The last step's trace starts from A_T = 0 (its bootstrap is `next_values[T-1]`).

  Args:
    rewards: [T, ...] reward of each step.
    values: [T, ...] V(obs_t).
    next_values: [T, ...] V(obs_{t+1}) of the same episode: for a step that ended the episode, the value of
      `info["final_obs"]` (its value is ignored when the step terminated).
    terminated: [T, ...] bool, the episode ended by the game's rules at this step.
    truncated: [T, ...] bool, the episode was cut by a step limit at this step.
    gamma: discount.
    gae_lambda: GAE lambda.

  Returns:
    (advantages [T, ...], returns [T, ...]) with returns = advantages + values.
  """
  not_terminal = 1.0 - terminated.astype(values.dtype)
  not_done = 1.0 - jnp.logical_or(terminated, truncated).astype(values.dtype)
  deltas = rewards + gamma * not_terminal * next_values - values

  def backward(acc, xs):
    delta, cont = xs
    acc = delta + gamma * gae_lambda * cont * acc
    return acc, acc

  _, advantages = jax.lax.scan(backward, jnp.zeros_like(values[0]), (deltas, not_done), reverse=True)
  return advantages, advantages + values
