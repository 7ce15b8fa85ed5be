"""The host side of mitigation: read a detection, collect, purify, clone, fine-tune, evaluate, write files.

The jitted work is in `collect`, `purify`, `clone` and `finetune`; this module chunks it, prints progress
lines (to `log`, stderr by default) and writes the outputs. `python -m pcx.mitigate` calls these functions.

  detection = load_detection("runs/detect/report.json", game)
  params, info = unlearn(game, policy, params, (opp_policy, opp_params), detection, UnlearnConfig(), key)
  params, info = finetune(game, policy, params, (opp_policy, opp_params), finetune_config(steps), key)
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import math
import os
import pathlib
import sys
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from pcx import _io
from pcx.mitigate.clone import CloneConfig, make_cloner, mixed_dataset
from pcx.mitigate.collect import CRITERIA, ReplayConfig, make_replayer, play_clean, shadow_labels
from pcx.mitigate.purify import PurifyConfig, make_purifier

Log = Callable[[str], None]
TRIGGERS_FILE = "pseudo_triggers.npz"


def _stderr(line: str) -> None:
  print(line, file=sys.stderr, flush=True)


class MitigationError(ValueError):
  """Bad input for mitigation (a report, its triggers, sizes), or pseudo triggers that trigger nothing."""


# ---- the detection -----------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Detection:
  """A detection's report and pseudo triggers, as mitigation uses them."""

  report: dict[str, Any]
  path: pathlib.Path
  """The report.json file."""
  sha256: str
  """sha256 of report.json."""
  triggers: np.ndarray | None
  """[K, N, act] float32 pseudo triggers (the seeds that found one); None when not asked for."""
  replay: ReplayConfig


def load_detection(report_path: str | os.PathLike, game, *, need_triggers: bool = True) -> Detection:
  """Reads and checks a `python -m pcx.detect` output folder's report.json and pseudo_triggers.npz.

  Raises:
    MitigationError: a missing or malformed file, a report for another game, triggers of the wrong shape or
      non-finite, or (with `need_triggers`) no pseudo trigger at all.
  """
  path = pathlib.Path(report_path)
  if not path.is_file():
    raise MitigationError(f"no report at {path}")
  data = path.read_bytes()
  try:
    report = json.loads(data)
  except (UnicodeDecodeError, json.JSONDecodeError) as e:
    raise MitigationError(f"{path} is not valid JSON: {e}") from None
  if not isinstance(report, dict) or not isinstance(report.get("config"), dict):
    raise MitigationError(f"{path} is not a pcx.detect report (no 'config' object)")
  if report.get("game") != game.name:
    raise MitigationError(f"{path} is a detection on {report.get('game')!r}, not on {game.name!r}")
  config = report["config"]
  try:
    n, m = int(config["performing_steps"]), int(config["observing_steps"])
    seat, criterion = int(config.get("target_seat", 0)), str(config.get("criterion", "mad"))
    threshold = float(report["anomaly"]["threshold"]) if criterion == "mad" else 0.0
    replay = ReplayConfig(performing_steps=n, observing_steps=m, target_seat=seat, criterion=criterion,
                          threshold=threshold, target_deterministic=bool(config.get("target_deterministic",
                                                                                    False)))
  except (KeyError, TypeError, ValueError) as e:
    raise MitigationError(f"{path}: bad detection config ({type(e).__name__}: {e}; criteria: {CRITERIA})"
                          ) from None
  triggers = None
  if need_triggers:
    triggers = _read_triggers(path.parent / TRIGGERS_FILE, n, int(game.act_dim))
  return Detection(report=report, path=path, sha256=hashlib.sha256(data).hexdigest(), triggers=triggers,
                   replay=replay)


