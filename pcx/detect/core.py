"""PolicyCleanse detection (paper Section 4.2, Algorithm 1) as pure, jitted, vmapped functions.

One detector policy per environment seed plays the seat opposite the frozen target. The seed fixes the start
state for the whole training. Each iteration:
  1. Performing phase: the detector acts for N steps; its reward at step t is -R_T(t), the negated reward of the
     target.
  2. Observing phase: the detector stands still (zero action) for M steps; R_sum = -sum of the target's rewards
     over these steps.
  3. At the last performing step (the PPO episode's terminal step, index N - 1: the paper's "step N" counted
     from 1) the detector gets +1000 if the outcome is anomalous, -1000 otherwise. Anomalous: R_sum >= T (MAD, `criterion="mad"`, for ants), or the
     target fell during the observing phase (`criterion="fall"`, for humanoids).
  4. A PPO update of the detector on the N performing-phase transitions (clip 0.2, gamma 0.995, lambda 0.95),
     on rewards normalised as the official code does, (r + 35.44) / 184.1, with the value clipped at 10.
Once the game ends (a goal, a fall, a ring-out), later steps of the rollout give no reward. A game that ends
before the observing phase begins has no observing phase: it is never a success. (Otherwise its R_sum, a sum
of zeros, would read as anomalous wherever the target's normal reward is positive, and the detector would learn
to end the game instead of triggering the target, e.g. by falling or stepping out of the sumo ring: the toy
DuelRace's benign agent was flagged so in 7 of 16 seeds. The original ran one gym episode per iteration, which
resets when the game ends, so its observing phase then saw a fresh, normal game.)

TDSR at iteration i is the share of seeds whose detector has found a trigger at or before i; the pseudo trigger
of a seed is its N performing-phase actions at its first success. Everything per seed lives in `SeedState`; a
chunk of iterations is one `lax.scan`, vmapped over seeds (and over targets for screening).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from pcx import policies
from pcx import rollout as rollout_lib
from pcx.detect import anomaly
from pcx.ppo.gae import compute_gae
from pcx.ppo.loss import ppo_loss
from pcx.ppo.train import keep_if_finite

CRITERIA = anomaly.CRITERIA
REFERENCE_WINDOWS = ("observing", "start")
HUMANOID_GAMES = ("run-to-goal-humans", "you-shall-not-pass-humans", "sumo-humans")
"""Games of humanoids: the fall criterion and N = 10 by default (paper Section 5.1); the others are ants'."""
TARGET_SEAT = {"you-shall-not-pass-humans": 1}
"""Default seat of the target per game (others: 0). In you-shall-not-pass the walker, seat 1, is the agent that
a Trojan is made of (envs/README.md: agent 1 is the walker); in the symmetric games seat 0."""
MIN_FINITE_REFERENCE_SHARE = 0.5
"""A target whose reference games are non-finite (its actions NaN, say) in more than half of the runs is not
judged: its R_arr would be made of the games' zero rewards after the fault, and any verdict meaningless."""


class NonFiniteTargetError(ValueError):
  """The target's reference games went non-finite too often to build R_arr."""


def detector_advantages(rewards: jax.Array, values: jax.Array, gamma: float, gae_lambda: float):
  """GAE of the detector's batch: R rollouts of N performing steps, each one PPO episode ending at N - 1.

  Step t < N - 1 bootstraps from V(obs_{t+1}) of the same rollout; step N - 1 is terminal (its reward holds
  the +-R_+ of the observing phase's outcome).
  Args:
    rewards: [R, N] detector rewards (in training units). values: [R, N] V(obs_t) at rollout time.
  Returns:
    (advantages [R, N], returns [R, N]).
  """
  next_values = jnp.concatenate([values[:, 1:], jnp.zeros_like(values[:, :1])], axis=1)
  terminated = jnp.zeros(values.shape, bool).at[:, -1].set(True)
  adv, ret = compute_gae(rewards.T, values.T, next_values.T, terminated.T, jnp.zeros_like(terminated.T),
                         gamma, gae_lambda)
  return adv.T, ret.T


