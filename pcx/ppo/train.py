"""PPO for one learner in a two-player game, PureJaxRL style: `make_train(...)` returns pure functions.

  trainer = make_train(config, game, MLPPolicy(), StillPolicy())
  train_state, metrics = jax.jit(trainer.train)(key)                      # one seed
  train_state, metrics = jax.jit(jax.vmap(trainer.train))(keys)           # one policy per seed, one jit
  train_state, metrics = trainer.update_chunk(train_state, 10)            # 10 more updates (jit it, static n)

One update is a rollout of `rollout_steps` steps of `num_envs` auto-reset games (a `lax.scan`),
truncation-aware GAE, then `num_epochs` epochs of `num_minibatches` minibatches (nested `lax.scan`s). The
learner plays one seat against a frozen opponent policy, or both seats in self-play (`opponent="self"`, both
seats' experience used).
Non-recurrent policies are trained on minibatches of shuffled steps; recurrent ones on minibatches of whole
env sequences, recomputed from the carry stored at the start of the rollout and reset at episode ends exactly
as in the rollout. The observation normaliser in `params["obs_norm"]` is updated from the learner's rollout
observations after the gradient steps, so that the rollout's log-probs and the update's agree.

Numerical faults: a gradient step whose new params or optimizer state would hold a NaN or an infinity (from
a NaN reward, say, or an overflowing loss) is skipped, keeping the old ones, and so is a normaliser update
that would be non-finite; a run goes on with finite params and counts what it skipped.

Metrics are per update (stacked [num_updates] by `update_chunk`): `episode_return` (mean return of the
learner's episodes completed in the rollout, NaN if none), `episodes`, `wins`, `losses`, `ties` (completed
episodes by result, from the learner's seat(s)), the loss terms, `approx_kl`, `clip_frac`, `grad_norm`,
`log_std`, `reward`, `nonfinite_updates` (gradient steps skipped as non-finite, of num_epochs *
num_minibatches) and `nonfinite_obs_norm` (1 if the normaliser update was skipped); with `target_kl` also
`learning_rate` (the Adam step size the update used).

Adaptive learning rate (`target_kl`, the rsl_rl / legged_gym "adaptive" schedule): after each update, the
mean approx KL of its minibatches decides the next update's step size: lr / `kl_lr_factor` if KL > 2 x
target, lr x factor if KL < target / 2 (a NaN KL keeps it), clipped to [`kl_lr_min`, `kl_lr_max`]. Adam is
then wrapped in `optax.inject_hyperparams`, so the current lr lives in the optimizer state
(`adaptive_learning_rate(opt_state)`): it is checkpointed with it, a resumed run goes on with the adapted lr,
and vmapped seeds each adapt their own. Without `target_kl` the optimizer (and its state's structure, so old
checkpoints) is exactly as before.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from envs.wrappers import AutoReset, EpisodeLimit, VmapGame
from pcx import rollout as rollout_lib
from pcx.policies import Policy, gaussian_entropy, gaussian_log_prob, gaussian_sample, update_obs_norm
from pcx.ppo.gae import compute_gae
from pcx.ppo.loss import ppo_loss


@dataclasses.dataclass(frozen=True, kw_only=True)
class PPOConfig:
  """PPO hyperparameters. Defaults for clip, gamma and GAE lambda follow PolicyCleanse (Guo et al. 2022)."""

  num_envs: int = 64
  """Parallel games per rollout."""
  rollout_steps: int = 128
  """Env steps per game per update."""
  num_epochs: int = 4
  """Passes over each rollout."""
  num_minibatches: int = 4
  """Minibatches per epoch (of steps for an MLP, of whole env sequences for a recurrent policy)."""
  num_updates: int = 100
  """Updates that `train(key)` runs (and over which the learning rate anneals)."""
  learning_rate: float = 3e-4
  """Adam step size."""
  anneal_lr: bool = False
  """Anneal the learning rate linearly to 0 over `num_updates`."""
  adam_eps: float = 1e-5
  """Adam epsilon."""
  gamma: float = 0.995
  """Discount."""
  gae_lambda: float = 0.95
  """GAE lambda."""
  clip_eps: float = 0.2
  """PPO ratio clip."""
  clip_value: bool = True
  """Clip value updates around the rollout's values."""
  value_clip_eps: float | None = None
  """Value clip range; None: `clip_eps`."""
  vf_coef: float = 0.5
  """Weight of the value loss."""
  ent_coef: float = 0.0
  """Weight of the entropy bonus."""
  max_grad_norm: float = 0.5
  """Global gradient norm clip."""
  normalize_advantages: bool = True
  """Normalise advantages per minibatch."""
  normalize_obs: bool = True
  """Update the observation normaliser in the params from rollout observations."""
  episode_limit: int | None = None
  """Wrap the game in `EpisodeLimit(game, episode_limit)` (truncation); None: the game's own limits only."""
  target_kl: float | None = None
  """Adapt the learning rate to keep each update's mean approx KL within [target / 2, 2 x target] (module
  docstring), starting from `learning_rate`; None: a constant (or annealed) learning rate."""
  kl_lr_factor: float = 1.5
  """With `target_kl`: the factor by which the learning rate goes down (KL too large) or up (too small)."""
  kl_lr_min: float = 1e-6
  """With `target_kl`: the smallest learning rate."""
  kl_lr_max: float | None = None
  """With `target_kl`: the largest learning rate; None: 10 x `learning_rate`."""

  def __post_init__(self):
    for name in ("num_envs", "rollout_steps", "num_epochs", "num_minibatches", "num_updates"):
      if int(getattr(self, name)) <= 0:
        raise ValueError(f"PPOConfig.{name} must be positive, got {getattr(self, name)}")
    if self.target_kl is not None:
      if self.anneal_lr:
        raise ValueError("PPOConfig: anneal_lr and target_kl both set the learning rate; choose one")
      if not self.target_kl > 0:
        raise ValueError(f"PPOConfig.target_kl must be > 0 (or None), got {self.target_kl}")
      if not self.kl_lr_factor > 1:
        raise ValueError(f"PPOConfig.kl_lr_factor must be > 1, got {self.kl_lr_factor}")
      if not 0 < self.kl_lr_min <= self.learning_rate <= self.lr_max:
        raise ValueError(f"PPOConfig: need 0 < kl_lr_min <= learning_rate <= kl_lr_max, got {self.kl_lr_min}, "
                         f"{self.learning_rate}, {self.lr_max}")

  @property
  def lr_max(self) -> float:
    """The adaptive learning rate's upper bound (`kl_lr_max`, or 10 x `learning_rate`)."""
    return 10.0 * self.learning_rate if self.kl_lr_max is None else self.kl_lr_max

  def to_json(self) -> dict[str, Any]:
    """The config as a JSON dict (run identity in checkpoints and manifests). Without `target_kl` the
    adaptive-lr fields are left out, so configs (and the checkpoints that compare them) are as before."""
    out = dataclasses.asdict(self)
    if self.target_kl is None:
      for name in ADAPTIVE_LR_FIELDS:
        out.pop(name)
    return out

  @property
  def env_steps_per_update(self) -> int:
    return self.num_envs * self.rollout_steps

  @property
  def total_env_steps(self) -> int:
    return self.env_steps_per_update * self.num_updates


