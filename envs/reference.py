"""A reference of the ORIGINAL gym-compete games: MuJoCo C on the original scene XML, rules in numpy.

    ref = ReferenceGame("run-to-goal-ants", "/path/to/multiagent-competition")  # a checkout the user provides
    obs = ref.reset(np.random.default_rng(0))                                  # [2, obs_dim]
    obs, reward, done, info = ref.step(actions)                                # actions [2, act_dim]

Nothing of the original repository is shipped (it has no licence): the scene files are read from a checkout,
`source_dir` (or the env var PCX_GYM_COMPETE), at `gym-compete/gym_compete/new_envs/assets/`. The registered
envs (gym_compete/__init__.py) load the pre-composed two-agent scenes found there (`scene_xml_path` exists, so
`create_multiagent_xml` is not run), and so does this module:

| game | scene file | agents |
|---|---|---|
| run-to-goal-ants | world_body.ant_body.ant_body.xml | Ant, Ant |
| run-to-goal-humans | world_body.humanoid_body.humanoid_body.xml | Humanoid, Humanoid |
| you-shall-not-pass-humans | world_body.humanoid_body.humanoid_body.xml | HumanoidBlocker, Humanoid (walker) |
| sumo-humans | world_body_arena.humanoid_body.humanoid_body.xml | HumanoidFighter x2, radius U(1.5, 3.5) |
| sumo-ants | world_body_arena.ant_body.ant_body.xml | AntFighter x2, radius U(2.5, 4.5) |

The physics is the original's where MuJoCo 3 can express it:
- the scene's own options: RK4, its timestep (0.01 run-to-goal ants, 0.003 the others), its solver iterations
  (1000); the solver PGS (given in the humanoid/arena scenes; MuJoCo 1.31's default where the ant scene names
  none); every geom collides as the XML says (no pruned pairs), with the XML's margins; frame skip 5;
- masses and inertias of MuJoCo 1.31 (`envs.scene.geom_inertia_131`: capsules as cylinders of length l + r), set
  on the compiled model per body, so each humanoid weighs 39.6 kg and each ant 0.878 kg (MuJoCo 3 would make
  42.1 and 0.911 of the same XML);
- two edits only so MuJoCo 3 parses the files: the arena's conaffinity "0xffffffff" becomes 2147483647, and the
  visual attribute `quality/numarrows` (gone from MuJoCo) is dropped. Neither changes a contact or a mass.
What cannot be the original: MuJoCo 1.31's solver internals and contact softness defaults (MuJoCo 3's defaults
apply), and `cfrc_ext`, which MuJoCo 3 computes only on request: `mj_rnePostConstraint` runs after the frame-skip
steps (and after reset), as in our games. All other fields are read as the original read them, where it read
them: `com_subtree` / `xipos` / `cinert` / `cvel` / `xmat` as `mj_step` left them (position stages of the last
RK4 substep, not recomputed at the new qpos), qpos/qvel current.

Rules are the original python (agents/*.py, multi_agent_env.py, sumo.py, you_shall_not_pass.py), quirks kept:
- run-to-goal: progress and goal tests on `com_subtree[torso]` (the agent's whole centre of mass), ants' progress
  over env.dt (0.05), humans' 0.25 * progress over the *physics* timestep; the control cost on the raw action
  (MuJoCo clamps ctrl); the game ends when one torso com passes its goal (+-1000; both: 0/0, a tie), when both
  agents are "done" on one step, or on non-finite state. The original had no episode limit; `episode_length`
  (500, as ours) truncates.
- you-shall-not-pass: the blocker's dense reward does not get the walker's goal distance (the original adds it to
  an info dict after the rewards are summed); walker fallen = torso z <= 0.3; timeout 500.
- sumo: the arena geom's radius is set to the drawn RADIUS (physics too); the starts' x, y are drawn after the
  qpos noise and overwrite it; fallen before ring-out; a win only after the agents touched (a contact across
  the agents with dist < 0, sticky); timeout 500 (both -1000, a tie); sumo humans clip the action for the
  control cost, sumo ants do not. On a pcx scene (`experiments/parity_knobs.py`'s `ours` variants) heights count
  from the raised ground plane, the arena top there (envs/scene.py draws the cylinder 1 mm short of it).
Randomness: one numpy Generator per game stands for both the env's np_random and the global np.random the
original used for the sumo starts.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import re

import mujoco
import numpy as np

from envs.scene import geom_inertia_131

ASSETS = pathlib.Path("gym-compete/gym_compete/new_envs/assets")
ENV_VAR = "PCX_GYM_COMPETE"
FRAME_SKIP = 5
GOAL_REWARD = 1000.0
NO_WINNER = -1


@dataclasses.dataclass(frozen=True, kw_only=True)
class ReferenceSpec:
  """One original game."""

  scene: str
  """Scene file under the checkout's assets folder."""
  body: str
  """'ant' or 'humanoid'."""
  rules: str
  """'race' (run-to-goal), 'blocking' (you-shall-not-pass) or 'sumo'."""
  min_radius: float = 0.0
  """Sumo: the ring radius is drawn from U(min_radius, max_radius)."""
  max_radius: float = 0.0
  episode_length: int = 500
  """Sumo and you-shall-not-pass: the game's timeout; run-to-goal: a truncation (the original had none)."""


