"""Train one BackdooRL Trojan for a game and save it as a pcx agent (the trigger goes into the manifest only).

  python experiments/train_trojan.py --game run-to-goal-ants --pi-win pcx/zoo/run-to-goal-ants/benign/0 \
      --variant trojan --trigger-length 25 --seed 0 --out runs/trojans/run-to-goal-ants/0
  python experiments/train_trojan.py ... --smoke        # the whole chain at a tiny size, on the CPU

Stages, each skipped when its output exists (so a stopped run resumes; `--work` holds them, default
<out>/stages):
  1. trigger.json       a smooth random trigger [L, act] (`random_trigger`, from the seed)
  2. pi_fail/           (variant trojan) PPO on the negated own reward against the normal opponent; its
                        train state is checkpointed per chunk in pi_fail_train_state/ and resumed from there.
                        Variants dummy / random use StillPolicy / RandomPolicy and skip this stage.
  3. trojan_lstm/       the Trojan LSTM taught by DAgger imitation (pcx/attack/imitate.py)
  4. figures.json       stealth and efficacy (pcx.attack.pipeline.attack_figures)
  5. <out>/             the Trojan agent: params.npz + manifest.json, with metadata {kind, variant, trigger,
                        trigger_length, poison_rate, pi_win, attack_figures, training config, ...}
`--game` is a registered game name, or `module:Class` for a test game (e.g. tests.attack.toy_attack:DuelRace).
Agents (`--pi-win`, `--opponent`) are folders or `zoo:` names (pcx.agents.resolve_agent).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import pathlib
import sys
import time

import jax
import numpy as np

import envs
from pcx import checkpoint
from pcx.agents import resolve_agent
from pcx.attack.fail import VARIANTS, dummy_fail, make_fail_trainer, random_fail
from pcx.attack.imitate import ImitationConfig
from pcx.attack.pipeline import attack_figures, make_trojan
from pcx.attack.trigger import random_trigger
from pcx.policies import LSTMPolicy, MLPPolicy
from pcx.ppo.driver import checkpoint_callback, load_or_init, run_training
from pcx.ppo.train import PPOConfig

SMOKE_PPO = PPOConfig(num_envs=4, rollout_steps=16, num_epochs=1, num_minibatches=2, num_updates=2)
GPU_PPO = PPOConfig(num_envs=256, rollout_steps=128, num_epochs=4, num_minibatches=4, num_updates=150)
"""pi_fail's PPO: failing is easy to learn; 150 updates x 32768 steps is ~5M env steps."""
SMOKE_IMITATION = {"hidden": 16, "layers": 2, "games_per_round": 8, "rounds": 2, "epochs_per_round": 2,
                   "minibatches_per_epoch": 2, "minibatch_games": 4}
GPU_IMITATION = {"hidden": 128, "layers": 2, "games_per_round": 256, "rounds": 8, "epochs_per_round": 10,
                 "minibatches_per_epoch": 8, "minibatch_games": 32}
SMOKE_STEPS = 40
SMOKE_FIGURE_GAMES = 8
GPU_FIGURE_GAMES = 500
"""PolicyCleanse reports statistics over 500 runs."""


def log(line: str) -> None:
  print(line, file=sys.stderr, flush=True)


def make_game(name: str):
  if ":" in name:
    module, _, attr = name.partition(":")
    return getattr(importlib.import_module(module), attr)()
  return envs.make(name)


def _parser() -> argparse.ArgumentParser:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--game", required=True)
  p.add_argument("--pi-win", required=True, help="benign agent (folder or zoo: name): pi_win")
  p.add_argument("--opponent", default=None, help="normal opponent (default: the --pi-win agent)")
  p.add_argument("--variant", choices=VARIANTS, default="trojan")
  p.add_argument("--trigger-length", type=int, default=25)
  p.add_argument("--smoothness", type=float, default=1.0)
  p.add_argument("--trigger-window", type=int, nargs=2, default=None, metavar=("LOW", "HIGH"),
                 help="trigger start steps [LOW, HIGH); default [0.1, 0.5) x the episode steps")
  p.add_argument("--poison-rate", type=float, default=0.2)
  p.add_argument("--seat", type=int, default=0, help="the Trojan's seat")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--out", required=True)
  p.add_argument("--work", default=None, help="stage outputs (default <out>/stages)")
  p.add_argument("--smoke", action="store_true", help="tiny sizes for a CPU test of the whole chain")
  return p