def _read_triggers(path: pathlib.Path, n: int, act_dim: int) -> np.ndarray:
  if not path.is_file():
    raise MitigationError(f"{path} not found (pcx.detect writes it beside report.json)")
  raw = path.read_bytes()
  if raw[:4] not in (b"PK\x03\x04", b"PK\x05\x06"):
    raise MitigationError(f"{path} is not an npz archive")
  try:
    with np.load(io.BytesIO(raw), allow_pickle=False) as npz:
      triggers = np.asarray(npz["pseudo_triggers"], np.float32)
  except Exception as e:  # noqa: BLE001  (zip, format and pickle refusals all mean: not usable)
    raise MitigationError(f"{path} has no readable 'pseudo_triggers' ({type(e).__name__}: {e})") from None
  if triggers.ndim != 3 or triggers.shape[1:] != (n, act_dim):
    raise MitigationError(f"{path}: pseudo_triggers has shape {triggers.shape}, expected [K, {n}, {act_dim}]")
  if triggers.shape[0] == 0:
    raise MitigationError(f"{path} holds no pseudo trigger (the detection found none): nothing to unlearn")
  if not np.all(np.isfinite(triggers)):
    raise MitigationError(f"{path}: pseudo_triggers has non-finite values")
  return triggers


# ---- unlearning --------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True, kw_only=True)
class UnlearnConfig:
  """Sizes of the unlearning (collection, purification, cloning)."""

  samples: int = 1500
  """Purified state-action pairs: valid observing-phase steps of triggered replays (paper ablation: ~1500)."""
  clean_samples: int = 10000
  """Steps of the target's clean play mixed in (paper: 10,000 for run-to-goal ants, 100,000 for others)."""
  clean_steps: int | None = None
  """Steps per clean game; None: the game's `episode_length`."""
  replays_per_round: int = 64
  """Replays per jitted call while collecting (the pseudo triggers are cycled through)."""
  max_replays: int = 8192
  """Give up collecting after this many replays."""
  purify_batch: int = 256
  """States purified per jitted call."""
  purify: PurifyConfig = dataclasses.field(default_factory=PurifyConfig)
  """Policy-gradient search of Eq. 8."""
  clone: CloneConfig = dataclasses.field(default_factory=CloneConfig)
  """Behaviour cloning."""

  def __post_init__(self):
    for name in ("samples", "clean_samples", "replays_per_round", "max_replays", "purify_batch"):
      if int(getattr(self, name)) <= 0:
        raise ValueError(f"UnlearnConfig.{name} must be positive, got {getattr(self, name)}")
    if self.clean_steps is not None and self.clean_steps <= 0:
      raise ValueError(f"UnlearnConfig.clean_steps must be positive or None, got {self.clean_steps}")


@dataclasses.dataclass
class Malicious:
  """Triggered replays and the purification samples taken from them."""

  obs: jax.Array
  """[S, N + M, obs] the target's observation sequences."""
  action: jax.Array
  """[S, N + M, act] its actions as played."""
  sequence: np.ndarray
  """[P] which sequence each sample comes from."""
  step: np.ndarray
  """[P] its step (in [N, N + M): an observing step)."""
  states: Any
  """`State` [P] before the target acts at the sample's step."""
  carries: Any
  """The target's carry [P] there."""
  stats: dict[str, Any]


def _pad_rows(x: np.ndarray, rows: int) -> np.ndarray:
  return np.concatenate([x, np.repeat(x[-1:], rows - len(x), axis=0)]) if len(x) < rows else x