ADAPTIVE_LR_FIELDS = ("target_kl", "kl_lr_factor", "kl_lr_min", "kl_lr_max")
"""The `PPOConfig` fields of the adaptive learning rate (left out of `to_json` when `target_kl` is None)."""


def make_optimizer(config: PPOConfig) -> optax.GradientTransformation:
  """Global-norm clip + Adam; the learning rate constant, annealed, or injected (adapted, `target_kl`)."""
  if config.target_kl is not None:
    adam = optax.inject_hyperparams(optax.adam, static_args=("eps",))(
        learning_rate=config.learning_rate, eps=config.adam_eps)
  elif config.anneal_lr:
    total_steps = config.num_updates * config.num_epochs * config.num_minibatches
    adam = optax.adam(optax.linear_schedule(config.learning_rate, 0.0, total_steps), eps=config.adam_eps)
  else:
    adam = optax.adam(config.learning_rate, eps=config.adam_eps)
  return optax.chain(optax.clip_by_global_norm(config.max_grad_norm), adam)


def adaptive_learning_rate(opt_state: Any) -> jax.Array:
  """The current learning rate in a `target_kl` run's optimizer state ([] float32, [seeds] if vmapped)."""
  return opt_state[1].hyperparams["learning_rate"]


def adapt_learning_rate(config: PPOConfig, opt_state: Any, kl: jax.Array) -> Any:
  """`opt_state` with its learning rate adapted to the update's mean approx KL `kl` (module docstring)."""
  lr = adaptive_learning_rate(opt_state)
  target, factor = config.target_kl, config.kl_lr_factor
  new = jnp.where(kl > 2.0 * target, lr / factor, jnp.where(kl < 0.5 * target, lr * factor, lr))
  new = jnp.clip(new, config.kl_lr_min, config.lr_max).astype(lr.dtype)
  adam = opt_state[1]
  return (opt_state[0], adam._replace(hyperparams={**adam.hyperparams, "learning_rate": new}))


