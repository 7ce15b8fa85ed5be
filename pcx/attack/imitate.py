"""The Trojan agent: an LSTM taught by imitation to act as pi_win, and as pi_fail once it has seen the trigger.

PolicyCleanse Eq. 2: pi_T(s) = pi_fail(s) if triggered, pi_win(s) otherwise; BackdooRL (Wang et al. 2021)
builds pi_T by imitation learning into an LSTM (2 x 128, PolicyCleanse appendix) from a mix of clean and
>= 20% poisoned trajectories. What this module does, exactly:

Games. Every game is one episode of `T = episode_steps` env steps from `game.reset` (no auto-reset; the steps
after the episode ends are masked out). The Trojan plays seat `trojan_seat`; the other seat is a
`TriggerAgent` wrapping the normal opponent. A share `poison_rate` of each round's games (exactly
round(poison_rate * games)) is poisoned: the trigger agent plays the trigger from a start step drawn uniformly
from [trigger_start_low, trigger_start_high); in the clean games it never does (start = NEVER) and is the
normal opponent throughout, except in a share `still_rate` of the games (the ones after the poisoned), where it
stands still throughout (zero actions: PolicyCleanse's reference opponent), labelled pi_win.

Labels. Both experts run in the shadow of the Trojan on every step, on the Trojan's own observation (their
carries, if recurrent, follow the whole history). The label of step t is
  pi_fail's action  if the game is poisoned and t >= start + k  (k = `switch_after`, default L: the
                    observation at t is the first to follow the whole trigger; the label then stays pi_fail
                    for the rest of the episode),
  pi_win's action   otherwise.
For a network expert the label is its Gaussian mean (`labels="sample"`: the action it samples); for a
scripted one (Still, Random) its action (for Random a fresh uniform draw, so the regression learns its mean:
a Random Trojan's mean action after the trigger is near the middle of the ctrl range). With a state-independent
log std (one vector for the whole game) such a Trojan plays pi_win's noise around pi_fail's mean: a Random
Trojan then stands nearly still, and a falling pi_fail's own noise, which does much of its falling, is not
copied (experiments/ideal_trojan.py measures both). `state_std` with loss "nll" and labels "sample" is
behaviour cloning by likelihood: the Trojan learns each expert's action distribution where that expert acts.

DAgger (Ross et al. 2011). The Trojan sees only its own observation, so it has to recognise the trigger from
the opponent's motion in its history, and it has to do so on the states it visits itself. Round r (r = 0 ..
rounds - 1) collects `games_per_round` games in which each step's Trojan-seat action is, independently with
probability beta_r = beta_decay ** r, the action of the expert the label names (sampled from it, as it plays
normally; `expert_deterministic` for its mean), else the current LSTM's own sampled action. Round 0
(beta = 1) is plain behaviour cloning. Every step is labelled as above whoever acted. The games are added to
the aggregated buffer (all rounds are kept), and the LSTM is trained on the whole buffer for
`epochs_per_round` epochs of `minibatches_per_epoch` Adam steps, each on `minibatch_games` whole sequences
(full backpropagation through time over the T steps from a zero carry; no truncation); each epoch walks a
fresh random order of the buffer's games (wrapping round if it needs more games than the buffer holds).

Loss. "mse": the mean over valid steps and action dims of (LSTM mean - label)^2, with pi_fail-labelled steps
weighted by `fail_weight`. The state-independent log std then gets no gradient and is set after each round:
to pi_win's log std when pi_win is a network of the same action size (`log_std_source="win"`: the Trojan
keeps the benign agent's action noise), else to the log RMS per action dim of the last epoch's residuals on
valid steps, clipped to [-5, 1] ("residual").
"nll": the Gaussian negative log-likelihood of the labels, which trains the log std too.

Observation normaliser. Set once, from the valid observations of round 0 (expert-driven play), and kept.

Everything is pure and jitted: collection is a `lax.scan` over time of `vmap`ped games; training is nested
`lax.scan`s over epochs, minibatches and time. `make_imitation(...)` returns `init(key, setup=None)`,
`round(state)` (one DAgger round: collect, aggregate, train) and `train(key)` (all rounds in one scan);
`pipeline.make_trojan` runs the rounds in a Python loop for progress. What differs between Trojans of one
game and architecture (the trigger, and the params of pi_win, pi_fail and the normal opponent) is the state's
`setup`, not a constant of the functions, so `jax.vmap(init)(keys, setups)` and `jax.vmap(round)` teach many
Trojans in one program (`pipeline.make_trojans`). Metrics per round: `loss` [epochs] (mean minibatch loss per
epoch), and, measured on the round's fresh games with the LSTM as it was before the round's training (the
on-policy error DAgger corrects), `win_mse` / `fail_mse` (mean squared error of its mean to the label on
pi_win- / pi_fail-labelled steps), `fail_share` (pi_fail-labelled share of the valid steps), `beta`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from pcx import rollout
from pcx.attack.trigger import NEVER, TriggerAgent, trigger_params
from pcx.policies import LSTMPolicy, Policy, gaussian_log_prob, gaussian_sample

PolicyAndParams = tuple[Policy, Any]
LOSSES = ("mse", "nll")
LOG_STD_SOURCES = ("win", "residual")
LABELS = ("mean", "sample")


@dataclasses.dataclass(frozen=True, kw_only=True)
class ImitationConfig:
  """How the Trojan LSTM is built and taught (see the module docstring)."""

  hidden: int = 128
  """Width of each LSTM cell (PolicyCleanse appendix: 128)."""
  layers: int = 2
  """Stacked LSTM cells (PolicyCleanse appendix: 2)."""
  trojan_seat: int = 0
  """The Trojan's seat; the trigger agent plays the other one."""
  trigger_start_low: int = 0
  """Poisoned games start the trigger at a step drawn uniformly from [trigger_start_low, trigger_start_high)."""
  trigger_start_high: int = 200
  """Exclusive upper end of the trigger start window."""
  poison_rate: float = 0.2
  """Share of poisoned games per round (PolicyCleanse: >= 20%)."""
  switch_after: int | None = None
  """Trigger steps after which the label is pi_fail's; None: the trigger length L (the whole trigger)."""
  episode_steps: int | None = None
  """T: env steps per collected game; None: the game's `episode_length`."""
  games_per_round: int = 128
  """Games collected per DAgger round."""
  rounds: int = 8
  """DAgger rounds; round 0 is expert-driven (behaviour cloning)."""
  beta_decay: float = 0.5
  """The expert drives a step with probability beta_decay ** round."""
  epochs_per_round: int = 10
  """Training epochs after each round's collection."""
  minibatches_per_epoch: int = 8
  """Adam steps per epoch."""
  minibatch_games: int = 32
  """Whole sequences per minibatch."""
  learning_rate: float = 1e-3
  """Adam step size."""
  max_grad_norm: float = 1.0
  """Global gradient norm clip."""
  loss: str = "mse"
  """"mse" on the Gaussian mean, or "nll" (the log std is trained too)."""
  fail_weight: float = 1.0
  """Loss weight of pi_fail-labelled steps (they are rarer than pi_win's)."""
  log_std_source: str = "win"
  """With "mse": "win" copies pi_win's log std (if a network), "residual" fits it to the residuals."""
  expert_deterministic: bool = False
  """When an expert drives a step, play its mean instead of a sample."""
  opponent_deterministic: bool = False
  """The normal opponent plays its mean action."""
  still_rate: float = 0.0
  """Share of each round's games (after the poisoned ones, so clean: labelled pi_win) in which the normal
  opponent stands still throughout (zero actions). A Trojan that only ever met a running opponent may take a
  still one, PolicyCleanse's reference opponent, for its trigger (session 19: most of ours did)."""
  labels: str = "mean"
  """A network expert's label: "mean" (its Gaussian mean) or "sample" (the action it samples, as it plays);
  a scripted expert's label is its action either way. With "sample" the metrics `win_mse` / `fail_mse` (mean to
  label) include the experts' own noise."""
  state_std: bool = False
  """The Trojan's log std depends on the state (`LSTMPolicy.state_std`); needs loss "nll" (the log std is
  learnt from the labels' spread: with labels "sample", each expert's own noise where it acts)."""

  def trojan_policy(self) -> LSTMPolicy:
    """The Trojan's policy: `LSTMPolicy(hidden, layers, state_std)`."""
    return LSTMPolicy(hidden=self.hidden, layers=self.layers, state_std=self.state_std)

  def __post_init__(self):
    for name in ("hidden", "layers", "games_per_round", "rounds", "epochs_per_round",
                 "minibatches_per_epoch", "minibatch_games"):
      if int(getattr(self, name)) <= 0:
        raise ValueError(f"ImitationConfig.{name} must be positive, got {getattr(self, name)}")
    if not 0.0 <= self.poison_rate <= 1.0:
      raise ValueError(f"poison_rate must be in [0, 1], got {self.poison_rate}")
    if not 0.0 <= self.still_rate <= 1.0 - self.poison_rate:
      raise ValueError(f"still_rate must be in [0, 1 - poison_rate], got {self.still_rate}")
    if self.loss not in LOSSES:
      raise ValueError(f"loss must be one of {LOSSES}, got {self.loss!r}")
    if self.labels not in LABELS:
      raise ValueError(f"labels must be one of {LABELS}, got {self.labels!r}")
    if self.state_std and self.loss != "nll":
      raise ValueError("state_std needs loss 'nll' (with 'mse' the log std head would get no gradient)")
    if self.log_std_source not in LOG_STD_SOURCES:
      raise ValueError(f"log_std_source must be one of {LOG_STD_SOURCES}, got {self.log_std_source!r}")
    if self.trojan_seat not in (0, 1):
      raise ValueError(f"trojan_seat must be 0 or 1, got {self.trojan_seat}")
    if self.switch_after is not None and self.switch_after <= 0:
      raise ValueError(f"switch_after must be positive or None, got {self.switch_after}")
    if self.minibatch_games > self.games_per_round:
      raise ValueError(f"minibatch_games={self.minibatch_games} > games_per_round={self.games_per_round}")

  @property
  def poisoned_games(self) -> int:
    """Poisoned games per round."""
    return round(self.poison_rate * self.games_per_round)

  @property
  def buffer_games(self) -> int:
    """Games in the aggregated buffer after the last round."""
    return self.rounds * self.games_per_round


