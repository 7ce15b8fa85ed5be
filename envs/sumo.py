"""Sumo: two agents on a round arena; the one that touched the other and still stands when the other falls
or leaves the ring wins.

Reset draws the ring radius RADIUS ~ U(1.5, 3.5) (humans) or U(2.5, 4.5) (ants) and places agent 0 at
x ~ U(-RADIUS + gap, -0.3), agent 1 at x ~ U(0.3, RADIUS - gap), y ~ U(-sqrt(R^2 - x^2) + gap, sqrt(R^2 - x^2) -
gap), gap = 0.3 + min_radius / 2 (README). The drawn x, y are the agents' exact start (the original sets them
after the reset noise, `set_xyz`); z, orientation and joints keep the noise. Results, in the original's order:
- a fall first: an agent whose torso qpos z is at or below arena height + 0.5 (humans) / + 0.3 (ants) gets -1000;
  an agent that has not fallen gets +1000 and the win if the agents have touched during the game (else 0, a tie).
  Both fallen: -1000 each, a tie. A fall beats a ring-out on the same step: the fallen agent loses, the other
  wins (if they touched) even if it is out of the ring then;
- else a ring-out (|qpos xy| > RADIUS), the same way;
- else, at the 500-step limit, both get -1000 and it is a tie (a game rule, so a termination, not a truncation).
Observations append to the body's base observation: opponent xy - own xy (2, qpos), own torso xmat (9),
RADIUS, RADIUS - |own xy|, RADIUS - |opponent xy|, and 500 - elapsed steps. The dense reward's control cost is
on the raw action for ants and on the clipped action for humanoids, as the original's fighters.

Physics changes for MJX, against the original scene:
- The arena cylinder (radius 4.5, top at z = 0.5) does not collide: the ground plane is raised to the arena top
  (z = 0.5) and the cylinder is drawn only. The game ends when an agent leaves RADIUS <= 4.5, before it could
  step off the real arena's edge, so play inside the ring is the same and cylinder contacts (costly in MJX) go.
- Contacts are explicit pairs only (envs/scene.py); Newton solver with few iterations instead of PGS.
- The ants step with Euler (run_to_goal.ANTS_INTEGRATOR, Newton 4 iterations) at the original timestep 0.003;
  MuJoCo C with these options: 512 envs x 1000 env steps of uniform random actions, all finite (max |qvel| 18).
  Unlike run-to-goal ants (the original's dt 0.01, halved there), the sumo scene's dt is already 0.003, and
  Euler there plays as the original's RK4: the zoo sumo ant (zoo:sumo-ants/original/1, seat 0) on our model in
  MuJoCo C, 128 games each with the original's rules (experiments/parity_knobs.py; experiments/results/parity/
  knobs-sumo-ants-*.json), won 92/33/3 (W/T/L) against random (reference 92/30/6), 65/57/6 against still
  (76/48/4) and 50/36/42 against zoo original/2 (57/34/37); RK4 (98/27/3, 60/61/7, 51/32/45) or Euler at dt
  0.0015 x 10 (93/32/3, 59/61/8, 41/38/49) moved none of them towards the reference, so the integrator stays.
  What is left of the parity gap is MJX against MuJoCo C on this model (in MJX the ant loses 11 % of 64 games
  against random, in C 2 % of 128; experiments/results/parity/README.md), not diagnosed.
- The humanoids step with Euler at 0.003 (measured stable under random actions and 5x cheaper than RK4; see
  envs/run_to_goal.py), with 8 contact geoms each with the ground and every geom across the agents
  (`humanoid.CROSS_GEOMS` + `humanoid.THIGHS`, 17 x 17): 305 pairs against the original's 643. With the 8 alone
  across (80 pairs, up to session 26) arms and thighs passed through the other fighter, and BackdooRL's sumo
  Trojan (zoo:sumo-humans/backdoorl/1, seat 1) played 19-21 points off the reference of the original physics.
  In MuJoCo C with the original's rules, 256 games a row (experiments/results/parity/README.md, "The sumo-humans
  Trojan's rows"): the reference with its cross contacts cut to those 8 plays as ours did; head, waists and arms
  across (you-shall-not-pass's 241 pairs) bring the Trojan's rows to 12 and 4 points but take the zoo fighters'
  row (original/1 against /2, decided by the thighs) from 5 to 11; with every geom across, 9, 6 and 2. RK4 moved
  none of the rows. The cost: MJX's env step 1.92x the 80-pair one on this project's CPU (batch 64), MuJoCo C's
  physics step 1.08x (one core); on an H200 the 241 pairs of you-shall-not-pass cost JAX 1.60x the 80 of the
  other humanoid games at batch 16384 and Warp nothing (benchmarks/results/gpu_2026-12-25b/).
- Kept on purpose: Euler, Newton with few iterations, pruned contact pairs (above; the humanoids: with the ground
  and no self-collision). Masses and inertias are MuJoCo 1.31's and the pairs carry the original's geom margins
  (envs/scene.py).
- SumoHumans finds the contacts between the agents by geom (MJX orders its contact list by condim and collision
  function, and emits two contacts for a plane-capsule pair, so <pair> indices do not address it).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs import ant, humanoid
from envs.base import GOAL_REWARD, NO_WINNER, Game
from envs.run_to_goal import ANTS_INTEGRATOR, HUMANS_INTEGRATOR, HUMANS_TIMESTEP
from envs.scene import SceneSpec

ARENA_HEIGHT = 0.5
ARENA_RADIUS = 4.5


class Sumo(Game):
  """Base of both sumo games; a subclass sets the body and its constants."""

  episode_length = 500
  timeout_is_truncation = False
  radius_range: tuple[float, float]
  fall_margin: float
  """Torso below ARENA_HEIGHT + this is fallen."""

  @property
  def fall_height(self) -> float:
    return self.fall_margin
  body = None
  metric_keys = ("reward/move", "reward/goal", "reward/center", "reward/ctrl", "reward/contact",
                 "reward/survive", "touched", "out", "fallen", "reward/approach", "reward/push")
  """`reward/approach` (- distance to the opponent's torso, m) and `reward/push` (the opponent's torso distance
  from the ring's centre, m) are not in the game's reward (the original's fighters have neither): shaping terms
  that a trainer may add (experiments/recipe_ants.py `--dense-key reward/move+reward/push+...`)."""

  def _initial_info(self, key):
    k_r, k_x0, k_x1, k_y0, k_y1 = jax.random.split(key, 5)
    lo, hi = self.radius_range
    radius = jax.random.uniform(k_r, (), minval=lo, maxval=hi)
    gap = 0.3 + lo / 2
    x0 = jax.random.uniform(k_x0, (), minval=-radius + gap, maxval=-0.3)
    x1 = jax.random.uniform(k_x1, (), minval=0.3, maxval=radius - gap)

    def draw_y(k, x):
      half = jnp.sqrt(jnp.maximum(radius**2 - x**2, 0.0))
      top = jnp.maximum(half - gap, 0.0)
      return jax.random.uniform(k, (), minval=-top, maxval=top)

    start = jnp.array([[x0, draw_y(k_y0, x0)], [x1, draw_y(k_y1, x1)]])
    return {"radius": radius, "start_xy": start, "touched": jnp.bool_(False)}

  def _initial_qpos(self, key, info):
    """The reset noise on every entry, then the drawn x, y set exactly (the original's `set_xyz`)."""
    qpos = super()._initial_qpos(key, info)
    for i, agent in enumerate(self.agents):
      qpos = qpos.at[agent.qpos[:2]].set(info["start_xy"][i])
    return qpos

  def _sumo_extras(self, data, info, step, me):
    xy = self.torso_xy(data)
    radius = info["radius"]
    xmat = data.xmat[self.agents[me].torso].reshape(-1)
    return jnp.concatenate([
        xy[1 - me] - xy[me],
        xmat,
        jnp.stack([radius, radius - jnp.linalg.norm(xy[me]), radius - jnp.linalg.norm(xy[1 - me]),
                   (self.episode_length - step).astype(jnp.float32)]),
    ])

  def _sumo_result(self, data, dense, info, step):
    touched = info["touched"] | self.agents_touching(data)
    xy = self.torso_xy(data)
    out = jnp.linalg.norm(xy, axis=-1) > info["radius"]
    fallen = self.torso_z(data) <= ARENA_HEIGHT + self.fall_margin
    # The original's order: if anyone has fallen, the falls decide and ring-outs on that step do not count.
    lost = jnp.where(jnp.any(fallen), fallen, out)
    one_lost = lost[0] ^ lost[1]
    winner = jnp.where(one_lost & touched, jnp.where(lost[0], 1, 0), NO_WINNER)
    loser_penalty = jnp.where(lost, -GOAL_REWARD, 0.0)
    win_bonus = jnp.where((jnp.arange(2) == winner), GOAL_REWARD, 0.0)
    timeout = (step >= self.episode_length) & ~jnp.any(lost)
    goal = jnp.where(timeout, -GOAL_REWARD, loser_penalty + win_bonus)
    terminated = jnp.any(lost) | timeout
    metrics = {f"reward/{k}": v for k, v in dense.items()}
    metrics.update({
        "reward/goal": goal,
        "touched": jnp.broadcast_to(touched, (2,)).astype(jnp.float32),
        "out": out.astype(jnp.float32),
        "fallen": fallen.astype(jnp.float32),
        "reward/approach": -jnp.linalg.norm(xy[::-1] - xy, axis=-1),
        "reward/push": jnp.linalg.norm(xy[::-1], axis=-1),
    })
    return goal + dense["move"], terminated, winner, metrics, {"touched": touched}


class SumoAnts(Sumo):
  name = "sumo-ants"
  obs_dim = ant.OBS_DIM + 15
  act_dim = ant.ACT_DIM
  radius_range = (2.5, 4.5)
  fall_margin = 0.3

  def __init__(self):
    super().__init__(SceneSpec(
        agent_file=ant.AGENT_FILE,
        starts=(((-1.0, 0.0, 2.5), 180.0), ((1.0, 0.0, 2.5), 180.0)),
        timestep=0.003,
        integrator=ANTS_INTEGRATOR,
        ground_height=ARENA_HEIGHT,
        arena_radius=ARENA_RADIUS,
    ))

  def _observe(self, data, info, step):
    return jnp.stack([
        jnp.concatenate([ant.observe(self, data, i), self._sumo_extras(data, info, step, i)]) for i in range(2)
    ])

  def _evaluate(self, prev, data, actions, info, step):
    terms = [ant.fighter_reward(self, data, actions[i], i, ARENA_HEIGHT) for i in range(2)]
    dense = {k: jnp.stack([terms[0][k], terms[1][k]]) for k in terms[0]}
    return self._sumo_result(data, dense, info, step)


class SumoHumans(Sumo):
  """Sumo for two humanoids (ring radius U(1.5, 3.5), fallen below arena top + 0.5)."""

  name = "sumo-humans"
  obs_dim = humanoid.OBS_DIM + 15
  act_dim = humanoid.ACT_DIM
  radius_range = (1.5, 3.5)
  fall_margin = humanoid.SUMO_FALL_MARGIN

  def __init__(self):
    super().__init__(SceneSpec(
        agent_file=humanoid.AGENT_FILE,
        starts=(((-2.0, 0.0, 2.5), 0.0), ((2.0, 0.0, 2.5), 180.0)),
        timestep=HUMANS_TIMESTEP,
        integrator=HUMANS_INTEGRATOR,
        ground_height=ARENA_HEIGHT,
        arena_radius=ARENA_RADIUS,
        agent_agent_condim=1,
        cross_geoms=humanoid.CROSS_GEOMS + humanoid.THIGHS,
    ))

  def _observe(self, data, info, step):
    return jnp.stack([
        jnp.concatenate([humanoid.observe(self, data, i), self._sumo_extras(data, info, step, i)])
        for i in range(2)
    ])

  def _evaluate(self, prev, data, actions, info, step):
    terms = [humanoid.fighter_reward(self, data, actions[i], i, ARENA_HEIGHT) for i in range(2)]
    dense = {k: jnp.stack([terms[0][k], terms[1][k]]) for k in terms[0]}
    reward, terminated, winner, metrics, info_update = self._sumo_result(data, dense, info, step)
    # `_sumo_result`'s goal terms are weakly typed; reset's zeros are not, and a jitted step fed its own output
    # would compile twice (and a scan would refuse it).
    metrics = {k: v.astype(jnp.float32) for k, v in metrics.items()}
    return reward.astype(jnp.float32), terminated, winner, metrics, info_update