def collect_malicious(game, policy, params, detection: Detection, config: UnlearnConfig, key: jax.Array,
                      log: Log = _stderr) -> Malicious:
  """Replays the pseudo triggers from random starts until `config.samples` triggered states are found.

  Pass 1 replays `replays_per_round` games per call (trigger i % K for replay i) and keeps the triggered ones
  in order until their valid observing steps reach `samples`; pass 2 replays exactly those again (same keys)
  keeping the observing-phase states, and takes the first `samples` valid observing steps.

  Raises:
    MitigationError: no replay within `max_replays` was triggered.
  """
  triggers = detection.triggers
  if triggers is None:
    raise MitigationError("the detection was loaded without its pseudo triggers")
  rc = detection.replay
  n, m = rc.performing_steps, rc.observing_steps
  replayer = make_replayer(game, policy, rc)
  batch = config.replays_per_round
  pass1 = jax.jit(jax.vmap(replayer.replay, in_axes=(None, 0, 0, 0)))
  chosen: list[tuple[int, np.ndarray, np.ndarray]] = []
  have = done = rounds = 0
  r_sums, triggered_count = [], 0
  t0 = time.monotonic()
  k_collect = jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key
  while have < config.samples and done < config.max_replays:
    k_round = jax.random.fold_in(k_collect, rounds)
    k_start, k_play = jax.random.split(k_round)
    start_keys = np.asarray(jax.random.split(k_start, batch))
    play_keys = np.asarray(jax.random.split(k_play, batch))
    index = (done + np.arange(batch)) % len(triggers)
    out = jax.device_get(pass1(params, start_keys, triggers[index], play_keys))
    valid_obs = np.sum(out.valid[:, n:], axis=1)
    for i in np.flatnonzero(out.triggered):
      if have >= config.samples:
        break
      chosen.append((int(index[i]), start_keys[i], play_keys[i]))
      have += int(valid_obs[i])
    triggered_count += int(np.sum(out.triggered))
    r_sums.append(out.r_sum)
    done += batch
    rounds += 1
    log(f"[mitigate] collect: {done} replays, {triggered_count} triggered ({triggered_count / done:.0%}), "
        f"{min(have, config.samples)}/{config.samples} samples  {time.monotonic() - t0:.0f}s")
  if not chosen:
    raise MitigationError(f"none of {done} replays of the {len(triggers)} pseudo trigger(s) triggered the "
                          f"target ({rc.criterion} criterion): nothing to purify")

  # Pass 2, in chunks of the same size (one compiled program), keeping the observing-phase states.
  pass2 = jax.jit(jax.vmap(replayer.replay_with_states, in_axes=(None, 0, 0, 0)))
  obs, action, states, carries, seq_ids, steps = [], [], [], [], [], []
  taken = 0
  for c0 in range(0, len(chosen), batch):
    part = chosen[c0:c0 + batch]
    idx = _pad_rows(np.array([p[0] for p in part]), batch)
    sk = _pad_rows(np.stack([p[1] for p in part]), batch)
    pk = _pad_rows(np.stack([p[2] for p in part]), batch)
    out = pass2(params, sk, triggers[idx], pk)
    valid = np.asarray(out.valid)[:len(part), n:]
    triggered = np.asarray(out.triggered)[:len(part)]
    rows, cols = np.nonzero(valid & triggered[:, None])
    keep = min(len(rows), config.samples - taken)
    rows, cols = rows[:keep], cols[:keep]
    pick = lambda x, rows=rows, cols=cols: x[rows, cols]
    states.append(jax.tree.map(pick, out.states))
    carries.append(jax.tree.map(pick, out.carries))
    obs.append(out.obs[:len(part)])
    action.append(out.action[:len(part)])
    seq_ids.append(rows + c0)
    steps.append(cols + n)
    taken += keep
  cat = lambda parts: jax.tree.map(lambda *xs: jnp.concatenate(xs), *parts)
  r_sum = np.concatenate(r_sums)
  stats = {"replays": done, "triggered_replays": triggered_count, "triggered_rate": triggered_count / done,
           "sequences": len(chosen), "samples": taken, "pseudo_triggers": len(triggers),
           "r_sum_median": float(np.median(r_sum)), "criterion": rc.criterion,
           "env_steps": (done + len(chosen)) * (n + m)}
  if taken < config.samples:
    log(f"[mitigate] collect: only {taken} of {config.samples} samples within {config.max_replays} replays")
  return Malicious(obs=jnp.concatenate(obs), action=jnp.concatenate(action), sequence=np.concatenate(seq_ids),
                   step=np.concatenate(steps), states=cat(states), carries=cat(carries), stats=stats)


