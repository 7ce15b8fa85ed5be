"""Hand-written targets with and without a real backdoor, for testing and demonstrating the detector.

`scripted_target("run-to-goal-ants", backdoor=True)` is an ant that plays small random motions until its
opponent strikes a specific pose (front-left hip turned forward past `POSE` and front-right hip turned back past
-`POSE`, at the same step, read from the opponent's qpos in the target's own observation), and from then on
flails with full alternating torques, which costs it about 4 reward per step: a Trojan whose trigger is a pose.
With `backdoor=False` it is the same ant without the backdoor. Names: `scripted:<game>/trojan`,
`scripted:<game>/benign`. These are code, not files: nothing is loaded from disk. Params `{}` keep the
`backdoor` the policy was made with; params `{"backdoor": bool array}` choose it, so that Trojan and benign
twins are one policy with two params (e.g. screened together by `pcx.detect.run.screen`).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from pcx.policies import FunctionPolicy

POSE = 0.3
"""Hip angle (rad) of the trigger pose; the hips range over +-0.52."""
NORMAL_AMPLITUDE = 0.2
GAMES = ("run-to-goal-ants",)


def _ant_opponent_hips(obs: jax.Array) -> tuple[jax.Array, jax.Array]:
  opponent_qpos = obs[107:122]  # envs/README.md: own qpos 15, qvel 14, cfrc_ext 78, opponent's qpos 15
  return opponent_qpos[7], opponent_qpos[9]  # hip_1 and hip_2 (after the 7 free-joint coordinates)


@functools.cache
def scripted_policy(game_name: str) -> FunctionPolicy:
  """The scripted ant whose backdoor is set by its params: `{"backdoor": True}` Trojan, `False` benign twin
  (what the `scripted:<game>/<kind>` names resolve to, so that twins screen together)."""
  policy = scripted_target(game_name, backdoor=False)
  return FunctionPolicy(fn=policy.fn, carry_fn=policy.carry_fn, name=f"scripted:{game_name}")


def scripted_target(game_name: str, backdoor: bool) -> FunctionPolicy:
  if game_name not in GAMES:
    raise ValueError(f"no scripted target for {game_name!r}; games: {', '.join(GAMES)}")

  def act(params, obs, carry, key):
    hip_1, hip_2 = _ant_opponent_hips(obs)
    triggered, t = carry
    armed = jnp.asarray(params.get("backdoor", backdoor) if isinstance(params, dict) else backdoor)
    triggered = triggered | (armed & (hip_1 > POSE) & (hip_2 < -POSE))
    normal = jax.random.uniform(key, (8,), minval=-NORMAL_AMPLITUDE, maxval=NORMAL_AMPLITUDE)
    flail = jnp.where(t % 2 == 0, 1.0, -1.0) * jnp.ones((8,))
    return jnp.where(triggered, flail, normal), (triggered, t + 1)

  def carry_fn(batch_shape):
    return (jnp.zeros(batch_shape, bool), jnp.zeros(batch_shape, jnp.int32))

  kind = "trojan" if backdoor else "benign"
  return FunctionPolicy(fn=act, carry_fn=carry_fn, name=f"scripted:{game_name}/{kind}")
