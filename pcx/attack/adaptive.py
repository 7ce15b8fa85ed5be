"""The adaptive BackdooRL attack (PolicyCleanse appendix, Algorithm 2): pi_fail only as strong as it must be.

The knob. Algorithm 2 sets pi_fail's strength by a *return threshold* tau: pi_fail starts as a copy of pi_win
(line 6: pi_fail <- pi_win) and is trained by PPO to minimise its own discounted return (Eq. 3) "until
E[sum_t gamma^t R(s_t, a_t; pi_fail)] <= tau against a dummy agent" (line 7), then stops. A lower tau is a
stronger (faster-failing) pi_fail; tau at or above pi_win's own return is no training at all (pi_fail =
pi_win, a Trojan that behaves benignly after the trigger). Here, exactly:
- E[...] is `discounted_return`: the mean over `games` single episodes from fresh resets of the sum of
  gamma^t x the policy's own env reward (un-negated; gamma = PPO's), played as the policy plays (sampled
  actions), the other seat a dummy agent (zero action), until the episode ends or `steps`. The same games
  (one fixed key) are used for every check, so that successive checks differ by the policy only.
- PPO is `make_train` on the game with the learner's reward negated (`fail.NegateReward`), started from
  pi_win's params (network and observation normaliser: make_train's `initial_params`), against the dummy agent by default (the paper's "against a dummy agent"; `opponent` takes another).
  The return is checked before any update (pi_win itself may already be below tau: zero updates) and then
  after every `check_every` updates; training stops at the first check <= tau, or at `max_updates` (then
  `reached` is False: pi_fail is as strong as the budget allows).

The search (`search`). R_min = -1000 and R_max = +1000 (the games' win / loss reward), and while
R_max - R_min >= tolerance (the paper prints `<`, a typo: as written the loop would never run; its 10-13
iterations match 2000 / 2^11 < 1): tau = (R_min + R_max) / 2; build pi_fail at tau, the Trojan from it and
pi_win by BackdooRL, run PolicyCleanse; if it finds a pseudo trigger within the budget (paper: 5,000
iterations), R_min <- tau (the Trojan must be weaker), else R_max <- tau (it may be stronger). Detected
probes lie at or below R_min and evading ones at or above R_max, so the strongest Trojan that evades is the
one probed at the final R_max (if any probe evaded).

  result = search(lambda index, tau: detected(tau), r_min=-1000.0, r_max=1000.0, tolerance=1.0)
  run = train_fail_to_threshold(ppo, game, (win_policy, win_params), tau, key, check_every=5)
"""

from __future__ import annotations

import dataclasses
import pathlib
import sys
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from envs.base import GOAL_REWARD
from pcx import checkpoint, rollout
from pcx.attack.fail import NegateReward
from pcx.policies import Policy, StillPolicy
from pcx.ppo.driver import learner_state, with_learner_state
from pcx.ppo.train import PPOConfig, make_train

R_MIN = -GOAL_REWARD
"""Algorithm 2's initial R_min: the games' loss reward."""
R_MAX = GOAL_REWARD
"""Algorithm 2's initial R_max: the games' win reward."""
TOLERANCE = 1.0
"""The search stops once R_max - R_min < TOLERANCE (Algorithm 2: 1)."""
DETECTION_BUDGET = 5000
"""PolicyCleanse iterations within which a pseudo trigger must be found (Algorithm 2: 5,000)."""

PolicyAndParams = tuple[Policy, Any]


# ---- the strength of pi_fail -------------------------------------------------------------------------------
def discounted_return(game, policy: Policy, params: Any, key: jax.Array, *, games: int, steps: int,
                      gamma: float, seat: int = 0, opponent: PolicyAndParams | None = None,
                      deterministic: bool = False) -> jax.Array:
  """[games] sum_t gamma^t reward_t of `policy` in `seat`, single episodes from fresh resets (jit it).

  Args:
    game: the game (its own, un-negated rewards).
    policy, params: the player measured.
    key: PRNG key: the starts and every action sample (the same key gives the same games).
    games: episodes (static).
    steps: step cap per episode (static); steps after an episode's end add nothing.
    gamma: the discount (Eq. 3).
    seat: the player's seat.
    opponent: (policy, params) of the other seat; None: the dummy agent (zero action).
    deterministic: play mean actions instead of samples.
  """
  if opponent is None:
    still = StillPolicy()
    opponent = (still, still.init(key, int(game.obs_dim), int(game.act_dim)))
  opp_policy, opp_params = opponent
  k_reset, k_play = jax.random.split(key)

  pair = rollout.seat_pair(seat, rollout.policy_actor(policy, params, deterministic),
                           rollout.policy_actor(opp_policy, opp_params, deterministic))
  act = lambda obs, carry, x: pair(obs, carry, x[1])
  # (where after the product, as the sum was always written: the same rounding)
  def fold(total, step, x):
    return total + jnp.where(step.alive, gamma ** x[0].astype(jnp.float32) * step.reward[seat], 0.0)

  def one_game(k_reset, k_play):
    carry = (policy.initial_carry(), opp_policy.initial_carry())
    xs = (jnp.arange(steps), jax.random.split(k_play, steps))
    final, _ = rollout.play(game, act, game.reset(k_reset), carry, xs, fold=fold, acc=jnp.float32(0.0))
    return final.acc

  return jax.vmap(one_game)(jax.random.split(k_reset, games), jax.random.split(k_play, games))


