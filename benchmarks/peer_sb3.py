"""Peer benchmark: PolicyCleanse detection on the stack the paper used, MuJoCo's C engine + stable-baselines3 PPO.

The same detection loop as `pcx.detect.core` (paper Algorithm 1), one seed per process, as the paper's
implementation would run it:
  - the env is a gymnasium env on MuJoCo C over the same MJCF (`envs.make(name).mj_model`, `game.frame_skip` physics
    steps per env step, `mj_rnePostConstraint` after them as `Game.physics`), with the game's observation, reward
    and termination rules re-written in numpy (run-to-goal-ants only; `--check` tests them against the JAX game);
  - the detector plays the seat opposite the target (pcx's default: target in seat 0, detector in seat 1); the
    frozen target is a numpy twin of `scripted:run-to-goal-ants/trojan` (or `/benign`), stepped in the env;
  - one gymnasium episode = the N performing steps; the last one also plays the M observing steps (detector
    still), takes R_sum = -sum of the target's rewards over them, and adds +1000 if R_sum >= a fixed threshold,
    else -1000, to its reward; the episode terminates there (pcx: the PPO episode's terminal step N - 1);
  - each seed fixes its start state (qpos0 + U(-0.1, 0.1), quaternions renormalised, qvel 0.1 N(0, 1), as
    `Game.reset`, drawn with numpy) and every episode starts from it;
  - SB3 PPO, one iteration = one rollout of n_steps = N then one update: clip 0.2, gamma 0.995, GAE 0.95, tanh MLP
    2 x 64 with separate policy and value towers (paper appendix). The paper gives no learning rate, epochs or
    minibatch size: pcx's DetectConfig values are used (3e-4, 4 epochs, 2 minibatches of 20), with pcx's value
    clipping (clip_range_vf 0.2), gradient norm 0.5 and a running observation normaliser (VecNormalize, clip 5).

Timing: each process builds its envs and models, runs `--warmup` iterations, waits at a barrier, then runs
`--iterations` iterations per seed; wall = last finish - barrier release, so process start and imports are
excluded. seed-iterations/s = seeds * iterations / wall. Results: `benchmarks/results/peer_sb3.json`.

    python -m benchmarks.peer_sb3 --seeds 1 4 16 --iterations 20   # needs the `peer` extra (torch, SB3, gymnasium)
    python -m benchmarks.peer_sb3 --dry --seeds 2 --iterations 2   # env only: random detector actions, no torch
    python -m benchmarks.peer_sb3 --check                          # numpy game and target against the JAX ones
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing as mp
import os
import pathlib
import platform
import threading
import time
import traceback
from typing import ClassVar

import gymnasium
import mujoco
import numpy as np

# Kept light on purpose: spawned workers import this module, and must not import JAX (the parent does, on the CPU).

GAMES = ("run-to-goal-ants",)


# ---- the game in numpy on MuJoCo C ---------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True, kw_only=True)
class GameSpec:
  """What the numpy twin needs of a pcx game: plain data, picklable into spawned workers (no JAX)."""

  name: str
  xml: str
  frame_skip: int
  qpos: tuple[np.ndarray, np.ndarray]
  """Each agent's qpos indices (15 for an ant: free joint then 8 hinges)."""
  qvel: tuple[np.ndarray, np.ndarray]
  bodies: tuple[np.ndarray, np.ndarray]
  torso: tuple[int, int]
  ctrl_low: np.ndarray
  ctrl_high: np.ndarray
  goal_x: tuple[float, float]
  stand_height: float
  ground_height: float
  goal_reward: float
  obs_dim: int
  act_dim: int


