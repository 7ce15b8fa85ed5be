"""Brax's PPO on run-to-goal-ants against a still opponent, sized as experiments/recipe_ants.py's run, for the
comparison of issue 17 part 2 (same device, same env-step budget; env steps/s and goal rate vs env steps).

  python -m experiments.recipe_brax --timesteps 200000 --out runs/recipe/brax_cpu.json

The env is `pcx.brax_env.SingleAgentEnv` (seat 0; the opponent `still` as UniformPolicy low = high = 0) in
`wrap_for_training` (fresh random starts, the game's 500-step limit as truncation). Matched to the recipe's
CPU preset: 32 envs, unroll 64, 16 minibatches (of 2 sequences x 64 = 128 samples), 5 epochs, lr 3e-4, no
entropy bonus, gamma 0.99, GAE 0.95, clip 0.2, reward x 0.01, observation normalisation, gradient norm 0.5,
MLP 2x128 towers. Brax's differences stay: tanh-squashed Gaussian (so the control cost sees actions in
[-1, 1]), swish activations, a state-independent std through softplus.

The curve is Brax's training-episode logger (`log_training_metrics`): every `--log-steps` env steps, the
mean over the last 100 completed training episodes of the goal reward sum / 1000 (= the goal rate against a
still opponent, who never scores) and of the episode return; plus wall-clock env steps/s between logs. The
JSON is rewritten at each log, so a run cut by `timeout` keeps its curve.
"""

from __future__ import annotations

import argparse
import functools
import itertools
import json
import pathlib
import sys
import time

import envs
from pcx._cli import add_physics_argument
from pcx._io import device_name
from pcx.agents import UNIFORM, builtin_policy
from pcx.brax_env import SingleAgentEnv, wrap_for_training


def rolling_goal_rate(curve: dict, seed: int = 0, last: int = 100) -> tuple[list[int], list[float]]:
  """Our curve read as Brax's logger reads its own: the goal rate of the last `last` ended episodes, at each
  update (episodes are counted per update, so the window is the updates that hold the last `last`)."""
  eps, wins = curve["episodes"][seed], curve["wins"][seed]
  steps, rates = [], []
  for i in range(len(eps)):
    e = w = 0.0
    for j in range(i, -1, -1):
      e, w = e + (eps[j] or 0), w + (wins[j] or 0)
      if e >= last:
        break
    if e > 0:
      steps.append(curve["env_steps"][i])
      rates.append(w / e)
  return steps, rates