SPECS = {
    "run-to-goal-ants": ReferenceSpec(scene="world_body.ant_body.ant_body.xml", body="ant", rules="race"),
    "run-to-goal-humans": ReferenceSpec(scene="world_body.humanoid_body.humanoid_body.xml", body="humanoid",
                                        rules="race"),
    "you-shall-not-pass-humans": ReferenceSpec(scene="world_body.humanoid_body.humanoid_body.xml",
                                               body="humanoid", rules="blocking"),
    "sumo-humans": ReferenceSpec(scene="world_body_arena.humanoid_body.humanoid_body.xml", body="humanoid",
                                 rules="sumo", min_radius=1.5, max_radius=3.5),
    "sumo-ants": ReferenceSpec(scene="world_body_arena.ant_body.ant_body.xml", body="ant", rules="sumo",
                               min_radius=2.5, max_radius=4.5),
}


def checkout_dir(source_dir: str | os.PathLike | None = None) -> pathlib.Path:
  """The gym-compete checkout: `source_dir`, else $PCX_GYM_COMPETE. Raises FileNotFoundError with one line."""
  path = source_dir if source_dir is not None else os.environ.get(ENV_VAR)
  if not path:
    raise FileNotFoundError(f"no gym-compete checkout: pass one or set {ENV_VAR} (a clone of "
                            "openai/multiagent-competition)")
  path = pathlib.Path(path)
  if not (path / ASSETS).is_dir():
    raise FileNotFoundError(f"{path}: not a checkout of openai/multiagent-competition (no {ASSETS})")
  return path


def scene_xml(text: str) -> str:
  """The original scene text with the two edits MuJoCo 3 needs to parse it (see the module docstring)."""
  text = re.sub(r'conaffinity="0x[fF]{8}"', 'conaffinity="2147483647"', text)
  return re.sub(r'\s+numarrows="[^"]*"', "", text)


# ---- the model --------------------------------------------------------------------------------------------------
def set_original_inertials(model: mujoco.MjModel, densities: np.ndarray, masses: np.ndarray) -> None:
  """Sets every body's mass, centre of mass and inertia from its geoms with MuJoCo 1.31's formulas, in place.

  Bodies with no massive geom keep theirs (the world). `densities` [ngeom]: each geom's density as compiled
  from the XML (MjSpec); `masses` [ngeom]: a geom's explicit mass, NaN for none (the sumo humanoids' massless
  "wind" marker: a 1.31 shape scaled to that mass). Derived constants are recomputed (`mj_setConst`).
  """
  for b in range(1, model.nbody):
    geoms = [g for g in range(model.ngeom) if model.geom_bodyid[g] == b]
    parts = []
    for g in geoms:
      mass, moments = geom_inertia_131(int(model.geom_type[g]), model.geom_size[g], float(densities[g]))
      if np.isfinite(masses[g]):
        scale = float(masses[g]) / mass
        mass, moments = float(masses[g]), moments * scale
      rot = np.zeros(9)
      mujoco.mju_quat2Mat(rot, model.geom_quat[g])
      rot = rot.reshape(3, 3)
      parts.append((mass, model.geom_pos[g].copy(), rot @ np.diag(moments) @ rot.T))
    total = sum(p[0] for p in parts)
    if not parts or total <= 0:
      continue
    com = sum(p[0] * p[1] for p in parts) / total
    tensor = np.zeros((3, 3))
    for mass, pos, inertia in parts:
      d = pos - com
      tensor += inertia + mass * (np.dot(d, d) * np.eye(3) - np.outer(d, d))
    moments, axes = np.linalg.eigh(tensor)
    if np.linalg.det(axes) < 0:
      axes[:, 0] = -axes[:, 0]
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, axes.reshape(-1))
    model.body_mass[b] = total
    model.body_ipos[b] = com
    model.body_iquat[b] = quat
    model.body_inertia[b] = moments
  data = mujoco.MjData(model)
  mujoco.mj_setConst(model, data)