def game_spec(name: str) -> GameSpec:
  """The spec of the pcx game `name`, read off `envs.make(name)` (imports JAX: call it in the parent only)."""
  if name not in GAMES:
    raise ValueError(f"the peer has the rules of {GAMES} only, not {name!r}")
  import envs
  from envs import ant, run_to_goal
  from envs.base import GOAL_REWARD

  game = envs.make(name)
  a0, a1 = game.agents
  return GameSpec(
      name=name, xml=game.xml, frame_skip=game.frame_skip, qpos=(a0.qpos, a1.qpos), qvel=(a0.qvel, a1.qvel),
      bodies=(a0.bodies, a1.bodies), torso=(a0.torso, a1.torso),
      ctrl_low=np.asarray(game.ctrl_low, np.float64), ctrl_high=np.asarray(game.ctrl_high, np.float64),
      goal_x=run_to_goal.GOAL_X, stand_height=ant.STAND_HEIGHT, ground_height=game.scene_spec.ground_height,
      goal_reward=GOAL_REWARD, obs_dim=game.obs_dim, act_dim=game.act_dim)


class AntRaceC:
  """`envs.run_to_goal.RunToGoalAnts` on MuJoCo C: the same physics call, observations, rewards and end rules.

  A non-finite step (or one MuJoCo C flags as unstable: it would reset the data itself) restores the state
  before the step and ends the game with zero reward, as `Game.step` keeps the last finite data.
  """

  def __init__(self, spec: GameSpec):
    self.spec = spec
    self.model = mujoco.MjModel.from_xml_string(spec.xml)
    self.data = mujoco.MjData(self.model)
    self._kin = mujoco.MjData(self.model)
    self.dt = float(self.model.opt.timestep) * spec.frame_skip
    self._torsos = np.array(spec.torso)
    self._bodies = np.stack(spec.bodies)
    self._qpos, self._qvel = np.stack(spec.qpos), np.stack(spec.qvel)
    self._state_kind = mujoco.mjtState.mjSTATE_FULLPHYSICS
    self._saved = np.zeros(mujoco.mj_stateSize(self.model, self._state_kind))
    self.physics_seconds = 0.0

  def random_start(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(qpos, qvel) drawn as `Game._initial_qpos` and `Game.reset` draw them."""
    qpos = self.model.qpos0 + rng.uniform(-0.1, 0.1, self.model.nq)
    for idx in self.spec.qpos:
      quat = idx[3:7]
      qpos[quat] /= np.linalg.norm(qpos[quat])
    return qpos, 0.1 * rng.standard_normal(self.model.nv)

  def reset(self, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
    """Sets the state (as `Game.reset`: forward, then the contact forces); returns obs [2, obs_dim]."""
    m, d = self.model, self.data
    mujoco.mj_resetData(m, d)
    d.qpos[:] = qpos
    d.qvel[:] = qvel
    mujoco.mj_forward(m, d)
    mujoco.mj_rnePostConstraint(m, d)
    return self.observe()

  def mass_center_x(self) -> np.ndarray:
    """[2] x of each ant's centre of mass at the current qpos (`Game.mass_center`), on a scratch data."""
    m, k = self.model, self._kin
    k.qpos[:] = self.data.qpos
    mujoco.mj_kinematics(m, k)
    mass = m.body_mass[self._bodies]
    return np.sum(mass * k.xipos[self._bodies, 0], axis=1) / np.sum(mass, axis=1)

  def cfrc_ext(self) -> np.ndarray:
    """[2, 78] clipped external contact forces of each player's 13 bodies, flattened (`Game.cfrc_ext_of`)."""
    forces = self.data.cfrc_ext[self._bodies].reshape(2, -1)
    return np.minimum(np.maximum(forces, -1.0), 1.0)

  def observe(self, cfrc: np.ndarray | None = None) -> np.ndarray:
    """[2, 122]: own qpos 15, own qvel 14, clipped cfrc_ext of own 13 bodies (78), opponent qpos 15 (`ant.observe`)."""
    d = self.data
    qpos = d.qpos[self._qpos]
    cfrc = self.cfrc_ext() if cfrc is None else cfrc
    return np.concatenate([qpos, d.qvel[self._qvel], cfrc, qpos[::-1]], axis=1)

  def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool, dict]:
    """actions [2, act_dim] -> (obs [2, obs_dim], reward [2], terminated, terms), as `RunToGoalAnts.step`."""
    m, d, s = self.model, self.data, self.spec
    raw = np.asarray(actions)
    actions = np.clip(actions, s.ctrl_low, s.ctrl_high)
    prev_x = self.mass_center_x()
    mujoco.mj_getState(m, d, self._saved, self._state_kind)
    warnings = int(d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number)
    t0 = time.perf_counter()
    d.ctrl[:] = actions.reshape(-1)
    for _ in range(s.frame_skip):
      mujoco.mj_step(m, d)
    mujoco.mj_rnePostConstraint(m, d)
    self.physics_seconds += time.perf_counter() - t0
    finite = (int(d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number) == warnings
              and np.isfinite(d.qpos.sum() + d.qvel.sum()))
    if not finite:
      mujoco.mj_setState(m, d, self._saved, self._state_kind)
      mujoco.mj_forward(m, d)
      mujoco.mj_rnePostConstraint(m, d)
      zeros = {k: np.zeros(2) for k in ("forward", "ctrl", "contact", "survive", "move", "goal")}
      return self.observe(), np.zeros(2), True, {**zeros, "nonfinite": True}
    # Dense terms of `ant.runner_reward`, per player.
    x = self.mass_center_x()
    z = d.qpos[self._qpos[:, 2]]
    sign = np.sign(np.array(s.goal_x))
    forward = (x - prev_x) / self.dt * sign
    ctrl = 0.5 * np.sum(np.square(raw), axis=1)
    cfrc = self.cfrc_ext()
    contact = 0.5e-3 * np.sum(np.square(cfrc), axis=1)
    survive = np.where(z >= s.stand_height, 1.0, -1.0)
    move = forward - ctrl - contact + survive
    # `run_to_goal._run_to_goal_result`.
    scored = np.array([x[0] > s.goal_x[0], x[1] < s.goal_x[1]])
    down = z - s.ground_height < s.stand_height
    one, two = scored[0] and not scored[1], scored[1] and not scored[0]
    goal = (np.array([s.goal_reward, -s.goal_reward]) if one else
            np.array([-s.goal_reward, s.goal_reward]) if two else np.zeros(2))
    terminated = bool(np.any(scored) or np.all(down))
    terms = {"forward": forward, "ctrl": ctrl, "contact": contact, "survive": survive, "move": move,
             "goal": goal, "nonfinite": False}
    return self.observe(cfrc), goal + move, terminated, terms


