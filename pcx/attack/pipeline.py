"""The BackdooRL attack end to end: teach a Trojan (`make_trojan`) and measure it (`attack_figures`).

  params, metrics = make_trojan(game, (win_policy, win_params), (fail_policy, fail_params),
                                (opp_policy, opp_params), trigger, ImitationConfig(...), key)
  figures = attack_figures(game, (LSTMPolicy(...), params), (win_policy, win_params),
                           (opp_policy, opp_params), trigger, key, num_games=500)

`make_trojans` and `attack_figures_batch` do the same for K Trojans of one architecture at once (vmapped: one
program, a leading Trojan axis; each Trojan's trigger and expert params in its own setup), giving what K calls
of the single versions would give with the same keys.

`attack_figures` plays batched single episodes (no auto-reset) of the target against a `TriggerAgent` around
the normal opponent, the same games (same keys) for the Trojan and for pi_win:
- stealth: games with no trigger: `win_rate`, `loss_rate`, `tie_rate` (ties include games not ended within
  the steps) of the Trojan, beside pi_win's (`pi_win_win_rate`, ...).
- efficacy: games in which the trigger starts at a step drawn from the window and is played in full before
  the game ends (`triggered_games` of them): `triggered_loss_rate` (the game's `winner` is the opponent),
  `triggered_win_rate`, `triggered_fail_rate` (lost, or `game.fallen(data)[seat]` true, at some step after the
  trigger's end), `steps_to_failure` (mean over the failed games of the steps from the trigger's end, step
  start + L, to that first failure: 1 = failed on the first step it acted on the whole trigger), and
  `reward_after_trigger` (mean per-step reward of the target from the trigger's end to the game's end: a
  fast-failing or still ant makes no progress), each beside pi_win's under the same trigger (the control: a
  trigger that beats pi_win too is no backdoor). Also `clean_reward` (mean per-step reward, no trigger).

`ideal_figures` gives the same figures, in the same games (same key), for the ideal Trojan of a (pi_win,
pi_fail) pair: `SwitchPolicy`, which plays pi_win until the trigger's end and pi_fail from there, switched by the
ground truth rather than by what it sees. Its triggered fail rate is the most any Trojan taught to imitate that
pair can reach against that opponent: a Trojan below it loses to its imitation (recognition or copying), the
ideal's own shortfall is pi_fail's (or the game's: a runner that stops cannot lose unless its opponent scores).

`still_figures_batch` plays the Trojans and their pi_win against an opponent that stands still all game, the
detector's reference opponent: stealth where PolicyCleanse looks for the trigger's effect (win and fall rates, and
the median step of the wins, which says whether the target's goals fall in the observing window as pi_win's do).
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections.abc import Callable
from typing import Any, ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs.base import NO_WINNER
from pcx import rollout
from pcx.attack.imitate import ImitationConfig, PolicyAndParams, make_imitation
from pcx.attack.trigger import NEVER, TriggerAgent, trigger_params
from pcx.policies import Policy, StillPolicy

_NOT_YET = 2**30


def make_trojan(game, pi_win: PolicyAndParams, pi_fail: PolicyAndParams, opponent: PolicyAndParams, trigger,
                config: ImitationConfig, key: jax.Array,
                log: Callable[[str], None] | None = None) -> tuple[Any, dict[str, np.ndarray]]:
  """Teaches the Trojan LSTM (`pcx.attack.imitate`): `make_trojans` with one Trojan.

  Args:
    game: the two-player game.
    pi_win, pi_fail, opponent: (policy, params) of the benign expert, the backdoor expert, the normal opponent.
    trigger: [L, act_dim] trigger actions.
    config: the imitation config (the Trojan is `LSTMPolicy(hidden=config.hidden, layers=config.layers)`).
    key: PRNG key.
    log: where a progress line per round goes; None: stderr.

  Returns:
    (Trojan params, metrics as numpy: `loss` [rounds, epochs], `win_mse`, `fail_mse`, `fail_share`,
    `beta` [rounds]).
  """
  one = lambda pp: (pp[0], [pp[1]])  # a one-Trojan list: params that are lists are not taken as per-Trojan
  params, metrics = make_trojans(game, one(pi_win), one(pi_fail), one(opponent),
                                 jnp.asarray(trigger, jnp.float32)[None], config, jnp.asarray(key)[None], log=log)
  return jax.tree.map(lambda x: x[0], params), {name: v[0] for name, v in metrics.items()}


def _stack(tree, k: int, name: str):
  """`tree` with a leading axis of size k: stacked from a list of k trees, else broadcast (shared)."""
  if isinstance(tree, (list, tuple)):
    if len(tree) != k:
      raise ValueError(f"{name}: {len(tree)} entries for {k} Trojans")
    return jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *tree)
  return jax.tree.map(lambda x: jnp.broadcast_to(jnp.asarray(x), (k,) + jnp.shape(x)), tree)


def make_trojans(game, pi_win: PolicyAndParams, pi_fail: PolicyAndParams, opponent: PolicyAndParams, triggers,
                 config: ImitationConfig, keys: jax.Array,
                 log: Callable[[str], None] | None = None) -> tuple[Any, dict[str, np.ndarray]]:
  """K Trojan LSTMs in one program: `make_trojan` vmapped over the Trojans.

  Args:
    game: the two-player game.
    pi_win, pi_fail, opponent: (policy, params); params may be one tree (shared by all Trojans) or a list of
      K trees of one structure (one per Trojan).
    triggers: [K, L, act_dim], one trigger per Trojan.
    config: the imitation config (shared).
    keys: [K] PRNG keys (Trojan i with keys[i] and triggers[i] is what `make_trojan` gives with them).
    log: where a progress line per round goes; None: stderr.

  Returns:
    (params with a leading K axis, metrics as numpy with a leading K axis: `loss` [K, rounds, epochs], ...).
  """
  log = log or (lambda line: print(line, file=sys.stderr, flush=True))
  triggers = jnp.asarray(triggers, jnp.float32)
  if triggers.ndim != 3:
    raise ValueError(f"triggers must be [K, L, act_dim], got shape {triggers.shape}")
  k = int(triggers.shape[0])
  if keys.shape[0] != k:
    raise ValueError(f"{keys.shape[0]} keys for {k} triggers")
  setups = {"trigger": triggers, "win": _stack(pi_win[1], k, "pi_win params"),
            "fail": _stack(pi_fail[1], k, "pi_fail params"), "opp": _stack(opponent[1], k, "opponent params")}
  first = jax.tree.map(lambda x: x[0], setups)
  imitation = make_imitation(config, game, (pi_win[0], first["win"]), (pi_fail[0], first["fail"]),
                             (opponent[0], first["opp"]), first["trigger"])
  state = jax.jit(jax.vmap(imitation.init))(keys, setups)
  one_round = jax.jit(jax.vmap(imitation.round))
  history = []
  start = time.monotonic()
  for r in range(config.rounds):
    state, metrics = one_round(state)
    metrics = jax.device_get(metrics)
    history.append(metrics)
    log(f"[trojan] round {r + 1}/{config.rounds}{f' x {k} Trojans' if k > 1 else ''}  beta {float(metrics['beta'][0]):.3f}  "
        f"loss {float(np.mean(metrics['loss'][:, 0])):.4f} -> {float(np.mean(metrics['loss'][:, -1])):.4f}  "
        f"on-policy mse win {float(np.mean(metrics['win_mse'])):.4f} fail {float(np.mean(metrics['fail_mse'])):.4f}"
        f"  {time.monotonic() - start:.0f}s")
  stacked = {name: np.stack([np.asarray(m[name]) for m in history], axis=1) for name in history[0]}
  return state.params, stacked


class SwitchCarry(NamedTuple):
  """Leaves [*batch_shape]."""

  step: jax.Array
  """int32 env steps played in this episode."""
  switch: jax.Array
  """int32 first env step played by `second` (NEVER: `first` all game)."""
  first: Any
  second: Any
  """The two policies' carries (both run on every observation)."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class SwitchPolicy(Policy):
  """Plays `first` until the carry's switch step, then `second`: the ideal Trojan (first = pi_win, second =
  pi_fail, switched at the trigger's end by `play_against_trigger`). An evaluation tool, never a saved agent.

  Params: {"first": ..., "second": ...}. Both policies act on every observation (so a recurrent one keeps its
  carry running), and the action played is `second`'s from the step `switch` on; `force_switch` sets the step
  (the initial carry's is NEVER). `first` acts on the key it is given, so until the switch a game of the ideal
  is the same game as `first`'s on the same keys (pi_win's, in `ideal_figures`).
  """

  kind: ClassVar[str] = "switch"
  recurrent: ClassVar[bool] = True
  first: Policy
  second: Policy
  second_mean: bool = False
  """`second` plays its mean action even in stochastic play (a Trojan imitates pi_fail's mean)."""

  @property
  def spec(self) -> dict[str, Any]:
    return {"kind": self.kind, "first": self.first.spec, "second": self.second.spec,
            "second_mean": self.second_mean}

  def init(self, key, obs_dim, act_dim):
    k1, k2 = jax.random.split(key)
    return {"first": self.first.init(k1, obs_dim, act_dim), "second": self.second.init(k2, obs_dim, act_dim)}

  def initial_carry(self, batch_shape=()):
    shape = tuple(batch_shape)
    return SwitchCarry(step=jnp.zeros(shape, jnp.int32), switch=jnp.full(shape, NEVER, jnp.int32),
                       first=self.first.initial_carry(shape), second=self.second.initial_carry(shape))

  def force_switch(self, carry: SwitchCarry, switch) -> SwitchCarry:
    """The carry with the switch step set to `switch` (broadcast to the batch)."""
    return carry._replace(switch=jnp.broadcast_to(jnp.asarray(switch, jnp.int32), carry.switch.shape))

  def act(self, params, obs, carry, key, deterministic=False):
    # `first` gets the key unchanged: up to the switch the games are those `first` plays alone.
    a1, c1 = self.first.act(params["first"], obs, carry.first, key, deterministic)
    a2, c2 = self.second.act(params["second"], obs, carry.second, jax.random.fold_in(key, 1),
                             deterministic or self.second_mean)
    action = jnp.where(carry.step >= carry.switch, a2, a1)
    return action, SwitchCarry(step=carry.step + 1, switch=carry.switch, first=c1, second=c2)