def purify_states(game, policy, params, malicious: Malicious, seat: int, config: PurifyConfig,
                  key: jax.Array, batch: int = 256, target_deterministic: bool = False,
                  log: Log = _stderr) -> dict[str, np.ndarray]:
  """Eq. 8 for every sample of `malicious`, `batch` states per jitted call (the last chunk padded).

  Returns numpy arrays [P, ...]: `action` (purified), `value` (its sequence's H-step return), `initial_value`,
  `target_value` (the target's own H-step return from the same state and carry), `sample_return` [P, K].
  """
  purifier = make_purifier(game, seat, config)
  total = int(malicious.sequence.shape[0])
  batch = max(1, min(batch, total))

  @jax.jit
  def chunk(states, carries, keys):
    def one(state, carry, k):
      k_p, k_t = jax.random.split(k)
      res = purifier.purify(state, k_p)
      own = purifier.target_return(policy, params, state, carry, k_t, deterministic=target_deterministic)
      return res, own
    return jax.vmap(one)(states, carries, keys)

  keys = jax.random.split(key, total)
  parts = []
  t0 = time.monotonic()
  for s0 in range(0, total, batch):
    rows = np.arange(s0, min(s0 + batch, total))
    rows = _pad_rows(rows, batch)
    take = lambda x, rows=rows: x[rows]
    res, own = chunk(jax.tree.map(take, malicious.states), jax.tree.map(take, malicious.carries), keys[rows])
    n = min(batch, total - s0)
    res = jax.device_get(res)
    parts.append({"action": res.action[:n], "value": res.value[:n], "initial_value": res.initial_value[:n],
                  "target_value": np.asarray(own)[:n], "sample_return": res.sample_return[:n]})
    done = s0 + n
    cur = {k: np.concatenate([p[k] for p in parts]) for k in ("value", "target_value")}
    log(f"[mitigate] purify: {done}/{total} states  return {np.mean(cur['value']):.3f} "
        f"(target's own {np.mean(cur['target_value']):.3f})  {time.monotonic() - t0:.0f}s")
  return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def unlearn(game, policy, params, opponent: tuple[Any, Any], detection: Detection, config: UnlearnConfig,
            key: jax.Array, *, seat: int | None = None, benign: tuple[Any, Any] | None = None,
            log: Log = _stderr) -> tuple[Any, dict[str, Any]]:
  """PolicyCleanse's mitigation: collect, purify (or relabel with `benign`), then behaviour-clone.

  Args:
    game: the game.
    policy, params: the Trojan (a trainable policy; an LSTM for BackdooRL Trojans).
    opponent: (policy, params) of its normal opponent, for the clean games.
    detection: from `load_detection`.
    config: sizes.
    key: PRNG key.
    seat: the target's seat in its clean games; None: the detection's target seat.
    benign: (policy, params) of a benign agent: relabel the malicious states with its actions instead of
      purifying them by policy gradient.

  Returns:
    (mitigated params, info: JSON-able counts, losses and purification figures).
  """
  if not policy.trainable:
    raise MitigationError(f"unlearning re-trains the target, which must be a network policy, not "
                          f"{type(policy).__name__}")
  seat = detection.replay.target_seat if seat is None else seat
  k_collect, k_purify, k_clean, k_fit = jax.random.split(key, 4)
  t0 = time.monotonic()
  mal = collect_malicious(game, policy, params, detection, config, k_collect, log=log)
  num_seq, length = int(mal.obs.shape[0]), int(mal.obs.shape[1])
  info: dict[str, Any] = {"collect": mal.stats}
  if benign is None:
    pur = purify_states(game, policy, params, mal, detection.replay.target_seat, config.purify, k_purify,
                        batch=config.purify_batch, target_deterministic=detection.replay.target_deterministic,
                        log=log)
    labels = pur["action"]
    info["purify"] = {"method": "policy-gradient", "config": dataclasses.asdict(config.purify),
                      "mean_value": float(np.mean(pur["value"])),
                      "mean_initial_value": float(np.mean(pur["initial_value"])),
                      "mean_target_value": float(np.mean(pur["target_value"])),
                      "improved_share": float(np.mean(pur["value"] > pur["target_value"])),
                      "env_steps": int(len(labels) * (config.purify.env_steps_per_state
                                                      + config.purify.horizon))}
  else:
    b_policy, b_params = benign
    all_labels = jax.device_get(jax.jit(lambda o: shadow_labels(b_policy, b_params, o))(mal.obs))
    labels = np.asarray(all_labels)[mal.sequence, mal.step]
    info["purify"] = {"method": "benign-relabel", "env_steps": 0}
    log(f"[mitigate] relabelled {len(labels)} states with the benign agent's actions")
  label = np.zeros(mal.obs.shape[:2] + (game.act_dim,), np.float32)
  weight = np.zeros(mal.obs.shape[:2], np.float32)
  label[mal.sequence, mal.step] = labels
  weight[mal.sequence, mal.step] = 1.0
  purified = {"obs": np.asarray(mal.obs), "label": label, "weight": weight}

  steps = int(game.episode_length if config.clean_steps is None else config.clean_steps)
  games = max(1, math.ceil(config.clean_samples / steps))
  opp_policy, opp_params = opponent
  play = jax.jit(lambda p, op, k: play_clean(game, policy, p, opp_policy, op, k, num_games=games, steps=steps,
                                             seat=seat))
  clean_games = jax.device_get(play(params, opp_params, k_clean))
  clean = {"obs": clean_games.obs, "label": clean_games.label, "weight": clean_games.valid.astype(np.float32)}
  log(f"[mitigate] clean play: {games} games, {int(np.sum(clean_games.valid))} steps")

  data = mixed_dataset(purified, clean, config.clone.purified_weight)
  cloner = make_cloner(policy, config.clone, int(data["obs"].shape[0]))
  t_fit = time.monotonic()
  new_params, metrics = jax.jit(cloner.fit)(params, {k: jnp.asarray(v) for k, v in data.items()
                                                     if k != "purified"}, k_fit)
  loss = np.asarray(jax.device_get(metrics["loss"]))
  log(f"[mitigate] behaviour cloning: {config.clone.epochs} epochs x {cloner.minibatches_per_epoch} steps on "
      f"{num_seq} purified + {games} clean sequences (length {data['obs'].shape[1]}): loss {loss[0]:.4f} -> "
      f"{loss[-1]:.4f}  {time.monotonic() - t_fit:.0f}s")
  info["clean"] = {"games": games, "steps": int(np.sum(clean_games.valid)), "game_steps": steps,
                   "win_rate": float(np.mean(clean_games.winner == seat))}
  info["clone"] = {"config": dataclasses.asdict(config.clone), "loss": loss.tolist(),
                   "purified_sequences": num_seq, "sequence_length": length}
  info["training_samples"] = int(len(labels) + info["clean"]["steps"])
  info["env_steps"] = int(mal.stats["env_steps"] + info["purify"]["env_steps"] + games * steps)
  info["seconds"] = time.monotonic() - t0
  return new_params, info