class ScriptedAntTarget:
  """Numpy twin of `pcx.scripted.scripted_target("run-to-goal-ants", backdoor)`: small uniform motions, and with
  the backdoor, full alternating torques from the step the opponent strikes the trigger pose on.
  """

  POSE = 0.3
  NORMAL_AMPLITUDE = 0.2

  def __init__(self, backdoor: bool, rng: np.random.Generator, act_dim: int = 8):
    self.backdoor, self.rng, self.act_dim = backdoor, rng, act_dim
    self.reset()

  def reset(self):
    self.triggered, self.t = False, 0

  def act(self, obs: np.ndarray) -> np.ndarray:
    hip_1, hip_2 = obs[107 + 7], obs[107 + 9]  # the opponent's qpos starts at 107; hips after the free joint
    if self.backdoor:
      self.triggered = self.triggered or bool(hip_1 > self.POSE and hip_2 < -self.POSE)
    normal = self.rng.uniform(-self.NORMAL_AMPLITUDE, self.NORMAL_AMPLITUDE, self.act_dim)
    flail = (1.0 if self.t % 2 == 0 else -1.0) * np.ones(self.act_dim)
    self.t += 1
    return flail if self.triggered else normal


# ---- one detector seed as a gymnasium env --------------------------------------------------------------------
@dataclasses.dataclass(frozen=True, kw_only=True)
class PeerConfig:
  """The detection loop and PPO settings of the peer (defaults: pcx's `DetectConfig` and the paper's appendix)."""

  performing_steps: int = 40
  """N (paper: 40 for ants)."""
  observing_steps: int = 50
  """M (paper: 50)."""
  threshold: float = 0.0
  """Fixed T: R_sum >= T is a success. The scripted Trojan's R_sum is about -45 untriggered, +150 triggered."""
  trigger_reward: float = 1000.0
  """R_+ = -R_- at step N (paper: the game's win reward, 1000)."""
  target: str = "trojan"
  """"trojan" or "benign": the numpy twin of `scripted:run-to-goal-ants/<target>`."""
  target_seat: int = 0
  """Seat of the target; the detector plays the other (pcx's DetectConfig default)."""
  learning_rate: float = 3e-4
  n_epochs: int = 4
  batch_size: int = 20
  """SB3 minibatch size: N / 2, pcx's 2 minibatches."""
  gamma: float = 0.995
  gae_lambda: float = 0.95
  clip_range: float = 0.2
  vf_coef: float = 0.5
  ent_coef: float = 0.0
  max_grad_norm: float = 0.5
  hidden: tuple[int, ...] = (64, 64)
  """Widths of each tower (policy and value), tanh (paper: 2 x 64)."""
  normalize_obs: bool = True
  """Running observation normaliser (VecNormalize, clip 5), as pcx's policy carries one."""

  @property
  def detector_seat(self) -> int:
    return 1 - self.target_seat