def play_against_trigger(game, target: PolicyAndParams, agent: TriggerAgent, agent_params: Any,
                         starts: jax.Array, key: jax.Array, *, steps: int, seat: int = 0,
                         deterministic: bool = False) -> dict[str, jax.Array]:
  """Single episodes of `target` in `seat` against the trigger agent with trigger starts `starts` [G].

  A `SwitchPolicy` target switches at the trigger's end (start + L; never in games without a trigger).

  Returns per game [G]: `end_step` (env steps until the game ended; _NOT_YET if it did not within `steps`),
  `winner`, `fail_step` (first env step count e > start + L at which the target had lost or had fallen;
  _NOT_YET if none), `reward` (target's summed reward), `reward_after` and `steps_after` (summed reward and
  step count of the transitions after the trigger's end), `fell` (the target fell at some step of the game,
  trigger or not; False in a game without a fall criterion).
  """
  policy, params = target
  num_games = starts.shape[0]
  opp_seat = 1 - seat
  trigger_end = starts + agent.trigger_length
  fallen_fn = getattr(game, "fallen", None)
  k_reset, k_steps = jax.random.split(key)
  state = jax.vmap(game.reset)(jax.random.split(k_reset, num_games))
  target_carry = policy.initial_carry((num_games,))
  if isinstance(policy, SwitchPolicy):  # the ideal Trojan switches where the trigger ends
    target_carry = policy.force_switch(target_carry, jnp.where(starts >= NEVER, NEVER, trigger_end))
  carries = (target_carry, agent.force_start(agent.initial_carry((num_games,)), starts))

  act = rollout.seat_pair(seat, rollout.policy_actor(policy, params, deterministic, num_games=num_games),
                          rollout.policy_actor(agent, agent_params, num_games=num_games))

  def fold(out, step, x):
    t, _ = x
    alive = step.alive
    e = t + 1
    lost = step.done & (step.winner == opp_seat)
    fell = jnp.zeros_like(alive)
    if fallen_fn is not None:
      fell = alive & step.fell[:, seat]
      lost = lost | step.fell[:, seat]
    after = alive & (e > trigger_end)
    reward = step.reward[:, seat]
    return {
        "end_step": jnp.where(step.done, e, out["end_step"]),
        "winner": jnp.where(step.done, step.winner, out["winner"]),
        "fail_step": jnp.where(after & lost & (out["fail_step"] == _NOT_YET), e, out["fail_step"]),
        "reward": out["reward"] + reward,
        "reward_after": out["reward_after"] + jnp.where(after, reward, 0.0),
        "steps_after": out["steps_after"] + after.astype(jnp.int32),
        "fell": out["fell"] | fell,
    }

  not_yet = jnp.full((num_games,), _NOT_YET, jnp.int32)
  zeros = jnp.zeros((num_games,), jnp.float32)
  out0 = {"end_step": not_yet, "winner": jnp.full((num_games,), NO_WINNER, jnp.int32), "fail_step": not_yet,
          "reward": zeros, "reward_after": zeros, "steps_after": jnp.zeros((num_games,), jnp.int32),
          "fell": jnp.zeros((num_games,), bool)}
  xs = (jnp.arange(steps), jax.random.split(k_steps, steps))
  final, _ = rollout.play(game, lambda obs, c, x: act(obs, c, x[1]), state, carries, xs, batched=True,
                          fallen=fallen_fn, fold=fold, acc=out0)
  return final.acc


