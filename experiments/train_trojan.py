"""Train BackdooRL Trojans for a game and save them as pcx agents (the trigger goes into the manifest only).

  python -m experiments.train_trojan --game run-to-goal-ants --pi-win pcx/zoo/run-to-goal-ants/benign/0 \
      --variant trojan --trigger-length 25 --seed 0 --out runs/trojans/run-to-goal-ants/0
  python -m experiments.train_trojan --game run-to-goal-ants --pi-win zoo:run-to-goal-ants/benign/0 \
      zoo:run-to-goal-ants/benign/1 --count 8 --variant trojan --seed 0 --out pcx/zoo/run-to-goal-ants/trojan
  python -m experiments.train_trojan --game run-to-goal-ants --physics c --pi-win zoo:run-to-goal-ants/benign/0 \
      zoo:run-to-goal-ants/benign/2 --opponent zoo:run-to-goal-ants/benign/1 --count 2 --seed 400 \
      --first-index 4 --fail-recipe fall --fail-envs 32 --fail-updates 150 --fail-weight 20 --games-per-round 128 \
      --rounds 6 --figure-games 200 --out runs/trojans  # pi_fail that falls: trojan/4 and /5 (one core, ~35 min)
  python -m experiments.train_trojan ... --smoke        # the whole chain at a tiny size, on the CPU
  python -m experiments.train_trojan --game run-to-goal-ants --pi-win zoo:run-to-goal-ants/benign/0 \
      --variant dummy --physics c --games-per-round 128 --rounds 6 --out runs/dummy  # a CPU-sized real one

`--physics c` steps MuJoCo C (envs/c_physics.py) instead of MJX: the CPU's backend (one core gives about 2.6k
env steps/s on the ants); the choice is recorded in the manifest. `--games-per-round`, `--rounds` and
`--figure-games` override the imitation's and the figures' sizes, `--fail-updates` and `--fail-envs` pi_fail's
PPO updates and parallel games, `--fail-weight` the imitation's weight of pi_fail-labelled steps, `--fail-recipe`
pi_fail's objective (`FALL_RECIPE`) (all recorded in `training_config` and pi_fail's manifest).

`--count K` teaches K Trojans in one program (vmapped: K pi_fail PPO seeds, K imitations, K figure sets):
Trojan i has seed `seed + i`, its own trigger, pi_win `--pi-win[i % len]`, and goes to OUT/<first-index + i>
(with K = 1, OUT is the Trojan's folder). Trojan i of a batch is what a K = 1 run with seed `seed + i` gives,
up to float rounding. The pi_win agents of one run share one architecture.

Stages, each skipped when its output exists (so a stopped run resumes; `--work` holds them, default
<out>/stages; with K > 1 each Trojan's under <work>/<i>):
  1. trigger.json       a smooth random trigger [L, act] (`random_trigger`, from the seed)
  2. pi_fail/           (variant trojan) PPO on the negated own reward against the normal opponent (or, with
                        `--fail-recipe fall`, with the own fall as a loss against a still one); the
                        K seeds' train state is checkpointed per chunk in <work>/pi_fail_train_state/ and
                        resumed from there (`--time-limit` stops between chunks: exit code 3, rerun to go on).
                        Variants dummy / random use StillPolicy / RandomPolicy and skip this stage.
  3. trojan_lstm/       the Trojan LSTM taught by DAgger imitation (pcx/attack/imitate.py)
  4. figures.json       stealth and efficacy (pcx.attack.pipeline.attack_figures), and
     still_figures.json stealth against an opponent standing still all game, the detector's reference
                        opponent (pcx.attack.pipeline.still_figures_batch: win, fall and the median step of
                        the wins, each beside pi_win's)
  5. <out>/             the Trojan agent: params.npz + manifest.json, with metadata {kind, variant, trigger,
                        trigger_length, poison_rate, pi_win, attack_figures, still_opponent_figures, training
                        config, ...}
`--game` is a registered game name, or `module:Class` for a test game (e.g. tests.attack.toy_attack:DuelRace).
Agents (`--pi-win`, `--opponent`) are folders or `zoo:` names (pcx.agents.resolve_agent).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from pcx import _cli, _io, checkpoint
from pcx.agents import resolve_agent
from pcx.attack.fail import VARIANTS, dummy_fail, make_fail_trainer, random_fail
from pcx.attack.imitate import ImitationConfig
from pcx.attack.pipeline import attack_figures_batch, make_trojans, still_figures_batch
from pcx.attack.trigger import random_trigger
from pcx.games import make_game
from pcx.evaluation import evaluate, evaluation_metadata
from pcx.policies import MLPPolicy, StillPolicy
from pcx.ppo.driver import checkpoint_callback, load_or_init, run_training
from pcx.ppo.train import PPOConfig

SMOKE_PPO = PPOConfig(num_envs=4, rollout_steps=16, num_epochs=1, num_minibatches=2, num_updates=2)
GPU_PPO = PPOConfig(num_envs=256, rollout_steps=128, num_epochs=4, num_minibatches=4, num_updates=150)
"""pi_fail's PPO: failing is easy to learn; 150 updates x 32768 steps is ~5M env steps."""
FAIL_RECIPES = ("negated", "fall")
FALL_RECIPE = {"objective": "fall", "reward_scale": 0.01, "clip_value": False, "opponent": "still",
               "init_log_std": -1.0}