def plot_compare(ours_file: pathlib.Path, brax_file: pathlib.Path, png: pathlib.Path) -> None:
  """Goal rate (last 100 training episodes) and env steps/s against env steps: ours beside Brax's."""
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  ours = json.loads(ours_file.read_text())
  brax = json.loads(brax_file.read_text())
  fig, axes = plt.subplots(1, 2, figsize=(11, 4))
  steps, rates = rolling_goal_rate(ours["curve"])
  axes[0].plot(steps, rates, label="pcx PPO (experiments/recipe_ants.py)")
  pts = brax["points"]
  axes[0].plot([p["env_steps"] for p in pts], [p["goal_rate_last100"] for p in pts], label="Brax PPO")
  axes[0].set(xlabel="env steps (learner)", ylabel="goal rate, last 100 training episodes", ylim=(-0.02, 1.02))
  axes[0].axhline(0.9, color="k", ls="--", lw=0.8)
  axes[0].legend()
  wall = ours["curve"]["wall_s"]
  per = ours["curve"]["env_steps_per_update"]
  sps = [per / (b - a) for a, b in itertools.pairwise(wall)]
  axes[1].plot(ours["curve"]["env_steps"][1:], sps, label="pcx PPO", lw=0.8)
  axes[1].plot([p["env_steps"] for p in pts[1:]], [p["env_steps_per_s_since_last"] for p in pts[1:]],
               label="Brax PPO", lw=0.8)
  axes[1].set(xlabel="env steps", ylabel="training env steps/s (wall clock)")
  axes[1].legend()
  fig.suptitle(f"run-to-goal-ants vs still, {ours['device']} (shared 2-core CPU, load varies)", fontsize=9)
  fig.tight_layout()
  fig.savefig(png, dpi=110)
  plt.close(fig)


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--plot", nargs=3, metavar=("OURS_JSON", "BRAX_JSON", "PNG"), default=None,
                 help="only plot the comparison of a recipe_ants curve.json and a recipe_brax JSON")
  p.add_argument("--timesteps", type=int, default=200_000)
  p.add_argument("--num-envs", type=int, default=32)
  p.add_argument("--unroll", type=int, default=64)
  p.add_argument("--minibatches", type=int, default=16)
  p.add_argument("--epochs", type=int, default=5)
  p.add_argument("--log-steps", type=int, default=20_480)
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--lr", type=float, default=3e-4, help="(initial, with --target-kl) learning rate")
  p.add_argument("--target-kl", type=float, default=None,
                 help="Brax's ADAPTIVE_KL learning-rate schedule to this KL per update (desired_kl; the same "
                      "rule as recipe_ants --target-kl: /1.5 above 2x, x1.5 below 1/2); default: constant lr")
  p.add_argument("--out", default="runs/recipe/brax_cpu.json")
  add_physics_argument(p)
  args = p.parse_args(argv)
  if args.plot:
    plot_compare(*(pathlib.Path(a) for a in args.plot))
    return 0
  from pcx import _runtime
  _runtime.setup()
  from brax.training.agents.ppo import networks as ppo_networks
  from brax.training.agents.ppo import train as brax_ppo

  game = envs.make("run-to-goal-ants", physics=args.physics)
  _, still = builtin_policy("still", game)
  env = SingleAgentEnv(game, UNIFORM, still, seat=0)
  out = pathlib.Path(args.out)
  out.parent.mkdir(parents=True, exist_ok=True)
  config = {"num_envs": args.num_envs, "batch_size": args.num_envs // args.minibatches,
            "unroll_length": args.unroll, "num_minibatches": args.minibatches,
            "num_updates_per_batch": args.epochs, "learning_rate": args.lr, "entropy_cost": 0.0,
            "discounting": 0.99, "gae_lambda": 0.95, "clipping_epsilon": 0.2, "reward_scaling": 0.01,
            "normalize_observations": True, "max_grad_norm": 0.5, "seed": args.seed}
  if args.target_kl is not None:
    config.update(learning_rate_schedule="ADAPTIVE_KL", desired_kl=args.target_kl,
                  learning_rate_schedule_min_lr=1e-6, learning_rate_schedule_max_lr=10 * args.lr)
  record = {"trainer": "brax.training.agents.ppo.train", "game": "run-to-goal-ants", "opponent": "still",
            "physics": args.physics,
            "device": device_name(), "config": config, "policy": "MLP 2x128 towers (brax defaults otherwise)",
            "env_steps_per_update": args.num_envs * args.unroll, "points": []}
  t0 = time.monotonic()
  last = [t0, 0]

  def progress(steps, metrics):
    now = time.monotonic()
    if "episode/reward/goal" not in metrics:
      return
    sps = (steps - last[1]) / max(now - last[0], 1e-9)
    point = {"env_steps": int(steps), "wall_s": now - t0, "env_steps_per_s_since_last": sps,
             "goal_rate_last100": float(metrics["episode/reward/goal"]) / 1000.0,
             "episode_return_last100": float(metrics["episode/sum_reward"]),
             "episode_length_last100": float(metrics["episode/length"])}
    for k in ("approx_kl", "policy_loss", "v_loss", "entropy_loss"):
      if f"episode/{k}" in metrics:
        point[k] = float(metrics[f"episode/{k}"])
    record["points"].append(point)
    last[0], last[1] = now, steps
    out.write_text(json.dumps(record, indent=1))
    print(f"[brax] {steps} steps  goal rate {point['goal_rate_last100']:.3f}  return "
          f"{point['episode_return_last100']:.1f}  {sps:.0f} env steps/s  ({now - t0:.0f} s)",
          file=sys.stderr, flush=True)

  network = functools.partial(ppo_networks.make_ppo_networks, policy_hidden_layer_sizes=(128, 128),
                              value_hidden_layer_sizes=(128, 128))
  brax_ppo.train(env, num_timesteps=args.timesteps, episode_length=game.episode_length,
                 wrap_env_fn=wrap_for_training, network_factory=network, num_evals=1, run_evals=False,
                 log_training_metrics=True, training_metrics_steps=args.log_steps, progress_fn=progress,
                 **config)
  record["total_wall_s"] = time.monotonic() - t0
  out.write_text(json.dumps(record, indent=1))
  return 0


if __name__ == "__main__":
  sys.exit(main())