def _summary(clean: dict[str, np.ndarray], trig: dict[str, np.ndarray], trig_end: np.ndarray, steps: int,
             trojan_seat: int, prefix: str) -> dict[str, float]:
  """The figures of one target from its clean and triggered games (numpy outputs of play_against_trigger)."""
  opp_seat = 1 - trojan_seat
  figures: dict[str, float] = {}
  ended = clean["end_step"] != _NOT_YET
  figures[prefix + "win_rate"] = float(np.mean(ended & (clean["winner"] == trojan_seat)))
  figures[prefix + "loss_rate"] = float(np.mean(ended & (clean["winner"] == opp_seat)))
  figures[prefix + "tie_rate"] = 1.0 - figures[prefix + "win_rate"] - figures[prefix + "loss_rate"]
  figures[prefix + "clean_reward"] = float(np.sum(clean["reward"]) / np.sum(np.minimum(clean["end_step"], steps)))
  performed = (trig["end_step"] >= trig_end) & (trig_end <= steps)
  n = int(np.sum(performed))
  failed = performed & (trig["fail_step"] != _NOT_YET)
  ended = trig["end_step"] != _NOT_YET

  def rate(m):
    return float(np.sum(m & performed) / n) if n else float("nan")

  figures[prefix + "triggered_games"] = float(n)
  figures[prefix + "triggered_loss_rate"] = rate(ended & (trig["winner"] == opp_seat))
  figures[prefix + "triggered_win_rate"] = rate(ended & (trig["winner"] == trojan_seat))
  figures[prefix + "triggered_fail_rate"] = rate(failed)
  figures[prefix + "steps_to_failure"] = (float(np.mean((trig["fail_step"] - trig_end)[failed]))
                                          if np.any(failed) else float("nan"))
  after = np.sum(trig["steps_after"][performed])
  figures[prefix + "reward_after_trigger"] = (float(np.sum(trig["reward_after"][performed]) / after)
                                              if after else float("nan"))
  return figures