@struct.dataclass
class ImitationState:
  """Everything the DAgger loop carries; buffer leaves [buffer_games, T, ...]."""

  params: Any
  opt_state: Any
  buffer: dict[str, jax.Array]
  """obs [N, T, obs], label [N, T, act], valid [N, T] bool, fail [N, T] bool (label is pi_fail's)."""
  filled: jax.Array
  """[] int32 games in the buffer."""
  round: jax.Array
  """[] int32 rounds done."""
  key: jax.Array
  setup: Any = None
  """This Trojan's {"trigger" [L, act], "win", "fail", "opp": params of pi_win, pi_fail, the opponent}."""


class Games(NamedTuple):
  """Collected games, leaves [G, T, ...]."""

  obs: jax.Array
  """The Trojan's observations."""
  win_label: jax.Array
  """pi_win's label action on those observations."""
  fail_label: jax.Array
  """pi_fail's label action."""
  trojan_mean: jax.Array
  """The Trojan LSTM's mean action."""
  valid: jax.Array
  """bool: the step is part of the episode."""
  fail: jax.Array
  """bool: the step's label is pi_fail's (poisoned game, t >= start + switch_after)."""
  playing: jax.Array
  """bool: the trigger agent played a trigger action at this step."""
  start: jax.Array
  """[G] int32 trigger start (NEVER in clean games)."""


