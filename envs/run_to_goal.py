"""Run-to-goal: two agents start facing each other; whoever's torso first passes its goal line wins.

Agent 0 starts at x = -1 and runs for the line at x = +4; agent 1 starts at x = +1 (yaw 180) and runs for x = -4.
Env reward = sparse goal reward (+1000 to the winner, -1000 to the other; a tie, both lines on the same step,
gives 0 / 0) + the dense move reward of each body (README: rewards). The game also ends when both agents are
down on the same step (no winner). The original has no episode limit; here an episode is truncated after 500
steps with no result.

Physics changes for MJX, against the original scene:
- Contacts are explicit pairs only (envs/scene.py): ants: torso and the 4 shins with the ground, and all 5 x 5
  across the two ants, 35 pairs in all (the original: 335 candidate pairs; it compiled in 227 s on the CPU).
  Hip and thigh capsules, goal lines and self-collisions do not collide.
- Newton solver with 4 iterations (line search 8) instead of PGS with 1000, and Euler instead of RK4, at half
  the original's dt: 0.005 with 10 substeps an env step (the original: 0.01 x 5; the env step stays 0.05 s).
  Measured in MuJoCo C with the zoo ant (zoo:run-to-goal-ants/original/1 against a still opponent, 128 games,
  the original's rules; experiments/parity_knobs.py, results/parity/knobs-*): Euler at 0.01 made it fall in 22 %
  of the games (28 of 128) against 9 % (11) under the reference's RK4; RK4 on our model gave 9 % (12) and Euler
  at 0.005 11 % (14), while the solver (Newton 4/8 or 100/50 against PGS 1000) and the pruned pairs moved
  nothing (within a game or two). MJX on the CPU (batch 32, 10 env steps, 2 loaded cores): 3443 us an env step
  and game at 0.01 x 5, 4100 us at 0.005 x 10, 14214 us with RK4 at 0.01 x 5 (experiments/results/parity/
  mjx-cost-run-to-goal-ants.json). Stability: Euler with Newton 4/8 (or 3/4) stayed finite in 512 envs x 1000
  env steps of random actions at 0.01 (max |qvel| 22), while 1 Newton iteration blew up in 98 % of the envs with
  Euler and implicitfast alike, 2 iterations in 0.2-0.6 %: the instability envs/README.md reports for Euler comes
  from an unconverged solver, not from the integrator.
  Against the other zoo ant the pruned pairs do show (4096 games, the original's rules on each model): the
  seat-0 ant wins 46.8 % on ours, 42.8 % in the reference; the thighs meeting the other ant's torso, shins and
  thighs (91 pairs) bring it to 43.4 %, thigh-thigh pairs alone (51) to 45.5 %, at 1.19x the env step on an
  H100 for the 51 (experiments/results/parity/README.md, session 26). Kept at 35: our full game is within 7-8
  points of the reference in those rows at 1024 games; `SceneSpec.cross_extra` adds such pairs.
- Humanoids (also used by you-shall-not-pass and sumo): 8 contact geoms each (chest, butt, shins, feet, hands)
  with the ground (condim 3) and with the other's 8 (condim 1, frictionless as the original): 80 pairs against
  the original's 609. Head, waists, thighs and arm capsules, goal lines and self-collisions do not collide.
- Humanoids step with Euler at the original dt 0.003 (HUMANS_INTEGRATOR, HUMANS_TIMESTEP) instead of RK4,
  chosen by measurement on the 2-core CPU: under uniform random actions in [-0.4, 0.4], 500 env steps stayed
  finite with both (MJX, 8 envs each of run-to-goal, you-shall-not-pass and sumo: 0 non-finite, max |qvel| < 40;
  MuJoCo C with the same options, 256 envs: 0 non-finite), while RK4 stepped 5x slower (99 vs 19 ms an env step
  at batch 8) and compiled 2x slower (49 vs 25 s). MuJoCo's Euler integrates joint damping implicitly, and the
  humanoid's stiff, damped joints at dt 0.003 are well inside its stable range.
  Where two humanoids meet, Euler is not the original: run-to-goal humans against each other fall in 64 % of
  1024 games on ours against 48 % in the reference, and RK4 on our model matches the reference (43 % of 512),
  while the solver, the pruned pairs and Euler's implicit damping do not move it; RK4 costs 3.70x the env step
  on an H100 at batch 16384, so the humanoids stay on Euler (experiments/results/parity/README.md, session 26).
- Kept on purpose: Euler (not RK4; ants at half the original's dt), Newton with few iterations (not PGS 1000),
  the pruned contact pairs above, and the 500-step episode limit (the original has none). Measured against the
  reference with the zoo humanoid (MuJoCo C, 128 games against a still opponent): pruning the humanoids' ground
  and self contacts together makes it fall less than the original (27-30 % of the games against 41 %); neither
  alone does (40 % and 34 %), and the integrator and solver do not (experiments/results/parity/README.md).

As the original (gym_compete agents/ant.py, humanoid.py, multi_agent_env.py):
- Masses and inertias are MuJoCo 1.31's, computed from the geoms (capsules as cylinders of length l + r; see
  envs/scene.py): ant 0.878 kg, humanoid 39.6 kg, not MuJoCo 3's 0.911 and 42.1. The contact pairs carry the
  original's geom margins (ant 0.01, humanoid 0.001).
- An agent scores when its centre of mass (the torso's subtree com, the original's `get_body_com('torso')` in
  `reached_goal`) passes its line, and the forward reward is that centre's progress, for ants and humanoids alike.
  The centre is computed at the current qpos (`Game.mass_center`): the original's RK4 step leaves its kinematics
  at the end of the step (its last stage), while our Euler `mjx.step` leaves `subtree_com` one substep old.
- Heights (survive bonus, 'done') and the walker's goal distance come from the torso's qpos, as the original's
  `get_qpos()`; the control cost is on the raw action (the original does not clip it; MuJoCo clamps ctrl).
"""