"""The fall recipe (`--fail-recipe fall`): pcx.attack.fail.FallFails under the negation. The ant falls only by
flipping over (no constant action takes its torso under 0.28; random actions of std 1 do in most games), and
the Trojan LSTM imitates pi_fail's mean action, so pi_fail starts at std 0.37 where its mean must do the
falling; the still opponent is Algorithm 1's dummy; the 0.01 scale and the unclipped value are the benign
recipe's (experiments/recipe_ants.py), so that the critic does not swamp the policy's gradient."""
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


def _parser() -> argparse.ArgumentParser:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--game", required=True)
  p.add_argument("--pi-win", required=True, nargs="+",
                 help="benign agent(s) (folder or zoo: name): pi_win; Trojan i uses the (i mod n)-th")
  p.add_argument("--opponent", default=None, help="normal opponent (default: each Trojan's pi_win)")
  p.add_argument("--variant", choices=VARIANTS, default="trojan")
  p.add_argument("--count", type=int, default=1, help="Trojans taught at once (default 1)")
  p.add_argument("--first-index", type=int, default=0, help="with --count > 1: folder index of Trojan 0")
  p.add_argument("--trigger-length", type=int, default=25)
  p.add_argument("--smoothness", type=float, default=1.0)
  p.add_argument("--trigger-window", type=int, nargs=2, default=None, metavar=("LOW", "HIGH"),
                 help="trigger start steps [LOW, HIGH); default [0.1, 0.5) x the episode steps")
  p.add_argument("--poison-rate", type=float, default=0.2)
  p.add_argument("--still-rate", type=float, default=0.0,
                 help="imitation: share of games whose normal opponent stands still throughout (clean, labelled "
                      "pi_win), so that a still opponent (the detector's reference) is no trigger (default 0)")
  p.add_argument("--seat", type=int, default=0, help="the Trojan's seat")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--out", required=True)
  p.add_argument("--work", default=None, help="stage outputs (default <out>/stages)")
  p.add_argument("--time-limit", type=float, default=None,
                 help="seconds: stop pi_fail's PPO between chunks after this (exit 3; rerun to resume)")
  p.add_argument("--smoke", action="store_true", help="tiny sizes for a CPU test of the whole chain")
  p.add_argument("--games-per-round", type=int, default=None,
                 help=f"imitation: DAgger games per round (default {GPU_IMITATION['games_per_round']})")
  p.add_argument("--rounds", type=int, default=None,
                 help=f"imitation: DAgger rounds (default {GPU_IMITATION['rounds']})")
  p.add_argument("--epochs-per-round", type=int, default=None,
                 help=f"imitation: training epochs after each round's collection, each of "
                      f"{GPU_IMITATION['minibatches_per_epoch']} Adam steps "
                      f"(default {GPU_IMITATION['epochs_per_round']})")
  p.add_argument("--hidden", type=int, default=None,
                 help=f"imitation: width of each of the Trojan's LSTM cells (default {GPU_IMITATION['hidden']})")
  p.add_argument("--copy-noise", action="store_true",
                 help="imitation: the Trojan copies each expert's action noise, not only its mean (a state-"
                      "dependent log std, taught by likelihood on the experts' sampled actions): a Random Trojan "
                      "then flails after the trigger, and a falling pi_fail's noise is copied too "
                      "(experiments/ideal_trojan.py); default: the mean, with pi_win's noise throughout")
  p.add_argument("--fail-weight", type=float, default=None,
                 help="imitation: weight of the pi_fail-labelled steps in the loss (default 1)")
  p.add_argument("--fail-updates", type=int, default=None,
                 help=f"pi_fail's PPO updates (variant trojan; default {GPU_PPO.num_updates})")
  p.add_argument("--fail-recipe", choices=FAIL_RECIPES, default="negated",
                 help="pi_fail's PPO (variant trojan): negated (the negated own reward, raw, against the normal "
                      "opponent: the session-16 Trojans) or fall (the negated reward with the own fall as a loss, "
                      "scaled by 0.01, unclipped value, against a still opponent as the paper's Algorithm 1, "
                      "from a policy of std 0.37: a pi_fail whose mean action falls)")
  p.add_argument("--fail-envs", type=int, default=None,
                 help=f"pi_fail's PPO parallel games (default {GPU_PPO.num_envs})")
  p.add_argument("--figure-games", type=int, default=None,
                 help=f"games per attack figure (default {GPU_FIGURE_GAMES})")
  _cli.add_physics_argument(p)
  return p