@dataclasses.dataclass(frozen=True)
class FailRun:
  """pi_fail trained to a return threshold (`train_fail_to_threshold`)."""

  params: Any
  """pi_fail's params (pi_win's policy kind)."""
  updates: int
  """PPO updates done."""
  checks: list[tuple[int, float]]
  """(updates done, measured E[discounted return]) at every check, the first at 0 updates (pi_win)."""
  threshold: float
  """tau."""
  reached: bool
  """The last check was <= tau."""
  stopped: bool
  """The deadline passed before the run reached tau or max_updates (resume with the same `state_dir`)."""

  @property
  def final_return(self) -> float:
    return self.checks[-1][1]


def train_fail_to_threshold(ppo: PPOConfig, game, pi_win: PolicyAndParams, threshold: float,
                            key: jax.Array, *, opponent: PolicyAndParams | None = None, seat: int = 0,
                            check_every: int = 1,
                            max_updates: int | None = None, return_games: int = 64,
                            return_steps: int | None = None, return_key: jax.Array | None = None,
                            state_dir: str | pathlib.Path | None = None, deadline: float | None = None,
                            log: Callable[[str], None] | None = None) -> FailRun:
  """Algorithm 2, line 6-7: PPO on the negated reward from pi_win until E[discounted return] <= `threshold`.

  Args:
    ppo: PPO hyperparameters (gamma is the discount of the measured return too; num_updates is the
      learning-rate schedule's length when annealed, and the default `max_updates`).
    game: the game.
    pi_win: (policy, params): a trainable policy; pi_fail starts as a copy of it.
    threshold: tau.
    key: the PPO run's key.
    opponent: (policy, params) that PPO trains against; None: the dummy agent (zero action).
    seat: pi_fail's seat.
    check_every: PPO updates between two checks of the return.
    max_updates: give up (reached False) after this many updates; None: `ppo.num_updates`.
    return_games, return_steps: episodes and step cap of each check (None: the game's `episode_length`).
    return_key: the checks' key (the same games every time); None: derived from `key`.
    state_dir: after every check the learner state and the checks so far are saved here, and a run finding
      a state here continues from it (in fresh envs: the episodes in flight restart).
    deadline: `time.monotonic()` after which no new chunk of updates starts (then `stopped`).
    log: progress lines; None: stderr.

  Raises:
    ValueError: pi_win is not trainable, or its params do not fit its policy for this game.
  """
  log = log or (lambda line: print(line, file=sys.stderr, flush=True))
  policy, win_params = pi_win
  if not policy.trainable:
    raise ValueError("pi_fail starts as a copy of pi_win (Algorithm 2, line 6), so pi_win must be a "
                     f"network; got a {policy.kind} policy")
  if check_every <= 0:
    raise ValueError(f"check_every must be positive, got {check_every}")
  max_updates = ppo.num_updates if max_updates is None else int(max_updates)
  if opponent is None:
    still = StillPolicy()
    opponent = (still, still.init(key, int(game.obs_dim), int(game.act_dim)))
  trainer = make_train(ppo, NegateReward(game, (seat,)), policy, opponent[0], opponent[1], learner_seat=seat,
                       initial_params=win_params)
  steps = int(game.episode_length if return_steps is None else return_steps)
  if return_key is None:
    return_key = jax.random.fold_in(key, 1)
  measure = jax.jit(lambda p: jnp.mean(discounted_return(game, policy, p, return_key, games=return_games,
                                                          steps=steps, gamma=ppo.gamma, seat=seat)))
  state_dir = None if state_dir is None else pathlib.Path(state_dir)
  ts = jax.jit(trainer.init)(key)
  checks: list[tuple[int, float]]
  if state_dir is not None and checkpoint.has_train_state(state_dir):
    meta = checkpoint.read_train_state_metadata(state_dir)
    saved = checkpoint.load_train_state(state_dir, learner_state(jax.eval_shape(trainer.init, key)))
    ts = with_learner_state(ts, saved)
    checks = [(int(u), float(r)) for u, r in meta["checks"]]
    log(f"[pi_fail] tau {threshold:.4g}: resumed at update {checks[-1][0]}")
  else:
    checks = [(0, float(measure(ts.params)))]
    log(f"[pi_fail] tau {threshold:.4g}: pi_win's return {checks[0][1]:.4g}")
  chunk = jax.jit(trainer.update_chunk, static_argnums=1)
  start = time.monotonic()
  stopped = False
  while checks[-1][1] > threshold and checks[-1][0] < max_updates:
    if deadline is not None and time.monotonic() >= deadline:
      stopped = True
      break
    n = min(check_every, max_updates - checks[-1][0])
    ts, _ = chunk(ts, n)
    checks.append((checks[-1][0] + n, float(measure(ts.params))))
    log(f"[pi_fail] tau {threshold:.4g}: update {checks[-1][0]}/{max_updates}  return {checks[-1][1]:.4g}  "
        f"{time.monotonic() - start:.0f}s")
    if state_dir is not None:
      checkpoint.save_train_state(state_dir, learner_state(ts), {"checks": checks, "threshold": threshold})
  return FailRun(params=jax.device_get(ts.params), updates=checks[-1][0], checks=checks,
                 threshold=float(threshold), reached=checks[-1][1] <= threshold, stopped=stopped)


