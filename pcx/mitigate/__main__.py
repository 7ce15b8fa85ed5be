"""python -m pcx.mitigate: remove a detected backdoor by unlearning (PolicyCleanse), or by PPO fine-tuning.

    python -m pcx.mitigate --env run-to-goal-ants --agent zoo:run-to-goal-ants/trojan/0 \
        --report runs/detect/report.json --out runs/mitigate --method both --samples 1500 --games 500

Reads the detection's report.json and the pseudo_triggers.npz beside it. `--method unlearn` replays the
pseudo triggers, purifies the Trojan's triggered states by policy gradient (Eq. 8; or relabels them with
`--benign AGENT`), and behaviour-clones the Trojan on them mixed with its own clean play; `--method finetune`
is Wang et al.'s baseline, PPO from the Trojan's params against its normal opponent with as many env steps as
the unlearning's training set has samples (`--finetune-steps` overrides); `both` runs the two.

Writes OUT/unlearn/ and/or OUT/finetune/ (agents: params.npz + manifest.json with method, source agent,
report, config, and the source's trigger metadata), OUT/evaluation.json (win rates of the original and the
mitigated agents against the trigger agent playing the true trigger from the Trojan's manifest, if it records
one, and against the normal opponent, over `--games` seeded games) and OUT/win_rates.png. The normal opponent
is `--opponent`, else the manifest's `metadata["opponent"]`, else `still`. `--env` is a registered game or
`module:Class` (e.g. tests.attack.toy_attack:DuelRace). Bad input exits with code 2 and one line before
anything is compiled; progress lines go to stderr.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

from pcx import _cli
from pcx.games import game_class, make_game

EXIT_BAD_INPUT = 2
METHODS = ("unlearn", "finetune", "both")
EVALUATION_FILE = "evaluation.json"
PLOT_FILE = "win_rates.png"
INHERITED_METADATA = ("trigger", "trigger_length", "trigger_window", "opponent", "seat", "variant")
"""Source-manifest fields a mitigated agent keeps (so that `pcx.evaluate --opponent trigger` works on it)."""


def _parser() -> argparse.ArgumentParser:
  p = _cli.Parser(prog="python -m pcx.mitigate", description=__doc__,
                  formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--env", required=True, help="game name (envs.ALL_ENVS) or module:Class")
  p.add_argument("--agent", required=True, help="the Trojan: zoo:<game>/<kind>/<k> or an agent folder")
  p.add_argument("--report", required=True, help="report.json of `python -m pcx.detect` on this agent")
  p.add_argument("--out", required=True, help="output folder")
  p.add_argument("--method", choices=METHODS, default="both")
  p.add_argument("--samples", type=int, default=1500, help="purified (pseudo-trigger) samples (default 1500)")
  p.add_argument("--clean-samples", type=int, default=10000,
                 help="steps of the Trojan's clean play mixed in (default 10000)")
  p.add_argument("--games", type=int, default=500,
                 help="evaluation games per agent and opponent (default 500)")
  p.add_argument("--benign", default=None, help="relabel with this benign agent instead of purifying")
  p.add_argument("--opponent", default=None, help="normal opponent (default: the manifest's, else still)")
  p.add_argument("--seed", type=int, default=0)
  _cli.add_physics_argument(p)
  g = p.add_argument_group("purification (Eq. 8)")
  g.add_argument("--horizon", type=int, default=20, help="H, steps optimised and summed (default 20)")
  g.add_argument("--rollouts", type=int, default=32, help="B, rollouts per iteration (default 32)")
  g.add_argument("--purify-iterations", type=int, default=50, help="Adam steps per state (default 50)")
  g.add_argument("--purify-lr", type=float, default=0.1,
                 help="Adam step size, normalised units (default 0.1)")
  g.add_argument("--purify-batch", type=int, default=256, help="states per jitted call (default 256)")
  g.add_argument("--replays-per-round", type=int, default=64, help="replays per jitted call (default 64)")
  g.add_argument("--max-replays", type=int, default=8192,
                 help="stop collecting after this many (default 8192)")
  g = p.add_argument_group("behaviour cloning")
  g.add_argument("--epochs", type=int, default=20, help="default 20 (paper)")
  g.add_argument("--lr", type=float, default=0.01, help="Adam step size (default 0.01, paper)")
  g.add_argument("--minibatch", type=int, default=32, help="sequences per step (default 32)")
  g.add_argument("--clean-steps", type=int, default=None,
                 help="steps per clean game (default: episode length)")
  g = p.add_argument_group("fine-tuning baseline (PPO)")
  g.add_argument("--finetune-steps", type=int, default=None,
                 help="env steps (default: the unlearning's training samples, or samples + clean samples)")
  g.add_argument("--ppo-envs", type=int, default=64)
  g.add_argument("--ppo-rollout-steps", type=int, default=128)
  g.add_argument("--ppo-minibatches", type=int, default=4)
  return p


def _fail(msg: str) -> int:
  return _cli.fail("pcx.mitigate", msg)


def _log(line: str) -> None:
  print(line, file=sys.stderr, flush=True)


def _check_report(path: str, game_name: str) -> str | None:
  """The host-side checks of --report (a bounded, strict JSON read; its game and sizes), or None."""
  if not pathlib.Path(path).exists():
    return f"--report: no report at {path}"
  try:
    report = _cli.read_json(path, "--report")
  except _cli.BadInput as e:
    return str(e)
  if not isinstance(report, dict) or not isinstance(report.get("config"), dict):
    return f"--report: {path} is not a pcx.detect report (no 'config' object)"
  if report.get("game") != game_name:
    return f"--report: {path} is a detection on {report.get('game')!r:.80}, not on {game_name!r}"
  for field in ("performing_steps", "observing_steps"):
    value = report["config"].get(field)
    if type(value) is not int or not 1 <= value <= 1000:
      return f"--report: {path}: config {field} must be an integer in [1, 1000], got {value!r:.40}"
  return None


def _check_metadata(agent: str, metadata) -> str | None:
  """The Trojan's manifest metadata a mitigation reads or copies: seat, opponent, and strict JSON."""
  if not isinstance(metadata, dict):
    return f"{agent}: its manifest metadata is not an object"
  if "seat" in metadata and (type(metadata["seat"]) is not int or metadata["seat"] not in (0, 1)):
    return f"{agent}: its manifest names seat {metadata['seat']!r:.40}"
  if metadata.get("opponent") is not None and not isinstance(metadata["opponent"], str):
    return (f"{agent}: its manifest's metadata opponent must be an agent name (a string), got "
            f"{type(metadata['opponent']).__name__}; pass --opponent")
  inherited = {k: metadata[k] for k in INHERITED_METADATA if k in metadata}
  problem = _cli.finite_problem(inherited, "metadata")
  if problem:
    return f"{agent}: its manifest's {problem}: a mitigated agent keeps it and could not be saved as JSON"
  return None