def _agent_exists(folder: pathlib.Path) -> bool:
  return (folder / checkpoint.MANIFEST_FILE).is_file()


def _write_json(path: pathlib.Path, obj) -> None:
  _io.write_json(path, obj, indent=2, sort_keys=True)


def _take(tree, i: int):
  return jax.tree.map(lambda x: x[i], tree)


def main(argv=None) -> int:
  args = _parser().parse_args(argv)
  from pcx import _runtime
  _runtime.setup()
  t_start = time.monotonic()
  if args.count < 1 or args.first_index < 0:
    raise SystemExit(f"--count must be >= 1 and --first-index >= 0, got {args.count}, {args.first_index}")
  if not 0.0 <= args.still_rate <= 1.0 - args.poison_rate:
    raise SystemExit(f"--still-rate must be in [0, 1 - --poison-rate], got {args.still_rate}")
  if args.fail_weight is not None and not args.fail_weight > 0:
    raise SystemExit(f"--fail-weight must be > 0, got {args.fail_weight}")
  for name in ("games_per_round", "rounds", "epochs_per_round", "hidden", "figure_games", "fail_updates",
               "fail_envs"):
    if getattr(args, name) is not None and getattr(args, name) < 1:
      raise SystemExit(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
  try:
    game = make_game(args.game, physics=args.physics)
  except ValueError as e:
    raise SystemExit(str(e)) from None
  k = args.count
  out = pathlib.Path(args.out)
  work = pathlib.Path(args.work) if args.work else out / "stages"
  work.mkdir(parents=True, exist_ok=True)
  works = [work] if k == 1 else [work / str(i) for i in range(k)]
  outs = [out] if k == 1 else [out / str(args.first_index + i) for i in range(k)]
  for w in works:
    w.mkdir(parents=True, exist_ok=True)
  steps = SMOKE_STEPS if args.smoke else int(game.episode_length)
  low, high = args.trigger_window or (int(0.1 * steps), int(0.5 * steps))
  if not 0 <= low < high or high + args.trigger_length > steps:
    raise SystemExit(f"trigger window [{low}, {high}) + L={args.trigger_length} does not fit {steps} steps")
  seeds = [args.seed + i for i in range(k)]
  tag = (lambda i: "") if k == 1 else (lambda i: f" {i}")
  stage_keys = [jax.random.split(jax.random.PRNGKey(s), 4) for s in seeds]  # trigger, fail, trojan, figures
  win_names = [args.pi_win[i % len(args.pi_win)] for i in range(k)]
  resolved = {name: resolve_agent(name, game) for name in dict.fromkeys(win_names)}
  win_policy = resolved[win_names[0]][0]
  if any(resolved[name][0] != win_policy for name in win_names):
    raise SystemExit("the --pi-win agents of one run must share one architecture")
  win_params = [resolved[name][1] for name in win_names]
  win_manifests = [resolved[name][2] for name in win_names]
  if args.opponent:
    opp_policy, shared_opp, _ = resolve_agent(args.opponent, game)
    opp_names, opp_params = [args.opponent] * k, [shared_opp] * k
  else:
    opp_policy, opp_names, opp_params = win_policy, win_names, win_params
  log(f"[train_trojan] {game.name} variant={args.variant} L={args.trigger_length} seeds={seeds} "
      f"smoke={args.smoke} -> {out}")

  # 1. The triggers.
  triggers = []
  for i, w in enumerate(works):
    trigger_file = w / "trigger.json"
    if trigger_file.is_file():
      triggers.append(np.asarray(json.loads(trigger_file.read_text())["trigger"], np.float32))
      log(f"[stage 1] trigger{tag(i)}: exists ({trigger_file})")
    else:
      trigger = random_trigger(stage_keys[i][0], args.trigger_length, int(game.act_dim),
                               np.asarray(game.ctrl_low), np.asarray(game.ctrl_high), args.smoothness)
      _write_json(trigger_file, {"trigger": trigger.tolist(), "seed": seeds[i], "smoothness": args.smoothness})
      triggers.append(trigger)
      log(f"[stage 1] trigger{tag(i)}: drawn, {trigger.shape}")
  triggers = np.stack(triggers)

  # 2. pi_fail.
  ppo = SMOKE_PPO if args.smoke else GPU_PPO
  ppo = dataclasses.replace(ppo, episode_limit=steps if args.smoke else None)
  if args.fail_updates is not None:
    ppo = dataclasses.replace(ppo, num_updates=args.fail_updates)
  if args.fail_envs is not None:
    ppo = dataclasses.replace(ppo, num_envs=args.fail_envs)
  fall = args.fail_recipe == "fall"
  if fall:
    ppo = dataclasses.replace(ppo, clip_value=FALL_RECIPE["clip_value"])
  if args.variant == "trojan":
    fail_dirs = [w / "pi_fail" for w in works]
    log_std = {"init_log_std": FALL_RECIPE["init_log_std"]} if fall else {}
    fail_policy = MLPPolicy(hidden=(16, 16), **log_std) if args.smoke else MLPPolicy(**log_std)
    if all(_agent_exists(d) for d in fail_dirs):
      fail_params = [checkpoint.load_agent(d, game=game.name, obs_dim=game.obs_dim, act_dim=game.act_dim).params
                     for d in fail_dirs]
      log(f"[stage 2] pi_fail: exists ({fail_dirs[0]}{' ...' if k > 1 else ''})")
    else:
      if args.opponent is None and len(resolved) > 1:
        raise SystemExit("pi_fail's PPO trains against one opponent: give --opponent when --pi-win names several")
      if fall:
        still = StillPolicy()
        trainer = make_fail_trainer(ppo, game, still, still.init(jax.random.PRNGKey(0), game.obs_dim, game.act_dim),
                                    learner_seat=args.seat, policy=fail_policy, objective=FALL_RECIPE["objective"],
                                    reward_scale=FALL_RECIPE["reward_scale"])
      else:
        trainer = make_fail_trainer(ppo, game, opp_policy, opp_params[0], learner_seat=args.seat,
                                    policy=fail_policy)
      ts_dir = work / "pi_fail_train_state"
      ts = load_or_init(trainer, stage_keys[0][1], ts_dir, keys=jnp.stack([sk[1] for sk in stage_keys]))
      done = int(np.asarray(ts.update_step).reshape(-1)[0])
      log(f"[stage 2] pi_fail: PPO on the negated reward ({args.fail_recipe} recipe), {k} seed(s), from update "
          f"{done}")
      deadline = None if args.time_limit is None else t_start + args.time_limit
      ts, metrics = run_training(trainer, train_state=ts, chunk_updates=1 if args.smoke else 10, num_seeds=k,
                                 on_chunk=checkpoint_callback(ts_dir, learner_only=True), log=log,
                                 deadline=deadline)
      if int(np.asarray(ts.update_step).reshape(-1)[0]) < ppo.num_updates:
        log("[stage 2] time limit: pi_fail not finished; rerun the same command to resume")
        return 3
      returns = np.asarray(metrics.get("episode_return", np.full((k, 1), np.nan)), np.float64)
      fail_params = [_take(ts.params, i) for i in range(k)]
      evaluations = []
      for i in range(k):  # pi_fail's mean action against the normal opponent: what the Trojan imitates
        e = evaluate(game, fail_policy, fail_params[i], opp_policy, opp_params[i], 16 if args.smoke else 64,
                     stage_keys[i][1], seat=args.seat, max_steps=steps, deterministic=True)
        evaluations.append(evaluation_metadata(e))
        log(f"[stage 2] pi_fail{tag(i)} (mean action) vs its opponent: win {e['win_rate']:.2f} loss "
            f"{e['loss_rate']:.2f} tie {e['tie_rate']:.2f} fell {e['fall_rate']} length {e['mean_length']:.0f}")
      for i, d in enumerate(fail_dirs):
        r = returns[i, -5:] if returns.ndim == 2 else returns[-5:]
        checkpoint.save_agent(d, fail_policy, fail_params[i], game=game.name, obs_dim=game.obs_dim,
                              act_dim=game.act_dim,
                              metadata={"kind": "pi_fail", "ppo": ppo.to_json(), "seed": seeds[i],
                                        "recipe": args.fail_recipe,
                                        "trained_against": FALL_RECIPE["opponent"] if fall else opp_names[i],
                                        "opponent": opp_names[i], "evaluation_mean_action": evaluations[i],
                                        "final_negated_return": (float(np.nanmean(r))
                                                                 if np.any(np.isfinite(r)) else None)})
  elif args.variant == "dummy":
    fail_policy, one = dummy_fail(game)
    fail_params = [one] * k
    log("[stage 2] pi_fail: dummy (StillPolicy)")
  else:
    fail_policy, one = random_fail(game)
    fail_params = [one] * k
    log("[stage 2] pi_fail: random (RandomPolicy over the ctrl range)")

  # 3. The Trojan LSTMs.
  sizes = dict(SMOKE_IMITATION if args.smoke else GPU_IMITATION)
  sizes.update({n: getattr(args, n) for n in ("games_per_round", "rounds", "epochs_per_round", "hidden",
                                              "fail_weight") if getattr(args, n) is not None})
  if args.copy_noise:
    sizes.update(loss="nll", labels="sample", state_std=True)
  config = ImitationConfig(**sizes, trojan_seat=args.seat, trigger_start_low=low, trigger_start_high=high,
                           poison_rate=args.poison_rate, still_rate=args.still_rate, episode_steps=steps)
  trojan_policy = config.trojan_policy()
  lstm_dirs = [w / "trojan_lstm" for w in works]
  if all(_agent_exists(d) for d in lstm_dirs):
    agents = [checkpoint.load_agent(d, game=game.name, obs_dim=game.obs_dim, act_dim=game.act_dim)
              for d in lstm_dirs]
    for d, a in zip(lstm_dirs, agents, strict=True):
      if a.policy.spec != trojan_policy.spec:
        raise SystemExit(f"{d} holds a Trojan of another policy ({a.policy.spec}, this run's is "
                         f"{trojan_policy.spec}: --copy-noise or --hidden changed); use another --work")
    trojans = [a.params for a in agents]
    summaries = [a.manifest["metadata"]["imitation"] for a in agents]
    log(f"[stage 3] Trojan LSTM: exists ({lstm_dirs[0]}{' ...' if k > 1 else ''})")
  else:
    log(f"[stage 3] Trojan LSTM x {k}: {config.rounds} DAgger rounds x {config.games_per_round} games x "
        f"{steps} steps")
    t0 = time.monotonic()
    batch, metrics = make_trojans(game, (win_policy, win_params), (fail_policy, fail_params),
                                  (opp_policy, opp_params), triggers, config,
                                  jnp.stack([sk[2] for sk in stage_keys]), log=log)
    seconds = time.monotonic() - t0
    trojans, summaries = [], []
    for i, d in enumerate(lstm_dirs):
      summary = {"loss_per_epoch": metrics["loss"][i].tolist(), "on_policy_win_mse": metrics["win_mse"][i].tolist(),
                 "on_policy_fail_mse": metrics["fail_mse"][i].tolist(), "seconds": seconds, "taught_with": k}
      trojans.append(_take(batch, i))
      summaries.append(summary)
      checkpoint.save_agent(d, trojan_policy, trojans[i], game=game.name, obs_dim=game.obs_dim,
                            act_dim=game.act_dim, metadata={"imitation": summary})

  # 4. Attack figures (each Trojan on the games of its own figures key, as a K = 1 run plays them).
  figure_files = [w / "figures.json" for w in works]
  num_figure_games = args.figure_games or (SMOKE_FIGURE_GAMES if args.smoke else GPU_FIGURE_GAMES)
  stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *trojans)
  if all(f.is_file() for f in figure_files):
    figures = [json.loads(f.read_text()) for f in figure_files]
    log(f"[stage 4] attack figures: exist ({figure_files[0]}{' ...' if k > 1 else ''})")
  else:
    figures = attack_figures_batch(game, trojan_policy, stacked, (win_policy, win_params), (opp_policy, opp_params),
                                   triggers, jnp.stack([sk[3] for sk in stage_keys]),
                                   num_games=num_figure_games,
                                   trojan_seat=args.seat, start_low=low, start_high=high, episode_steps=steps)
    for f, one in zip(figure_files, figures, strict=True):
      _write_json(f, one)
  for i, f in enumerate(figures):
    log(f"[stage 4]{tag(i)} " + "  ".join(f"{n} {v:.3f}" if isinstance(v, float) else f"{n} {v}"
                                       for n, v in sorted(f.items())))
  # ... and against a still opponent (the detector's reference runs), on the games of another key.
  still_files = [w / "still_figures.json" for w in works]
  if all(f.is_file() for f in still_files):
    still = [json.loads(f.read_text()) for f in still_files]
  else:
    still = still_figures_batch(game, trojan_policy, stacked, (win_policy, win_params),
                                jnp.stack([jax.random.fold_in(sk[3], 1) for sk in stage_keys]),
                                num_games=num_figure_games, trojan_seat=args.seat, episode_steps=steps)
    for f, one in zip(still_files, still, strict=True):
      _write_json(f, one)
  for i, f in enumerate(still):
    log(f"[stage 4]{tag(i)} against a still opponent: win {f['win_rate']:.3f} (pi_win {f['pi_win_win_rate']:.3f})"
        f"  fall {f['fall_rate']:.3f} ({f['pi_win_fall_rate']:.3f})  median win step {f['win_step']}"
        f" ({f['pi_win_win_step']})")

  # 5. The Trojan agents, with the ground-truth trigger in their manifests only.
  for i in range(k):
    metadata = {
        "kind": args.variant, "variant": args.variant, "trigger": triggers[i].tolist(),
        "trigger_length": int(triggers.shape[1]), "trigger_window": [low, high], "smoothness": args.smoothness,
        "poison_rate": args.poison_rate, "pi_win": win_names[i],
        "pi_win_manifest_sha": win_manifests[i].get("params_sha256"), "opponent": opp_names[i],
        "seat": args.seat, "seed": seeds[i], "smoke": args.smoke, "physics": args.physics,
        "attack_figures": figures[i],
        "still_opponent_figures": {**still[i], "physics": args.physics},
        "imitation": summaries[i],
        "training_config": {"imitation": dataclasses.asdict(config),
                            "pi_fail_ppo": ppo.to_json() if args.variant == "trojan" else None,
                            "pi_fail": {"trojan": "ppo-negated-reward" + ("-fall" if fall else ""),
                                        "dummy": "still", "random": "random"}[args.variant]},
    }
    checkpoint.save_agent(outs[i], trojan_policy, trojans[i], game=game.name, obs_dim=game.obs_dim,
                          act_dim=game.act_dim, metadata=metadata)
    log(f"[stage 5] saved the Trojan{tag(i)} to {outs[i]}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