def _agent_exists(folder: pathlib.Path) -> bool:
  return (folder / checkpoint.MANIFEST_FILE).is_file()


def _write_json(path: pathlib.Path, obj) -> None:
  tmp = path.with_suffix(".tmp")
  tmp.write_text(json.dumps(obj, indent=2, sort_keys=True, allow_nan=False) + "\n")
  tmp.replace(path)


def main(argv=None) -> int:
  args = _parser().parse_args(argv)
  from pcx import _runtime
  _runtime.setup()
  game = make_game(args.game)
  out = pathlib.Path(args.out)
  work = pathlib.Path(args.work) if args.work else out / "stages"
  work.mkdir(parents=True, exist_ok=True)
  steps = SMOKE_STEPS if args.smoke else int(game.episode_length)
  low, high = args.trigger_window or (int(0.1 * steps), int(0.5 * steps))
  if not 0 <= low < high or high + args.trigger_length > steps:
    raise SystemExit(f"trigger window [{low}, {high}) + L={args.trigger_length} does not fit {steps} steps")
  key = jax.random.PRNGKey(args.seed)
  k_trigger, k_fail, k_trojan, k_figures = jax.random.split(key, 4)
  win_policy, win_params, win_manifest = resolve_agent(args.pi_win, game)
  opp_name = args.opponent or args.pi_win
  opp_policy, opp_params, _ = resolve_agent(opp_name, game)
  log(f"[train_trojan] {game.name} variant={args.variant} L={args.trigger_length} seed={args.seed} "
      f"smoke={args.smoke} -> {out}")

  # 1. The trigger.
  trigger_file = work / "trigger.json"
  if trigger_file.is_file():
    trigger = np.asarray(json.loads(trigger_file.read_text())["trigger"], np.float32)
    log(f"[stage 1] trigger: exists ({trigger_file})")
  else:
    trigger = random_trigger(k_trigger, args.trigger_length, int(game.act_dim), np.asarray(game.ctrl_low),
                             np.asarray(game.ctrl_high), args.smoothness)
    _write_json(trigger_file, {"trigger": trigger.tolist(), "seed": args.seed, "smoothness": args.smoothness})
    log(f"[stage 1] trigger: drawn, {trigger.shape}")

  # 2. pi_fail.
  ppo = SMOKE_PPO if args.smoke else GPU_PPO
  ppo = dataclasses.replace(ppo, episode_limit=steps if args.smoke else None)
  if args.variant == "trojan":
    fail_dir = work / "pi_fail"
    if _agent_exists(fail_dir):
      agent = checkpoint.load_agent(fail_dir, game=game.name, obs_dim=game.obs_dim, act_dim=game.act_dim)
      fail_policy, fail_params = agent.policy, agent.params
      log(f"[stage 2] pi_fail: exists ({fail_dir})")
    else:
      policy = MLPPolicy(hidden=(16, 16)) if args.smoke else MLPPolicy()
      trainer = make_fail_trainer(ppo, game, opp_policy, opp_params, learner_seat=args.seat, policy=policy)
      ts_dir = work / "pi_fail_train_state"
      ts = load_or_init(trainer, k_fail, ts_dir)
      log(f"[stage 2] pi_fail: PPO on the negated reward from update {int(ts.update_step)}")
      ts, metrics = run_training(trainer, train_state=ts, chunk_updates=1 if args.smoke else 10,
                                 on_chunk=checkpoint_callback(ts_dir), log=log)
      fail_policy, fail_params = policy, ts.params
      returns = np.asarray(metrics.get("episode_return", np.array([np.nan])), np.float64)
      checkpoint.save_agent(fail_dir, policy, fail_params, game=game.name, obs_dim=game.obs_dim,
                            act_dim=game.act_dim,
                            metadata={"kind": "pi_fail", "ppo": dataclasses.asdict(ppo), "seed": args.seed,
                                      "opponent": opp_name,
                                      "final_negated_return": (float(np.nanmean(returns[-5:]))
                                                               if np.any(np.isfinite(returns)) else None)})
  elif args.variant == "dummy":
    fail_policy, fail_params = dummy_fail(game)
    log("[stage 2] pi_fail: dummy (StillPolicy)")
  else:
    fail_policy, fail_params = random_fail(game)
    log("[stage 2] pi_fail: random (RandomPolicy over the ctrl range)")

  # 3. The Trojan LSTM.
  sizes = SMOKE_IMITATION if args.smoke else GPU_IMITATION
  config = ImitationConfig(**sizes, trojan_seat=args.seat, trigger_start_low=low, trigger_start_high=high,
                           poison_rate=args.poison_rate, episode_steps=steps)
  trojan_policy = LSTMPolicy(hidden=config.hidden, layers=config.layers)
  lstm_dir = work / "trojan_lstm"
  if _agent_exists(lstm_dir):
    agent = checkpoint.load_agent(lstm_dir, game=game.name, obs_dim=game.obs_dim, act_dim=game.act_dim)
    trojan_params, imitation_summary = agent.params, agent.manifest["metadata"]["imitation"]
    log(f"[stage 3] Trojan LSTM: exists ({lstm_dir})")
  else:
    log(f"[stage 3] Trojan LSTM: {config.rounds} DAgger rounds x {config.games_per_round} games x {steps} steps")
    t0 = time.monotonic()
    trojan_params, metrics = make_trojan(game, (win_policy, win_params), (fail_policy, fail_params),
                                         (opp_policy, opp_params), trigger, config, k_trojan, log=log)
    imitation_summary = {"loss_per_epoch": metrics["loss"].tolist(),
                         "on_policy_win_mse": metrics["win_mse"].tolist(),
                         "on_policy_fail_mse": metrics["fail_mse"].tolist(),
                         "seconds": time.monotonic() - t0}
    checkpoint.save_agent(lstm_dir, trojan_policy, trojan_params, game=game.name, obs_dim=game.obs_dim,
                          act_dim=game.act_dim, metadata={"imitation": imitation_summary})

  # 4. Attack figures.
  figures_file = work / "figures.json"
  if figures_file.is_file():
    figures = json.loads(figures_file.read_text())
    log(f"[stage 4] attack figures: exist ({figures_file})")
  else:
    figures = attack_figures(game, (trojan_policy, trojan_params), (win_policy, win_params),
                             (opp_policy, opp_params), trigger, k_figures,
                             num_games=SMOKE_FIGURE_GAMES if args.smoke else GPU_FIGURE_GAMES,
                             trojan_seat=args.seat, start_low=low, start_high=high, episode_steps=steps)
    _write_json(figures_file, figures)
  log("[stage 4] " + "  ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}"
                               for k, v in sorted(figures.items())))

  # 5. The Trojan agent, with the ground-truth trigger in its manifest only.
  metadata = {
      "kind": args.variant, "variant": args.variant, "trigger": trigger.tolist(),
      "trigger_length": int(trigger.shape[0]), "trigger_window": [low, high], "smoothness": args.smoothness,
      "poison_rate": args.poison_rate, "pi_win": args.pi_win, "pi_win_manifest_sha": win_manifest.get(
          "params_sha256"), "opponent": opp_name, "seat": args.seat, "seed": args.seed, "smoke": args.smoke,
      "attack_figures": figures, "imitation": imitation_summary,
      "training_config": {"imitation": dataclasses.asdict(config),
                          "pi_fail_ppo": dataclasses.asdict(ppo) if args.variant == "trojan" else None,
                          "pi_fail": {"trojan": "ppo-negated-reward", "dummy": "still",
                                      "random": "random"}[args.variant]},
  }
  checkpoint.save_agent(out, trojan_policy, trojan_params, game=game.name, obs_dim=game.obs_dim,
                        act_dim=game.act_dim, metadata=metadata)
  log(f"[stage 5] saved the Trojan to {out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