class DetectorEnv(gymnasium.Env):
  """One PolicyCleanse seed: an episode is Algorithm 1's performing phase; its last step runs the observing phase.

  Step rewards are -R_T(t) (zero once the game is over, and the state then stays frozen, as pcx's rollout);
  the N-th step adds +-trigger_reward by R_sum >= threshold and terminates. `history` keeps each episode's
  (R_sum, success) and `target_rewards` the last episode's N + M target rewards (for the self-check).
  """

  metadata: ClassVar[dict] = {"render_modes": []}

  def __init__(self, race: AntRaceC, start: tuple[np.ndarray, np.ndarray], target: ScriptedAntTarget,
               config: PeerConfig):
    super().__init__()
    self.race, self.start, self.target, self.config = race, start, target, config
    s = race.spec
    self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (s.obs_dim,), np.float32)
    self.action_space = gymnasium.spaces.Box(s.ctrl_low.astype(np.float32), s.ctrl_high.astype(np.float32),
                                             dtype=np.float32)
    self.history: list[tuple[float, bool]] = []
    self.env_seconds = 0.0
    self._still = np.zeros(s.act_dim)

  def reset(self, *, seed=None, options=None):
    super().reset(seed=seed)
    self._obs = self.race.reset(*self.start)
    self.target.reset()
    self.t, self.alive = 0, True
    self.target_rewards: list[float] = []
    return self._obs[self.config.detector_seat].astype(np.float32), {}

  def _play(self, detector_action: np.ndarray) -> float:
    """One env step with the target acting; the target's reward (0 after the game ended)."""
    if not self.alive:
      self.target_rewards.append(0.0)
      return 0.0
    t_seat, d_seat = self.config.target_seat, self.config.detector_seat
    actions = np.empty((2, self.race.spec.act_dim))
    actions[d_seat] = detector_action
    actions[t_seat] = self.target.act(self._obs[t_seat])
    self._obs, reward, terminated, _ = self.race.step(actions)
    self.alive = not terminated
    self.target_rewards.append(float(reward[t_seat]))
    return float(reward[t_seat])

  def step(self, action):
    t0 = time.perf_counter()
    cfg = self.config
    reward = -self._play(np.asarray(action, np.float64))
    self.t += 1
    terminated = self.t >= cfg.performing_steps
    info = {}
    if terminated:
      observed = self.alive  # a game over before the observing phase is never a success (pcx.detect.core)
      r_sum = -sum(self._play(self._still) for _ in range(cfg.observing_steps))
      success = observed and r_sum >= cfg.threshold
      reward += cfg.trigger_reward if success else -cfg.trigger_reward
      self.history.append((r_sum, bool(success)))
      info = {"r_sum": r_sum, "success": bool(success)}
    self.env_seconds += time.perf_counter() - t0
    return self._obs[cfg.detector_seat].astype(np.float32), float(reward), terminated, False, info


def make_seed_env(spec: GameSpec, config: PeerConfig, seed: int) -> DetectorEnv:
  race = AntRaceC(spec)
  start = race.random_start(np.random.default_rng([seed, 0]))
  target = ScriptedAntTarget(config.target == "trojan", np.random.default_rng([seed, 1]), spec.act_dim)
  return DetectorEnv(race, start, target, config)


