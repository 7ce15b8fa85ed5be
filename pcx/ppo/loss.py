"""The clipped PPO objective (Schulman et al. 2017) with value clipping and an entropy bonus."""

from __future__ import annotations

import jax
import jax.numpy as jnp

ADV_EPS = 1e-8
"""Added to the advantage std when normalising."""


def ppo_loss(
    log_prob: jax.Array,
    old_log_prob: jax.Array,
    advantages: jax.Array,
    value: jax.Array,
    old_value: jax.Array,
    returns: jax.Array,
    entropy: jax.Array,
    *,
    clip_eps: float | jax.Array = 0.2,
    vf_coef: float | jax.Array = 0.5,
    ent_coef: float | jax.Array = 0.0,
    clip_value: bool = True,
    value_clip_eps: float | jax.Array | None = None,
    normalize_advantages: bool = True,
) -> tuple[jax.Array, dict[str, jax.Array]]:
  """PPO loss of one minibatch; every input has the same shape [B] (any shape; means over all entries).

    ratio   = exp(log_prob - old_log_prob)
    A       = (advantages - mean) / (std + 1e-8) if normalize_advantages
    L_pi    = -mean(min(ratio * A, clip(ratio, 1 - eps, 1 + eps) * A))
    L_v     = 0.5 * mean(max((v - R)^2, (old_v + clip(v - old_v, -eps_v, eps_v) - R)^2))   (clip_value)
              0.5 * mean((v - R)^2)                                                    (otherwise)
    loss    = L_pi + vf_coef * L_v - ent_coef * mean(entropy)

  Args:
    log_prob: [B] log pi(a|s) under the current params.
    old_log_prob: [B] log pi(a|s) at rollout time.
    advantages: [B] GAE advantages.
    value: [B] V(s) under the current params.
    old_value: [B] V(s) at rollout time.
    returns: [B] value targets (advantages + old values).
    entropy: [B] policy entropy at s.
    clip_eps: PPO ratio clip.
    vf_coef: weight of the value loss.
    ent_coef: weight of the entropy bonus.
    clip_value: clip the value update around `old_value`.
    value_clip_eps: value clip range; None means `clip_eps`.
    normalize_advantages: normalise advantages over the minibatch.

  Returns:
    (loss [], metrics) with metrics "loss/total", "loss/policy", "loss/value", "loss/entropy",
    "approx_kl" (mean of (ratio - 1) - log ratio), "clip_frac".
  """
  if normalize_advantages:
    advantages = (advantages - jnp.mean(advantages)) / (jnp.std(advantages) + ADV_EPS)
  log_ratio = log_prob - old_log_prob
  ratio = jnp.exp(log_ratio)
  surrogate = jnp.minimum(ratio * advantages, jnp.clip(ratio, 1.0 - clip_eps, 1.0 + clip_eps) * advantages)
  policy_loss = -jnp.mean(surrogate)

  value_err = jnp.square(value - returns)
  if clip_value:
    eps_v = clip_eps if value_clip_eps is None else value_clip_eps
    clipped = old_value + jnp.clip(value - old_value, -eps_v, eps_v)
    value_err = jnp.maximum(value_err, jnp.square(clipped - returns))
  value_loss = 0.5 * jnp.mean(value_err)

  mean_entropy = jnp.mean(entropy)
  loss = policy_loss + vf_coef * value_loss - ent_coef * mean_entropy
  metrics = {
      "loss/total": loss,
      "loss/policy": policy_loss,
      "loss/value": value_loss,
      "loss/entropy": mean_entropy,
      "approx_kl": jnp.mean((ratio - 1.0) - log_ratio),
      "clip_frac": jnp.mean((jnp.abs(ratio - 1.0) > clip_eps).astype(jnp.float32)),
  }
  return loss, metrics