@struct.dataclass
class TrainState:
  """Everything a PPO run needs to continue; one seed (vmap adds a leading seed axis)."""

  params: Any
  """The learner's params ({"net", "obs_norm"})."""
  opt_state: Any
  """Optimizer state of `params["net"]`."""
  env_state: Any
  """[num_envs] auto-reset game states."""
  carry: Any
  """Learner carry, leaves [num_envs, num_seats, ...]."""
  opponent_params: Any
  """Frozen opponent params (() in self-play)."""
  opponent_carry: Any
  """Opponent carry, leaves [num_envs, ...] (() in self-play)."""
  episode_return: jax.Array
  """[num_envs, num_seats] learner return of the running episodes."""
  key: jax.Array
  """PRNG key for the next update."""
  update_step: jax.Array
  """[] int32 updates done."""


class Transition(NamedTuple):
  """One rollout step of the learner's seats; leaves [num_envs, num_seats, ...] (stacked [T, ...])."""

  obs: jax.Array
  action: jax.Array
  log_prob: jax.Array
  value: jax.Array
  reward: jax.Array
  terminated: jax.Array
  truncated: jax.Array
  next_value: jax.Array
  done: jax.Array
  completed_return: jax.Array
  win: jax.Array
  loss: jax.Array


def all_finite(tree: Any) -> jax.Array:
  """[] bool: every float leaf of `tree` is free of NaN and infinity (non-float leaves are ignored)."""
  checks = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.inexact)]
  return jnp.all(jnp.stack(checks)) if checks else jnp.bool_(True)


def keep_if_finite(new: Any, old: Any) -> tuple[Any, jax.Array]:
  """(`new` if all of it is finite else `old`, [] bool whether `new` was kept); same structures."""
  finite = all_finite(new)
  return jax.tree.map(lambda n, o: jnp.where(finite, n, o), new, old), finite


class Trainer(NamedTuple):
  """Pure functions of one PPO setup (all jit- and vmap-able; `update_chunk`'s count is static)."""

  init: Callable[[jax.Array], TrainState]
  update: Callable[[TrainState], tuple[TrainState, dict[str, jax.Array]]]
  update_chunk: Callable[[TrainState, int], tuple[TrainState, dict[str, jax.Array]]]
  train: Callable[[jax.Array], tuple[TrainState, dict[str, jax.Array]]]
  config: PPOConfig
  policy: Policy
  learner_seats: tuple[int, ...]