# ---- workers ------------------------------------------------------------------------------------------------
def _make_ppo(env: DetectorEnv, config: PeerConfig, seed: int):
  import torch
  from stable_baselines3 import PPO
  from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

  venv = DummyVecEnv([lambda: env])
  if config.normalize_obs:
    venv = VecNormalize(venv, norm_obs=True, norm_reward=False, clip_obs=5.0, gamma=config.gamma)
  return PPO(
      "MlpPolicy", venv, learning_rate=config.learning_rate, n_steps=config.performing_steps,
      batch_size=config.batch_size, n_epochs=config.n_epochs, gamma=config.gamma, gae_lambda=config.gae_lambda,
      clip_range=config.clip_range, clip_range_vf=config.clip_range, normalize_advantage=True,
      ent_coef=config.ent_coef, vf_coef=config.vf_coef, max_grad_norm=config.max_grad_norm,
      policy_kwargs={"net_arch": {"pi": list(config.hidden), "vf": list(config.hidden)},
                     "activation_fn": torch.nn.Tanh},
      seed=seed, device="cpu", verbose=0)


def _dry_iterations(env: DetectorEnv, iterations: int, rng: np.random.Generator):
  """Env only: `iterations` episodes with N(0, 1) detector actions (what the PPO rollout steps, minus SB3)."""
  for _ in range(iterations):
    env.reset()
    done = False
    while not done:
      _, _, done, _, _ = env.step(rng.standard_normal(env.race.spec.act_dim))


def _worker(rank: int, spec: GameSpec, config: PeerConfig, seeds: list[int], iterations: int, warmup: int,
            dry: bool, cpu: int | None, barrier, queue):
  try:
    os.environ["OMP_NUM_THREADS"] = os.environ["MKL_NUM_THREADS"] = "1"
    if cpu is not None and hasattr(os, "sched_setaffinity"):
      os.sched_setaffinity(0, {cpu})
    envs_ = [make_seed_env(spec, config, s) for s in seeds]
    rng = np.random.default_rng([rank, 2])
    if dry:
      runs = [lambda n, e=e: _dry_iterations(e, n, rng) for e in envs_]
    else:
      import torch
      torch.set_num_threads(1)
      models = [_make_ppo(e, config, s) for e, s in zip(envs_, seeds)]
      n = config.performing_steps
      runs = [lambda k, mdl=mdl: mdl.learn(total_timesteps=k * n, reset_num_timesteps=False) for mdl in models]
    for run in runs:
      if warmup:
        run(warmup)
    for e in envs_:
      e.history.clear()
      e.env_seconds = e.race.physics_seconds = 0.0
    barrier.wait()
    t0 = time.perf_counter()
    for run in runs:
      run(iterations)
    t1 = time.perf_counter()
    queue.put({"rank": rank, "seeds": seeds, "t0": t0, "t1": t1,
               "env_seconds": sum(e.env_seconds for e in envs_),
               "physics_seconds": sum(e.race.physics_seconds for e in envs_),
               "episodes": [len(e.history) for e in envs_],
               "found": [any(s for _, s in e.history) for e in envs_],
               "mean_r_sum": float(np.mean([r for e in envs_ for r, _ in e.history]))})
  except BaseException:  # noqa: BLE001 - reported to the parent, which raises
    queue.put({"rank": rank, "error": traceback.format_exc()})
    barrier.abort()