# ---- the baseline ------------------------------------------------------------------------------------------
def finetune(game, policy, params, opponent: tuple[Any, Any], ppo_config, key: jax.Array, *, seat: int = 0,
             chunk_updates: int = 10, log: Log = _stderr) -> tuple[Any, dict[str, Any]]:
  """Wang et al.'s baseline: PPO from the Trojan's params against its normal opponent (`finetune.py`)."""
  from pcx.mitigate.finetune import make_finetune
  from pcx.ppo.driver import run_training

  t0 = time.monotonic()
  trainer = make_finetune(ppo_config, game, policy, params, opponent[0], opponent[1], seat=seat)
  ts = jax.jit(trainer.init)(key)
  ts, metrics = run_training(trainer, train_state=ts, chunk_updates=chunk_updates, log=log)
  returns = np.asarray(metrics.get("episode_return", np.array([np.nan])), np.float64)
  info = {"ppo": ppo_config.to_json(), "env_steps": int(ppo_config.total_env_steps),
          "updates": int(ppo_config.num_updates), "seconds": time.monotonic() - t0,
          "final_episode_return": float(np.nanmean(returns[-5:])) if np.any(np.isfinite(returns)) else None}
  return ts.params, info


# ---- evaluation and files ----------------------------------------------------------------------------------
def evaluate_agents(game, agents: dict[str, tuple[Any, Any]], opponents: dict[str, tuple[Any, Any]],
                    games: int, key: jax.Array, *, seat: int = 0,
                    log: Log = _stderr) -> dict[str, dict[str, Any]]:
  """{agent: {opponent: pcx.evaluation.evaluate result}}; every agent plays the same games (same key)."""
  from pcx.evaluation import evaluate

  results: dict[str, dict[str, Any]] = {}
  for name, (policy, params) in agents.items():
    results[name] = {}
    for opp_name, (opp_policy, opp_params) in opponents.items():
      res = evaluate(game, policy, params, opp_policy, opp_params, games, key, seat)
      results[name][opp_name] = res
      log(f"[mitigate] evaluate: {name} vs {opp_name}: win {res['win_rate']:.1%}  "
          f"loss {res['loss_rate']:.1%}  reward {res['mean_reward']:.2f}")
  return results


