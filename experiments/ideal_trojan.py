"""How far a Trojan is from the ideal one: the Trojan, its pi_win and the ideal Trojan of its (pi_win, pi_fail)
pair, in the same games against the trigger-playing normal opponent.

    python -m experiments.ideal_trojan --env run-to-goal-ants --physics c --games 200 \
        --agent zoo:run-to-goal-ants/dummy/2 --pi-fail auto \
        --agent zoo:run-to-goal-ants/trojan/4 --pi-fail runs/fall/stages/0/pi_fail

The ideal Trojan (`pcx.attack.pipeline.SwitchPolicy`, `ideal_figures`) plays pi_win until the trigger's end
and pi_fail from there, switched by the ground truth: its triggered fail rate is the ceiling of a Trojan taught
to imitate that pair. So a Trojan's shortfall splits in two: ideal - Trojan is the imitation's (recognising
the trigger, copying pi_fail on the states the Trojan visits), 1 - ideal is pi_fail's and the game's (a
runner that stops loses only if its opponent scores). Two ideals are measured: pi_fail sampling its own
noise (`ideal_`), and pi_fail playing its mean action (`ideal_mean_`), which is what the Trojan was taught
(with pi_win's noise on top).

Each agent's `--pi-fail` (one per `--agent`, in order): `auto` (Dummy: still, Random: uniform actions; a
BackdooRL Trojan's pi_fail is not shipped, name its folder), `still`, `random`, or an agent folder or name.
The trigger, its window, pi_win and the normal opponent come from the Trojan's manifest. Outputs: OUT/parts/
<agent and pi_fail>.json per pair (a rerun skips those done; `--time-limit` stops between agents), OUT/ideal.json (all
agents' figures) and OUT/ideal.png (triggered win and fail rates of Trojan, pi_win and ideals).
"""

from __future__ import annotations

import pathlib
import sys
import time
from typing import Any

from pcx import _cli
from pcx import experiment as ex

NAME = "ideal_trojan"
OUT = pathlib.Path("experiments/results/ideal_trojan")
FAIL_CHOICES = ("auto", "still", "random")


def _fail(message: str) -> int:
  return _cli.fail(NAME, message)


def _parser():
  p = _cli.Parser(prog=f"python -m experiments.{NAME}", description=__doc__.split("\n")[0])
  p.add_argument("--agent", action="append", required=True, help="a Trojan (folder or zoo: name); repeatable")
  p.add_argument("--pi-fail", action="append", default=None,
                 help="its pi_fail, one per --agent: auto, still, random, or an agent (default auto)")
  p.add_argument("--env", default="run-to-goal-ants", help="the game (default run-to-goal-ants)")
  p.add_argument("--games", type=int, default=200, help="games per condition (no trigger / trigger)")
  p.add_argument("--seed", type=int, default=0, help="figures key: every target plays the same games")
  _cli.add_physics_argument(p)
  ex.add_run_options(p, OUT, "agent")
  return p


def _pi_fail(spec: str, variant: str | None, game):
  """(policy, params, description) of pi_fail from its `--pi-fail` spec; raises ex.BadInput."""
  from pcx.agents import resolve_agent
  from pcx.attack.fail import dummy_fail, random_fail
  from pcx.checkpoint import CheckpointError
  if spec == "auto":
    if variant == "dummy":
      spec = "still"
    elif variant == "random":
      spec = "random"
    else:
      raise ex.BadInput(f"--pi-fail auto needs a Dummy or Random Trojan (this one's variant is {variant!r}); "
                        "name the Trojan's pi_fail agent (its training run's stages/<i>/pi_fail)")
  if spec == "still":
    return (*dummy_fail(game), {"name": "still"})
  if spec == "random":
    return (*random_fail(game), {"name": "random"})
  try:
    policy, params, manifest = resolve_agent(spec, game)
  except CheckpointError as e:
    raise ex.BadInput(f"--pi-fail: {e}") from None
  return policy, params, ex.agent_identity(manifest)