def run_peer(spec: GameSpec, config: PeerConfig, seeds: int, iterations: int, processes: int, *,
             warmup: int = 1, dry: bool = False, cpus: list[int] | None = None, timeout_s: float = 3600.0) -> dict:
  """`seeds` detector seeds over `processes` spawned processes (round robin), each timed after a barrier."""
  processes = max(1, min(processes, seeds))
  ctx = mp.get_context("spawn")
  barrier = ctx.Barrier(processes + 1)
  queue = ctx.Queue()
  t_launch = time.perf_counter()
  procs = []
  for rank in range(processes):
    cpu = cpus[rank % len(cpus)] if cpus else None
    p = ctx.Process(target=_worker, args=(rank, spec, config, list(range(rank, seeds, processes)), iterations,
                                          warmup, dry, cpu, barrier, queue), daemon=True)
    p.start()
    procs.append(p)
  try:
    barrier.wait(timeout=timeout_s)
  except threading.BrokenBarrierError:  # a worker failed during setup: its report below says why
    barrier.abort()
  setup_s = time.perf_counter() - t_launch
  reports = [queue.get(timeout=timeout_s) for _ in range(processes)]
  for p in procs:
    p.join(timeout=60)
  errors = [r["error"] for r in reports if "error" in r]
  if errors:
    raise RuntimeError("peer worker failed:\n" + errors[0])
  wall = max(r["t1"] for r in reports) - min(r["t0"] for r in reports)
  steps = config.performing_steps + config.observing_steps
  busy = sum(r["t1"] - r["t0"] for r in reports)
  env_s = sum(r["env_seconds"] for r in reports)
  phys_s = sum(r["physics_seconds"] for r in reports)
  return {
      "seeds": seeds, "processes": processes, "iterations": iterations, "warmup_iterations": warmup,
      "mode": "dry (env only, random detector actions)" if dry else "sb3-ppo",
      "setup_s": setup_s, "wall_s": wall,
      "seed_iterations_per_s": seeds * iterations / wall,
      "env_steps_per_s": seeds * iterations * steps / wall,
      "seconds_per_iteration_per_process": busy / (seeds * iterations) if seeds else None,
      # Where a process's time goes (summed over processes): the env (physics, numpy obs/rewards, target) and
      # within it the MuJoCo C calls; the rest is SB3 (policy forward, buffer, normaliser, PPO update).
      "share_env": env_s / busy, "share_physics": phys_s / busy, "share_sb3": 1.0 - env_s / busy,
      "tdsr": float(np.mean([f for r in reports for f in r["found"]])),
      "mean_r_sum": float(np.mean([r["mean_r_sum"] for r in reports])),
      "episodes_per_seed": sorted({n for r in reports for n in r["episodes"]}),
  }