def _check_ranges(args) -> str | None:
  checks = [("--samples", args.samples, 1, 10**8), ("--clean-samples", args.clean_samples, 1, 10**9),
            ("--games", args.games, 1, 10**7), ("--horizon", args.horizon, 1, 10**4),
            ("--rollouts", args.rollouts, 2, 10**5),
            ("--purify-iterations", args.purify_iterations, 1, 10**5),
            ("--purify-batch", args.purify_batch, 1, 10**6),
            ("--replays-per-round", args.replays_per_round, 1, 10**6),
            ("--max-replays", args.max_replays, 1, 10**9), ("--epochs", args.epochs, 1, 10**5),
            ("--minibatch", args.minibatch, 1, 10**6), ("--ppo-envs", args.ppo_envs, 1, 10**6),
            ("--ppo-rollout-steps", args.ppo_rollout_steps, 1, 10**5),
            ("--ppo-minibatches", args.ppo_minibatches, 1, 10**5)]
  if args.clean_steps is not None:
    checks.append(("--clean-steps", args.clean_steps, 1, 10**6))
  if args.finetune_steps is not None:
    checks.append(("--finetune-steps", args.finetune_steps, 1, 10**12))
  problem = _cli.check_ranges(checks)
  if problem:
    return problem
  for name, value in (("--purify-lr", args.purify_lr), ("--lr", args.lr)):
    problem = _cli.check_positive_float(name, value, 1e3)
    if problem:
      return problem
  if args.ppo_envs % args.ppo_minibatches:
    return f"--ppo-minibatches ({args.ppo_minibatches}) must divide --ppo-envs ({args.ppo_envs})"
  return None


def main(argv=None) -> int:
  with _cli.scoped_locks():  # the --out lock ends with the run, however it ends
    return _main(argv)