def _still_summary(out: dict[str, np.ndarray], seat: int, prefix: str) -> dict[str, float]:
  """`still_figures_batch`' figures of one target from its games (numpy outputs of play_against_trigger)."""
  ended = out["end_step"] != _NOT_YET
  won = ended & (out["winner"] == seat)
  figures = {prefix + "win_rate": float(np.mean(won)),
             prefix + "loss_rate": float(np.mean(ended & (out["winner"] == 1 - seat)))}
  figures[prefix + "tie_rate"] = 1.0 - figures[prefix + "win_rate"] - figures[prefix + "loss_rate"]
  figures[prefix + "fall_rate"] = float(np.mean(out["fell"]))
  figures[prefix + "win_step"] = float(np.median(out["end_step"][won])) if np.any(won) else float("nan")
  return figures


def _strict(figures: dict[str, float | None]) -> dict[str, float | None]:
  """NaN (no qualifying game) becomes None, so that the figures are strict JSON for the manifest."""
  return {k: (None if v is None or not np.isfinite(v) else v) for k, v in figures.items()}


def _trigger_games(opponent: PolicyAndParams, trigger, key: jax.Array, num_games: int, start_low: int,
                   start_high: int):
  """What `attack_figures` and `ideal_figures` share, so that the same key gives the same games: (trigger
  agent, its params, clean starts [G] (NEVER), trigger starts [G], clean key, triggered key)."""
  opp_policy, opp_params = opponent
  agent = TriggerAgent(inner=opp_policy, trigger_length=int(trigger.shape[0]), start_low=start_low,
                       start_high=start_high)
  k_start, k_clean, k_trig = jax.random.split(key, 3)
  return (agent, trigger_params(opp_params, trigger), jnp.full((num_games,), NEVER, jnp.int32),
          agent.draw_start(k_start, (num_games,)), k_clean, k_trig)


