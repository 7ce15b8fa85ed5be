"""Re-training by behaviour cloning (paper Section 4.3, last step; ablation: 20 epochs, learning rate 0.01).

The target (same policy kind and size; its params are the starting point) is trained to reproduce labelled
observation sequences:

- purified sequences: each replay's whole observation sequence (performing and observing phase), so that the
  LSTM's carry sees the pseudo trigger; only the purified steps (observing-phase states s_n with their
  purified action a_n) carry loss weight, `purified_weight` each;
- clean sequences: the target's own clean games, every valid step labelled with its own mean action, weight 1.

The two sets are pooled into one array of sequences padded to the longer length (padding weight 0; the LSTM is
causal, so padding at the end changes nothing before it). The loss is the weighted mean over steps and action
dims of (policy mean - label)^2, each sequence run from a zero carry with full backpropagation through time.
The paper names no optimiser: we use Adam (`learning_rate` 0.01 as the paper's) with global-norm clipping, on
`params["net"]` only. Its log std and value head get no gradient from this loss (they stay the target's), and
its observation normaliser is kept. An epoch is one pass over all sequences in a fresh random order, in
minibatches of `minibatch_sequences` (the last one wraps round to the start of the order).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from pcx.policies import Policy


@dataclasses.dataclass(frozen=True, kw_only=True)
class CloneConfig:
  """Behaviour cloning of the target on the mixed set (see the module docstring)."""

  epochs: int = 20
  """Passes over the mixed set (paper: 20)."""
  learning_rate: float = 0.01
  """Adam step size (paper: 0.01; the optimiser is not named there)."""
  minibatch_sequences: int = 32
  """Sequences per Adam step."""
  max_grad_norm: float = 1.0
  """Global gradient-norm clip."""
  purified_weight: float = 1.0
  """Loss weight of a purified step relative to a clean one."""

  def __post_init__(self):
    if self.epochs <= 0 or self.minibatch_sequences <= 0:
      raise ValueError(f"epochs and minibatch_sequences must be positive, got {self.epochs}, "
                       f"{self.minibatch_sequences}")
    if not (self.learning_rate > 0 and self.max_grad_norm > 0 and self.purified_weight >= 0):
      raise ValueError("CloneConfig needs learning_rate > 0, max_grad_norm > 0, purified_weight >= 0")


def mixed_dataset(purified: dict[str, np.ndarray], clean: dict[str, np.ndarray],
                  purified_weight: float = 1.0) -> dict[str, np.ndarray]:
  """Pools purified and clean sequences, padded to a common length (numpy; host side).

  Args:
    purified: {"obs" [P, T1, obs], "label" [P, T1, act], "weight" [P, T1]} (weight 1 on purified steps).
    clean: {"obs" [C, T2, obs], "label" [C, T2, act], "weight" [C, T2]} (weight 1 on valid steps).
    purified_weight: multiplies the purified sequences' weights.

  Returns:
    {"obs" [P + C, T, obs], "label" [P + C, T, act], "weight" [P + C, T], "purified" [P + C] bool},
    T = max(T1, T2), float32.
  """
  length = max(purified["obs"].shape[1], clean["obs"].shape[1])

  def pad(x):
    x = np.asarray(x, np.float32)
    width = [(0, 0), (0, length - x.shape[1])] + [(0, 0)] * (x.ndim - 2)
    return np.pad(x, width)

  out = {k: np.concatenate([pad(purified[k]), pad(clean[k])]) for k in ("obs", "label")}
  weight = pad(purified["weight"]) * np.float32(purified_weight)
  out["weight"] = np.concatenate([weight, pad(clean["weight"])])
  out["purified"] = np.concatenate([np.ones(len(purified["obs"]), bool), np.zeros(len(clean["obs"]), bool)])
  return out


def sequence_means(policy: Policy, params, obs: jax.Array) -> jax.Array:
  """The policy's mean action on sequences obs [S, T, obs] -> [S, T, act], each from a zero carry."""
  def step(carry, o):
    mean, _, _, carry = policy.apply(params, o, carry)
    return carry, mean
  _, means = jax.lax.scan(step, policy.initial_carry((obs.shape[0],)), jnp.swapaxes(obs, 0, 1))
  return jnp.swapaxes(means, 0, 1)


def clone_loss(policy: Policy, params, batch: dict[str, jax.Array]) -> jax.Array:
  """Weighted mean over steps and action dims of (mean - label)^2 on batch {"obs", "label", "weight"}."""
  means = sequence_means(policy, params, batch["obs"])
  err = jnp.mean(jnp.square(means - batch["label"]), axis=-1)
  return jnp.sum(batch["weight"] * err) / jnp.maximum(jnp.sum(batch["weight"]), 1e-8)


class Cloner(NamedTuple):
  fit: Callable[[Any, dict[str, jax.Array], jax.Array], tuple[Any, dict[str, jax.Array]]]
  """`fit(params, data, key) -> (params, {"loss": [epochs]})` (mean minibatch loss per epoch)."""
  config: CloneConfig
  minibatches_per_epoch: int


def make_cloner(policy: Policy, config: CloneConfig, num_sequences: int) -> Cloner:
  """Pure behaviour cloning of `policy` on `num_sequences` sequences (see the module docstring)."""
  if not policy.trainable:
    raise ValueError(f"behaviour cloning needs a trainable policy, got {type(policy).__name__}")
  if num_sequences <= 0:
    raise ValueError(f"num_sequences must be positive, got {num_sequences}")
  mb = min(config.minibatch_sequences, num_sequences)
  per_epoch = math.ceil(num_sequences / mb)
  tx = optax.chain(optax.clip_by_global_norm(config.max_grad_norm), optax.adam(config.learning_rate))

  def fit(params, data, key):
    def loss_fn(net, batch):
      return clone_loss(policy, {**params, "net": net}, batch)

    def epoch(c, k):
      def sgd(c, j):
        net, opt_state = c
        rows = order[(j * mb + jnp.arange(mb)) % num_sequences]
        batch = {name: data[name][rows] for name in ("obs", "label", "weight")}
        loss, grads = jax.value_and_grad(loss_fn)(net, batch)
        updates, opt_state = tx.update(grads, opt_state, net)
        return (optax.apply_updates(net, updates), opt_state), loss

      order = jax.random.permutation(k, num_sequences)
      c, losses = jax.lax.scan(sgd, c, jnp.arange(per_epoch))
      return c, jnp.mean(losses)

    (net, _), losses = jax.lax.scan(epoch, (params["net"], tx.init(params["net"])),
                                    jax.random.split(key, config.epochs))
    return {**params, "net": net}, {"loss": losses}

  return Cloner(fit=fit, config=config, minibatches_per_epoch=per_epoch)
