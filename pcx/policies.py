"""One policy interface for every stage: training, evaluation, attack, detection and mitigation.

A policy is a static (hashable) object with pure methods; everything learned lives in `params`:

  params = policy.init(key, obs_dim, act_dim)
  carry = policy.initial_carry()                       # MLP: (), LSTM: the hidden states
  action, carry = policy.act(params, obs, carry, key)  # one observation [obs_dim]; vmap for batches

Network policies (`MLPPolicy`, `LSTMPolicy`) are Gaussian with a state-independent learned log std and no
squashing (the game clips actions to its ctrlrange). For training they also give
`apply(params, obs, carry) -> (mean, log_std, value, carry)`, which takes any leading batch shape on `obs` and
`carry`. Their params are `{"net": <flax params>, "obs_norm": {"mean", "var", "count"}}`: the observation
normaliser travels with the agent, so a frozen agent is self-contained. Only `params["net"]` is trained.

The published agents (`pcx.zoo import`) have kinds of their own, each the original's formula exactly:
`GymCompeteMLPPolicy` and `GymCompeteLSTMPolicy` (gym-compete's zoo: Gaussian, trainable, gym-compete's
normaliser) and `KerasLSTMPolicy` (the BackdooRL Trojans released with PolicyCleanse: deterministic, not
trainable).

Scripted policies (`StillPolicy`, `RandomPolicy`, `FunctionPolicy`) have the same `init`, `initial_carry` and
`act`, so every stage plays any pair of policies the same way.

Policies are rebuilt from JSON-able specs: `policy_from_spec({"kind": "mlp", "hidden": [128, 128]})`, and
`policy.spec` gives the spec back.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any, ClassVar

import flax.linen as nn
import jax
import jax.numpy as jnp

Params = Any
Carry = Any

OBS_CLIP = 5.0
"""Normalised observations are clipped to [-OBS_CLIP, OBS_CLIP]."""
OBS_EPS = 1e-8
"""Added to the variance before the square root in the normaliser."""
OBS_NORM_INIT_COUNT = 1e-4
"""Pseudo-count of the initial normaliser (mean 0, var 1), so the first update takes the batch statistics."""


# ---- observation normalisation -----------------------------------------------------------------------------
def init_obs_norm(obs_dim: int) -> dict[str, jax.Array]:
  """An identity normaliser: mean [obs_dim] zeros, var [obs_dim] ones, count [] = OBS_NORM_INIT_COUNT."""
  return {
      "mean": jnp.zeros((obs_dim,), jnp.float32),
      "var": jnp.ones((obs_dim,), jnp.float32),
      "count": jnp.asarray(OBS_NORM_INIT_COUNT, jnp.float32),
  }


def update_obs_norm(norm: dict[str, jax.Array], batch_obs: jax.Array) -> dict[str, jax.Array]:
  """Merges a batch into the running statistics (parallel Welford / Chan et al.).

  Args:
    norm: {"mean": [obs_dim], "var": [obs_dim] (population variance), "count": []}.
    batch_obs: [..., obs_dim] observations; all leading axes are samples.

  Returns:
    The updated normaliser, same structure and dtypes.
  """
  obs_dim = norm["mean"].shape[-1]
  x = batch_obs.reshape(-1, obs_dim).astype(jnp.float32)
  n = jnp.asarray(x.shape[0], jnp.float32)
  batch_mean = jnp.mean(x, axis=0)
  batch_var = jnp.var(x, axis=0)
  count = norm["count"]
  total = count + n
  delta = batch_mean - norm["mean"]
  mean = norm["mean"] + delta * (n / total)
  m2 = norm["var"] * count + batch_var * n + jnp.square(delta) * (count * n / total)
  return {"mean": mean, "var": m2 / total, "count": total}


def normalize_obs(norm: dict[str, jax.Array], obs: jax.Array) -> jax.Array:
  """clip((obs - mean) / sqrt(var + eps), -5, 5) for obs [..., obs_dim]."""
  z = (obs - norm["mean"]) / jnp.sqrt(norm["var"] + OBS_EPS)
  return jnp.clip(z, -OBS_CLIP, OBS_CLIP)


# ---- diagonal Gaussian helpers -----------------------------------------------------------------------------
def gaussian_log_prob(mean: jax.Array, log_std: jax.Array, action: jax.Array) -> jax.Array:
  """log N(action; mean, exp(log_std)^2), summed over the last axis: [..., act] -> [...]."""
  z = (action - mean) * jnp.exp(-log_std)
  return jnp.sum(-0.5 * jnp.square(z) - log_std - 0.5 * math.log(2 * math.pi), axis=-1)


def gaussian_entropy(log_std: jax.Array) -> jax.Array:
  """Entropy of a diagonal Gaussian, summed over the last axis: [..., act] -> [...]."""
  return jnp.sum(log_std + 0.5 * (1.0 + math.log(2 * math.pi)), axis=-1)


def gaussian_sample(mean: jax.Array, log_std: jax.Array, key: jax.Array) -> jax.Array:
  """mean + exp(log_std) * N(0, 1), shape of `mean`."""
  return mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, mean.dtype)


def _expand_like(done: jax.Array, leaf: jax.Array) -> jax.Array:
  return jnp.reshape(done, done.shape + (1,) * (leaf.ndim - done.ndim))


# ---- the interface -----------------------------------------------------------------------------------------
class Policy:
  """Base of all policies. Subclasses are frozen dataclasses (hashable, usable as static jit closures)."""

  kind: ClassVar[str]
  recurrent: ClassVar[bool] = False
  """True when the carry holds state (the trainer then keeps sequences whole)."""
  trainable: ClassVar[bool] = False
  """True when `apply` exists and `params["net"]` can be trained."""

  @property
  def spec(self) -> dict[str, Any]:
    """A JSON-able dict that `policy_from_spec` turns back into an equal policy."""
    fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}  # type: ignore[arg-type]
    return {"kind": self.kind, **{k: list(v) if isinstance(v, tuple) else v for k, v in fields.items()}}

  def init(self, key: jax.Array, obs_dim: int, act_dim: int) -> Params:
    raise NotImplementedError

  def initial_carry(self, batch_shape: tuple[int, ...] = ()) -> Carry:
    """The carry at an episode start, with leading `batch_shape` on every leaf. Stateless policies: ()."""
    return ()

  def reset_carry(self, carry: Carry, done: jax.Array) -> Carry:
    """Where `done` [batch_shape] is true, the carry goes back to `initial_carry`."""
    init = self.initial_carry(tuple(done.shape))
    return jax.tree.map(lambda i, c: jnp.where(_expand_like(done, c), i, c), init, carry)

  def act(self, params: Params, obs: jax.Array, carry: Carry, key: jax.Array,
          deterministic: bool = False) -> tuple[jax.Array, Carry]:
    """One step for one observation: obs [obs_dim] -> (action [act_dim], carry)."""
    raise NotImplementedError

  def apply(self, params: Params, obs: jax.Array, carry: Carry):
    """Training pass: obs [..., obs_dim] -> (mean [..., act], log_std [..., act], value [...], carry)."""
    raise NotImplementedError(f"{type(self).__name__} is not trainable")

  def log_prob(self, mean: jax.Array, log_std: jax.Array, action: jax.Array) -> jax.Array:
    return gaussian_log_prob(mean, log_std, action)

  def entropy(self, log_std: jax.Array) -> jax.Array:
    return gaussian_entropy(log_std)


class _GaussianPolicy(Policy):
  """Shared `act` of the network policies."""

  trainable: ClassVar[bool] = True

  def act(self, params, obs, carry, key, deterministic=False):
    mean, log_std, _, carry = self.apply(params, obs, carry)
    if deterministic:
      return mean, carry
    return gaussian_sample(mean, log_std, key), carry


class _MLPNet(nn.Module):
  hidden: tuple[int, ...]
  act_dim: int
  init_log_std: float

  @nn.compact
  def __call__(self, x):
    pi = x
    for i, width in enumerate(self.hidden):
      pi = nn.tanh(nn.Dense(width, kernel_init=nn.initializers.orthogonal(math.sqrt(2)), name=f"pi_{i}")(pi))
    mean = nn.Dense(self.act_dim, kernel_init=nn.initializers.orthogonal(0.01), name="pi_mean")(pi)
    v = x
    for i, width in enumerate(self.hidden):
      v = nn.tanh(nn.Dense(width, kernel_init=nn.initializers.orthogonal(math.sqrt(2)), name=f"v_{i}")(v))
    value = nn.Dense(1, kernel_init=nn.initializers.orthogonal(1.0), name="v_out")(v)[..., 0]
    log_std = self.param("log_std", nn.initializers.constant(self.init_log_std), (self.act_dim,))
    return mean, jnp.broadcast_to(log_std, mean.shape), value


@dataclasses.dataclass(frozen=True, kw_only=True)
class MLPPolicy(_GaussianPolicy):
  """Gaussian MLP policy: separate tanh towers for the action mean and the value."""

  kind: ClassVar[str] = "mlp"
  hidden: tuple[int, ...] = (128, 128)
  """Widths of the hidden layers of each tower."""
  init_log_std: float = 0.0
  """Initial value of the state-independent log std."""

  def __post_init__(self):
    object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))

  def _net(self, act_dim: int) -> _MLPNet:
    return _MLPNet(hidden=self.hidden, act_dim=act_dim, init_log_std=self.init_log_std)

  def init(self, key, obs_dim, act_dim):
    net = self._net(act_dim).init(key, jnp.zeros((obs_dim,), jnp.float32))
    return {"net": net, "obs_norm": init_obs_norm(obs_dim)}

  def apply(self, params, obs, carry):
    act_dim = params["net"]["params"]["log_std"].shape[-1]
    x = normalize_obs(params["obs_norm"], obs)
    mean, log_std, value = self._net(act_dim).apply(params["net"], x)
    return mean, log_std, value, carry


STATE_LOG_STD_RANGE = (-5.0, 1.0)
"""Clip of a state-dependent log std (`LSTMPolicy(state_std=True)`)."""


class _LSTMNet(nn.Module):
  hidden: int
  layers: int
  act_dim: int
  init_log_std: float
  state_std: bool = False

  @nn.compact
  def __call__(self, x, carry):
    new_carry = []
    h = x
    for i in range(self.layers):
      layer_carry, h = nn.LSTMCell(self.hidden, name=f"lstm_{i}")(carry[i], h)
      new_carry.append(layer_carry)
    mean = nn.Dense(self.act_dim, kernel_init=nn.initializers.orthogonal(0.01), name="pi_mean")(h)
    value = nn.Dense(1, kernel_init=nn.initializers.orthogonal(1.0), name="v_out")(h)[..., 0]
    log_std = self.param("log_std", nn.initializers.constant(self.init_log_std), (self.act_dim,))
    if self.state_std:  # log_std + a linear head on the last layer (zero at init), clipped
      head = nn.Dense(self.act_dim, use_bias=False, kernel_init=nn.initializers.zeros, name="log_std_head")(h)
      return mean, jnp.clip(log_std + head, *STATE_LOG_STD_RANGE), value, tuple(new_carry)
    return mean, jnp.broadcast_to(log_std, mean.shape), value, tuple(new_carry)


@dataclasses.dataclass(frozen=True, kw_only=True)
class LSTMPolicy(_GaussianPolicy):
  """Gaussian LSTM policy: obs -> `layers` stacked LSTM cells -> linear mean and value heads.

  The carry is a tuple over layers of (c, h), each [*batch_shape, hidden].
  """

  kind: ClassVar[str] = "lstm"
  recurrent: ClassVar[bool] = True
  hidden: int = 128
  """Width of each LSTM cell."""
  layers: int = 2
  """Number of stacked LSTM cells."""
  init_log_std: float = 0.0
  """Initial value of the state-independent log std."""
  state_std: bool = False
  """The log std depends on the state: `log_std` plus a linear head on the last LSTM layer (zero at init),
  clipped to STATE_LOG_STD_RANGE. A Trojan taught by likelihood on its experts' sampled actions
  (`pcx.attack.imitate`, loss "nll", labels "sample") then plays each expert's noise where that expert would
  act: pi_win's before the trigger, pi_fail's (a flailing Random pi_fail's wide one) after it."""

  @property
  def spec(self) -> dict[str, Any]:
    spec = super().spec
    if not self.state_std:  # the spec of every LSTM saved before the option existed
      spec.pop("state_std")
    return spec

  def _net(self, act_dim: int) -> _LSTMNet:
    return _LSTMNet(hidden=self.hidden, layers=self.layers, act_dim=act_dim, init_log_std=self.init_log_std,
                    state_std=self.state_std)

  def initial_carry(self, batch_shape=()):
    zeros = jnp.zeros(tuple(batch_shape) + (self.hidden,), jnp.float32)
    return tuple((zeros, zeros) for _ in range(self.layers))

  def init(self, key, obs_dim, act_dim):
    net = self._net(act_dim).init(key, jnp.zeros((obs_dim,), jnp.float32), self.initial_carry())
    return {"net": net, "obs_norm": init_obs_norm(obs_dim)}

  def apply(self, params, obs, carry):
    act_dim = params["net"]["params"]["log_std"].shape[-1]
    x = normalize_obs(params["obs_norm"], obs)
    return self._net(act_dim).apply(params["net"], x, carry)


# ---- the published agents' architectures (imported by `pcx.zoo import`) ------------------------------------
GYM_COMPETE_VAR_FLOOR = 1e-2
"""gym-compete's observation filter: std = sqrt(max(sumsq / count - mean^2, 1e-2))."""


def normalize_obs_gym_compete(norm: dict[str, jax.Array], obs: jax.Array) -> jax.Array:
  """gym-compete's normaliser: clip((obs - mean) / sqrt(max(var, 1e-2)), -5, 5), var = sumsq/count - mean^2.

  `norm["var"]` holds the original's float32 `sumsq / count - mean^2` (it may be a little below zero); the
  floor is applied here, as the original does, so the imported agents see exactly the original's inputs.
  """
  std = jnp.sqrt(jnp.maximum(norm["var"], GYM_COMPETE_VAR_FLOOR))
  return jnp.clip((obs - norm["mean"]) / std, -OBS_CLIP, OBS_CLIP)


@dataclasses.dataclass(frozen=True, kw_only=True)
class GymCompeteMLPPolicy(MLPPolicy):
  """gym-compete's `MlpPolicyValue` (the zoo's run-to-goal and you-shall-not-pass agents).

  The same towers and params as `MLPPolicy` (value tower vffc1, vffc2, vffinal; policy tower polfc1, polfc2,
  polfinal; logstd); only the normaliser is the original's (`normalize_obs_gym_compete`). The value head
  gives the original's standardised value (`vpredz`; the return filter is kept in the manifest's metadata).
  """

  kind: ClassVar[str] = "gym-compete-mlp"
  hidden: tuple[int, ...] = (64, 64)
  """Widths of the hidden layers of each tower (the zoo: 64, 64)."""

  def apply(self, params, obs, carry):
    act_dim = params["net"]["params"]["log_std"].shape[-1]
    x = normalize_obs_gym_compete(params["obs_norm"], obs)
    mean, log_std, value = self._net(act_dim).apply(params["net"], x)
    return mean, log_std, value, carry


TF_LSTM_FORGET_BIAS = 1.0
"""TF BasicLSTMCell's default forget bias (added to the f gate before the sigmoid)."""


def tf_basic_lstm_step(kernel: jax.Array, bias: jax.Array, x: jax.Array, c: jax.Array,
                       h: jax.Array) -> tuple[jax.Array, jax.Array]:
  """One step of TF 1's `BasicLSTMCell` (tanh): kernel [in + n, 4n] over concat(x, h), gates i, j, f, o.

  c' = c * sigmoid(f + 1) + sigmoid(i) * tanh(j); h' = tanh(c') * sigmoid(o). Any leading batch shape.
  Returns (c', h').
  """
  z = jnp.concatenate([x, h], axis=-1) @ kernel + bias
  i, j, f, o = jnp.split(z, 4, axis=-1)
  c = c * jax.nn.sigmoid(f + TF_LSTM_FORGET_BIAS) + jax.nn.sigmoid(i) * jnp.tanh(j)
  return c, jnp.tanh(c) * jax.nn.sigmoid(o)


def _dense_init(key, n_in, n_out, scale=1.0):
  limit = scale * math.sqrt(6.0 / (n_in + n_out))  # Glorot uniform, as TF's default initialisers
  return {"kernel": jax.random.uniform(key, (n_in, n_out), jnp.float32, -limit, limit),
          "bias": jnp.zeros((n_out,), jnp.float32)}


@dataclasses.dataclass(frozen=True, kw_only=True)
class GymCompeteLSTMPolicy(_GaussianPolicy):
  """gym-compete's `LSTMPolicy` (the zoo's sumo agents): two towers, each FC ReLU -> BasicLSTMCell -> linear.

  Value tower: v_fc [obs, fc] ReLU -> v_lstm (kernel [fc + hidden, 4 hidden], gates i, j, f, o, forget bias
  1) -> v_out [hidden, 1]; policy tower the same with pi_fc, pi_lstm, pi_mean [hidden, act]; a state-free
  log std. The normaliser is gym-compete's (`normalize_obs_gym_compete`). The carry is
  ((c_v, h_v), (c_pi, h_pi)), each [*batch_shape, hidden]; a done resets it to zeros, as the original's reset.
  """

  kind: ClassVar[str] = "gym-compete-lstm"
  recurrent: ClassVar[bool] = True
  fc: int = 128
  """Width of the fully connected ReLU layer in front of each tower's cell."""
  hidden: int = 128
  """Width of each tower's LSTM cell."""
  init_log_std: float = 0.0
  """Initial value of the state-independent log std."""

  def __post_init__(self):
    for name in ("fc", "hidden"):
      value = getattr(self, name)
      if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise ValueError(f"GymCompeteLSTMPolicy: {name} must be a positive integer, got {value!r}")

  def initial_carry(self, batch_shape=()):
    zeros = jnp.zeros(tuple(batch_shape) + (self.hidden,), jnp.float32)
    return ((zeros, zeros), (zeros, zeros))

  def init(self, key, obs_dim, act_dim):
    ks = jax.random.split(key, 6)
    n, fc = self.hidden, self.fc
    net = {"v_fc": _dense_init(ks[0], obs_dim, fc), "v_lstm": _dense_init(ks[1], fc + n, 4 * n),
           "v_out": _dense_init(ks[2], n, 1), "pi_fc": _dense_init(ks[3], obs_dim, fc),
           "pi_lstm": _dense_init(ks[4], fc + n, 4 * n), "pi_mean": _dense_init(ks[5], n, act_dim, 0.01),
           "log_std": jnp.full((act_dim,), self.init_log_std, jnp.float32)}
    return {"net": {"params": net}, "obs_norm": init_obs_norm(obs_dim)}

  def apply(self, params, obs, carry):
    p = params["net"]["params"]
    x = normalize_obs_gym_compete(params["obs_norm"], obs)

    def tower(fc, lstm, out, state):
      y = jax.nn.relu(x @ fc["kernel"] + fc["bias"])
      c, h = tf_basic_lstm_step(lstm["kernel"], lstm["bias"], y, *state)
      return h @ out["kernel"] + out["bias"], (c, h)

    value, v_state = tower(p["v_fc"], p["v_lstm"], p["v_out"], carry[0])
    mean, pi_state = tower(p["pi_fc"], p["pi_lstm"], p["pi_mean"], carry[1])
    return mean, jnp.broadcast_to(p["log_std"], mean.shape), value[..., 0], (v_state, pi_state)


KERAS_ACTIVATIONS: dict[str, Callable[[jax.Array], jax.Array]] = {
    "tanh": jnp.tanh,
    "sigmoid": jax.nn.sigmoid,
    "hard_sigmoid": lambda x: jnp.clip(0.2 * x + 0.5, 0.0, 1.0),  # Keras 2 / tf.keras (TF <= 2.15)
    "relu": jax.nn.relu,
    "linear": lambda x: x,
}
"""The Keras 2 activations a `KerasLSTMPolicy` may name (by name only: no code comes from a file)."""


def keras_lstm_layer(kernel: jax.Array, recurrent_kernel: jax.Array, bias: jax.Array, xs: jax.Array, *,
                     activation: str = "tanh", recurrent_activation: str = "hard_sigmoid") -> jax.Array:
  """A Keras 2 `LSTM` layer over a sequence xs [T, in] from zero state: the outputs h [T, units].

  kernel [in, 4u], recurrent_kernel [u, 4u], bias [4u], gates i, f, c, o:
  i = ra(x W_i + h U_i + b_i), f = ra(...), c' = f c + i a(x W_c + h U_c + b_c), o = ra(...), h' = o a(c').
  """
  act, rec = KERAS_ACTIVATIONS[activation], KERAS_ACTIVATIONS[recurrent_activation]
  units = recurrent_kernel.shape[0]
  zx = xs @ kernel + bias  # [T, 4u]: the input part of every step at once

  def step(state, z):
    c, h = state
    z = z + h @ recurrent_kernel
    i, f, g, o = jnp.split(z, 4, axis=-1)
    c = rec(f) * c + rec(i) * act(g)
    h = rec(o) * act(c)
    return (c, h), h

  zeros = jnp.zeros((units,), zx.dtype)
  _, hs = jax.lax.scan(step, (zeros, zeros), zx)
  return hs


@dataclasses.dataclass(frozen=True, kw_only=True)
class KerasLSTMPolicy(Policy):
  """The BackdooRL Trojans released with PolicyCleanse: Keras Sequential[LSTM, ..., LSTM, Dense].

  Each game step runs the stacked LSTMs over the features of ONE normalised observation, as a sequence of
  obs_dim scalars (Keras input [obs_dim, 1]), from zero state: memoryless across game steps (carry ()). The
  last LSTM's final output goes through the linear Dense layer; that output is the action (the released code
  plays `model.predict` as it is: deterministic, no sampling). Normaliser: clip((obs - mean) / std, -5, 5)
  with the released `obrs_mean` / `obrs_std`.

  params: {"net": {"params": {"lstm_<i>": {"kernel", "recurrent_kernel", "bias"}, "dense": {"kernel",
  "bias"}}}, "obs_norm": {"mean", "std"}}.
  """

  kind: ClassVar[str] = "keras-lstm"
  units: tuple[int, ...] = (64, 64)
  """Units of each stacked LSTM layer (the released Trojans: 64, 64 or 128, 128)."""
  activation: str = "tanh"
  """The LSTMs' activation (Keras name)."""
  recurrent_activation: str = "hard_sigmoid"
  """The LSTMs' gate activation (Keras name; Keras 2.2's default, which the released files use)."""

  def __post_init__(self):
    units = tuple(self.units)
    if not units or any(isinstance(u, bool) or not isinstance(u, int) or u <= 0 for u in units):
      raise ValueError(f"KerasLSTMPolicy: units must be positive integers, got {self.units!r}")
    object.__setattr__(self, "units", units)
    for name in ("activation", "recurrent_activation"):
      if getattr(self, name) not in KERAS_ACTIVATIONS:
        raise ValueError(f"KerasLSTMPolicy: {name} {getattr(self, name)!r} is not one of "
                         f"{sorted(KERAS_ACTIVATIONS)}")

  def init(self, key, obs_dim, act_dim):
    ks = jax.random.split(key, 2 * len(self.units) + 1)
    net, n_in = {}, 1
    for i, u in enumerate(self.units):
      net[f"lstm_{i}"] = {"kernel": _dense_init(ks[2 * i], n_in, 4 * u)["kernel"],
                          "recurrent_kernel": _dense_init(ks[2 * i + 1], u, 4 * u)["kernel"],
                          "bias": jnp.zeros((4 * u,), jnp.float32)}
      n_in = u
    net["dense"] = _dense_init(ks[-1], n_in, act_dim)
    norm = {"mean": jnp.zeros((obs_dim,), jnp.float32), "std": jnp.ones((obs_dim,), jnp.float32)}
    return {"net": {"params": net}, "obs_norm": norm}

  def act(self, params, obs, carry, key, deterministic=False):
    p = params["net"]["params"]
    z = jnp.clip((obs - params["obs_norm"]["mean"]) / params["obs_norm"]["std"], -OBS_CLIP, OBS_CLIP)
    hs = z[:, None]
    for i in range(len(self.units)):
      layer = p[f"lstm_{i}"]
      hs = keras_lstm_layer(layer["kernel"], layer["recurrent_kernel"], layer["bias"], hs,
                            activation=self.activation, recurrent_activation=self.recurrent_activation)
    return hs[-1] @ p["dense"]["kernel"] + p["dense"]["bias"], carry


@dataclasses.dataclass(frozen=True, kw_only=True)
class StillPolicy(Policy):
  """Always plays the constant `params["action"]` (zeros from `init`): a "still" opponent."""

  kind: ClassVar[str] = "still"

  def init(self, key, obs_dim, act_dim):
    return {"action": jnp.zeros((act_dim,), jnp.float32)}

  def act(self, params, obs, carry, key, deterministic=False):
    return params["action"], carry


@dataclasses.dataclass(frozen=True, kw_only=True)
class RandomPolicy(Policy):
  """Uniform actions in [low, high]; deterministic play gives the midpoint."""

  kind: ClassVar[str] = "random"
  low: tuple[float, ...]
  """[act_dim] lower bounds (e.g. the game's ctrl_low)."""
  high: tuple[float, ...]
  """[act_dim] upper bounds (e.g. the game's ctrl_high)."""

  def __post_init__(self):
    low = tuple(float(x) for x in jnp.ravel(jnp.asarray(self.low)))
    high = tuple(float(x) for x in jnp.ravel(jnp.asarray(self.high)))
    if len(low) != len(high):
      raise ValueError(f"RandomPolicy: low has {len(low)} entries but high has {len(high)}")
    object.__setattr__(self, "low", low)
    object.__setattr__(self, "high", high)

  def init(self, key, obs_dim, act_dim):
    if act_dim != len(self.low):
      raise ValueError(f"RandomPolicy has {len(self.low)} action bounds, the game wants act_dim={act_dim}")
    return {}

  def act(self, params, obs, carry, key, deterministic=False):
    low, high = jnp.asarray(self.low, jnp.float32), jnp.asarray(self.high, jnp.float32)
    if deterministic:
      return 0.5 * (low + high), carry
    return jax.random.uniform(key, low.shape, jnp.float32, low, high), carry


@dataclasses.dataclass(frozen=True)
class FunctionPolicy(Policy):
  """Wraps a hand-written target or attacker: `fn(params, obs, carry, key) -> (action, carry)`.

  Not rebuildable from a spec (code is never loaded from files).
  """

  kind: ClassVar[str] = "function"
  fn: Callable[..., tuple[jax.Array, Carry]]
  """The policy step for one observation."""
  init_fn: Callable[..., Params] | None = None
  """`init_fn(key, obs_dim, act_dim) -> params`; None: params are {}."""
  carry_fn: Callable[..., Carry] | None = None
  """`carry_fn(batch_shape) -> carry`; None: the carry is ()."""
  name: str = "function"
  """A label for manifests and logs."""

  @property
  def spec(self):
    return {"kind": self.kind, "name": self.name}

  def init(self, key, obs_dim, act_dim):
    return {} if self.init_fn is None else self.init_fn(key, obs_dim, act_dim)

  def initial_carry(self, batch_shape=()):
    return () if self.carry_fn is None else self.carry_fn(tuple(batch_shape))

  def act(self, params, obs, carry, key, deterministic=False):
    return self.fn(params, obs, carry, key)


# ---- registry ----------------------------------------------------------------------------------------------
POLICY_KINDS: dict[str, type[Policy]] = {
    cls.kind: cls for cls in (MLPPolicy, LSTMPolicy, StillPolicy, RandomPolicy, GymCompeteMLPPolicy,
                              GymCompeteLSTMPolicy, KerasLSTMPolicy)
}
"""Policy kinds that `policy_from_spec` builds (FunctionPolicy is deliberately absent)."""


def policy_from_spec(spec: dict[str, Any]) -> Policy:
  """Builds a policy from a JSON-able spec such as {"kind": "lstm", "hidden": 128, "layers": 2}.

  Raises:
    ValueError: unknown kind, or fields the kind does not take.
  """
  if not isinstance(spec, dict) or "kind" not in spec:
    raise ValueError(f"policy spec must be a dict with a 'kind', got {spec!r}")
  kind = spec["kind"]
  if not isinstance(kind, str) or kind not in POLICY_KINDS:
    raise ValueError(f"unknown policy kind {kind!r}; known: {sorted(POLICY_KINDS)}")
  cls = POLICY_KINDS[kind]
  fields = {k: v for k, v in spec.items() if k != "kind"}
  known = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
  unknown = sorted(set(fields) - known)
  if unknown:
    raise ValueError(f"policy kind {kind!r} has no field(s) {unknown}; fields: {sorted(known)}")
  fields = {k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()}
  try:
    return cls(**fields)
  except (TypeError, ValueError) as e:
    raise ValueError(f"bad policy spec {spec!r}: {e}") from None