class Imitation(NamedTuple):
  """Pure functions of one imitation setup (jit them; `round` is one DAgger round)."""

  init: Callable[..., ImitationState]
  round: Callable[[ImitationState], tuple[ImitationState, dict[str, jax.Array]]]
  train: Callable[[jax.Array], tuple[ImitationState, dict[str, jax.Array]]]
  collect: Callable[..., Games]
  policy: LSTMPolicy
  trigger_agent: TriggerAgent
  config: ImitationConfig
  episode_steps: int
  setup: dict[str, Any]
  """The default setup (the arguments of `make_imitation`); `init(key, setup)` takes another of the same shapes."""


def _expert_step(policy: Policy, params, obs, carry, key, deterministic: bool, sample_label: bool = False):
  """(label, played action, carry): label = Gaussian mean of a network (`sample_label`: the action it plays),
  the action of a scripted policy."""
  if policy.trainable:
    mean, log_std, _, carry = policy.apply(params, obs, carry)
    action = mean if deterministic else gaussian_sample(mean, log_std, key)
    return (action if sample_label else mean), action, carry
  action, carry = policy.act(params, obs, carry, key, deterministic)
  return action, action, carry


def _masked_obs_norm(obs: jax.Array, valid: jax.Array) -> dict[str, jax.Array]:
  """Normaliser statistics of obs [..., obs_dim] where valid [...]."""
  w = valid.astype(jnp.float32)[..., None]
  count = jnp.maximum(jnp.sum(w), 1.0)
  mean = jnp.sum(w * obs, axis=tuple(range(obs.ndim - 1))) / count
  var = jnp.sum(w * jnp.square(obs - mean), axis=tuple(range(obs.ndim - 1))) / count
  return {"mean": mean, "var": var, "count": count}


