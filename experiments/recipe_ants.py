"""A benign training recipe for run-to-goal-ants that moves the policy: PPO against a fixed opponent (still
first), the original's dense shaping at a sane reward scale, and a measured learning curve.

  python -m experiments.recipe_ants --run-dir runs/recipe/cpu --time-limit 3000             # CPU-sized
  python -m experiments.recipe_ants --run-dir runs/recipe/cpu --time-limit 3000 --resume    # go on
  python -m experiments.recipe_ants --preset gpu --seeds 8 --run-dir experiments/gpu/state/recipe ...
  python -m experiments.recipe_ants --curve-only --run-dir runs/recipe/cpu --out experiments/results/recipe
  python -m experiments.recipe_ants --opponent random --init-agent pcx/zoo/run-to-goal-ants/benign/0 ...

Why the earlier runs did not learn (experiments/train_benign.py's GPU config; approx KL 3e-4 per update):
- Reward scale. The env reward is +-1000 for a goal plus a dense move reward of order 1 per step, so the
  discounted returns are in the hundreds. With the value loss in those units, its gradient dominates the
  *global* gradient norm, which PPO clips to 0.5: the policy tower's share of each clipped step is tiny.
  And value clipping (+-0.2 around the rollout's values, absolute units) lets the value move by at most 0.2 a
  sample per update toward targets in the hundreds. Here the learner's reward is multiplied by
  `reward_scale` (0.01: goal 10, dense ~0.01 a step) and value clipping is off.
- Exploration cost. The control cost is on the raw Gaussian action (as the original): with log std 0 its
  mean is 0.5 * 8 = 4 a step, four times the survive bonus, and the first thing PPO learns is to shrink the
  std. The recipe starts at log std -0.5 (std 0.61, control cost ~1.5 a step).
- Opponent. Self-play from scratch gives a moving, equally clumsy opponent; the bar is goals against a still
  one, so the recipe trains against `still` first (the curriculum's next stages, `random` and then self-play
  snapshots, take the same compiled program: opponents are `UniformPolicy` params or frozen learner params).

Shaping (Bansal et al. 2018, gym_compete agents/ant.py): learner reward = reward_scale * (goal + coef *
move), move = forward velocity - 0.5 |a|^2 - 0.5e-3 |clip(cfrc_ext)|^2 + (+1 standing, -1 down), with coef
annealed linearly from 1 to 0 over `anneal_env_steps` env steps of each env (0: never annealed).

Learning rate. With a constant lr (2e-4 and 3e-4 on the CPU preset) the approx KL per update climbed (lr 2e-4,
C physics: 0.011 over updates 1-100, 0.042 at 701-800, 0.088 at 1401-1500) while the log std shrank, and the
goal rate against still fell back from 50% (updates 701-900) to 40% (experiments/results/recipe/README.md,
session 8). `--target-kl T` adapts the lr after each update to keep the KL
within [T/2, 2T] (lr / 1.5 above, x 1.5 below, clipped to [1e-6, 10 x --lr]; PPOConfig.target_kl); the lr is
in the checkpointed optimizer state, so --resume goes on with the adapted lr. Recommended: 0.01 to 0.02 (not
yet measured on the ants; the default stays None, a constant lr, so existing runs resume unchanged).

The learning curve is read off the training rollouts (the learner's stochastic policy against the fixed
opponent, seat 0): per update, episodes ended, goals (wins), goal rate = wins / episodes; plus the mean
shaped return, approx KL, clip fraction, log std (and the learning rate with --target-kl). Every chunk
rewrites RUN_DIR/curve.json and checkpoints the learner (learner-only, resumable with --resume). At the end (or --eval-games > 0 at each stop) the learner is
evaluated with `pcx.evaluation.evaluate` against still and random (seat 0, stochastic play, as the zoo's
manifests).

Curriculum (`--init-agent PATH`, an agent folder from `pcx.checkpoint.save_agent`): a fresh run starts its
learner from that agent's params, the policy network and the observation normaliser's statistics (mean, var,
count) alike, instead of `policy.init`; the optimizer (Adam moments, the adaptive lr from --lr) starts fresh,
as do the envs. The agent must be for the run's game, obs_dim and act_dim, with the run's policy spec (kind,
hidden sizes, init_log_std), else the command refuses it in one line. The run's config records it as
`init_agent` {"path", "params_sha256", "steps" (the agent's own env steps, when its manifest says)}: in the
checkpoint, curve.json and the saved agent's manifest (metadata.training.init_agent). A --resume goes on from
the checkpoint (the init is not applied again) and keeps that record; --init-agent may be repeated there only
with the same params (sha256), and cannot be added to a run begun without it.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import pathlib
import sys
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import envs
from envs.wrappers import Wrapper
from pcx import _cli, _io, checkpoint
from pcx._io import device_name
from pcx.agents import UNIFORM, builtin_policy
from pcx.evaluation import evaluate, evaluation_metadata
from pcx.games import with_physics
from pcx.policies import policy_from_spec
from pcx.ppo.driver import checkpoint_callback, load_or_init, run_training
from pcx.ppo.train import PPOConfig, TrainState, make_train

GAME = "run-to-goal-ants"
MADE_BY = "experiments/recipe_ants.py"
POLICY = {"kind": "mlp", "hidden": [128, 128], "init_log_std": -0.5}
"""PolicyCleanse's benign architecture (MLP 2x128), with a smaller initial std (see the module docstring)."""
RECIPE_PPO = {"learning_rate": 3e-4, "anneal_lr": False, "gamma": 0.99, "gae_lambda": 0.95, "clip_eps": 0.2,
              "clip_value": False, "vf_coef": 0.5, "ent_coef": 0.0, "max_grad_norm": 0.5,
              "normalize_advantages": True, "normalize_obs": True}