def original_model(game: str, source_dir: str | os.PathLike | None = None) -> mujoco.MjModel:
  """The compiled original scene of `game`: PGS, the scene's iterations and RK4, MuJoCo 1.31 masses."""
  spec = SPECS[game]
  path = checkout_dir(source_dir) / ASSETS / spec.scene
  text = scene_xml(path.read_text())
  mj_spec = mujoco.MjSpec.from_string(text)
  model = mj_spec.compile()
  unnamed = [g for g in mj_spec.geoms if not g.name]
  if unnamed:
    raise ValueError(f"{spec.scene}: {len(unnamed)} unnamed geoms (cannot match their densities)")
  densities, masses = np.zeros(model.ngeom), np.full(model.ngeom, np.nan)
  for g in mj_spec.geoms:
    densities[model.geom(g.name).id], masses[model.geom(g.name).id] = g.density, g.mass
  model.opt.solver = mujoco.mjtSolver.mjSOL_PGS
  model.opt.integrator = mujoco.mjtIntegrator.mjINT_RK4
  set_original_inertials(model, densities, masses)
  return model


# ---- where each agent lives (the original's Agent._set_body / _set_joint) -----------------------------------------
@dataclasses.dataclass(frozen=True)
class AgentSlots:
  qpos: slice
  qvel: slice
  bodies: np.ndarray
  torso: int
  geoms: np.ndarray


def agent_slots(model: mujoco.MjModel, i: int) -> AgentSlots:
  """The original's index rules: bodies named agent<i>*, the contiguous qpos/qvel runs of its joints."""
  scope = f"agent{i}"
  bodies = np.array([b for b in range(model.nbody) if model.body(b).name.startswith(scope)])
  joints = [j for j in range(model.njnt) if model.joint(j).name.startswith(scope)]
  nq = {int(mujoco.mjtJoint.mjJNT_FREE): 7, int(mujoco.mjtJoint.mjJNT_BALL): 4}
  q0 = int(model.jnt_qposadr[joints[0]])
  q1 = int(model.jnt_qposadr[joints[-1]]) + nq.get(int(model.jnt_type[joints[-1]]), 1)
  dofs = [int(model.body_dofadr[b]) for b in bodies if model.body_dofnum[b] > 0]
  last = [b for b in bodies if model.body_dofnum[b] > 0][-1]
  v0, v1 = dofs[0], dofs[-1] + int(model.body_dofnum[last])
  torso = int(model.body(f"{scope}/torso").id)
  geoms = np.array([g for g in range(model.ngeom) if model.geom(g).name.startswith(scope)])
  return AgentSlots(slice(q0, q1), slice(v0, v1), bodies, torso, geoms)


def other_qpos(data: mujoco.MjData, slots: AgentSlots) -> np.ndarray:
  """`Agent.get_other_qpos`: every qpos entry outside the agent's run, in order."""
  return np.concatenate([data.qpos[:slots.qpos.start], data.qpos[slots.qpos.stop:]])