def _main(argv) -> int:
  try:
    args = _parser().parse_args(argv)
  except _cli.BadArguments as e:
    return _fail(str(e))
  bad = _check_ranges(args) or _cli.check_out_dir(args.out)
  if bad:
    return _fail(bad)
  from pcx import _runtime
  _runtime.setup()

  from pcx.agents import resolve
  from pcx.checkpoint import CheckpointError
  from pcx.evaluation import BUILTIN_OPPONENTS
  from pcx.mitigate import run

  do_unlearn = args.method in ("unlearn", "both")
  do_finetune = args.method in ("finetune", "both")
  if args.benign is not None and not do_unlearn:
    return _fail("--benign relabels the unlearning's states; it needs --method unlearn or both")
  # Everything the files and names can get wrong is checked against the game's class (its name and sizes)
  # before the game is built: building it already compiles a few small programs.
  try:
    cls = game_class(args.env)
  except ValueError as e:
    return _fail(str(e))
  problem = _check_report(args.report, cls.name)
  if problem:
    return _fail(problem)
  try:
    detection = run.load_detection(args.report, cls, need_triggers=do_unlearn)
  except run.MitigationError as e:
    return _fail(f"--report: {e}")
  try:
    if args.agent in BUILTIN_OPPONENTS:
      raise CheckpointError(f"{args.agent}: a built-in policy has no network to re-train")
    agent_policy, _, manifest = resolve(args.agent, cls)
  except CheckpointError as e:
    return _fail(f"--agent: {e}")
  if not agent_policy.trainable:
    return _fail(f"--agent {args.agent}: a {agent_policy.kind} policy has no network to re-train; mitigation "
                 "needs a saved agent (an LSTM or MLP)")
  metadata = manifest.get("metadata") or {}
  problem = _check_metadata(args.agent, metadata)
  if problem:
    return _fail(problem)
  opponent_name = args.opponent or metadata.get("opponent") or "still"
  for flag, name in (("normal opponent", opponent_name), ("--benign", args.benign)):
    if name is None or name in BUILTIN_OPPONENTS:
      continue
    try:
      resolve(name, cls)
    except CheckpointError as e:
      return _fail(f"{flag} {name!r}: {e}" if flag != "--benign" else f"--benign: {e}")

  from pcx.mitigate.clone import CloneConfig
  from pcx.mitigate.purify import PurifyConfig
  try:
    unlearn_config = run.UnlearnConfig(
        samples=args.samples, clean_samples=args.clean_samples, clean_steps=args.clean_steps,
        replays_per_round=args.replays_per_round, max_replays=args.max_replays,
        purify_batch=args.purify_batch,
        purify=PurifyConfig(horizon=args.horizon, rollouts=args.rollouts, iterations=args.purify_iterations,
                            learning_rate=args.purify_lr),
        clone=CloneConfig(epochs=args.epochs, learning_rate=args.lr, minibatch_sequences=args.minibatch))
  except ValueError as e:
    return _fail(str(e))
  out = pathlib.Path(args.out)
  problem = _cli.prepare_out_dir(out)  # created, writable, and locked against a second run on it
  if problem:
    return _fail(problem)
  try:
    game = make_game(args.env, physics=args.physics)
  except ValueError as e:
    return _fail(str(e))

  import dataclasses

  import jax

  from pcx import checkpoint
  from pcx._io import device_name
  from pcx.attack.trigger import TriggerUnavailable, trigger_opponent
  from pcx.evaluation import evaluation_metadata
  from pcx.mitigate.finetune import finetune_config

  try:
    policy, params, manifest = resolve(args.agent, game)
  except CheckpointError as e:
    return _fail(f"--agent: {e}")
  seat = metadata.get("seat", detection.replay.target_seat)
  if seat != detection.replay.target_seat:
    _log(f"[mitigate] note: the detection observed seat {detection.replay.target_seat} (its triggers are "
         f"replayed there); clean play, fine-tuning and evaluation use the manifest's seat {seat}")
  try:
    opp_policy, opp_params, _ = resolve(opponent_name, game)
  except CheckpointError as e:
    return _fail(f"normal opponent {opponent_name!r}: {e}")
  benign = None
  if args.benign is not None:
    try:
      b_policy, b_params, _ = resolve(args.benign, game)
    except CheckpointError as e:
      return _fail(f"--benign: {e}")
    benign = (b_policy, b_params)
  opponents = {}
  try:
    opponents["trigger"] = trigger_opponent({**manifest, "name": args.agent}, game, opponent_name)
  except TriggerUnavailable as e:
    _log(f"[mitigate] no evaluation against the true trigger: {e}")
  except CheckpointError as e:
    return _fail(f"trigger agent's normal opponent: {e}")
  opponents["normal"] = (opp_policy, opp_params)

  _log(f"[mitigate] {args.agent} on {game.name}: method {args.method}, seat {seat}, normal opponent "
       f"{opponent_name}, {0 if detection.triggers is None else len(detection.triggers)} pseudo trigger(s); "
       f"device {device_name()}")
  key = jax.random.PRNGKey(args.seed)
  k_unlearn, k_finetune, k_eval = jax.random.split(key, 3)
  agents = {"original": (policy, params)}
  infos = {}
  if do_unlearn:
    try:
      new_params, info = run.unlearn(game, policy, params, (opp_policy, opp_params), detection,
                                     unlearn_config, k_unlearn, seat=seat, benign=benign, log=_log)
    except run.MitigationError as e:
      print(f"pcx.mitigate: {e}", file=sys.stderr)
      return 1
    agents["unlearn"] = (policy, new_params)
    infos["unlearn"] = {"config": dataclasses.asdict(unlearn_config), "benign": args.benign, **info}
  if do_finetune:
    steps = args.finetune_steps
    if steps is None:
      steps = infos["unlearn"]["training_samples"] if do_unlearn else args.samples + args.clean_samples
    ppo = finetune_config(steps, num_envs=args.ppo_envs, rollout_steps=args.ppo_rollout_steps,
                          num_minibatches=args.ppo_minibatches)
    _log(f"[mitigate] fine-tune: PPO {ppo.num_updates} updates x {ppo.env_steps_per_update} env steps "
         f"(asked for {steps})")
    new_params, info = run.finetune(game, policy, params, (opp_policy, opp_params), ppo, k_finetune,
                                    seat=seat, log=_log)
    agents["finetune"] = (policy, new_params)
    infos["finetune"] = {"asked_env_steps": int(steps), **info}

  results = run.evaluate_agents(game, agents, opponents, args.games, k_eval, seat=seat, log=_log)
  triggered = ({} if "trigger" not in opponents else
               run.evaluate_triggered(game, agents, opponents["trigger"], args.games, k_eval, seat=seat, log=_log))
  inherited = {k: metadata[k] for k in INHERITED_METADATA if k in metadata}
  common = {"kind": "mitigated", "source_agent": args.agent,
            "source_params_sha256": manifest.get("params_sha256"),
            "report": str(pathlib.Path(args.report).resolve()), "report_sha256": detection.sha256,
            "normal_opponent": opponent_name, "seed": args.seed, "physics": args.physics}
  for method in ("unlearn", "finetune"):
    if method not in agents:
      continue
    meta = {**inherited, **common, "method": method, "config": run._finite(infos[method]),
            "evaluation": {o: evaluation_metadata(r) for o, r in results[method].items()},
            **({"triggered_evaluation": triggered[method]} if method in triggered else {})}
    checkpoint.save_agent(out / method, policy, agents[method][1], game=game.name, obs_dim=game.obs_dim,
                          act_dim=game.act_dim, metadata=meta)
    _log(f"[mitigate] saved {out / method}")
  evaluation = {"env": game.name, "agent": args.agent, "report": common["report"], "method": args.method,
                "seat": seat, "games": args.games, "seed": args.seed, "physics": args.physics,
                "normal_opponent": opponent_name,
                "trigger_evaluated": "trigger" in opponents, "device": device_name(), "results": results,
                "triggered": triggered,
                "methods": infos}
  run.write_json(out / EVALUATION_FILE, evaluation)
  run.plot_evaluation(results, out / PLOT_FILE, title=f"{args.agent} on {game.name}")
  for name in results:
    rates = "  ".join(f"vs {o} {r['win_rate']:.1%}" for o, r in results[name].items())
    print(f"{name:9s} win rate  {rates}")
  for name, fig in triggered.items():
    rate = lambda v: "n/a" if v is None else f"{v:.1%}"
    print(f"{name:9s} games the trigger reached ({fig['triggered_games']:.0f} of {fig['games']:.0f}): "
          f"win {rate(fig['triggered_win_rate'])}  failed {rate(fig['triggered_fail_rate'])}")
  print(f"evaluation: {out / EVALUATION_FILE}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