"""Shared by every preset. Constant learning rate, so that a run can be extended by --resume."""
PRESETS = {
    "cpu": {"num_envs": 32, "rollout_steps": 64, "num_epochs": 5, "num_minibatches": 16},
    "gpu": {"num_envs": 1024, "rollout_steps": 32, "num_epochs": 4, "num_minibatches": 16},
    "smoke": {"num_envs": 2, "rollout_steps": 8, "num_epochs": 1, "num_minibatches": 2},
}
"""Sizes: cpu 2048 env steps per update (16 minibatches of 128, 80 Adam steps); gpu 32k env steps per update
and seed (16 minibatches of 2k, 64 Adam steps; 305 updates = 10M env steps)."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class RecipeConfig:
  """Everything that decides a recipe run (stored in the checkpoint and in the agents' manifests)."""

  ppo: PPOConfig
  policy: dict[str, Any] = dataclasses.field(default_factory=lambda: dict(POLICY))
  reward_scale: float = 0.01
  """Multiplies the learner's reward (goal and dense) before GAE."""
  anneal_env_steps: int = 0
  """Env steps (of each env) over which the dense coefficient goes from 1 to 0; 0: dense kept at 1."""
  opponent: str = "still"
  """Fixed opponent at seat 1: still or random (UniformPolicy params)."""
  game: str = GAME
  """Registered game, or module:Class (a test game)."""
  dense_key: str = "reward/move"
  """Metric of the dense shaping reward."""
  physics: str = "mjx"
  """The game's physics backend (`--physics`: mjx or c, envs/c_physics.py)."""
  init_agent: dict[str, Any] | None = None
  """The agent the learner started from (`--init-agent`: {"path", "params_sha256", ...}); None: a fresh
  `policy.init`."""

  def to_json(self) -> dict[str, Any]:
    out = {"game": self.game, "dense_key": self.dense_key, "ppo": self.ppo.to_json(), "policy": self.policy,
           "reward_scale": self.reward_scale, "anneal_env_steps": self.anneal_env_steps,
           "opponent": self.opponent, "learner_seat": 0}
    if self.physics != "mjx":  # MJX runs' configs as before the backends, so their checkpoints still resume
      out["physics"] = self.physics
    if self.init_agent is not None:  # absent for a fresh init, so earlier runs' configs are unchanged
      out["init_agent"] = dict(self.init_agent)
    return out


class ScaledShaping(Wrapper):
  """Learner reward = scale * (sparse + coef * dense), coef = clip(1 - env_steps / anneal_steps, 0, 1).

  `dense_key`: one metric, or several joined by `+` (their sum: sumo's `reward/move+reward/approach+reward/push`).

  Each env counts its steps in `metrics["recipe/steps"]` ([2] int32; `AutoReset` carries it across episode
  ends), so the count is the env's age (updates x rollout steps), restored by `restart_clock` on resume.
  """

  def __init__(self, game, scale: float, anneal_steps: int = 0, dense_key: str = "reward/move",
               sparse_key: str = "reward/goal"):
    super().__init__(game)
    keys = tuple(getattr(game, "metric_keys", ()))
    for key in (*dense_key.split("+"), sparse_key):
      if key not in keys:
        raise ValueError(f"{getattr(game, 'name', game)} has no metric {key!r}")
    if not scale > 0 or anneal_steps < 0:
      raise ValueError(f"scale must be > 0 and anneal_steps >= 0, got {scale}, {anneal_steps}")
    self.scale, self.anneal_steps = float(scale), int(anneal_steps)
    self.dense_key, self.sparse_key = dense_key, sparse_key
    self.metric_keys = keys + ("recipe/steps",)

  def coef(self, steps: jax.Array) -> jax.Array:
    if self.anneal_steps == 0:
      return jnp.ones(steps.shape, jnp.float32)
    return jnp.clip(1.0 - steps.astype(jnp.float32) / self.anneal_steps, 0.0, 1.0)

  def reset(self, key):
    state = self.game.reset(key)
    return state.replace(metrics={**state.metrics, "recipe/steps": jnp.zeros((2,), jnp.int32)})

  def step(self, state, actions):
    steps = state.metrics["recipe/steps"]
    state = self.game.step(state, actions)
    dense = sum(state.metrics[k] for k in self.dense_key.split("+"))
    reward = self.scale * (state.metrics[self.sparse_key] + self.coef(steps) * dense)
    return state.replace(reward=reward.astype(jnp.float32),
                         metrics={**state.metrics, "recipe/steps": steps + 1})


def restart_clock(ts: TrainState, rollout_steps: int) -> TrainState:
  """Sets every env's shaping step count to updates done x rollout steps (fresh envs after a resume)."""
  metrics = ts.env_state.metrics
  steps = (ts.update_step * rollout_steps).astype(jnp.int32)
  shape = metrics["recipe/steps"].shape
  steps = jnp.broadcast_to(steps.reshape(steps.shape + (1,) * (len(shape) - steps.ndim)), shape)
  return ts.replace(env_state=ts.env_state.replace(metrics={**metrics, "recipe/steps": steps}))


def make_game(name: str, physics: str = "mjx"):
  if ":" in name:
    module, _, attr = name.partition(":")
    return with_physics(getattr(importlib.import_module(module), attr)(), name, physics)
  return envs.make(name, physics)


def opponent_params(name: str, game) -> dict[str, jax.Array]:
  policy, params = builtin_policy(name, game)
  assert policy is UNIFORM
  return params


def make_trainer(config: RecipeConfig, game, dense_key: str | None = None, initial_params: Any = None):
  """(PPO `Trainer` of seat 0 against the fixed opponent on the shaped game, the learner's policy).

  `initial_params`: the learner's params at init (network and normaliser, e.g. `load_init_agent`'s); None:
  `policy.init`.
  """
  shaped = ScaledShaping(game, config.reward_scale, config.anneal_env_steps, dense_key or config.dense_key)
  policy = policy_from_spec(config.policy)
  return make_train(config.ppo, shaped, policy, UNIFORM, opponent_params(config.opponent, game),
                    learner_seat=0, initial_params=initial_params), policy


def load_init_agent(path: str, game, config: RecipeConfig) -> tuple[dict[str, Any], Any]:
  """(the `init_agent` record, the params) of the agent folder `path`, checked against the run.

  Raises:
    checkpoint.AgentLoadError: (one line) an unreadable agent, or one for another game, obs_dim or act_dim,
      or with another policy spec than the run's.
  """
  agent = checkpoint.load_agent(path, game=game.name, obs_dim=int(game.obs_dim), act_dim=int(game.act_dim))
  policy = policy_from_spec(config.policy)
  if agent.policy != policy:
    raise checkpoint.AgentLoadError(
        f"{path}: agent has policy {json.dumps(agent.policy.spec)}, this run {json.dumps(policy.spec)} "
        "(see --init-log-std)")
  record = {"path": str(path), "params_sha256": agent.manifest["params_sha256"]}
  steps = agent.manifest.get("metadata", {}).get("steps")
  if isinstance(steps, int) and not isinstance(steps, bool):
    record["steps"] = steps
  return record, agent.params


CURVE_KEYS = ("episodes", "wins", "losses", "ties", "episode_return", "approx_kl", "clip_frac", "log_std",
              "grad_norm", "loss/value", "loss/policy", "reward", "learning_rate")


def curve_of(history: dict[str, np.ndarray], config: RecipeConfig, seconds: list[float]) -> dict[str, Any]:
  """The learning curve: per update (per seed) env steps, goal rate and the training numbers."""
  per_update = config.ppo.env_steps_per_update
  n = history["episodes"].shape[1] if history else 0
  episodes = history.get("episodes", np.zeros((0, 0)))
  wins = history.get("wins", np.zeros((0, 0)))
  rate = np.where(episodes > 0, wins / np.maximum(episodes, 1), np.nan)
  out = {"env_steps_per_update": per_update, "updates": n,
         "env_steps": [per_update * (i + 1) for i in range(n)],
         "goal_rate": [[None if not np.isfinite(v) else float(v) for v in row] for row in rate],
         "wall_s": [float(s) for s in seconds]}
  for k in CURVE_KEYS:
    if k in history:
      out[k] = [[None if not np.isfinite(v) else float(v) for v in row] for row in np.asarray(history[k], float)]
  return out


def plot_curve(curve: dict[str, Any], path: pathlib.Path, title: str, window: int = 10) -> None:
  """Goal rate (smoothed over `window` updates' episodes) and mean shaped return against env steps."""
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  steps = np.asarray(curve["env_steps"], float)
  fig, axes = plt.subplots(1, 3, figsize=(14, 4))
  eps = np.asarray(curve["episodes"], float)
  wins = np.asarray(curve["wins"], float)
  for s in range(eps.shape[0]):
    kernel = np.ones(max(1, min(window, eps.shape[1])))  # "same" keeps the series' length only if shorter
    e, w = np.convolve(eps[s], kernel, "same"), np.convolve(wins[s], kernel, "same")
    axes[0].plot(steps, np.where(e > 0, w / np.maximum(e, 1), np.nan), label=f"seed {s}")
    ret = np.asarray([np.nan if v is None else v for v in curve["episode_return"][s]], float)
    axes[1].plot(steps[np.isfinite(ret)], ret[np.isfinite(ret)], ".-", ms=2, lw=0.6)
    axes[2].plot(steps, np.asarray(curve["approx_kl"][s], float))
  axes[0].axhline(0.9, color="k", ls="--", lw=0.8)
  axes[0].set(xlabel="env steps (learner)", ylabel=f"goal rate vs opponent ({window}-update window)",
              ylim=(-0.02, 1.02))
  axes[1].set(xlabel="env steps", ylabel="mean shaped return of the episodes ended (scaled)")
  axes[2].set(xlabel="env steps", ylabel="approx KL per update", yscale="log")
  fig.suptitle(title, fontsize=9)
  fig.tight_layout()
  path.parent.mkdir(parents=True, exist_ok=True)
  fig.savefig(path, dpi=110)
  plt.close(fig)


def _parser() -> argparse.ArgumentParser:
  p = argparse.ArgumentParser(prog="python -m experiments.recipe_ants", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--preset", choices=sorted(PRESETS), default="cpu")
  p.add_argument("--game", default=GAME, help="registered game, or module:Class (tests)")
  p.add_argument("--dense-key", default="reward/move",
                 help="the dense shaping metric, or several joined by + (summed), e.g. for sumo "
                      "reward/move+reward/approach+reward/push (default reward/move)")
  p.add_argument("--seeds", type=int, default=1, help="agents at once (vmapped); seed i = --seed + i")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--updates", type=int, default=5000, help="total updates of the run (constant lr)")
  p.add_argument("--num-envs", type=int, default=None)
  p.add_argument("--rollout-steps", type=int, default=None)
  p.add_argument("--epochs", type=int, default=None)
  p.add_argument("--minibatches", type=int, default=None)
  p.add_argument("--lr", type=float, default=None, help="(initial, with --target-kl) learning rate")
  p.add_argument("--target-kl", type=float, default=None,
                 help="adapt the lr to this approx KL per update (recommended 0.01-0.02); default: constant lr")
  p.add_argument("--reward-scale", type=float, default=0.01)
  p.add_argument("--init-log-std", type=float, default=POLICY["init_log_std"])
  p.add_argument("--anneal-env-steps", type=int, default=0,
                 help="per-env steps over which the dense reward is annealed away (0: kept)")
  p.add_argument("--opponent", choices=("still", "random"), default="still")
  p.add_argument("--init-agent", default=None, metavar="PATH",
                 help="start a fresh run's learner from this agent folder's params and observation "
                      "normaliser (same game, obs/act dims and policy spec); recorded in the config as "
                      "init_agent")
  p.add_argument("--chunk", type=int, default=5, help="updates per jitted call (one checkpoint each)")
  p.add_argument("--run-dir", default="runs/recipe/cpu")
  p.add_argument("--resume", action="store_true")
  p.add_argument("--time-limit", type=float, default=None, help="no new chunk after this many seconds")
  p.add_argument("--eval-games", type=int, default=0, help="evaluation games per opponent at the end")
  p.add_argument("--eval-seed", type=int, default=12345)
  p.add_argument("--save-agent", default=None, help="save seed 0's learner as an agent folder here")
  p.add_argument("--save-agents", default=None, metavar="DIR",
                 help="save every seed's learner as an agent folder DIR/<seed> (the evaluation, if any, "
                      "is seed 0's and is recorded in seed 0's folder only)")
  p.add_argument("--curve-only", action="store_true", help="only write curve JSON/PNG from RUN_DIR")
  p.add_argument("--out", default=None, help="where curve.json / curve.png are copied (default RUN_DIR)")
  _cli.add_physics_argument(p)
  return p


def config_from_args(args) -> RecipeConfig:
  sizes = dict(PRESETS[args.preset])
  for name, value in (("num_envs", args.num_envs), ("rollout_steps", args.rollout_steps),
                      ("num_epochs", args.epochs), ("num_minibatches", args.minibatches)):
    if value is not None:
      sizes[name] = value
  ppo = PPOConfig(**{**RECIPE_PPO, **sizes, "num_updates": args.updates,
                     **({} if args.lr is None else {"learning_rate": args.lr}),
                     **({} if args.target_kl is None else {"target_kl": args.target_kl})})
  return RecipeConfig(ppo=ppo, policy={**POLICY, "init_log_std": args.init_log_std},
                      reward_scale=args.reward_scale, anneal_env_steps=args.anneal_env_steps,
                      opponent=args.opponent, game=args.game, dense_key=args.dense_key, physics=args.physics)


def _devices_of(saved: dict) -> str:
  """The devices a saved run trained on, with the updates each ran ("gpu:A (0-740), gpu:B (740-)")."""
  devices = saved.get("devices") or [{"from_update": 0, "device": saved.get("device")}]
  ends = [d["from_update"] for d in devices[1:]] + [saved["curve"]["updates"]]
  return ", ".join(f"{d['device']} ({d['from_update']}-{end})" for d, end in zip(devices, ends))


def _same_run(saved: dict | None, config: dict) -> bool:
  """Whether a checkpoint's config is this run's: equal, except that a run without lr annealing may be
  extended (`--updates` larger or smaller: the total is then only where the run stops)."""
  if saved is None:
    return False
  strip = lambda c: {**c, "ppo": {k: v for k, v in c["ppo"].items() if k != "num_updates"}}
  if not config.get("ppo", {}).get("anneal_lr", True) and not saved.get("ppo", {}).get("anneal_lr", True):
    return strip(saved) == strip(config)
  return saved == config


def main(argv=None) -> int:
  args = _parser().parse_args(argv)
  from pcx import _runtime
  _runtime.setup()
  config = config_from_args(args)
  run_dir = pathlib.Path(args.run_dir)
  out = pathlib.Path(args.out) if args.out else run_dir
  out.mkdir(parents=True, exist_ok=True)
  curve_file = run_dir / "curve.json"
  log = lambda line: print(line, file=sys.stderr, flush=True)
  title = (f"{config.game} vs {config.opponent}, {args.seeds} seed(s), {config.ppo.num_envs} envs x "
           f"{config.ppo.rollout_steps} steps/update, on {device_name()}")
  if args.curve_only:
    saved = json.loads(curve_file.read_text())
    _io.write_json(out / "curve.json", saved)
    plot_curve(saved["curve"], out / "curve.png", title.replace(f"on {device_name()}", f"on {_devices_of(saved)}"))
    return 0

  game = make_game(config.game, config.physics)
  seeds = [args.seed + i for i in range(args.seeds)]
  keys = jnp.stack([jax.random.PRNGKey(s) for s in seeds])
  state_dir = run_dir / "train_state"
  resuming = args.resume and checkpoint.has_train_state(state_dir)
  initial_params = None
  if args.init_agent is not None:
    try:
      record, initial_params = load_init_agent(args.init_agent, game, config)
    except checkpoint.AgentLoadError as e:
      log(f"recipe_ants: error: --init-agent refused: {e}")
      return 2
    config = dataclasses.replace(config, init_agent=record)
  saved_config = checkpoint.read_train_state_metadata(state_dir).get("config") if resuming else None
  if resuming:  # the checkpoint holds the learner: no init, but the record of where it started is kept
    initial_params = None
    saved_init = (saved_config or {}).get("init_agent")
    saved_sha = None if saved_init is None else saved_init.get("params_sha256")
    if config.init_agent is not None and saved_sha != config.init_agent["params_sha256"]:
      started = "without an init agent" if saved_init is None else f"from params sha256 {saved_sha}"
      log(f"recipe_ants: error: {state_dir} was started {started}, not from --init-agent {args.init_agent} "
          "(--init-agent applies to a fresh run only)")
      return 2
    config = dataclasses.replace(config, init_agent=saved_init)
  trainer, policy = make_trainer(config, game, initial_params=initial_params)
  meta = {"config": config.to_json(), "seeds": seeds}
  history: dict[str, np.ndarray] = {}
  seconds: list[float] = []
  evaluations: list[dict[str, Any]] = []
  devices: list[dict[str, Any]] = []
  if resuming:
    if not _same_run(saved_config, meta["config"]):
      log(f"recipe_ants: error: {state_dir} was saved with another config")
      return 2
    train_state = load_or_init(trainer, keys[0], state_dir, keys=keys)
    train_state = jax.vmap(lambda t: restart_clock(t, config.ppo.rollout_steps))(train_state)
    saved = json.loads(curve_file.read_text())
    done = int(np.asarray(train_state.update_step).reshape(-1)[0])
    history = {k: np.asarray(saved["history"][k], float)[:, :done] for k in saved["history"]}
    seconds = saved["curve"]["wall_s"][:done]
    evaluations = list(saved.get("evaluations", []))
    devices = [d for d in saved.get("devices", [{"from_update": 0, "device": saved.get("device")}])
               if d["from_update"] < done]
    log(f"[recipe] resumed at update {done}")
  elif checkpoint.has_train_state(state_dir):
    log(f"recipe_ants: error: {state_dir} exists (pass --resume, or another --run-dir)")
    return 2
  else:
    train_state = jax.jit(jax.vmap(trainer.init))(keys)
    if config.init_agent is not None:
      log(f"[recipe] learner initialised from {config.init_agent['path']} "
          f"(params sha256 {config.init_agent['params_sha256'][:16]}...)")
  run_dir.mkdir(parents=True, exist_ok=True)
  if not devices or devices[-1]["device"] != device_name():  # which card trained which updates
    devices.append({"from_update": int(np.asarray(train_state.update_step).reshape(-1)[0]), "device": device_name()})
  save_state = checkpoint_callback(state_dir, meta, learner_only=True)
  t_last = [time.monotonic()]
  wall0 = seconds[-1] if seconds else 0.0

  def on_chunk(ts, metrics, done):
    now = time.monotonic()
    n = metrics["episodes"].shape[1]
    base = seconds[-1] if seconds else wall0
    seconds.extend(base + (now - t_last[0]) * (i + 1) / n for i in range(n))
    t_last[0] = now
    for k in metrics:
      v = np.asarray(metrics[k], float)
      history[k] = np.concatenate([history[k], v], axis=1) if k in history else v
    save_state(ts, metrics, done)
    curve = curve_of(history, config, seconds)
    _io.write_json(curve_file, {"config": config.to_json(), "seeds": seeds, "device": device_name(),
                             "devices": devices, "curve": curve, "evaluations": evaluations,
                             "history": {k: v.tolist() for k, v in history.items()}})

  log(f"[recipe] {title}; {config.ppo.env_steps_per_update} env steps per update and seed; "
      f"config {json.dumps(config.to_json())}")
  deadline = None if args.time_limit is None else time.monotonic() + args.time_limit
  train_state, _ = run_training(trainer, train_state=train_state, chunk_updates=args.chunk,
                                num_seeds=len(seeds), on_chunk=on_chunk, log=log, deadline=deadline)
  done = int(np.asarray(train_state.update_step).reshape(-1)[0])
  saved = json.loads(curve_file.read_text()) if curve_file.is_file() else None
  evaluation = {}
  if args.eval_games > 0:
    params = jax.tree.map(lambda x: x[0], train_state.params)
    for name in ("still", "random"):
      t0 = time.monotonic()
      rates = evaluate(game, policy, params, UNIFORM, opponent_params(name, game), args.eval_games,
                       jax.random.PRNGKey(args.eval_seed), 0)
      evaluation[name] = {**evaluation_metadata(rates), "mean_length": rates.get("mean_length"),
                          "at_update": done, "env_steps": done * config.ppo.env_steps_per_update}
      log(f"[eval] seed {seeds[0]} at update {done} vs {name}: win {rates['win_rate']:.1%} over "
          f"{args.eval_games} games ({time.monotonic() - t0:.0f} s)")
    if saved is not None:
      evaluations.append(evaluation)
      saved["evaluations"] = evaluations
      _io.write_json(curve_file, saved)
  def save(path, i):
    params = jax.tree.map(lambda x: x[i], train_state.params)
    checkpoint.save_agent(path, policy, params, game=game.name, obs_dim=game.obs_dim,
                          act_dim=game.act_dim, metadata={
                              "kind": "benign", "seed": seeds[i], "made_by": MADE_BY,
                              "training": config.to_json(), "updates": done,
                              "steps": done * config.ppo.env_steps_per_update,
                              **({"evaluation": evaluation, "evaluation_seed": args.eval_seed}
                                 if i == 0 and evaluation else {}),
                              "device": _devices_of(saved) if saved else device_name()})
  if args.save_agent:
    save(args.save_agent, 0)
  if args.save_agents:
    for i, s in enumerate(seeds):
      save(pathlib.Path(args.save_agents) / str(s), i)
      log(f"[recipe] seed {s}'s learner saved to {pathlib.Path(args.save_agents) / str(s)}")
  if saved is not None:
    if out != run_dir:
      _io.write_json(out / "curve.json", saved)
    plot_curve(saved["curve"], out / "curve.png", title)
  return 0


if __name__ == "__main__":
  sys.exit(main())