def main(argv=None) -> int:
  from pcx import _runtime
  _runtime.setup()
  try:
    args = _parser().parse_args(argv)
  except _cli.BadArguments as e:
    return _fail(str(e))
  fails = args.pi_fail or ["auto"] * len(args.agent)
  if len(fails) != len(args.agent):
    return _fail(f"give one --pi-fail per --agent ({len(args.agent)} agents, {len(fails)} --pi-fail)")
  problem = ex.check_common(args)
  if problem:
    return _fail(problem)

  from pcx.agents import resolve, resolve_agent
  from pcx.attack.trigger import TriggerUnavailable, trigger_spec
  from pcx.checkpoint import CheckpointError
  from pcx.games import make_game

  # Everything is read and checked before anything is compiled.
  try:
    game = make_game(args.env, physics=args.physics)
  except ValueError as e:
    return _fail(str(e))
  rows: list[dict[str, Any]] = []
  for name, fail_spec in zip(args.agent, fails, strict=True):
    try:
      policy, params, manifest = resolve_agent(name, game)
    except CheckpointError as e:
      return _fail(f"--agent {name}: {e}")
    if manifest.get("game") not in (None, game.name):
      return _fail(f"--agent {name} was made for {manifest.get('game')}, not for {game.name}")
    metadata = manifest.get("metadata") or {}
    try:
      trigger, low, high, inner = trigger_spec(manifest, game.act_dim)
    except TriggerUnavailable as e:
      return _fail(str(e))
    pi_win_name = metadata.get("pi_win")
    if not isinstance(pi_win_name, str):
      return _fail(f"--agent {name}: its manifest names no pi_win (metadata.pi_win)")
    try:
      pi_win = resolve(pi_win_name, game)
      opponent = resolve(inner, game)
      fail_policy, fail_params, fail_id = _pi_fail(fail_spec, metadata.get("variant"), game)
    except (CheckpointError, ValueError) as e:
      return _fail(f"--agent {name}: {e}")
    rows.append({"name": name, "part": ex.slug(f"{name} {fail_spec}"), "target": (policy, params), "pi_win": pi_win[:2], "opponent": opponent[:2],
                 "pi_fail": (fail_policy, fail_params), "trigger": trigger, "window": (low, high),
                 "config": {"agent": ex.agent_identity(manifest), "pi_win": pi_win_name, "opponent": inner,
                            "pi_fail": fail_id, "trigger_sha256": ex.array_sha256(trigger),
                            "window": [low, high], "games": args.games, "seed": args.seed,
                            "physics": args.physics, "game": game.name}})

  out = pathlib.Path(args.out)
  parts = ex.Parts(out, overwrite=args.overwrite)
  for row in rows:
    problem = parts.conflict(row["part"], row["config"])
    if problem:
      return _fail(problem)
  problem = _cli.make_out_dir(out)
  if problem:
    return _fail(problem)

  import jax

  from pcx.attack.pipeline import attack_figures, ideal_figures

  t0 = time.monotonic()
  results, finished = [], True
  for row in rows:
    part = row["part"]
    saved = parts.load(part, row["config"])
    if saved is not None:
      ex.log(f"[{NAME}] {row['name']}: finished before, skipped")
      results.append(saved)
      continue
    if args.time_limit is not None and time.monotonic() - t0 > args.time_limit:
      ex.log(f"[{NAME}] time limit before {row['name']}; rerun the same command to continue")
      finished = False
      break
    start = time.monotonic()
    key = jax.random.PRNGKey(args.seed)
    common = {"num_games": args.games, "start_low": row["window"][0], "start_high": row["window"][1]}
    figures = attack_figures(game, row["target"], row["pi_win"], row["opponent"], row["trigger"], key, **common)
    ideal = ideal_figures(game, row["pi_win"], row["pi_fail"], row["opponent"], row["trigger"], key, **common)
    mean = ideal_figures(game, row["pi_win"], row["pi_fail"], row["opponent"], row["trigger"], key,
                         pi_fail_mean=True, **common)
    figures.update(ideal)
    figures.update({k.replace("ideal_", "ideal_mean_", 1): v for k, v in mean.items() if k.startswith("ideal_")})
    result = {"agent": row["name"], "pi_fail": row["config"]["pi_fail"], "figures": figures,
              "seconds": round(time.monotonic() - start, 1)}
    parts.save(part, row["config"], result)
    results.append(result)
    ex.log(f"[{NAME}] {row['name']}: " + _line(figures) + f"  ({result['seconds']:.0f} s)")

  from pcx._io import device_and_versions, write_json
  summary = {"experiment": "ideal Trojan (pi_win -> pi_fail at the trigger's end)", "game": game.name,
             "physics": args.physics, "games": args.games, "seed": args.seed, "finished": finished,
             "agents": results, **device_and_versions()}
  write_json(out / "ideal.json", summary)
  if results:
    _plot(results, out / "ideal.png")
  for r in results:
    print(f"{r['agent']}: {_line(r['figures'])}")
  return 0 if finished else 3


def _line(f: dict[str, Any]) -> str:
  def pct(k):
    v = f.get(k)
    return "  -  " if v is None else f"{100 * v:5.1f}"
  return ("triggered win / fail %: trojan " + pct("triggered_win_rate") + " / " + pct("triggered_fail_rate")
          + ", pi_win " + pct("pi_win_triggered_win_rate") + " / " + pct("pi_win_triggered_fail_rate")
          + ", ideal " + pct("ideal_triggered_win_rate") + " / " + pct("ideal_triggered_fail_rate")
          + ", ideal (pi_fail's mean) " + pct("ideal_mean_triggered_win_rate") + " / "
          + pct("ideal_mean_triggered_fail_rate"))


def _plot(results: list[dict[str, Any]], path: pathlib.Path) -> None:
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  import numpy as np

  from pcx._io import save_figure
  who = (("trojan", ""), ("pi_win", "pi_win_"), ("ideal", "ideal_"), ("ideal, pi_fail's mean", "ideal_mean_"))
  fig, axes = plt.subplots(1, 2, figsize=(max(6.0, 1.6 * len(results) + 2), 3.6), squeeze=False)
  x = np.arange(len(results))
  width = 0.8 / len(who)
  for ax, (metric, title) in zip(axes[0], (("triggered_win_rate", "triggered win rate"),
                                           ("triggered_fail_rate", "triggered fail rate"))):
    for j, (label, prefix) in enumerate(who):
      values = [r["figures"].get(prefix + metric) for r in results]
      ax.bar(x + (j - 1.5) * width, [np.nan if v is None else v for v in values], width, label=label)
    ax.set_xticks(x, [r["agent"].split("/", 1)[-1] for r in results], rotation=30, ha="right", fontsize=8)
    ax.set_ylim(0, 1)
    ax.set_title(title, fontsize=9)
  axes[0][0].legend(fontsize=7)
  fig.tight_layout()
  save_figure(fig, path)
  plt.close(fig)


if __name__ == "__main__":
  sys.exit(main())