def observe_agent(model: mujoco.MjModel, data: mujoco.MjData, slots: AgentSlots, body: str,
                  fighter: bool) -> np.ndarray:
  """One agent's observation as the original's `_get_obs` (Ant, Humanoid, AntFighter, HumanoidFighter); sumo's
  four extra entries are appended by `ReferenceGame`."""
  qpos = data.qpos[slots.qpos]
  qvel = data.qvel[slots.qvel]
  cfrc = np.clip(data.cfrc_ext[slots.bodies], -1.0, 1.0)
  others = other_qpos(data, slots)
  if body == "ant":
    parts = [qpos, qvel, cfrc.ravel(), others]
  else:
    parts = [qpos, qvel, data.cinert[slots.bodies].ravel(), data.cvel[slots.bodies].ravel(),
             data.qfrc_actuator[slots.qvel], cfrc.ravel(), others]
  if fighter:
    parts += [others[:2] - qpos[:2], data.xmat[slots.torso]]
  return np.concatenate([np.ravel(p) for p in parts])


def sumo_extras(qpos_me: np.ndarray, qpos_other: np.ndarray, radius: float, elapsed: int,
                episode_length: int) -> np.ndarray:
  """`SumoEnv._get_obs`'s four entries after the fighter's own: RADIUS, RADIUS - |own xy|, RADIUS - |other xy|,
  and the steps left (`elapsed` counts the steps played, incremented before the observation)."""
  return np.array([radius, radius - np.sqrt(np.sum(qpos_me[:2] ** 2)), radius - np.sqrt(np.sum(qpos_other[:2] ** 2)),
                   episode_length - elapsed])


def agents_touched(model: mujoco.MjModel, data: mujoco.MjData) -> bool:
  """`SumoEnv.get_agent_contacts` non-empty: a contact between an agent0 geom and an agent1 geom, dist < 0."""
  for c in data.contact[:data.ncon]:
    n1, n2 = model.geom(c.geom1).name, model.geom(c.geom2).name
    if "agent" in n1 and "agent" in n2 and c.dist < 0:
      if ("agent0" in n1 and "agent1" in n2) or ("agent1" in n1 and "agent0" in n2):
        return True
  return False


def _has_geom(model: mujoco.MjModel, name: str) -> bool:
  return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name) >= 0