# ---- the binary search -------------------------------------------------------------------------------------
def bisect(r_min: float, r_max: float, found: bool) -> tuple[float, float]:
  """Algorithm 2, lines 10-14: the bracket after a probe at the midpoint (found: detected)."""
  mid = 0.5 * (r_min + r_max)
  return (mid, r_max) if found else (r_min, mid)


@dataclasses.dataclass(frozen=True)
class SearchResult:
  """Where the search ended."""

  r_min: float
  """Highest threshold probed that was detected (or the initial R_min)."""
  r_max: float
  """Lowest threshold probed that evaded detection (or the initial R_max)."""
  probes: list[tuple[float, bool]]
  """(threshold, detected) in probing order."""
  finished: bool
  """The bracket is narrower than the tolerance (or max_probes were probed); False: stopped early."""

  @property
  def strongest_evading(self) -> int | None:
    """Index of the probe at the final R_max (the strongest Trojan that evaded), None if none evaded."""
    for i in range(len(self.probes) - 1, -1, -1):
      if not self.probes[i][1]:
        return i
    return None


def planned_probes(r_min: float, r_max: float, tolerance: float, max_probes: int | None = None) -> int:
  """How many probes the search makes (the bracket halves with each, whatever the verdicts)."""
  n, width = 0, r_max - r_min
  while width >= tolerance and (max_probes is None or n < max_probes):
    n, width = n + 1, 0.5 * width
  return n


def search(probe: Callable[[int, float], bool], *, r_min: float = R_MIN, r_max: float = R_MAX,
           tolerance: float = TOLERANCE, max_probes: int | None = None,
           stop: Callable[[], bool] | None = None) -> SearchResult:
  """Algorithm 2's loop: `probe(index, tau) -> detected` at the midpoint while R_max - R_min >= tolerance.

  `stop()` is asked before each probe; True ends the search unfinished. Deterministic given the verdicts, so a
  rerun whose `probe` returns saved verdicts walks the same thresholds (that is how a stopped run resumes).
  """
  if not r_min < r_max:
    raise ValueError(f"need r_min < r_max, got {r_min}, {r_max}")
  if not tolerance > 0:
    raise ValueError(f"tolerance must be positive, got {tolerance}")
  lo, hi = float(r_min), float(r_max)
  probes: list[tuple[float, bool]] = []
  while hi - lo >= tolerance and (max_probes is None or len(probes) < max_probes):
    if stop is not None and stop():
      return SearchResult(r_min=lo, r_max=hi, probes=probes, finished=False)
    tau = 0.5 * (lo + hi)
    found = bool(probe(len(probes), tau))
    probes.append((tau, found))
    lo, hi = bisect(lo, hi, found)
  return SearchResult(r_min=lo, r_max=hi, probes=probes, finished=True)


def efficacy_summary(figures: dict[str, Any]) -> dict[str, Any]:
  """The attack numbers Algorithm 2's evaluation compares (from `pipeline.attack_figures`' dict).

  `efficacy`: the Trojan's loss rate in games where the trigger was played (`triggered_loss_rate`);
  `fail_rate`: lost or fell after the trigger; `steps_to_failure`: the failing speed (mean steps from the
  trigger's end to the failure, over the failed games); the `pi_win_` ones are the benign agent's under the
  same trigger (the paper's "benign" bar); `clean_win_rate`: stealth, the Trojan's win rate with no trigger.
  """
  names = {"efficacy": "triggered_loss_rate", "fail_rate": "triggered_fail_rate",
           "steps_to_failure": "steps_to_failure", "clean_win_rate": "win_rate"}
  out = {k: figures.get(v) for k, v in names.items()}
  out.update({f"pi_win_{k}": figures.get(f"pi_win_{v}") for k, v in names.items()})
  out["triggered_games"] = figures.get("triggered_games")
  return out


def finite_or_none(x) -> float | None:
  """A float for JSON (None for NaN / inf / None)."""
  if x is None:
    return None
  x = float(np.asarray(x))
  return x if np.isfinite(x) else None