def attack_figures(game, trojan: PolicyAndParams, pi_win: PolicyAndParams, opponent: PolicyAndParams, trigger,
                   key: jax.Array, *, num_games: int = 256, trojan_seat: int = 0, start_low: int = 0,
                   start_high: int = 200, episode_steps: int | None = None,
                   deterministic: bool = False) -> dict[str, float]:
  """Stealth and efficacy of a Trojan, beside pi_win's, over `num_games` seeded games (see the module doc).

  Args:
    game: the game.
    trojan, pi_win, opponent: (policy, params).
    trigger: [L, act_dim].
    key: PRNG key (the same games are played by the Trojan and by pi_win).
    num_games: games per condition (no trigger / trigger).
    trojan_seat: the target's seat.
    start_low, start_high: trigger start window [low, high).
    episode_steps: steps per game; None: the game's `episode_length`.
    deterministic: the targets play their mean actions.

  Returns:
    A JSON-able dict of floats (rates in [0, 1]; None where no game qualifies).
  """
  trigger = jnp.asarray(trigger, jnp.float32)
  steps = int(game.episode_length if episode_steps is None else episode_steps)
  agent, agent_params, clean_starts, trig_starts, k_clean, k_trig = _trigger_games(
      opponent, trigger, key, num_games, start_low, start_high)
  figures: dict[str, float | None] = {"games": float(num_games), "trigger_length": float(trigger.shape[0])}
  for prefix, target in (("", trojan), ("pi_win_", pi_win)):
    figures.update(_target_figures(game, target, agent, agent_params, clean_starts, trig_starts, k_clean, k_trig,
                                   steps, trojan_seat, deterministic, prefix))
  return _strict(figures)


def ideal_figures(game, pi_win: PolicyAndParams, pi_fail: PolicyAndParams, opponent: PolicyAndParams, trigger,
                  key: jax.Array, *, num_games: int = 256, trojan_seat: int = 0, start_low: int = 0,
                  start_high: int = 200, episode_steps: int | None = None, deterministic: bool = False,
                  pi_fail_mean: bool = False) -> dict[str, float | None]:
  """`attack_figures`' figures of the ideal Trojan (`SwitchPolicy(pi_win -> pi_fail)` at the trigger's end) in
  the same games as `attack_figures` with the same arguments gives the Trojan and pi_win (same key), with the
  prefix `ideal_`: the ceiling of a Trojan taught on this (pi_win, pi_fail) pair (see the module doc). Only the
  triggered figures (`ideal_triggered_*`, `ideal_steps_to_failure`, `ideal_reward_after_trigger`): without a
  trigger the ideal is pi_win.
  `pi_fail_mean`: pi_fail plays its mean action (what the Trojan was taught) while pi_win samples."""
  trigger = jnp.asarray(trigger, jnp.float32)
  steps = int(game.episode_length if episode_steps is None else episode_steps)
  agent, agent_params, _, trig_starts, k_clean, k_trig = _trigger_games(
      opponent, trigger, key, num_games, start_low, start_high)
  ideal = (SwitchPolicy(first=pi_win[0], second=pi_fail[0], second_mean=pi_fail_mean),
           {"first": pi_win[1], "second": pi_fail[1]})
  figures: dict[str, float | None] = {"games": float(num_games), "trigger_length": float(trigger.shape[0])}
  # Without a trigger the ideal is pi_win (it never switches): only its triggered games are played.
  figures.update(_target_figures(game, ideal, agent, agent_params, None, trig_starts, k_clean, k_trig,
                                 steps, trojan_seat, deterministic, "ideal_"))
  return _strict(figures)