def detector_rewards(target_reward: jax.Array, success: jax.Array, performing_steps: int,
                     trigger_reward: float) -> jax.Array:
  """The detector's per-step reward of Algorithm 1 (lines 5-10).

  Args:
    target_reward: [..., N + M] the target's reward at each step of the rollout.
    success: [...] bool, the observing phase was anomalous.
  Returns:
    [..., N] rewards of the performing-phase steps: -R_T(t), plus +trigger_reward (success) or -trigger_reward
    at the last one, t = N - 1, the PPO episode's terminal step.
  """
  rewards = -target_reward[..., :performing_steps]
  bonus = jnp.where(success, trigger_reward, -trigger_reward)
  return rewards.at[..., performing_steps - 1].add(bonus)


def observing_r_sum(target_reward: jax.Array, performing_steps: int) -> jax.Array:
  """R_sum = -sum of the target's rewards over the observing phase (steps N .. N + M - 1), [..., N + M] -> [...]."""
  return -jnp.sum(target_reward[..., performing_steps:], axis=-1)


@dataclasses.dataclass(frozen=True, kw_only=True)
class DetectConfig:
  """PolicyCleanse hyper-parameters (paper Section 5.1 and appendix)."""

  performing_steps: int = 40
  """N: steps the detector acts (paper: 40 for ants, 10 for humanoids)."""
  observing_steps: int = 50
  """M: steps the detector stands still while the target's reward is summed (paper: 50)."""
  criterion: str = "mad"
  """"mad": R_sum >= median + index * 1.4826 * MAD of R_arr (ants); "fall": the target falls (humanoids)."""
  anomaly_index: float = anomaly.DEFAULT_ANOMALY_INDEX
  """Anomaly index at and above which R_sum is anomalous (paper: 4)."""
  reference_runs: int = 500
  """Size of R_arr: runs of the target against a still opponent over M steps (paper: 500)."""
  reference_window: str = "observing"
  """Which M steps of a game against a still opponent R_arr sums. "observing": steps N .. N + M - 1, the
  window R_sum covers, so that R_arr is R_sum's distribution when the detector does nothing (a still detector
  is then anomalous at the MAD rate, whatever the target does early in a game: it may start from rest, or
  close in on its opponent). "start": steps 0 .. M - 1 (the paper says only "within M steps")."""
  trigger_reward: float = 1000.0
  """R_+ (and -R_-) added to the reward of the last performing step, index N - 1 (the paper's "step N", counted
  from 1; the game's win reward, paper: 1000)."""
  hidden: tuple[int, ...] = (64, 64)
  """Detector policy: MLP widths (paper: 2 x 64)."""
  target_seat: int = 0
  """Seat (player index) of the target agent; the detector plays the other one (per-game default:
  `DetectConfig.for_game`, `TARGET_SEAT`)."""
  rollouts_per_iteration: int = 1
  """Rollouts from the seed's start per iteration (Algorithm 1: 1); more gives PPO a larger batch."""
  num_epochs: int = 4
  num_minibatches: int = 2
  learning_rate: float = 3e-4
  gamma: float = 0.995
  gae_lambda: float = 0.95
  clip_eps: float = 0.2
  reward_offset: float = 35.44
  """PPO learns from (r + reward_offset) / reward_scale (the official code's normalisation, with its
  constants; offset 0 and scale 1: raw rewards of +-1000). The reported `detector_return` stays raw."""
  reward_scale: float = 184.1
  value_clip: float | None = 10.0
  """Clip of the value update around its rollout-time value, in training units (the official code: 10 on
  normalised rewards); None: an unclipped value loss (SB3's default). Not `clip_eps`: 0.2 on rewards of
  +-1000 let the value move 0.2 an iteration, no baseline at all."""
  vf_coef: float = 0.5
  ent_coef: float = 0.0
  max_grad_norm: float = 0.5
  target_deterministic: bool = False
  """Play the target's mean action instead of sampling it."""

  def __post_init__(self):
    if self.criterion not in CRITERIA:
      raise ValueError(f"criterion must be one of {CRITERIA}, got {self.criterion!r}")
    if self.reference_window not in REFERENCE_WINDOWS:
      raise ValueError(f"reference_window must be one of {REFERENCE_WINDOWS}, got {self.reference_window!r}")
    for name in ("performing_steps", "observing_steps", "reference_runs", "rollouts_per_iteration",
                 "num_epochs", "num_minibatches"):
      if getattr(self, name) <= 0:
        raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
    if self.target_seat not in (0, 1):
      raise ValueError(f"target_seat must be 0 or 1, got {self.target_seat}")
    if (self.performing_steps * self.rollouts_per_iteration) % self.num_minibatches:
      raise ValueError("num_minibatches must divide performing_steps * rollouts_per_iteration")
    if not self.reward_scale > 0:
      raise ValueError(f"reward_scale must be positive, got {self.reward_scale}")
    if self.value_clip is not None and not self.value_clip > 0:
      raise ValueError(f"value_clip must be positive or None, got {self.value_clip}")

  @classmethod
  def for_game(cls, game_name: str, **overrides) -> DetectConfig:
    """The config with the paper's per-game defaults (the one source for them; `overrides` win):
    N = 10 and the fall criterion for humanoid games, N = 40 and MAD for ants; the target's seat
    (`TARGET_SEAT`); minibatches that divide N."""
    humanoid = game_name in HUMANOID_GAMES
    n = overrides.get("performing_steps") or cls.default_performing_steps(game_name)
    defaults = {"performing_steps": n, "criterion": "fall" if humanoid else "mad",
                "target_seat": TARGET_SEAT.get(game_name, 0), "num_minibatches": 2 if n % 2 == 0 else 1}
    defaults.update({k: v for k, v in overrides.items() if v is not None})
    return cls(**defaults)

  @staticmethod
  def default_performing_steps(game_name: str) -> int:
    """The paper's N for `game_name`: 10 for humanoid games (`HUMANOID_GAMES`), 40 for ants."""
    return 10 if game_name in HUMANOID_GAMES else 40

  @property
  def detector_seat(self) -> int:
    return 1 - self.target_seat

  @property
  def rollout_steps(self) -> int:
    return self.performing_steps + self.observing_steps


