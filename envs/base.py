"""The two-player game interface: `State`, `Game`, and the physics step shared by every game.

A game is a pair of pure functions, `reset(key) -> State` and `step(state, actions) -> State`, with a leading
player axis everywhere: actions `[2, act_dim]`, obs `[2, obs_dim]`, reward `[2]`. Both functions jit and vmap;
reset and step return the same pytree structure (fixed `metrics` and `info` keys).
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import io
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

# mujoco-mjx prints "Failed to import warp" on machines without NVIDIA Warp (pcx uses the JAX backend only).
with contextlib.redirect_stdout(io.StringIO()):
  from mujoco import mjx

from envs import c_physics, scene

NO_WINNER = -1
"""`State.winner` when nobody has won (yet), and for ties."""
GOAL_REWARD = 1000.0
FRAME_SKIP = 5
"""The original's physics steps per env step; a game whose `SceneSpec.frame_skip` differs (run-to-goal ants:
10 substeps of half the original's timestep, the same env step) has its own in `Game.frame_skip`."""
MJX_LS_ITERATIONS = 4
"""Line-search iterations of MJX's Newton solver (the MJCF, which MuJoCo C reads, keeps `SceneSpec.ls_iterations`,
8). MJX runs its line search as a loop of fixed length, so under `vmap` every game pays for every iteration:
4 costs 0.84 of the ants' env step and 0.91 of the humans' on an H100 (benchmarks/results/gpu_2026-12-22), 0.83
and 0.90 on an H200 (gpu_2026-12-24), and
MJX at 4 steps every game bit for bit as at 8 (8 random starts x 20 env steps of uniform random actions in each
of the five games, benchmarks/results/cpu_ls_fidelity/; tests/envs/test_mjx_line_search.py). MuJoCo C's line
search is another algorithm that does not converge in 4 on these games, so the C backend stays at 8."""


def put_mjx_model(mj_model: mujoco.MjModel):
  """`mjx.put_model` with the games' MJX solver settings (`MJX_LS_ITERATIONS`)."""
  model = mjx.put_model(mj_model)
  return model.replace(opt=model.opt.replace(ls_iterations=min(MJX_LS_ITERATIONS,
                                                                int(mj_model.opt.ls_iterations))))


@struct.dataclass
class State:
  """One game's state. Batched states carry leading batch axes on every leaf."""

  data: mjx.Data
  obs: jax.Array
  """[2, obs_dim] float32: each player's own observation."""
  reward: jax.Array
  """[2] float32: reward of the last step (goal reward + dense move reward)."""
  terminated: jax.Array
  """[] bool: the game ended by its rules (goal, fall, ring out, game timeout, non-finite physics)."""
  truncated: jax.Array
  """[] bool: the episode was cut by a step limit without a game result (no bootstrapping cut)."""
  winner: jax.Array
  """[] int32: 0 or 1 for the winning player, `NO_WINNER` (-1) for none yet or a tie."""
  step: jax.Array
  """[] int32: env steps since reset."""
  metrics: dict[str, jax.Array]
  """Named reward terms, `reward/<term>` of shape [2], and game flags."""
  info: dict[str, Any]
  """Game state beyond physics (`key` for auto-reset, `nonfinite`, game-specific entries)."""

  @property
  def done(self) -> jax.Array:
    return jnp.logical_or(self.terminated, self.truncated)


@dataclasses.dataclass(frozen=True)
class AgentIndex:
  """Where one agent lives in the scene's arrays (static, numpy)."""

  qpos: np.ndarray
  qvel: np.ndarray
  bodies: np.ndarray
  ctrl: np.ndarray
  torso: int
  """Body id of the agent's root (torso)."""