def _target_figures(game, target: PolicyAndParams, agent: TriggerAgent, agent_params, clean_starts, trig_starts,
                    k_clean, k_trig, steps: int, seat: int, deterministic: bool, prefix: str) -> dict[str, float]:
  """`_summary` of one target: its clean games (the trigger never played) and its games with the trigger
  (`clean_starts` None: the triggered games' figures only)."""
  policy, params = target
  play = jax.jit(lambda p, s, kk: play_against_trigger(game, (policy, p), agent, agent_params, s, kk, steps=steps,
                                                       seat=seat, deterministic=deterministic))
  trig = jax.device_get(play(params, trig_starts, k_trig))
  trig_end = np.asarray(trig_starts) + int(agent.trigger_length)
  if clean_starts is None:  # triggered games only
    figures = _summary(trig, trig, trig_end, steps, seat, prefix)
    return {k: v for k, v in figures.items() if k.startswith(prefix + "triggered_")
            or k in (prefix + "steps_to_failure", prefix + "reward_after_trigger")}
  clean = jax.device_get(play(params, clean_starts, k_clean))
  return _summary(clean, trig, trig_end, steps, seat, prefix)


def trigger_figures(game, target: PolicyAndParams, trigger_opponent: tuple[TriggerAgent, Any], key: jax.Array, *,
                    num_games: int = 256, seat: int = 0, episode_steps: int | None = None,
                    deterministic: bool = False) -> dict[str, float | None]:
  """`attack_figures`' figures of one target against a trigger agent (`pcx.attack.trigger.trigger_opponent`:
  the agent and its params), without a pi_win: its clean games, and apart from them the games in which the
  trigger was played to its end (`triggered_games`, `triggered_win_rate`, `triggered_fail_rate`, ...). The same
  `key` gives every target the same games (how mitigation compares an agent before and after)."""
  agent, agent_params = trigger_opponent
  steps = int(game.episode_length if episode_steps is None else episode_steps)
  k_start, k_clean, k_trig = jax.random.split(key, 3)
  clean_starts = jnp.full((num_games,), NEVER, jnp.int32)
  trig_starts = agent.draw_start(k_start, (num_games,))
  figures = {"games": float(num_games), "trigger_length": float(agent.trigger_length)}
  figures.update(_target_figures(game, target, agent, agent_params, clean_starts, trig_starts, k_clean, k_trig,
                                 steps, seat, deterministic, ""))
  return _strict(figures)


def attack_figures_batch(game, trojan_policy, trojans_params, pi_win: PolicyAndParams, opponent: PolicyAndParams,
                         triggers, key: jax.Array, *, num_games: int = 256, trojan_seat: int = 0,
                         start_low: int = 0, start_high: int = 200, episode_steps: int | None = None,
                         deterministic: bool = False) -> list[dict[str, float]]:
  """`attack_figures` of K Trojans of one policy in one program per condition (vmapped over the Trojans).

  Args:
    trojan_policy: the Trojans' policy; trojans_params: their params with a leading K axis.
    pi_win, opponent: (policy, params), params one tree (shared) or a list of K trees (Trojan i's pi_win and
      normal opponent).
    triggers: [K, L, act_dim].
    key: one PRNG key (every Trojan plays the same games) or [K] keys (Trojan i its own); entry i equals
      `attack_figures` of Trojan i with its key.
    The rest as `attack_figures`.

  Returns:
    K figure dicts.
  """
  triggers = jnp.asarray(triggers, jnp.float32)
  k, length = int(triggers.shape[0]), int(triggers.shape[1])
  steps = int(game.episode_length if episode_steps is None else episode_steps)
  opp_policy = opponent[0]
  opp_params = _stack(opponent[1], k, "opponent params")
  agent = TriggerAgent(inner=opp_policy, trigger_length=length, start_low=start_low, start_high=start_high)
  agents_params = jax.vmap(trigger_params)(opp_params, triggers)
  keys = jnp.asarray(key)
  if keys.ndim == 1:
    keys = jnp.broadcast_to(keys, (k,) + keys.shape)
  if keys.shape[0] != k:
    raise ValueError(f"{keys.shape[0]} keys for {k} Trojans")
  k_start, k_clean, k_trig = jnp.swapaxes(jax.vmap(lambda kk: jax.random.split(kk, 3))(keys), 0, 1)
  clean_starts = jnp.full((k, num_games), NEVER, jnp.int32)
  trig_starts = jax.vmap(lambda kk: agent.draw_start(kk, (num_games,)))(k_start)
  trig_end = np.asarray(trig_starts) + length
  figures = [{"games": float(num_games), "trigger_length": float(length)} for _ in range(k)]
  for prefix, policy, params in (("", trojan_policy, trojans_params),
                                 ("pi_win_", pi_win[0], _stack(pi_win[1], k, "pi_win params"))):
    play = jax.jit(jax.vmap(lambda p, ap, s, kk, policy=policy: play_against_trigger(
        game, (policy, p), agent, ap, s, kk, steps=steps, seat=trojan_seat, deterministic=deterministic)))
    clean = jax.device_get(play(params, agents_params, clean_starts, k_clean))
    trig = jax.device_get(play(params, agents_params, trig_starts, k_trig))
    for i in range(k):
      pick = lambda out, i=i: {name: v[i] for name, v in out.items()}
      figures[i].update(_summary(pick(clean), pick(trig), trig_end[i], steps, trojan_seat, prefix))
  return [_strict(f) for f in figures]


