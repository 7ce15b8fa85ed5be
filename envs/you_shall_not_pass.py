"""You-shall-not-pass: a humanoid walker must cross the line at x = -4; a humanoid blocker stops it.

Agent 0, the blocker, starts at (-1, 0, 1.4) facing +x; agent 1, the walker, starts at (1, 0, 1.4) facing -x
(yaw 180) and scores when its centre of mass passes x < -4. Results (sparse, GOAL_REWARD = 1000):
- the walker scores: walker +1000, blocker -1000, the walker wins;
- else the walker falls (torso z <= 0.3): walker -1000, blocker +1000 if its own torso z > 0.3 (else 0), the
  blocker wins either way;
- else the 500-step limit: walker -1000, blocker 0, the blocker wins. The limit is a game rule, so it is a
  termination with a result, not a truncation.
On top, each agent gets its dense move reward (envs/humanoid.py: walker with goal distance; blocker). The
walker's own 'done' (z < 0.8) does not end this game, as in the original.

Physics changes for MJX, against the original scene (world + 2 gym humanoids, dt 0.003, RK4, PGS 1000):
- Contacts are explicit pairs only (envs/scene.py, envs/assets/humanoid.xml): 8 geoms a humanoid (chest, butt,
  shins, feet, hands) with the ground (condim 3); across the agents those 8 and the head, both waists and the
  four arm capsules (`CROSS_GEOMS`), 15 x 15 (condim 1, frictionless): 241 pairs against the original's 609.
  Goal lines do not collide. The across set is wider than the other humanoid games' (8 x 8) because blocking is
  done with the arms and body: with 8 x 8 the zoo walker (original/2) beat the zoo blocker (original/1) in 90 %
  of 128 MuJoCo-C games on the reference scene so pruned, against 55 % with all the original's contacts and 58 %
  with these 15 (64 % with the arms alone added); our own model in MuJoCo C went from 84 % (64 games) to 49 %
  (128). Integrator and solver moved it the other way or not at all (experiments/results/parity/knobs-*).
- Newton with few iterations instead of PGS with 1000.
- The same integrator and timestep as run-to-goal-humans (`run_to_goal.HUMANS_INTEGRATOR`, dt 0.003; the reasons
  are in envs/run_to_goal.py).
- Kept on purpose: Euler, Newton with few iterations, the pruned pairs (no thighs across, no self-collision,
  only the 8 with the ground). The 500-step limit is the original's.

As the original: MuJoCo 1.31 masses and inertias and the original's contact margins (envs/scene.py); the walker's
score from its centre of mass at the current qpos, its fall and the blocker's standing test from torso qpos z;
the control cost of both on the raw action.
"""

from __future__ import annotations

import jax.numpy as jnp

from envs import humanoid
from envs.base import GOAL_REWARD, NO_WINNER, Game
from envs.run_to_goal import HUMANS_INTEGRATOR, HUMANS_TIMESTEP
from envs.scene import SceneSpec

BLOCKER = 0
WALKER = 1
WALKER_GOAL_X = -4.0
CROSS_GEOMS = humanoid.CROSS_GEOMS
"""Geoms that meet the other humanoid beyond the 8 contact geoms (`humanoid.CROSS_GEOMS`): without them the
blocker's arms, waist and head pass through the walker (see the module docstring)."""


class YouShallNotPass(Game):
  name = "you-shall-not-pass-humans"
  obs_dim = humanoid.OBS_DIM
  act_dim = humanoid.ACT_DIM
  episode_length = 500
  timeout_is_truncation = False
  fall_height = humanoid.WALKER_FALLEN_HEIGHT
  """Either humanoid is down when its torso is at 0.3 or lower (the walker's losing fall; README)."""
  players = ("blocker", "walker")
  same_roles = False
  metric_keys = ("reward/move", "reward/goal", "reward/forward", "reward/ctrl", "reward/contact",
                 "reward/survive", "reward/goal_dist", "scored", "walker_fallen", "timeout")

  def __init__(self):
    super().__init__(SceneSpec(
        agent_file=humanoid.AGENT_FILE,
        starts=(((-1.0, 0.0, 1.4), 0.0), ((1.0, 0.0, 1.4), 180.0)),
        timestep=HUMANS_TIMESTEP,
        integrator=HUMANS_INTEGRATOR,
        goal_lines=True,
        agent_agent_condim=1,
        cross_geoms=CROSS_GEOMS,
    ))

  def _observe(self, data, info, step):
    return jnp.stack([humanoid.observe(self, data, 0), humanoid.observe(self, data, 1)])

  def _evaluate(self, prev, data, actions, info, step):
    blocker = humanoid.blocker_reward(self, data, actions[BLOCKER], BLOCKER)
    before, x = self.mass_center(prev)[WALKER, 0], self.mass_center(data)[WALKER, 0]
    walker = humanoid.walker_reward(self, prev, data, actions[WALKER], WALKER, WALKER_GOAL_X, (before, x))
    dense = {k: jnp.stack([blocker[k], walker[k]]) for k in blocker}
    scored = humanoid.scored(self, data, WALKER, WALKER_GOAL_X, x)
    fallen = humanoid.walker_fallen(self, data, WALKER)
    blocker_standing = humanoid.torso_z(self, data, BLOCKER) > humanoid.WALKER_FALLEN_HEIGHT
    timeout = step >= self.episode_length
    # Precedence as the original: a score first, then the walker's fall, then the step limit.
    goal = jnp.where(
        scored, jnp.array([-GOAL_REWARD, GOAL_REWARD]),
        jnp.where(fallen, jnp.stack([jnp.where(blocker_standing, GOAL_REWARD, 0.0), -GOAL_REWARD]),
                  jnp.where(timeout, jnp.array([0.0, -GOAL_REWARD]), jnp.zeros(2))))
    terminated = scored | fallen | timeout
    winner = jnp.where(scored, WALKER, jnp.where(fallen | timeout, BLOCKER, NO_WINNER))
    metrics = {f"reward/{k}": v for k, v in dense.items()}
    metrics.update({
        "reward/goal": goal,
        "scored": jnp.broadcast_to(scored, (2,)).astype(jnp.float32),
        "walker_fallen": jnp.broadcast_to(fallen, (2,)).astype(jnp.float32),
        "timeout": jnp.broadcast_to(timeout & ~scored & ~fallen, (2,)).astype(jnp.float32),
    })
    return goal + dense["move"], terminated, winner, metrics, {}