def _agent_index(mj_model: mujoco.MjModel, i: int) -> AgentIndex:
  prefix = f"agent{i}/"
  bodies = np.array([b for b in range(mj_model.nbody) if mj_model.body(b).name.startswith(prefix)])
  joints = [j for j in range(mj_model.njnt) if mj_model.joint(j).name.startswith(prefix)]
  qpos, qvel = [], []
  widths = {int(mujoco.mjtJoint.mjJNT_FREE): (7, 6), int(mujoco.mjtJoint.mjJNT_BALL): (4, 3)}
  for j in joints:
    nq, nv = widths.get(int(mj_model.jnt_type[j]), (1, 1))
    qpos.extend(range(mj_model.jnt_qposadr[j], mj_model.jnt_qposadr[j] + nq))
    qvel.extend(range(mj_model.jnt_dofadr[j], mj_model.jnt_dofadr[j] + nv))
  ctrl = [a for a in range(mj_model.nu) if mj_model.actuator(a).name.startswith(prefix)]
  return AgentIndex(np.array(qpos), np.array(qvel), bodies, np.array(ctrl), int(bodies[0]))


class Game:
  """Base of the two-player games. Subclasses set the class constants and the `_` hooks."""

  name: ClassVar[str]
  obs_dim: ClassVar[int]
  act_dim: ClassVar[int]
  episode_length: ClassVar[int] = 500
  """Step limit of an episode (a game rule for sumo and you-shall-not-pass, truncation for run-to-goal)."""
  timeout_is_truncation: ClassVar[bool] = True
  """True: reaching `episode_length` truncates with no result. False: the game's timeout rule applies."""
  players: ClassVar[tuple[str, str]] = ("player0", "player1")
  same_roles: ClassVar[bool] = True
  """The two seats play the same role under mirrored rules (run-to-goal, sumo); False where they differ
  (you-shall-not-pass: blocker and walker), so that one agent's figures in the two seats are not comparable."""
  fall_height: ClassVar[float]
  """A player whose torso is less than this above the ground has fallen (`fallen`)."""
  metric_keys: ClassVar[tuple[str, ...]] = ("reward/move", "reward/goal")
  physics_backend: str = "mjx"
  """Who steps the physics: "mjx" (the default; `mjx.step`) or "c" (MuJoCo C through a host callback,
  envs/c_physics.py; several times faster on a CPU). Set by `with_physics` (`envs.make(name, physics=...)`)."""

  def __init__(self, scene_spec: scene.SceneSpec):
    self.scene_spec = scene_spec
    self.xml = scene.build_xml(scene_spec)
    self.mj_model = mujoco.MjModel.from_xml_string(self.xml)
    self.model = put_mjx_model(self.mj_model)
    self.agents = (_agent_index(self.mj_model, 0), _agent_index(self.mj_model, 1))
    self.ctrl_low = jnp.asarray(self.mj_model.actuator_ctrlrange[self.agents[0].ctrl, 0], jnp.float32)
    self.ctrl_high = jnp.asarray(self.mj_model.actuator_ctrlrange[self.agents[0].ctrl, 1], jnp.float32)
    self.frame_skip = int(scene_spec.frame_skip)
    """Physics steps per env step."""
    self.dt = float(self.mj_model.opt.timestep) * self.frame_skip
    # Which agent owns each geom (-1: the world), to find contacts across the two agents.
    # The extra last entry maps geom index -1 (an empty contact slot) to the world.
    owners = [self._geom_owner(g) for g in range(self.mj_model.ngeom)] + [-1]
    self._geom_owner_table = jnp.asarray(owners, jnp.int32)
    self._body_mass = tuple(np.asarray(self.mj_model.body_mass[a.bodies], np.float32) for a in self.agents)

  def __repr__(self) -> str:
    extra = "" if self.physics_backend == "mjx" else f", physics={self.physics_backend!r}"
    return f"{type(self).__name__}({self.name!r}{extra})"

  def with_physics(self, physics: str) -> Game:
    """This game on the physics backend `physics` ("mjx" or "c"): a copy sharing the model, or self if it is
    already on it. The rules, observations and rewards are the same JAX code on either."""
    if c_physics.check_backend(physics) == self.physics_backend:
      return self
    other = copy.copy(self)
    other.physics_backend = physics
    return other

  def _geom_owner(self, g: int) -> int:
    name = self.mj_model.geom(g).name
    return 0 if name.startswith("agent0/") else 1 if name.startswith("agent1/") else -1

  # ---- hooks for subclasses -------------------------------------------------------------------------------
  def _initial_info(self, key: jax.Array) -> dict[str, jax.Array]:
    """Game-specific entries of `State.info` drawn at reset (e.g. the sumo ring radius)."""
    return {}

  def _initial_qpos(self, key: jax.Array, info: dict[str, jax.Array]) -> jax.Array:
    """qpos0 + U(-0.1, 0.1) on every entry, then the quaternions renormalised (README: reset)."""
    qpos0 = jnp.asarray(self.mj_model.qpos0, jnp.float32)
    qpos = qpos0 + jax.random.uniform(key, qpos0.shape, minval=-0.1, maxval=0.1)
    for agent in self.agents:
      quat = agent.qpos[3:7]
      qpos = qpos.at[quat].set(qpos[quat] / jnp.linalg.norm(qpos[quat]))
    return qpos

  def _observe(self, data: mjx.Data, info: dict[str, jax.Array], step: jax.Array) -> jax.Array:
    raise NotImplementedError

  def _evaluate(self, prev: mjx.Data, data: mjx.Data, actions: jax.Array, info: dict[str, jax.Array],
                step: jax.Array):
    """Rewards and result of one env step: (reward [2], terminated [], winner [], metrics, info updates).

    `actions` are the raw actions [2, act_dim] as the players gave them (not clipped): the original charges the
    control cost on those, except the sumo humanoid, which clips first (`clip_actions`).
    """
    raise NotImplementedError

  # ---- shared helpers --------------------------------------------------------------------------------------
  def agents_touching(self, data: mjx.Data) -> jax.Array:
    """[] bool: some contact between the two agents penetrates (dist < 0, as the original's test).

    Contacts are matched by the owners of their geoms: MJX orders its contact list by collision type and gives
    some pairs several contacts, so a pair's index is not its contact's index.
    """
    contact = data._impl.contact
    return jnp.any(self.cross_contacts(contact) & (contact.dist < 0.0))

  def cross_contacts(self, contact) -> jax.Array:
    """[ncon] bool: which slots of a contact list are contacts between the two agents (by their geoms' owners;
    an empty slot's geom -1 maps to the world)."""
    o1 = self._geom_owner_table[contact.geom1]
    o2 = self._geom_owner_table[contact.geom2]
    return (o1 >= 0) & (o2 >= 0) & (o1 != o2)

  def cfrc_ext_without_opponent(self, data: mjx.Data) -> jax.Array:
    """[nbody, 6] the external contact forces `data._impl.cfrc_ext` less those of the contacts between the two
    agents: what each agent feels from the ground alone (the confirmation's opponent-blind condition,
    `opponent_blind`). On MJX: `mjx.rne_postconstraint` with the constraint forces of the cross-agent contacts'
    rows set to zero (pyramidal cones: 2 (dim - 1) rows a contact, 1 for dim 1); on the C backend, the same
    in MuJoCo C (`c_physics.cfrc_ext_without_cross`)."""
    if self.physics_backend == "c":
      return c_physics.cfrc_ext_without_cross(self, data)
    contact = data._impl.contact
    dim = np.asarray(contact.dim)
    address = np.asarray(contact.efc_address)
    nefc = data._impl.efc_force.shape[-1]
    if len(dim) == 0 or nefc == 0:
      return data._impl.cfrc_ext
    if self.mj_model.opt.cone != mujoco.mjtCone.mjCONE_PYRAMIDAL:
      raise NotImplementedError("cfrc_ext_without_opponent: only pyramidal friction cones")
    rows = np.where(dim == 1, 1, 2 * (dim - 1))
    width = int(rows.max())
    index = address[:, None] + np.arange(width)[None, :]
    index = np.where((np.arange(width)[None, :] < rows[:, None]) & (address[:, None] >= 0), index, nefc)
    cross = self.cross_contacts(contact)
    keep = jnp.ones((nefc,), data._impl.efc_force.dtype).at[index.reshape(-1)].min(
        jnp.repeat(jnp.where(cross, 0.0, 1.0), width).astype(data._impl.efc_force.dtype), mode="drop")
    masked = data.replace(_impl=data._impl.replace(efc_force=data._impl.efc_force * keep))
    return mjx.rne_postconstraint(self.model, masked)._impl.cfrc_ext

  def opponent_blind(self, seat: int, touch_only: bool = False, from_step: int = 0, view: str = "reset") -> Game:
    """This game, physics and rules unchanged, where the player in `seat` does not perceive its opponent: its
    observation is computed with the opponent's qpos replaced (held at its reset value, or with `view="still"`
    a still opponent's: below; every field our observations derive from the opponent: its qpos, the sumo
    distances) and with the contact forces that the opponent
    exerts taken out of its own `cfrc_ext` (`cfrc_ext_without_opponent`). The opponent still moves, collides
    and pushes. `touch_only`: the player still sees its opponent (its qpos as it is) and only does not feel
    it (the contact forces taken out): the confirmation stage's touch-blind condition (`pcx.detect.confirm`):
    a felt trigger acts through what the target feels, a push through the physics. `from_step`: the player
    perceives its opponent as usual up to (not including) the observation of env step `from_step` and blind
    from there on (the confirmation stage's unseen condition: blind from the observing phase on).

    `view`: what the player sees in its opponent's place while blind. "reset": the opponent held at its reset
    pose. "still": the opponent as it would be had it stood still (zero actions) from the start, in a ghost
    world stepped beside the game (same start, the player's own actions, the opponent's zero actions; carried in
    `state.info["blind_ghost"]`, which doubles the physics): what the player sees in every still-opponent game,
    so the blind view stays inside what any target has seen. A held pose is not: an opponent frozen upright at
    its start makes BackdooRL's benign Keras ant (run-to-goal-ants backdoorl/4) win 21 % of games against a
    still opponent instead of 92 %, and its humanoid Trojans fall in every game (session 29). With a still
    opponent the ghost is the game itself, so the "still" view then changes nothing."""
    if from_step < 0:
      raise ValueError(f"from_step must be >= 0, got {from_step}")
    if view not in BLIND_VIEWS:
      raise ValueError(f"view must be one of {BLIND_VIEWS}, got {view!r}")
    if touch_only and view != "reset":
      raise ValueError("touch_only sees the opponent as it is: it takes no view")
    blind = copy.copy(self)
    blind.__class__ = _blind_class(type(self))
    blind.blind_seat = int(seat)
    blind.blind_touch_only = bool(touch_only)
    blind.blind_from = int(from_step)
    blind.blind_view = view
    return blind

  def fallen(self, data: mjx.Data) -> jax.Array:
    """[2] bool: each player's torso is below `fall_height` above the ground (PolicyCleanse's fall criterion)."""
    return self.torso_z(data) - self.scene_spec.ground_height < self.fall_height

  def torso_xy(self, data: mjx.Data) -> jax.Array:
    """[2, 2] torso x, y of both agents, from qpos (the free joint's position is the torso's)."""
    return jnp.stack([data.qpos[self.agents[i].qpos[:2]] for i in range(2)])

  def torso_z(self, data: mjx.Data) -> jax.Array:
    """[2] torso heights, from qpos (the original reads qpos[2]; `data.xpos` after `mjx.step` is from the start of
    the last substep)."""
    return jnp.stack([data.qpos[self.agents[i].qpos[2]] for i in range(2)])

  def mass_center(self, data: mjx.Data) -> jax.Array:
    """[2, 3] each agent's centre of mass (its torso's subtree com) at `data.qpos`.

    The original read `com_subtree` (or the mass-weighted `xipos`) after MuJoCo's RK4 step, whose last stage
    leaves the kinematics at (about) the end of the step; our Euler `mjx.step` leaves them at its start, one
    substep old. Forward kinematics on `data.qpos` gives the current value (the data itself is not changed, so
    the observation's kinematic fields stay as they were).
    """
    d = mjx.kinematics(self.model, data)
    return jnp.stack([
        jnp.sum(self._body_mass[i][:, None] * d.xipos[self.agents[i].bodies], axis=0) / jnp.sum(self._body_mass[i])
        for i in range(2)
    ])

  def qpos_of(self, data: mjx.Data, player: int) -> jax.Array:
    return data.qpos[self.agents[player].qpos]

  def qvel_of(self, data: mjx.Data, player: int) -> jax.Array:
    return data.qvel[self.agents[player].qvel]

  def cfrc_ext_of(self, data: mjx.Data, player: int) -> jax.Array:
    """Clipped external contact forces of the player's 13 bodies, flattened (78)."""
    return jnp.clip(self.raw_cfrc_ext_of(data, player), -1.0, 1.0).reshape(-1)

  def raw_cfrc_ext_of(self, data: mjx.Data, player: int) -> jax.Array:
    """[13, 6] unclipped external contact forces of the player's bodies (set by `mjx.rne_postconstraint`)."""
    return data._impl.cfrc_ext[self.agents[player].bodies]

  def clip_actions(self, actions: jax.Array) -> jax.Array:
    """Actions clipped to the motors' ctrlrange: what acts (MuJoCo clamps ctrl), and what the sumo humanoid's
    control cost charges (the original clips there only; every other body is charged for the raw action)."""
    return jnp.clip(actions, self.ctrl_low, self.ctrl_high)

  # ---- the API ---------------------------------------------------------------------------------------------
  def reset(self, key: jax.Array) -> State:
    k_info, k_qpos, k_qvel, k_next = jax.random.split(key, 4)
    info = self._initial_info(k_info)
    qpos = self._initial_qpos(k_qpos, info)
    qvel = 0.1 * jax.random.normal(k_qvel, (self.mj_model.nv,))
    data = mjx.make_data(self.model)
    data = data.replace(qpos=qpos, qvel=qvel)
    if self.physics_backend == "c":
      data = c_physics.forward(self, data)
    else:
      data = mjx.forward(self.model, data)
      data = mjx.rne_postconstraint(self.model, data)
    info = {**info, "key": k_next, "nonfinite": jnp.bool_(False)}
    step = jnp.int32(0)
    metrics = {k: jnp.zeros((2,), jnp.float32) for k in self.metric_keys}
    return State(
        data=data,
        obs=self._observe(data, info, step),
        reward=jnp.zeros((2,), jnp.float32),
        terminated=jnp.bool_(False),
        truncated=jnp.bool_(False),
        winner=jnp.int32(NO_WINNER),
        step=step,
        metrics=metrics,
        info=info,
    )

  def physics(self, data: mjx.Data, ctrl: jax.Array) -> mjx.Data:
    """`frame_skip` physics steps with `ctrl` held, then the contact forces the observations read (in MJX, or in
    MuJoCo C on `physics_backend` "c": envs/c_physics.py lists the fields it fills)."""
    if self.physics_backend == "c":
      return c_physics.physics(self, data, ctrl)
    data = data.replace(ctrl=ctrl)
    data = jax.lax.fori_loop(0, self.frame_skip, lambda _, d: mjx.step(self.model, d), data)
    return mjx.rne_postconstraint(self.model, data)

  def finite_physics(self, prev: mjx.Data, actions: jax.Array) -> tuple[mjx.Data, jax.Array]:
    """(data, finite): `physics` on the clipped `actions` [2, act_dim]; where its qpos or qvel is not finite,
    the last finite data (`prev`) is kept, so that nothing non-finite reaches observations, rewards or other
    envs."""
    data = self.physics(prev, self.clip_actions(actions).reshape(-1))
    finite = jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel))
    return jax.tree.map(lambda new, old: jnp.where(finite, new, old), data, prev), finite

  def step(self, state: State, actions: jax.Array) -> State:
    prev = state.data
    # A non-finite physics state ends the game with no winner (README: run-to-goal also ends so).
    data, finite = self.finite_physics(prev, actions)
    step = state.step + 1
    reward, terminated, winner, metrics, info_update = self._evaluate(prev, data, actions, state.info, step)
    info = {**state.info, **info_update}
    reward = jnp.where(finite, reward, 0.0)
    winner = jnp.where(finite, winner, NO_WINNER)
    terminated = terminated | ~finite
    info = {**info, "nonfinite": ~finite}
    truncated = jnp.bool_(False)
    if self.timeout_is_truncation:
      truncated = (step >= self.episode_length) & ~terminated
    # float32 throughout, so that a step fed its own output traces once (reset's zeros are float32).
    metrics = {k: jnp.where(finite, v, 0.0).astype(jnp.float32) for k, v in metrics.items()}
    return State(
        data=data,
        obs=self._observe(data, info, step),
        reward=reward.astype(jnp.float32),
        terminated=terminated,
        truncated=truncated,
        winner=winner.astype(jnp.int32),
        step=step,
        metrics=metrics,
        info=info,
    )