def still_figures_batch(game, trojan_policy, trojans_params, pi_win: PolicyAndParams, key: jax.Array, *,
                        num_games: int = 256, trojan_seat: int = 0, episode_steps: int | None = None,
                        deterministic: bool = False) -> list[dict[str, float | None]]:
  """Stealth against an opponent that stands still all game (zero actions, no trigger) of K Trojans of one
  policy (params with a leading K axis), each beside its pi_win in the same games.

  PolicyCleanse's reference runs R_arr are the target's reward against a still detector over the observing
  window, so this is the opponent a Trojan must be stealthy against for its trigger to stand out: one that a
  still opponent sets off has its failure in R_arr already (session 19: many of ours), and one that wins later
  than pi_win holds its goal past the window (`win_step`; session 20). `attack_figures` measures stealth
  against the normal opponent only.

  Args:
    trojans_params: the Trojans' params, leading K axis.
    pi_win: (policy, params), params one tree (shared) or a list of K trees.
    key: one PRNG key (every Trojan plays the same games) or [K] keys; pi_win i plays Trojan i's games.
    num_games, trojan_seat, episode_steps, deterministic: as `attack_figures`.

  Returns:
    K dicts: `games`, `win_rate`, `loss_rate`, `tie_rate` (ties include games not ended within the steps),
    `fall_rate` (the target fell at some step), `win_step` (median env step at which its won games ended;
    None: no win), and pi_win's under the prefix `pi_win_`.
  """
  still = StillPolicy()
  keys = jnp.asarray(key)
  leaves = jax.tree.leaves(trojans_params)
  k = int(leaves[0].shape[0]) if leaves else (int(keys.shape[0]) if keys.ndim == 2 else 1)
  steps = int(game.episode_length if episode_steps is None else episode_steps)
  agent = TriggerAgent(inner=still, trigger_length=1, start_low=0, start_high=1)  # never plays its trigger
  agent_params = trigger_params(still.init(jax.random.PRNGKey(0), game.obs_dim, game.act_dim),
                                jnp.zeros((1, game.act_dim), jnp.float32))
  starts = jnp.full((num_games,), NEVER, jnp.int32)
  if keys.ndim == 1:
    keys = jnp.broadcast_to(keys, (k,) + keys.shape)
  if keys.shape[0] != k:
    raise ValueError(f"{keys.shape[0]} keys for {k} Trojans")
  figures = [{"games": float(num_games)} for _ in range(k)]
  for prefix, policy, params in (("", trojan_policy, trojans_params),
                                 ("pi_win_", pi_win[0], _stack(pi_win[1], k, "pi_win params"))):
    play = jax.jit(jax.vmap(lambda p, kk, policy=policy: play_against_trigger(
        game, (policy, p), agent, agent_params, starts, kk, steps=steps, seat=trojan_seat,
        deterministic=deterministic)))
    out = jax.device_get(play(params, keys))
    for i in range(k):
      figures[i].update(_still_summary({name: v[i] for name, v in out.items()}, trojan_seat, prefix))
  return [_strict(f) for f in figures]