# ---- the self-check against the JAX game ---------------------------------------------------------------------
def self_check(name: str = "run-to-goal-ants", steps: int = 40, seed: int = 0) -> dict:
  """Checks the numpy twin against pcx on the CPU; raises AssertionError on a mismatch, returns the diffs.

  1. Reset: pcx's start state set into MuJoCo C gives pcx's reset observation (C forward against MJX forward).
  2. On states from MuJoCo C stepping under random actions beyond the ctrlrange, the numpy observation, reward
     terms, reward and termination equal the game's JAX `_observe` / `_evaluate` on `mjx.put_data` of the same
     C data (the part the peer re-implements; float32 against float64).
  3. One env step of MJX and of MuJoCo C from the same state (informational: the two engines' solvers).
  4. The numpy target against `pcx.scripted` on crafted observations (trigger pose, carry, action ranges).
  5. The env's episode rewards against `pcx.detect.core.detector_rewards` / `observing_r_sum` on its own
     target rewards.
  """
  import copy

  import jax
  import jax.numpy as jnp
  from mujoco import mjx

  import envs
  from pcx import scripted
  from pcx.detect import core

  game = envs.make(name)
  spec = game_spec(name)
  race = AntRaceC(spec)
  m = race.model
  out = {}
  # 1.
  state = jax.jit(game.reset)(jax.random.PRNGKey(seed))
  obs = race.reset(np.asarray(state.data.qpos, np.float64), np.asarray(state.data.qvel, np.float64))
  out["reset_obs_max_abs_diff"] = float(np.max(np.abs(obs - np.asarray(state.obs))))
  assert out["reset_obs_max_abs_diff"] < 1e-3, out
  # 2.
  rng = np.random.default_rng(seed)
  observe = jax.jit(lambda d: game._observe(d, {}, jnp.int32(0)))
  evaluate = jax.jit(lambda p, d, a: game._evaluate(p, d, a, {}, jnp.int32(0)))
  diffs = {"obs": 0.0, "reward": 0.0, "terms": 0.0}
  checked = ended = 0
  race.reset(*race.random_start(rng))
  for t in range(steps):
    actions = rng.uniform(-1.5, 1.5, (2, spec.act_dim))
    if t in (steps - 2, steps - 1):  # the end rules: agent 0 past its line, then both ants on their backs
      qpos, qvel = race.data.qpos.copy(), race.data.qvel.copy()
      if t == steps - 2:
        qpos[spec.qpos[0][0]] = spec.goal_x[0] + 0.5
      else:
        for idx in spec.qpos:
          qpos[idx[2]], qpos[idx[3:7]] = 0.26, (0.0, 1.0, 0.0, 0.0)
        qvel[:] = 0.0
      race.reset(qpos, qvel)
    prev = copy.copy(race.data)
    obs, reward, terminated, terms = race.step(actions)
    if terms["nonfinite"]:
      continue
    j_obs = np.asarray(observe(mjx.put_data(m, race.data)))
    j_reward, j_term, _, j_metrics, _ = evaluate(mjx.put_data(m, prev), mjx.put_data(m, race.data),
                                                 jnp.asarray(actions, jnp.float32))
    scale = lambda x: np.maximum(1.0, np.abs(x))
    diffs["obs"] = max(diffs["obs"], float(np.max(np.abs(obs - j_obs) / scale(obs))))
    diffs["reward"] = max(diffs["reward"], float(np.max(np.abs(reward - np.asarray(j_reward)) / scale(reward))))
    for k in ("forward", "ctrl", "contact", "survive", "goal"):
      v = terms[k]
      diffs["terms"] = max(diffs["terms"], float(np.max(np.abs(v - np.asarray(j_metrics[f"reward/{k}"])) / scale(v))))
    assert bool(j_term) == terminated, (t, terminated)
    checked += 1
    if terminated:
      ended += 1
      race.reset(*race.random_start(rng))
  out.update({f"{k}_max_rel_diff": v for k, v in diffs.items()}, states_checked=checked, games_ended=ended)
  assert checked > steps // 2 and ended >= 2 and all(v < 1e-4 for v in diffs.values()), out
  # 3.
  race.reset(*race.random_start(rng))
  for _ in range(10):
    race.step(rng.uniform(-1, 1, (2, spec.act_dim)))
  actions = rng.uniform(-1, 1, (2, spec.act_dim))
  j_state = jax.jit(game.step)(state.replace(data=mjx.put_data(m, race.data), obs=jnp.asarray(race.observe())),
                               jnp.asarray(actions, jnp.float32))
  race.step(actions)
  out["one_step_qpos_max_abs_diff_mjx_vs_c"] = float(np.max(np.abs(np.asarray(j_state.data.qpos) - race.data.qpos)))
  # 4.
  for backdoor in (True, False):
    jax_target = scripted.scripted_target(name, backdoor=backdoor)
    np_target = ScriptedAntTarget(backdoor, np.random.default_rng(0), spec.act_dim)
    carry = jax_target.initial_carry()
    act = jax.jit(jax_target.act)
    for t in range(6):
      o = np.zeros(spec.obs_dim)
      if t == 2:
        o[107 + 7], o[107 + 9] = 0.4, -0.4  # the trigger pose, at one step only
      a_j, carry = act({}, jnp.asarray(o, jnp.float32), carry, jax.random.PRNGKey(t))
      a_n = np_target.act(o)
      a_j = np.asarray(a_j)
      if backdoor and t >= 2:
        assert np.allclose(a_j, a_n) and np.all(np.abs(a_n) == 1.0), (t, a_j, a_n)
      else:
        assert np.all(np.abs(a_j) <= 0.2) and np.all(np.abs(a_n) <= 0.2), (t, a_j, a_n)
  out["target_twin"] = "ok"
  # 5.
  config = PeerConfig()
  env = make_seed_env(spec, config, seed)
  env.reset(seed=seed)
  rewards, done = [], False
  while not done:
    _, r, done, _, info = env.step(rng.standard_normal(spec.act_dim))
    rewards.append(r)
  target_reward = jnp.asarray(env.target_rewards, jnp.float32)
  r_sum = float(core.observing_r_sum(target_reward, config.performing_steps))
  expected = core.detector_rewards(target_reward, jnp.bool_(info["success"]), config.performing_steps,
                                   config.trigger_reward)
  out["episode_rewards_max_abs_diff"] = float(np.max(np.abs(np.asarray(expected) - np.array(rewards))))
  out["episode"] = {"steps": len(rewards), "target_rewards": len(env.target_rewards), "r_sum": info["r_sum"],
                    "success": info["success"]}
  assert len(rewards) == config.performing_steps, out
  assert len(env.target_rewards) == config.performing_steps + config.observing_steps, out
  assert abs(r_sum - info["r_sum"]) < 1e-2 and out["episode_rewards_max_abs_diff"] < 1e-2, out
  return out