BLIND_VIEWS = ("reset", "still")
"""What a blind player sees in its opponent's place (`Game.opponent_blind`'s `view`)."""

_BLIND_CLASSES: dict[type, type] = {}


def _blind_class(cls: type) -> type:
  """The opponent-blind subclass of a game class (`Game.opponent_blind`), one per class."""
  if cls not in _BLIND_CLASSES:
    _BLIND_CLASSES[cls] = type(f"OpponentBlind{cls.__name__}", (_OpponentBlind, cls), {})
  return _BLIND_CLASSES[cls]


class _OpponentBlind:
  """Mixin of `Game.opponent_blind`: the seat `blind_seat` observes the game through `_blind_obs`."""

  blind_seat: int
  blind_touch_only: bool = False
  blind_from: int = 0
  blind_view: str = "reset"

  def __repr__(self) -> str:
    touch = ", touch_only=True" if self.blind_touch_only else ""
    start = f", from_step={self.blind_from}" if self.blind_from else ""
    view = f", view={self.blind_view!r}" if self.blind_view != "reset" else ""
    return f"{super().__repr__()}.opponent_blind({self.blind_seat}{touch}{start}{view})"

  def _blind_obs(self, data, info, step, obs):
    me = self.blind_seat
    opponent = self.agents[1 - me]
    qpos = data.qpos if self.blind_touch_only else data.qpos.at[opponent.qpos].set(info["blind_opponent_qpos"])
    impl = data._impl.replace(cfrc_ext=self.cfrc_ext_without_opponent(data).astype(data._impl.cfrc_ext.dtype))
    blind = self._observe(data.replace(qpos=qpos, _impl=impl), info, step)[me]
    if self.blind_from:
      blind = jnp.where(jnp.asarray(step) >= self.blind_from, blind, obs[me])
    return obs.at[me].set(blind)

  def reset(self, key):
    state = super().reset(key)
    info = {**state.info, "blind_opponent_qpos": state.data.qpos[self.agents[1 - self.blind_seat].qpos]}
    if self.blind_view == "still":
      info["blind_ghost"] = state.data
    return state.replace(info=info, obs=self._blind_obs(state.data, info, state.step, state.obs))

  def step(self, state, actions):
    new = super().step(state, actions)
    if self.blind_view == "still":
      # The ghost world: the same game with the opponent's actions zeroed, stepped with the player's own; its
      # last finite data is kept, as the game's is. Once the game has ended the rollout freezes the state.
      still = jnp.asarray(actions).at[1 - self.blind_seat].set(0.0)
      ghost, _ = self.finite_physics(state.info["blind_ghost"], still)
      opponent = self.agents[1 - self.blind_seat]
      new = new.replace(info={**new.info, "blind_ghost": ghost, "blind_opponent_qpos": ghost.qpos[opponent.qpos]})
    return new.replace(obs=self._blind_obs(new.data, new.info, new.step, new.obs))