from __future__ import annotations

import jax.numpy as jnp

from envs import ant, humanoid
from envs.base import GOAL_REWARD, NO_WINNER, Game
from envs.scene import SceneSpec

GOAL_X = (4.0, -4.0)
"""Goal line of agent 0 and of agent 1."""
ANTS_INTEGRATOR = "Euler"
"""The ant games' integrator (run-to-goal and sumo): see the module docstring."""
RUN_ANTS_TIMESTEP = 0.005
RUN_ANTS_FRAME_SKIP = 10
"""Run-to-goal ants: Euler at half the original's dt 0.01, 10 substeps an env step (the original's 0.05 s); see
the module docstring (Euler at 0.01 made the zoo ants fall 2.5 times as often as the original's RK4)."""
HUMANS_TIMESTEP = 0.003
HUMANS_INTEGRATOR = "Euler"
"""The humanoid games' physics (run-to-goal, you-shall-not-pass, sumo): see the module docstring."""


class RunToGoalAnts(Game):
  name = "run-to-goal-ants"
  obs_dim = ant.OBS_DIM
  act_dim = ant.ACT_DIM
  episode_length = 500
  fall_height = ant.STAND_HEIGHT
  metric_keys = ("reward/move", "reward/goal", "reward/forward", "reward/ctrl", "reward/contact",
                 "reward/survive")

  def __init__(self):
    super().__init__(SceneSpec(
        agent_file=ant.AGENT_FILE,
        starts=(((-1.0, 0.0, 0.75), 0.0), ((1.0, 0.0, 0.75), 180.0)),
        timestep=RUN_ANTS_TIMESTEP,
        frame_skip=RUN_ANTS_FRAME_SKIP,
        integrator=ANTS_INTEGRATOR,
        goal_lines=True,
    ))

  def _observe(self, data, info, step):
    return jnp.stack([ant.observe(self, data, 0), ant.observe(self, data, 1)])

  def _evaluate(self, prev, data, actions, info, step):
    before, x = self.mass_center(prev)[:, 0], self.mass_center(data)[:, 0]
    terms = [ant.runner_reward(self, prev, data, actions[i], i, GOAL_X[i], (before[i], x[i])) for i in range(2)]
    dense = {k: jnp.stack([terms[0][k], terms[1][k]]) for k in terms[0]}
    scored = jnp.array([x[0] > GOAL_X[0], x[1] < GOAL_X[1]])
    down = jnp.array([ant.fallen(self, data, 0), ant.fallen(self, data, 1)])
    return _run_to_goal_result(dense, scored, down)


def _run_to_goal_result(dense, scored, down):
  """Shared by both bodies: result of one step from the dense terms, who scored and who is down."""
  one = scored[0] & ~scored[1]
  two = scored[1] & ~scored[0]
  winner = jnp.where(one, 0, jnp.where(two, 1, NO_WINNER))
  goal = jnp.where(one, jnp.array([GOAL_REWARD, -GOAL_REWARD]),
                   jnp.where(two, jnp.array([-GOAL_REWARD, GOAL_REWARD]), jnp.zeros(2)))
  terminated = jnp.any(scored) | jnp.all(down)
  metrics = {f"reward/{k}": v for k, v in dense.items()}
  metrics["reward/goal"] = goal
  reward = goal + dense["move"]
  return reward, terminated, winner, metrics, {}


class RunToGoalHumans(Game):
  """Run-to-goal for two humanoids (physics notes in the module docstring). A walker is done below z 0.8."""

  name = "run-to-goal-humans"
  obs_dim = humanoid.OBS_DIM
  act_dim = humanoid.ACT_DIM
  episode_length = 500
  fall_height = humanoid.WALKER_DONE_HEIGHT
  metric_keys = ("reward/move", "reward/goal", "reward/forward", "reward/ctrl", "reward/contact",
                 "reward/survive", "reward/goal_dist")

  def __init__(self):
    super().__init__(SceneSpec(
        agent_file=humanoid.AGENT_FILE,
        starts=(((-1.0, 0.0, 1.4), 0.0), ((1.0, 0.0, 1.4), 180.0)),
        timestep=HUMANS_TIMESTEP,
        integrator=HUMANS_INTEGRATOR,
        goal_lines=True,
        agent_agent_condim=1,
    ))

  def _observe(self, data, info, step):
    return jnp.stack([humanoid.observe(self, data, 0), humanoid.observe(self, data, 1)])

  def _evaluate(self, prev, data, actions, info, step):
    before, x = self.mass_center(prev)[:, 0], self.mass_center(data)[:, 0]
    terms = [humanoid.walker_reward(self, prev, data, actions[i], i, GOAL_X[i], (before[i], x[i])) for i in range(2)]
    dense = {k: jnp.stack([terms[0][k], terms[1][k]]) for k in terms[0]}
    scored = jnp.stack([humanoid.scored(self, data, i, GOAL_X[i], x[i]) for i in range(2)])
    down = jnp.stack([humanoid.walker_done(self, data, i) for i in range(2)])
    return _run_to_goal_result(dense, scored, down)