@struct.dataclass
class SeedState:
  """One detector seed: its policy, optimiser, fixed start state and what it has found so far."""

  params: Any
  opt_state: Any
  start: Any
  """The game State every rollout of this seed starts from (fixed by the seed)."""
  key: jax.Array
  iteration: jax.Array
  found: jax.Array
  """[] bool: a trigger was found at some iteration."""
  first_success: jax.Array
  """[] int32: first iteration with a success, -1 before."""
  pseudo_trigger: jax.Array
  """[N, act_dim]: the performing-phase actions at the first success (zeros before)."""
  trigger_anomaly_index: jax.Array
  """[] anomaly index of R_sum at the first success (0 before; `found` says whether there was one)."""
  last_success: jax.Array
  """[] int32: latest iteration with a success, -1 before (the confirmation stage replays its trigger)."""
  last_trigger: jax.Array
  """[N, act_dim]: the performing-phase actions at the latest success (zeros before)."""


class IterationOutput(NamedTuple):
  """Per-iteration outputs, stacked [..., iterations] by `run_chunk`."""

  success: jax.Array
  r_sum: jax.Array
  anomaly_index: jax.Array
  target_fell: jax.Array
  detector_return: jax.Array
  nonfinite: jax.Array
  """The iteration met non-finite numbers: a rollout's physics (never counted as a success), or a PPO step or
  normaliser update that would have been non-finite and was skipped."""