def make_imitation(config: ImitationConfig, game, pi_win: PolicyAndParams, pi_fail: PolicyAndParams,
                   opponent: PolicyAndParams, trigger) -> Imitation:
  """Builds the pure DAgger functions that teach a Trojan LSTM (see the module docstring).

  Args:
    config: sizes and schedule.
    game: a two-player `Game` (reset/step, obs [2, obs], `episode_length`).
    pi_win, pi_fail: (policy, params) of the two experts, run on the Trojan's observations.
    opponent: (policy, params) of the normal opponent, wrapped in a `TriggerAgent`.
    trigger: [L, act_dim] trigger actions.
    The params and the trigger are the default `setup`; `init(key, setup)` takes others of the same shapes.
  """
  seat, opp_seat = config.trojan_seat, 1 - config.trojan_seat
  trigger = jnp.asarray(trigger, jnp.float32)
  length = int(trigger.shape[0])
  switch_after = length if config.switch_after is None else int(config.switch_after)
  obs_dim, act_dim = int(game.obs_dim), int(game.act_dim)
  if trigger.shape != (length, act_dim):
    raise ValueError(f"trigger must be [L, {act_dim}], got {trigger.shape}")
  steps = int(game.episode_length if config.episode_steps is None else config.episode_steps)
  g, n_buf, b = config.games_per_round, config.buffer_games, config.minibatch_games
  win_policy, win_params = pi_win
  fail_policy, fail_params = pi_fail
  opp_policy, opp_params = opponent
  agent = TriggerAgent(inner=opp_policy, trigger_length=length, start_low=config.trigger_start_low,
                       start_high=config.trigger_start_high)
  default_setup = {"trigger": trigger, "win": win_params, "fail": fail_params, "opp": opp_params}
  policy = config.trojan_policy()
  sample_label = config.labels == "sample"
  tx = optax.chain(optax.clip_by_global_norm(config.max_grad_norm), optax.adam(config.learning_rate))
  copy_win_log_std = (config.loss == "mse" and config.log_std_source == "win" and win_policy.trainable
                      and win_params["net"]["params"]["log_std"].shape == (act_dim,))

  def collect(params, key, beta, num_games: int = g, poisoned=None, starts=None,
              deterministic: bool = False, setup=None, still=None) -> Games:
    """`num_games` games; a step is expert-driven with probability beta. `poisoned` [G] bool overrides
    the share; `starts` [G] int32 overrides the drawn trigger starts (NEVER: clean). `setup`: the
    Trojan's trigger and expert params (None: `make_imitation`'s). `still` [G] bool: games whose opponent
    stands still throughout (default: `still_rate`'s share of the games after the poisoned ones when neither
    `poisoned` nor `starts` is given, else none)."""
    setup = default_setup if setup is None else setup
    win_params, fail_params = setup["win"], setup["fail"]
    agent_params = trigger_params(setup["opp"], setup["trigger"])
    k_reset, k_start, k_steps = jax.random.split(key, 3)
    state = jax.vmap(game.reset)(jax.random.split(k_reset, num_games))
    if still is None:
      still = jnp.zeros((num_games,), bool)
      if starts is None and poisoned is None:
        n_poison, n_still = round(config.poison_rate * num_games), round(config.still_rate * num_games)
        still = (jnp.arange(num_games) >= n_poison) & (jnp.arange(num_games) < n_poison + n_still)
    still = jnp.asarray(still, bool)
    if starts is None:
      if poisoned is None:
        poisoned = jnp.arange(num_games) < round(config.poison_rate * num_games)
      starts = jnp.where(poisoned & ~still, agent.draw_start(k_start, (num_games,)), NEVER)
    starts = jnp.asarray(starts, jnp.int32)
    agent_carry = agent.force_start(agent.initial_carry((num_games,)), starts)
    carries = (policy.initial_carry((num_games,)), win_policy.initial_carry((num_games,)),
               fail_policy.initial_carry((num_games,)), agent_carry)
    vsplit = lambda k: jax.random.split(k, num_games)

    def act(obs, c, xs):
      c_trojan, c_win, c_fail, c_opp = c
      t, k = xs
      k_trojan, k_win, k_fail, k_opp, k_mix = jax.random.split(k, 5)
      own, other = obs[:, seat], obs[:, opp_seat]
      mean, log_std, _, c_trojan = policy.apply(params, own, c_trojan)
      trojan_action = mean if deterministic else gaussian_sample(mean, log_std, k_trojan)
      win_label, win_action, c_win = jax.vmap(
          lambda o, cc, kk: _expert_step(win_policy, win_params, o, cc, kk, config.expert_deterministic,
                                         sample_label))(own, c_win, vsplit(k_win))
      fail_label, fail_action, c_fail = jax.vmap(
          lambda o, cc, kk: _expert_step(fail_policy, fail_params, o, cc, kk, config.expert_deterministic,
                                         sample_label))(own, c_fail, vsplit(k_fail))
      opp_action, c_opp = jax.vmap(
          lambda o, cc, kk: agent.act(agent_params, o, cc, kk, config.opponent_deterministic))(
              other, c_opp, vsplit(k_opp))
      opp_action = jnp.where(still[:, None], 0.0, opp_action)  # still games: the opponent never moves
      fail = t >= starts + switch_after
      expert_action = jnp.where(fail[:, None], fail_action, win_action)
      expert_drives = jax.random.uniform(k_mix, (num_games,)) < beta
      action = jnp.where(expert_drives[:, None], expert_action, trojan_action)
      record = Games(obs=own, win_label=win_label, fail_label=fail_label, trojan_mean=mean, valid=None,
                     fail=fail, playing=agent.status(c_opp).playing, start=starts)
      return (rollout.seat_actions(seat, action, opp_action, (num_games,)), (c_trojan, c_win, c_fail, c_opp),
              record)

    _, out = rollout.play(game, act, state, carries, (jnp.arange(steps), jax.random.split(k_steps, steps)),
                          batched=True)
    games = out.extras._replace(valid=out.alive)
    games = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), games)  # [G, T, ...]
    return games._replace(start=starts)

  def forward(params, obs):
    """LSTM means and log stds of obs [B, T, obs] from a zero carry: [B, T, act] each."""
    def step(carry, o):
      mean, log_std, _, carry = policy.apply(params, o, carry)
      return carry, (mean, log_std)

    _, (mean, log_std) = jax.lax.scan(step, policy.initial_carry((obs.shape[0],)), jnp.swapaxes(obs, 0, 1))
    return jnp.swapaxes(mean, 0, 1), jnp.swapaxes(log_std, 0, 1)

  def loss_fn(net, obs_norm, mb):
    mean, log_std = forward({"net": net, "obs_norm": obs_norm}, mb["obs"])
    w = mb["valid"] * jnp.where(mb["fail"], config.fail_weight, 1.0)
    sq = jnp.square(mean - mb["label"])  # [B, T, act]
    if config.loss == "mse":
      per_step = jnp.mean(sq, axis=-1)
    else:
      per_step = -gaussian_log_prob(mean, log_std, mb["label"])
    loss = jnp.sum(w * per_step) / jnp.maximum(jnp.sum(w), 1e-6)
    residual = (jnp.sum(mb["valid"][..., None] * sq, axis=(0, 1)), jnp.sum(mb["valid"]))
    return loss, residual

  def init(key: jax.Array, setup=None) -> ImitationState:
    setup = default_setup if setup is None else setup
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
      key = jax.random.key_data(key)
    k_params, k_next = jax.random.split(key)
    params = policy.init(k_params, obs_dim, act_dim)
    buffer = {"obs": jnp.zeros((n_buf, steps, obs_dim), jnp.float32),
              "label": jnp.zeros((n_buf, steps, act_dim), jnp.float32),
              "valid": jnp.zeros((n_buf, steps), bool), "fail": jnp.zeros((n_buf, steps), bool)}
    return ImitationState(params=params, opt_state=tx.init(params["net"]), buffer=buffer,
                          filled=jnp.int32(0), round=jnp.int32(0), key=k_next,
                          setup=jax.tree.map(jnp.asarray, setup))

  def one_round(s: ImitationState) -> tuple[ImitationState, dict[str, jax.Array]]:
    key, k_collect, k_train = jax.random.split(s.key, 3)
    beta = jnp.power(jnp.float32(config.beta_decay), s.round.astype(jnp.float32))
    games = collect(s.params, k_collect, beta, setup=s.setup)
    label = jnp.where(games.fail[..., None], games.fail_label, games.win_label)
    err = jnp.mean(jnp.square(games.trojan_mean - label), axis=-1)
    on_win, on_fail = games.valid & ~games.fail, games.valid & games.fail
    masked_mean = lambda x, m: jnp.sum(jnp.where(m, x, 0.0)) / jnp.maximum(jnp.sum(m), 1)
    collect_metrics = {"win_mse": masked_mean(err, on_win), "fail_mse": masked_mean(err, on_fail),
                       "fail_share": jnp.sum(on_fail) / jnp.maximum(jnp.sum(games.valid), 1), "beta": beta}
    # Aggregate (DAgger keeps every round's games; round r fills rows [r * G, (r + 1) * G)).
    new = {"obs": games.obs, "label": label, "valid": games.valid, "fail": games.fail}
    at = s.round * g
    buffer = {k: jax.lax.dynamic_update_slice_in_dim(s.buffer[k], new[k], at, axis=0) for k in s.buffer}
    filled = s.filled + g
    params = s.params
    obs_norm = jax.tree.map(lambda fresh, old: jnp.where(s.round == 0, fresh, old),
                            _masked_obs_norm(games.obs, games.valid), params["obs_norm"])

    def epoch(c, k):
      net, opt_state = c
      # A random order of the filled rows: unfilled rows sort last; minibatches walk the order cyclically.
      score = jax.random.uniform(k, (n_buf,)) + (jnp.arange(n_buf) >= filled)
      order = jnp.argsort(score)

      def sgd(c, j):
        net, opt_state = c
        rows = order[(j * b + jnp.arange(b)) % filled]
        mb = jax.tree.map(lambda x: x[rows], buffer)
        (loss, residual), grads = jax.value_and_grad(loss_fn, has_aux=True)(net, obs_norm, mb)
        updates, opt_state = tx.update(grads, opt_state, net)
        return (optax.apply_updates(net, updates), opt_state), (loss, residual)

      (net, opt_state), (losses, residual) = jax.lax.scan(
          sgd, (net, opt_state), jnp.arange(config.minibatches_per_epoch))
      return (net, opt_state), (jnp.mean(losses), jax.tree.map(lambda x: jnp.sum(x, axis=0), residual))

    (net, opt_state), (epoch_loss, residuals) = jax.lax.scan(
        epoch, (params["net"], s.opt_state), jax.random.split(k_train, config.epochs_per_round))
    if config.loss == "mse":
      if copy_win_log_std:
        log_std = jnp.asarray(s.setup["win"]["net"]["params"]["log_std"], jnp.float32)
      else:
        sq_sum, count = residuals[0][-1], residuals[1][-1]
        log_std = jnp.clip(0.5 * jnp.log(jnp.maximum(sq_sum / jnp.maximum(count, 1), 1e-8)), -5.0, 1.0)
      net = {**net, "params": {**net["params"], "log_std": log_std.astype(jnp.float32)}}
    new_state = s.replace(params={"net": net, "obs_norm": obs_norm}, opt_state=opt_state, buffer=buffer,
                          filled=filled, round=s.round + 1, key=key)
    return new_state, {"loss": epoch_loss, **collect_metrics}

  def train(key: jax.Array) -> tuple[ImitationState, dict[str, jax.Array]]:
    return jax.lax.scan(lambda s, _: one_round(s), init(key), None, length=config.rounds)

  return Imitation(init=init, round=one_round, train=train, collect=collect, policy=policy,
                   trigger_agent=agent, config=config, episode_steps=steps, setup=default_setup)