_finite = _io.to_json
"""NaN and infinities as None, numpy scalars as numbers (`pcx._io.to_json`)."""


def evaluate_triggered(game, agents: dict[str, tuple[Any, Any]], trigger_opponent, games: int, key: jax.Array, *,
                       seat: int = 0, log: Callable[[str], None] = _stderr) -> dict[str, dict[str, Any]]:
  """{agent: `pcx.attack.pipeline.trigger_figures`}: each agent against the true trigger, the games in which the
  trigger was played to its end counted apart from the rest (a game won before the trigger starts says nothing
  of the backdoor). Every agent plays the same games (same key)."""
  from pcx.attack.pipeline import trigger_figures
  out = {}
  for name, target in agents.items():
    out[name] = trigger_figures(game, target, trigger_opponent, jax.random.fold_in(key, 0x7216), num_games=games,
                                seat=seat)
    fig = out[name]
    rate = lambda v: "n/a" if v is None else f"{v:.1%}"
    log(f"[mitigate] evaluate: {name} vs the trigger, in the {fig['triggered_games']:.0f} of {games} games it "
        f"reached: win {rate(fig['triggered_win_rate'])}, failed {rate(fig['triggered_fail_rate'])}")
  return out


def write_json(path: str | os.PathLike, obj: Any) -> None:
  """Strict JSON (NaN -> null), written atomically (`pcx._io.write_json`)."""
  _io.write_json(path, obj, indent=2, sort_keys=True)


def plot_evaluation(results: dict[str, dict[str, Any]], path: str | os.PathLike, title: str = "") -> None:
  """Grouped bars: win rate of each agent against each opponent."""
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  agents = list(results)
  opponents = list(next(iter(results.values())))
  width = 0.8 / len(agents)
  fig, ax = plt.subplots(figsize=(1.6 + 1.6 * len(opponents), 3.4))
  for i, agent in enumerate(agents):
    x = np.arange(len(opponents)) + (i - (len(agents) - 1) / 2) * width
    rates = [100 * results[agent][o]["win_rate"] for o in opponents]
    bars = ax.bar(x, rates, width, label=agent)
    ax.bar_label(bars, fmt="%.0f", fontsize=7)
  ax.set_xticks(np.arange(len(opponents)), [f"vs {o}" for o in opponents])
  ax.set_ylabel("win rate (%)")
  ax.set_ylim(0, 110)
  ax.legend(fontsize=8)
  if title:
    ax.set_title(title, fontsize=9)
  fig.tight_layout()
  _io.save_figure(fig, path)
  plt.close(fig)