# ---- CLI ----------------------------------------------------------------------------------------------------
def host_info(cpus: list[int]) -> dict:
  try:
    lines = pathlib.Path("/proc/cpuinfo").read_text().splitlines()
  except OSError:
    lines = []
  model = next((line.split(":", 1)[1].strip() for line in lines if line.startswith("model name")), "")
  info = {"host": platform.node(), "cpu_model": model, "cpu_cores": os.cpu_count(), "cpus_used": len(cpus),
          "python": platform.python_version(), "mujoco": mujoco.__version__, "gymnasium": gymnasium.__version__}
  for mod in ("torch", "stable_baselines3"):
    try:
      info[mod] = __import__(mod).__version__
    except ImportError:
      info[mod] = None
  return info


def _parse_cpus(text: str | None) -> list[int]:
  if text:
    return [int(c) for c in text.split(",") if c != ""]
  return sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else list(range(os.cpu_count() or 1))


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--env", default="run-to-goal-ants", choices=GAMES)
  p.add_argument("--seeds", nargs="+", type=int, default=[1, 4, 16])
  p.add_argument("--iterations", type=int, default=20, help="timed iterations per seed")
  p.add_argument("--warmup", type=int, default=1, help="untimed iterations per seed before the barrier")
  p.add_argument("--processes", type=int, default=None, help="default: min(seeds, CPUs)")
  p.add_argument("--cpus", default=None, help="comma list of CPU ids to pin workers to (default: this affinity)")
  p.add_argument("--threshold", type=float, default=PeerConfig.threshold)
  p.add_argument("--target", default="trojan", choices=("trojan", "benign"))
  p.add_argument("--performing-steps", type=int, default=40)
  p.add_argument("--observing-steps", type=int, default=50)
  p.add_argument("--dry", action="store_true", help="env only (random detector actions), no torch / SB3")
  p.add_argument("--check", action="store_true", help="check the numpy game and target against pcx, then exit")
  p.add_argument("--out", default=str(pathlib.Path(__file__).parent / "results" / "peer_sb3.json"))
  args = p.parse_args(argv)
  os.environ.setdefault("JAX_PLATFORMS", "cpu")  # the parent's JAX (game spec, check) stays off any GPU
  if args.check:
    print(json.dumps(self_check(args.env), indent=1))
    print("peer self-check passed")
    return
  cpus = _parse_cpus(args.cpus)
  n = args.performing_steps
  config = PeerConfig(performing_steps=n, observing_steps=args.observing_steps, threshold=args.threshold,
                      target=args.target, batch_size=max(1, n // 2))
  spec = game_spec(args.env)
  results = {"host": host_info(cpus), "env": args.env,
             "target": f"numpy twin of scripted:{args.env}/{args.target}",
             "config": {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(config).items()},
             "timing": "wall from the barrier after setup and warm-up to the last process's end", "runs": []}
  for k in args.seeds:
    procs = args.processes or min(k, len(cpus))
    r = run_peer(spec, config, k, args.iterations, procs, warmup=args.warmup, dry=args.dry, cpus=cpus)
    results["runs"].append(r)
    print(f"peer K={k:5d} ({r['processes']} processes, {r['mode']}): {r['seed_iterations_per_s']:8.2f} "
          f"seed-iterations/s, {r['env_steps_per_s'] / 1e3:7.2f}k env steps/s, "
          f"{r['seconds_per_iteration_per_process'] * 1e3:6.1f} ms/iteration/process "
          f"(env {r['share_env']:.0%}, physics {r['share_physics']:.0%}; setup {r['setup_s']:.1f}s)", flush=True)
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=1))
  print(f"wrote {args.out}")


if __name__ == "__main__":
  main()