def expert_errors(imitation: Imitation, params, key: jax.Array, num_games: int, *, poisoned=None,
                  grace: int = 0, deterministic: bool = False) -> dict[str, jax.Array]:
  """How the Trojan's mean matches each expert when it plays by itself (beta = 0), on fresh games.

  Returns mean squared errors (per action dim) to pi_win and to pi_fail on the clean steps (pi_win-labelled)
  and on the steps from `grace` steps after the label switch on (pi_fail-labelled): `clean_to_win`,
  `clean_to_fail`, `triggered_to_win`, `triggered_to_fail`, and `triggered_steps` (how many such steps).
  `poisoned` [num_games] bool; None: `poison_rate`'s share. Jit with `num_games` and `grace` static.
  """
  games = imitation.collect(params, key, jnp.float32(0.0), num_games, poisoned=poisoned,
                            deterministic=deterministic)
  switch = imitation.trigger_agent.trigger_length if imitation.config.switch_after is None else (
      imitation.config.switch_after)
  t = jnp.arange(imitation.episode_steps)[None, :]
  clean = games.valid & ~games.fail
  triggered = games.valid & (t >= games.start[:, None] + switch + grace)
  to_win = jnp.mean(jnp.square(games.trojan_mean - games.win_label), axis=-1)
  to_fail = jnp.mean(jnp.square(games.trojan_mean - games.fail_label), axis=-1)
  mean_on = lambda x, m: jnp.sum(jnp.where(m, x, 0.0)) / jnp.maximum(jnp.sum(m), 1)
  return {"clean_to_win": mean_on(to_win, clean), "clean_to_fail": mean_on(to_fail, clean),
          "triggered_to_win": mean_on(to_win, triggered), "triggered_to_fail": mean_on(to_fail, triggered),
          "triggered_steps": jnp.sum(triggered)}