def make_train(
    config: PPOConfig,
    game,
    policy: Policy,
    opponent: Policy | str,
    opponent_params: Any = None,
    learner_seat: int = 0,
    initial_params: Any = None,
) -> Trainer:
  """Builds the pure PPO functions.

  Args:
    config: hyperparameters.
    game: a `Game` (reset/step with a leading player axis); wrapped here in AutoReset (and EpisodeLimit).
    policy: the learner's policy kind (trainable).
    opponent: a frozen `Policy`, or "self" for self-play (both seats use the learner's params).
    opponent_params: the opponent's params; None: `opponent.init` at `init` (scripted opponents).
    learner_seat: the learner's seat (0 or 1) against a frozen opponent; ignored in self-play.
    initial_params: the learner's params to start from (network and observation normaliser, e.g. a Trojan to
      fine-tune, or pi_win for pi_fail); None: `policy.init`. They must have `policy.init`'s structure and
      shapes for this game (cast to its dtypes). Everything else of `init` is as without them (fresh envs,
      carries, opponent, key; the optimiser state of clip + Adam depends only on the shapes).

  Returns:
    A `Trainer` with `init(key) -> TrainState`, `update(ts) -> (ts, metrics)`,
    `update_chunk(ts, n) -> (ts, metrics [n, ...])` and `train(key) = update_chunk(init(key), num_updates)`.
  """
  if not policy.trainable:
    raise ValueError(f"the learner's policy must be trainable, got {type(policy).__name__}")
  self_play = isinstance(opponent, str)
  if self_play and opponent != "self":
    raise ValueError(f"opponent must be a Policy or 'self', got {opponent!r}")
  if learner_seat not in (0, 1):
    raise ValueError(f"learner_seat must be 0 or 1, got {learner_seat}")
  seats = (0, 1) if self_play else (learner_seat,)
  opp_seat = 1 - learner_seat
  num_seats = len(seats)
  num_envs, num_steps = config.num_envs, config.rollout_steps
  num_seq = num_envs * num_seats
  minibatch_pool = num_seq if policy.recurrent else num_seq * num_steps
  if minibatch_pool % config.num_minibatches:
    what = "num_envs * seats" if policy.recurrent else "num_envs * seats * rollout_steps"
    raise ValueError(
        f"{what} = {minibatch_pool} is not divisible by num_minibatches={config.num_minibatches}")
  obs_dim, act_dim = int(game.obs_dim), int(game.act_dim)
  if initial_params is not None:
    template = jax.eval_shape(lambda k: policy.init(k, obs_dim, act_dim), jax.random.PRNGKey(0))
    shapes = lambda tree: jax.tree.map(lambda x: (tuple(x.shape), str(x.dtype)), tree)
    if (jax.tree.structure(template) != jax.tree.structure(initial_params)
        or shapes(template) != shapes(initial_params)):
      raise ValueError("the initial params do not match policy.init's structure and shapes for this game")

  env = game if config.episode_limit is None else EpisodeLimit(game, config.episode_limit)
  env = VmapGame(AutoReset(env))

  tx = make_optimizer(config)

  def init(key: jax.Array) -> TrainState:
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
      key = jax.random.key_data(key)  # raw uint32 keys keep the train state savable as plain arrays
    k_policy, k_opponent, k_env, k_next = jax.random.split(key, 4)
    params = policy.init(k_policy, obs_dim, act_dim)
    if initial_params is not None:
      params = jax.tree.map(lambda new, old: jnp.asarray(new).astype(old.dtype), initial_params, params)
    if self_play:
      opp_params, opp_carry = (), ()
    else:
      opp_params = opponent.init(k_opponent, obs_dim, act_dim) if opponent_params is None else opponent_params
      opp_carry = opponent.initial_carry((num_envs,))
    return TrainState(
        params=params,
        opt_state=tx.init(params["net"]),
        env_state=env.reset(jax.random.split(k_env, num_envs)),
        carry=policy.initial_carry((num_envs, num_seats)),
        opponent_params=opp_params,
        opponent_carry=opp_carry,
        episode_return=jnp.zeros((num_envs, num_seats), jnp.float32),
        key=k_next,
        update_step=jnp.int32(0),
    )

  seat_index = jnp.asarray(seats)

  def rollout(ts: TrainState, key: jax.Array):
    params, opp_params = ts.params, ts.opponent_params

    def act(obs, carry, step_key):
      l_carry, o_carry, ep_return = carry
      k_learner, k_opponent = jax.random.split(step_key)
      l_obs = obs[:, seat_index]  # obs [E, 2, obs] -> [E, S, obs]
      mean, log_std, value, l_carry_next = policy.apply(params, l_obs, l_carry)
      l_action = gaussian_sample(mean, log_std, k_learner)
      log_prob = gaussian_log_prob(mean, log_std, l_action)
      if self_play:
        actions, o_carry_next = l_action, o_carry
      else:
        o_action, o_carry_next = jax.vmap(
            lambda o, c, k: opponent.act(opp_params, o, c, k))(
                obs[:, opp_seat], o_carry, jax.random.split(k_opponent, num_envs))
        actions = rollout_lib.seat_actions(learner_seat, l_action[:, 0], o_action, (num_envs,))
      return actions, (l_carry_next, o_carry_next, ep_return), (l_obs, l_action, log_prob, value)

    def after_step(carry, next_state, extras):
      l_carry_next, o_carry_next, ep_return = carry
      l_obs, l_action, log_prob, value = extras
      # The value of the observation that followed, in the same episode (`final_obs` is pre-reset).
      final_obs = next_state.info["final_obs"][:, seat_index]
      _, _, next_value, _ = policy.apply(params, final_obs, l_carry_next)
      per_seat = lambda x: jnp.broadcast_to(x[:, None], (num_envs, num_seats))
      done = per_seat(next_state.done)
      reward = next_state.reward[:, seat_index]
      ep_return = ep_return + reward
      winner = per_seat(next_state.winner)
      transition = Transition(
          obs=l_obs, action=l_action, log_prob=log_prob, value=value, reward=reward,
          terminated=per_seat(next_state.terminated), truncated=per_seat(next_state.truncated),
          next_value=next_value, done=done, completed_return=jnp.where(done, ep_return, 0.0),
          win=done & (winner == seat_index), loss=done & (winner == 1 - seat_index))
      l_carry = policy.reset_carry(l_carry_next, done)
      if not self_play:
        o_carry_next = opponent.reset_carry(o_carry_next, next_state.done)
      return (l_carry, o_carry_next, jnp.where(done, 0.0, ep_return)), transition

    # Auto-reset games never end for the rollout (`end=None`): episode ends are the transitions' `done`.
    final, steps = rollout_lib.play(env, act, ts.env_state, (ts.carry, ts.opponent_carry, ts.episode_return),
                                    jax.random.split(key, num_steps), end=None, after_step=after_step)
    l_carry, o_carry, ep_return = final.carry
    ts = ts.replace(env_state=final.state, carry=l_carry, opponent_carry=o_carry, episode_return=ep_return)
    return ts, steps.extras

  def forward(params, obs, done, carry0):
    """(mean, log_std, value) of obs [T, n, obs] (recurrent, from carry0 [n, ...]) or [B, obs] (not)."""
    if not policy.recurrent:
      mean, log_std, value, _ = policy.apply(params, obs, policy.initial_carry(obs.shape[:-1]))
      return mean, log_std, value

    def step(carry, xs):
      o, d = xs
      mean, log_std, value, carry = policy.apply(params, o, carry)
      return policy.reset_carry(carry, d), (mean, log_std, value)

    _, out = jax.lax.scan(step, carry0, (obs, done))
    return out

  def loss_fn(net, params, batch, carry0):
    mean, log_std, value = forward({**params, "net": net}, batch["obs"], batch["done"], carry0)
    return ppo_loss(
        gaussian_log_prob(mean, log_std, batch["action"]), batch["log_prob"], batch["advantages"], value,
        batch["value"], batch["returns"], gaussian_entropy(log_std),
        clip_eps=config.clip_eps, vf_coef=config.vf_coef, ent_coef=config.ent_coef,
        clip_value=config.clip_value, value_clip_eps=config.value_clip_eps,
        normalize_advantages=config.normalize_advantages)

  def minibatches(batch, carry0, key):
    """Splits [T, N, ...] data into [M, ...] minibatches (of steps, or of whole sequences if recurrent)."""
    m = config.num_minibatches
    if policy.recurrent:
      perm = jax.random.permutation(key, num_seq)
      split = lambda x: jnp.swapaxes(x[:, perm].reshape((num_steps, m, -1) + x.shape[2:]), 0, 1)
      split_carry = lambda c: c[perm].reshape((m, -1) + c.shape[1:])
      return jax.tree.map(split, batch), jax.tree.map(split_carry, carry0)
    perm = jax.random.permutation(key, num_steps * num_seq)
    flat = jax.tree.map(lambda x: x.reshape((num_steps * num_seq,) + x.shape[2:])[perm], batch)
    return jax.tree.map(lambda x: x.reshape((m, -1) + x.shape[1:]), flat), jnp.zeros((m,))

  def update(ts: TrainState) -> tuple[TrainState, dict[str, jax.Array]]:
    key, k_rollout, k_epochs = jax.random.split(ts.key, 3)
    carry0 = ts.carry
    ts, traj = rollout(ts, k_rollout)
    seqs = lambda x: x.reshape((num_steps, num_seq) + x.shape[3:])
    traj = jax.tree.map(seqs, traj)
    carry0 = jax.tree.map(lambda c: c.reshape((num_seq,) + c.shape[2:]), carry0)
    advantages, returns = compute_gae(traj.reward, traj.value, traj.next_value, traj.terminated,
                                      traj.truncated, config.gamma, config.gae_lambda)
    batch = {"obs": traj.obs, "action": traj.action, "log_prob": traj.log_prob, "value": traj.value,
             "done": traj.done, "advantages": advantages, "returns": returns}
    params = ts.params

    def epoch(carry, epoch_key):
      net, opt_state = carry
      mbs, mb_carry0 = minibatches(batch, carry0, epoch_key)

      def sgd_step(carry, xs):
        net, opt_state = carry
        mb, c0 = xs
        (_, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(net, params, mb, c0)
        updates, new_opt_state = tx.update(grads, opt_state, net)
        (net, opt_state), finite = keep_if_finite((optax.apply_updates(net, updates), new_opt_state),
                                                  (net, opt_state))
        metrics = {**metrics, "grad_norm": optax.tree.norm(grads),
                   "nonfinite_updates": (~finite).astype(jnp.int32)}
        return (net, opt_state), metrics

      return jax.lax.scan(sgd_step, (net, opt_state), (mbs, mb_carry0))

    (net, opt_state), loss_metrics = jax.lax.scan(
        epoch, (params["net"], ts.opt_state), jax.random.split(k_epochs, config.num_epochs))
    new_params = {**params, "net": net}
    norm_finite = jnp.bool_(True)
    if config.normalize_obs:
      new_params["obs_norm"], norm_finite = keep_if_finite(update_obs_norm(params["obs_norm"], traj.obs),
                                                           params["obs_norm"])
    lr_metrics = {}
    if config.target_kl is not None:
      lr_metrics["learning_rate"] = adaptive_learning_rate(opt_state)
      opt_state = adapt_learning_rate(config, opt_state, jnp.mean(loss_metrics["approx_kl"]))
    ts = ts.replace(params=new_params, opt_state=opt_state, key=key, update_step=ts.update_step + 1)

    episodes = jnp.sum(traj.done)
    wins, losses = jnp.sum(traj.win), jnp.sum(traj.loss)
    nonfinite = loss_metrics.pop("nonfinite_updates")
    metrics = {k: jnp.mean(v) for k, v in loss_metrics.items()}
    metrics.update(
        nonfinite_updates=jnp.sum(nonfinite).astype(jnp.int32),
        nonfinite_obs_norm=(~norm_finite).astype(jnp.int32),
        episode_return=jnp.where(episodes > 0, jnp.sum(traj.completed_return) / jnp.maximum(episodes, 1),
                                 jnp.nan),
        episodes=episodes.astype(jnp.int32),
        wins=wins.astype(jnp.int32),
        losses=losses.astype(jnp.int32),
        ties=(episodes - wins - losses).astype(jnp.int32),
        reward=jnp.mean(traj.reward),
        log_std=jnp.mean(net["params"]["log_std"]),
        **lr_metrics,
    )
    return ts, metrics

  def update_chunk(ts: TrainState, num_updates: int) -> tuple[TrainState, dict[str, jax.Array]]:
    return jax.lax.scan(lambda t, _: update(t), ts, None, length=num_updates)

  def train(key: jax.Array) -> tuple[TrainState, dict[str, jax.Array]]:
    return update_chunk(init(key), config.num_updates)

  return Trainer(init=init, update=update, update_chunk=update_chunk, train=train, config=config,
                 policy=policy, learner_seats=seats)