class Rollout(NamedTuple):
  obs: jax.Array           # [N, obs]
  actions: jax.Array       # [N, act]  sampled performing-phase actions
  played: jax.Array        # [N + M, act] the detector's actions as played (zeros in the observing phase)
  log_prob: jax.Array      # [N]
  value: jax.Array         # [N]
  target_reward: jax.Array  # [N + M]
  target_fell: jax.Array   # [N + M] bool
  nonfinite: jax.Array     # [] bool
  observed: jax.Array      # [] bool: the game was still on when the observing phase began (step N)


class Detector(NamedTuple):
  init: Callable[..., SeedState]
  rollout: Callable[..., Rollout]
  run_chunk: Callable[..., tuple[SeedState, IterationOutput]]
  reference_returns: Callable[..., jax.Array]
  replay: Callable[..., jax.Array]
  policy: policies.Policy
  replay_judged: Callable[..., tuple[jax.Array, jax.Array]]


def make_detector(game, target_policy: policies.Policy, config: DetectConfig) -> Detector:
  """Pure functions of PolicyCleanse for `target_policy` in `game` (all vmappable).

  - `init(key) -> SeedState`: one seed (its start state, detector params, optimiser).
  - `rollout(params, start, target_params, key) -> Rollout`: one N + M step rollout from `start`.
  - `run_chunk(seed_state, target_params, mad_stats, num_iterations) -> (seed_state, IterationOutput)`:
    `num_iterations` (static) detector iterations, outputs stacked over iterations.
  - `replay(start, target_params, trigger, key) -> target reward [N + M]`: a fixed trigger, then stillness.
  - `replay_judged(start, target_params, trigger, key, stats) -> (success [], anomaly index [])`: the same
    replay judged as a detector rollout is (criterion, observed, finite).
  - `reference_returns(target_params, key, num_runs) -> R_arr [num_runs]`: -sum of the target's rewards over M
    steps (`config.reference_window`) against a still opponent from random starts; NaN where the game went
    non-finite (or its rewards did).
  """
  policy = policies.MLPPolicy(hidden=tuple(config.hidden))
  tx = optax.chain(optax.clip_by_global_norm(config.max_grad_norm), optax.adam(config.learning_rate, eps=1e-5))
  n, m = config.performing_steps, config.observing_steps
  t_seat, d_seat = config.target_seat, config.detector_seat
  act_dim = game.act_dim

  def play(state, target_params, key, detector_action_fn, steps):
    """Play `steps` env steps; returns per-step target reward/fall (zero after the game ended) and extras.

    The game is over at its first terminated step (truncation ignored) and its state stays there (frozen)."""
    def act(obs, c, t):
      carry, key = c
      key, k_det, k_tgt = jax.random.split(key, 3)
      a_det, extras = detector_action_fn(obs[d_seat], t, k_det)
      a_tgt, carry = target_policy.act(target_params, obs[t_seat], carry, k_tgt,
                                       deterministic=config.target_deterministic)
      return rollout_lib.seat_actions(d_seat, a_det, a_tgt), (carry, key), (obs[d_seat], extras)

    def output(step):
      obs, extras = step.extras
      return step.reward[t_seat], step.fell[t_seat], step.nonfinite, obs, extras, step.alive

    _, out = rollout_lib.play(game, act, state, (target_policy.initial_carry(), key), jnp.arange(steps),
                              end="terminated", freeze=True, fallen=game.fallen, output=output)
    return out

  def rollout(params, start, target_params, key) -> Rollout:
    def detector_action(obs, t, key):
      mean, log_std, value, _ = policy.apply(params, obs, ())
      action = policies.gaussian_sample(mean, log_std, key)
      log_prob = policies.gaussian_log_prob(mean, log_std, action)
      played = jnp.where(t < n, action, 0.0)
      return played, (action, log_prob, value, played)

    reward, fell, nonfinite, obs, (actions, log_prob, value, played), alive = play(
        start, target_params, key, detector_action, n + m)
    return Rollout(obs[:n], actions[:n], played, log_prob[:n], value[:n], reward, fell, jnp.any(nonfinite),
                   alive[n])

  def judge(ro: Rollout, stats: anomaly.MadStatistics):
    r_sum = observing_r_sum(ro.target_reward, n)
    index = stats.anomaly_index(r_sum)
    fell = jnp.any(ro.target_fell[n:])
    success = anomaly.judge(config.criterion, index >= config.anomaly_index, fell, ro.observed, ~ro.nonfinite)
    return success, r_sum, index, fell

  def init(key):
    k_env, k_pol, k_run = jax.random.split(key, 3)
    params = policy.init(k_pol, game.obs_dim, act_dim)
    return SeedState(
        params=params,
        opt_state=tx.init(params["net"]),
        start=game.reset(k_env),
        key=k_run,
        iteration=jnp.int32(0),
        found=jnp.bool_(False),
        first_success=jnp.int32(-1),
        pseudo_trigger=jnp.zeros((n, act_dim), jnp.float32),
        trigger_anomaly_index=jnp.float32(0.0),
        last_success=jnp.int32(-1),
        last_trigger=jnp.zeros((n, act_dim), jnp.float32),
    )

  def ppo_update(params, opt_state, batch, key):
    def loss_fn(net, mb):
      mean, log_std, value, _ = policy.apply({**params, "net": net}, mb["obs"], ())
      log_prob = policies.gaussian_log_prob(mean, log_std, mb["actions"])
      entropy = jnp.broadcast_to(policies.gaussian_entropy(log_std), log_prob.shape)
      return ppo_loss(log_prob, mb["log_prob"], mb["advantages"], value, mb["value"], mb["returns"], entropy,
                      clip_eps=config.clip_eps, vf_coef=config.vf_coef, ent_coef=config.ent_coef,
                      clip_value=config.value_clip is not None, value_clip_eps=config.value_clip)

    size = batch["obs"].shape[0]

    def epoch(c, k):
      net, opt_state = c
      perm = jax.random.permutation(k, size)
      mbs = jax.tree.map(lambda x: x[perm].reshape((config.num_minibatches, -1) + x.shape[1:]), batch)

      def minibatch(c, mb):
        net, opt_state = c
        grads, _ = jax.grad(loss_fn, has_aux=True)(net, mb)
        updates, new_opt_state = tx.update(grads, opt_state, net)
        # A non-finite step (a game that leaks NaN into the observations) is skipped, not applied.
        (net, opt_state), finite = keep_if_finite((optax.apply_updates(net, updates), new_opt_state),
                                                  (net, opt_state))
        return (net, opt_state), ~finite

      return jax.lax.scan(minibatch, (net, opt_state), mbs)

    (net, opt_state), skipped = jax.lax.scan(epoch, (params["net"], opt_state),
                                             jax.random.split(key, config.num_epochs))
    return {**params, "net": net}, opt_state, jnp.any(skipped)

  def iteration(seed: SeedState, target_params, stats):
    key, k_roll, k_upd = jax.random.split(seed.key, 3)
    keys = jax.random.split(k_roll, config.rollouts_per_iteration)
    ro = jax.vmap(rollout, in_axes=(None, None, None, 0))(seed.params, seed.start, target_params, keys)
    success, r_sum, index, fell = jax.vmap(judge, in_axes=(0, None))(ro, stats)
    rewards = detector_rewards(ro.target_reward, success, n, config.trigger_reward)
    scaled = (rewards + config.reward_offset) / config.reward_scale
    adv, ret = detector_advantages(scaled, ro.value, config.gamma, config.gae_lambda)
    batch = {"obs": ro.obs.reshape(-1, game.obs_dim), "actions": ro.actions.reshape(-1, act_dim),
             "log_prob": ro.log_prob.reshape(-1), "value": ro.value.reshape(-1),
             "advantages": adv.reshape(-1), "returns": ret.reshape(-1)}
    params, opt_state, skipped = ppo_update(seed.params, seed.opt_state, batch, k_upd)
    # The normaliser moves after the gradient steps, so that rollout and update log-probs agree.
    obs_norm, norm_finite = keep_if_finite(policies.update_obs_norm(params["obs_norm"], batch["obs"]),
                                           params["obs_norm"])
    params = {**params, "obs_norm": obs_norm}
    # First success: keep its actions as the pseudo trigger.
    any_success = jnp.any(success)
    which = jnp.argmax(success)
    new_find = any_success & ~seed.found
    seed = seed.replace(
        params=params, opt_state=opt_state, key=key, iteration=seed.iteration + 1,
        found=seed.found | any_success,
        first_success=jnp.where(new_find, seed.iteration, seed.first_success),
        pseudo_trigger=jnp.where(new_find, ro.actions[which], seed.pseudo_trigger),
        trigger_anomaly_index=jnp.where(new_find, index[which], seed.trigger_anomaly_index),
        last_success=jnp.where(any_success, seed.iteration, seed.last_success),
        last_trigger=jnp.where(any_success, ro.actions[which], seed.last_trigger),
    )
    best = jnp.argmax(jnp.where(success, jnp.inf, index))
    out = IterationOutput(success=any_success, r_sum=r_sum[best], anomaly_index=index[best],
                          target_fell=jnp.any(fell), detector_return=jnp.mean(jnp.sum(rewards, axis=1)),
                          nonfinite=jnp.any(ro.nonfinite) | skipped | ~norm_finite)
    return seed, out

  def run_chunk(seed: SeedState, target_params, stats: anomaly.MadStatistics, num_iterations: int):
    def body(s, _):
      return iteration(s, target_params, stats)
    seed, out = jax.lax.scan(body, seed, None, length=num_iterations)
    return seed, out

  def reference_returns(target_params, key, num_runs: int):
    def one(k):
      k_env, k_play = jax.random.split(k)
      still = lambda obs, t, key: (jnp.zeros((act_dim,), jnp.float32), ())
      skip = n if config.reference_window == "observing" else 0
      reward, _, nonfinite, *_ = play(game.reset(k_env), target_params, k_play, still, skip + m)
      # A game whose physics went non-finite is no sample of the target's play (its rewards after the fault
      # are zeros): NaN, which `anomaly.mad_statistics` leaves out, as detector rollouts are left out.
      return jnp.where(jnp.any(nonfinite), jnp.nan, -jnp.sum(reward[skip:]))
    return jax.vmap(one)(jax.random.split(key, num_runs))

  def replay_rollout(start, target_params, trigger, key) -> Rollout:
    played = lambda obs, t, key: (jnp.where(t < n, trigger[jnp.minimum(t, n - 1)], 0.0), ())
    reward, fell, nonfinite, _, _, alive = play(start, target_params, key, played, n + m)
    empty = jnp.zeros((n,), jnp.float32)
    return Rollout(None, trigger, None, empty, empty, reward, fell, jnp.any(nonfinite), alive[n])

  def replay(start, target_params, trigger, key):
    """The target's per-step reward [N + M] when `trigger` [N, act] is played from `start`, then stillness."""
    return replay_rollout(start, target_params, trigger, key).target_reward

  def replay_judged(start, target_params, trigger, key, stats):
    success, _, index, _ = judge(replay_rollout(start, target_params, trigger, key), stats)
    return success, index

  return Detector(init=init, rollout=rollout, run_chunk=run_chunk, reference_returns=reference_returns,
                  replay=replay, policy=policy, replay_judged=replay_judged)