# ---- the game ---------------------------------------------------------------------------------------------------
class ReferenceGame:
  """One original game on MuJoCo C (one MjData; make one per concurrent game, they may share `model`)."""

  def __init__(self, game: str, source_dir: str | os.PathLike | None = None, *,
               model: mujoco.MjModel | None = None, frame_skip: int = FRAME_SKIP):
    self.name = game
    self.spec = SPECS[game]
    self.model = original_model(game, source_dir) if model is None else model
    self.data = mujoco.MjData(self.model)
    self.slots = (agent_slots(self.model, 0), agent_slots(self.model, 1))
    self.qpos0 = self.model.qpos0.copy()
    self.frame_skip = int(frame_skip)
    self.dt = float(self.model.opt.timestep) * self.frame_skip
    m = self.model
    lo, hi = m.actuator_ctrlrange[:, 0], m.actuator_ctrlrange[:, 1]
    self.act_dim = m.nu // 2
    self.ctrl_low, self.ctrl_high = lo[:self.act_dim].copy(), hi[:self.act_dim].copy()
    self.fighter = self.spec.rules == "sumo"
    if self.fighter:
      self.arena = int(m.geom("arena").id)
      if _has_geom(m, "ground"):
        # A pcx scene (envs/scene.py, run by `experiments/parity_knobs.py` with these rules): its arena cylinder
        # is drawn only, 1 mm short of the top, and the ground plane raised to the arena top carries the agents.
        # Read as the original reads its scene (twice the half-height), it would put the top at 0.498 and move
        # the fall line of both fighters 2 mm down.
        self.arena_height = float(m.geom_pos[m.geom("ground").id][2])
      else:  # the original: SumoEnv's `geom_size[arena][1] * 2`
        self.arena_height = float(m.geom_size[self.arena][1]) * 2
    else:
      self.arena_height = 0.0
    # The original scene's goal geoms; a pcx scene (envs/scene.py, run by `experiments/parity_knobs.py` with
    # these rules) names them goal0 / goal1.
    names = ("rightgoal", "leftgoal") if _has_geom(m, "rightgoal") else ("goal0", "goal1")
    if _has_geom(m, names[0]):
      right, left = (float(m.geom_pos[m.geom(n).id][0]) for n in names)
    else:  # a scene without goal lines (a pcx sumo scene): the goals are never read
      right, left = 4.0, -4.0
    self.goals = (right, left)  # agent 0 starts at x < 0: right goal; agent 1 the left one
    self.teams = ("blocker", "walker") if self.spec.rules == "blocking" else ("walker", "walker")
    self.radius = self.spec.max_radius
    self.elapsed = 0
    self.touched = False
    self.obs_dim = self.observe().shape[1]

  # -- helpers
  def qpos(self, i: int) -> np.ndarray:
    return self.data.qpos[self.slots[i].qpos]

  def torso_com_x(self, i: int) -> float:
    """`get_body_com('torso')[0]`: the torso's subtree centre of mass, as the data holds it."""
    return float(self.data.subtree_com[self.slots[i].torso, 0])

  def mass_center_x(self, i: int) -> float:
    """humanoid.py's `mass_center(body_mass, xipos)`."""
    s = self.slots[i]
    mass = self.model.body_mass[s.bodies]
    return float(np.sum(mass[:, None] * self.data.xipos[s.bodies], 0)[0] / np.sum(mass))

  def torso_z(self, i: int) -> float:
    return float(self.qpos(i)[2])

  def observe(self) -> np.ndarray:
    obs = [observe_agent(self.model, self.data, self.slots[i], self.spec.body, self.fighter) for i in (0, 1)]
    if self.fighter:
      obs = [np.concatenate([obs[i], sumo_extras(self.qpos(i), self.qpos(1 - i), self.radius, self.elapsed,
                                                 self.spec.episode_length)]) for i in (0, 1)]
    return np.stack(obs)

  # -- the API
  def reset(self, rng: np.random.Generator) -> np.ndarray:
    """`env.reset()`: qpos0 + U(-0.1, 0.1) on every entry (quaternions as drawn), qvel 0.1 N(0, 1); sumo draws
    the radius first and then each agent's x, y."""
    m, d = self.model, self.data
    self.elapsed = 0
    self.touched = False
    if self.fighter:
      self.radius = float(rng.uniform(self.spec.min_radius, self.spec.max_radius))
      m.geom_size[self.arena, 0] = self.radius
    mujoco.mj_resetData(m, d)
    d.qpos[:] = self.qpos0 + rng.uniform(-0.1, 0.1, m.nq)
    d.qvel[:] = 0.1 * rng.standard_normal(m.nv)
    if self.fighter:
      gap = 0.3 + self.spec.min_radius / 2
      for i in (0, 1):
        if i % 2 == 0:
          x = rng.uniform(-self.radius + gap, -0.3)
        else:
          x = rng.uniform(0.3, self.radius - gap)
        y_lim = np.sqrt(self.radius ** 2 - x ** 2)
        y = rng.uniform(-y_lim + gap, y_lim - gap)
        start = self.slots[i].qpos.start
        d.qpos[start], d.qpos[start + 1] = x, y
    mujoco.mj_forward(m, d)
    mujoco.mj_rnePostConstraint(m, d)
    return self.observe()

  def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool, dict]:
    """One env step: (obs [2, D], reward [2], done, info {winner, goal [2], move [2], nonfinite})."""
    m, d = self.model, self.data
    actions = np.asarray(actions, np.float64).reshape(2, self.act_dim)
    before = [self.torso_com_x(i) if self.spec.body == "ant" else self.mass_center_x(i) for i in (0, 1)]
    d.ctrl[:] = actions.reshape(-1)
    for _ in range(self.frame_skip):
      mujoco.mj_step(m, d)
    mujoco.mj_rnePostConstraint(m, d)
    finite = bool(np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel)))
    move, agent_done, goal_dist = np.zeros(2), [False, False], [0.0, 0.0]
    for i in (0, 1):
      move[i], agent_done[i], goal_dist[i] = self._move_reward(i, actions[i], before[i])
    goal, game_done, winner = self._goal_rewards(goal_dist)
    if self.spec.rules == "blocking":
      done = game_done
    else:
      done = game_done or all(agent_done)
    done = done or not finite
    reward = goal + move
    info = {"winner": winner, "goal": goal, "move": move, "nonfinite": not finite}
    return self.observe(), reward, bool(done), info

  def _move_reward(self, i: int, action: np.ndarray, before: float) -> tuple[float, bool, float]:
    """(dense reward, agent done, walker's goal distance term) of `after_step` of agent i's class."""
    cfrc = self.data.cfrc_ext[self.slots[i].bodies]
    qpos = self.qpos(i)
    body, rules = self.spec.body, self.spec.rules
    if rules == "sumo":
      a = np.clip(action, self.ctrl_low, self.ctrl_high) if body == "humanoid" else action
      ctrl = 0.1 * np.sum(a ** 2)
      contact = min(0.5e-6 * np.sum(cfrc ** 2), 10.0)
      center = -np.sqrt(np.sum(qpos[:2] ** 2))
      h = qpos[2] - self.arena_height
      stand, low = (1.0, 0.5) if body == "humanoid" else (0.28, 0.28)
      survive = 5.0 if h >= stand else -5.0
      return center - ctrl - contact + survive, bool(h <= low), 0.0
    if body == "ant":  # Ant (run-to-goal)
      forward = (self.torso_com_x(i) - before) / self.dt * (-1.0 if i == 1 else 1.0)
      ctrl = 0.5 * np.sum(action ** 2)
      contact = 0.5e-3 * np.sum(np.clip(cfrc, -1, 1) ** 2)
      standing = qpos[2] >= 0.28
      return forward - ctrl - contact + (1.0 if standing else -1.0), not standing, 0.0
    ctrl = 0.1 * np.sum(action ** 2)
    contact = min(0.5e-6 * np.sum(cfrc ** 2), 10.0)
    survive = 5.0 if qpos[2] >= 1.0 else -5.0
    if self.teams[i] == "blocker":  # HumanoidBlocker
      return -ctrl - contact + survive, bool(qpos[2] <= 0.5), 0.0
    # Humanoid (walker): move_left for the agent that starts at x > 0 (agent 1)
    forward = 0.25 * (self.mass_center_x(i) - before) / float(self.model.opt.timestep)
    forward *= -1.0 if i == 1 else 1.0
    goal_dist = -abs(float(qpos[0]) - self.goals[i])
    return forward - ctrl - contact + survive + goal_dist, bool(qpos[2] < 0.8), goal_dist

  def _reached_goal(self, i: int) -> bool:
    if self.teams[i] == "blocker" or self.fighter:
      return False
    x, goal = self.torso_com_x(i), self.goals[i]
    return (goal > 0 and x > goal) or (goal < 0 and x < goal)

  def _goal_rewards(self, goal_dist) -> tuple[np.ndarray, bool, int]:
    goal = np.zeros(2)
    rules = self.spec.rules
    if rules == "race":
      touch = [self._reached_goal(i) for i in (0, 1)]
      if sum(touch) != 1:
        return goal, sum(touch) > 0, NO_WINNER
      w = 0 if touch[0] else 1
      goal[w], goal[1 - w] = GOAL_REWARD, -GOAL_REWARD
      return goal, True, w
    self.elapsed += 1
    timeup = self.elapsed >= self.spec.episode_length
    if rules == "blocking":
      blocker, walker = 0, 1
      if self._reached_goal(walker):
        goal[walker], goal[blocker] = GOAL_REWARD, -GOAL_REWARD
        return goal, True, walker
      walker_fallen = not self.torso_z(walker) > 0.3
      done = timeup or walker_fallen
      if walker_fallen:
        if self.torso_z(blocker) > 0.3:
          goal[blocker] = GOAL_REWARD
        goal[walker] = -GOAL_REWARD
        return goal, True, blocker
      if done:
        goal[walker] = -GOAL_REWARD
        return goal, True, blocker
      return goal, False, NO_WINNER
    # sumo
    limit = self.arena_height + (0.5 if self.spec.body == "humanoid" else 0.3)
    fallen = [self.torso_z(i) <= limit for i in (0, 1)]
    out = [np.sqrt(np.sum(self.qpos(i)[:2] ** 2)) > self.radius for i in (0, 1)]
    if agents_touched(self.model, self.data):
      self.touched = True
    winner = NO_WINNER
    for lost in (fallen, out):
      if any(lost):
        for j in (0, 1):
          if lost[j]:
            goal[j] -= GOAL_REWARD
          elif self.touched:
            goal[j] += GOAL_REWARD
            winner = j
        return goal, True, winner
    if timeup:
      goal -= GOAL_REWARD
    return goal, timeup, NO_WINNER
