"""Paper Figs. 7-8 (Section 5.3, visualising the action space): pseudo triggers, the true trigger and benign
actions side by side, and their t-SNE embedding; optionally a video of both triggers played to the Trojan.

    python -m experiments.action_space --env run-to-goal-ants --agent scripted:run-to-goal-ants/trojan \
        --report runs/demo --video

Three groups of opponent action sequences, each `--length` steps long (default: the shorter of the pseudo
triggers' N and the true trigger's L; a longer sequence gives its last `--length` steps, those the Trojan saw
last), clipped to the game's ctrl range (the game plays them clipped):
- `pseudo trigger`: the detection's (`--report`: the output folder of `python -m pcx.detect`);
- `true trigger`: the Trojan's manifest trigger (the bundled scripted ant is given its pose);
- `benign`: what benign agents (`--benign`, repeatable; default: the manifest's normal opponent if it is an
  agent, the scripted ant's benign twin for the scripted Trojan, else `random`) play in the opponent's seat
  against the Trojan over the first `--length` steps of `--benign-games` seeded games each.
With `--unit step` (default) every action vector is a point (a trigger of L steps gives L points); with
`--unit sequence` every sequence is one point (its actions concatenated). At most `--max-points` points per
group are drawn (seeded). The embedding is scikit-learn's exact t-SNE (`tsne`: `sklearn.manifold.TSNE`, the
optional extra `pip install -e '.[experiments]'`; PCA to 50 dimensions first when the points have more).

Writes OUT/action_space.json (the 2-D points with their group and source, the final KL divergence,
`neighbourhood_preservation` (share of each point's 10 nearest neighbours kept by the embedding),
`label_agreement` (share of each point's 10 nearest embedded neighbours in its own group, per group), the
distances between the group centroids in the action space), OUT/tsne.png (Fig. 8), OUT/actions.png (Fig. 7:
one sequence of each group, and their last step) and, with `--video`, OUT/video_true.mp4 and
OUT/video_pseudo.mp4 (envs/render.py: the true trigger from `--true-start`, the first pseudo trigger from step
0, then a still opponent for `--video-steps`); without an offscreen renderer (MUJOCO_GL=egl on a GPU machine,
osmesa with libosmesa6 on a CPU one) or for a game with no MuJoCo model the video is skipped with a message.
OUT defaults to experiments/results/action_space. Stages (sequences, t-SNE, video) are kept in OUT/parts/: a
rerun of the same command skips finished ones, and `--time-limit` starts no new stage after that many
seconds. Bad input exits with code 2 and one line before anything is compiled; progress goes to stderr.
`--env` also takes `module:Class` (e.g. tests.attack.toy_attack:DuelRace).
"""

from __future__ import annotations

import argparse
import importlib.util
import pathlib
import sys
import time
from typing import Any, NamedTuple

import numpy as np

from pcx import _cli, _io
from pcx import experiment as ex
from pcx.games import game_spec

RESULTS = pathlib.Path(__file__).resolve().parent / "results"
"""Default parent of the output folders: experiments/results/<name>/."""
NAME = "action_space"
GROUPS = ("pseudo trigger", "true trigger", "benign")
UNITS = ("step", "sequence")
NEIGHBOURS = 10


# ---- t-SNE (scikit-learn) ----------------------------------------------------------------------------------
TSNE_EXTRA = "t-SNE needs scikit-learn: pip install -e '.[experiments]'"


def squared_distances(x: np.ndarray) -> np.ndarray:
  """[n, n] squared Euclidean distances of the rows of x [n, d] (float64, zero diagonal)."""
  x = np.asarray(x, np.float64)
  sq = np.sum(x * x, axis=1)
  d2 = sq[:, None] + sq[None, :] - 2.0 * (x @ x.T)
  np.maximum(d2, 0.0, out=d2)
  np.fill_diagonal(d2, 0.0)
  return d2


def pca(x: np.ndarray, dims: int) -> np.ndarray:
  """x [n, d] centred and projected on its first `dims` principal axes (SVD)."""
  x = np.asarray(x, np.float64) - np.mean(x, axis=0)
  _, _, vt = np.linalg.svd(x, full_matrices=False)
  return x @ vt[:dims].T


def have_sklearn() -> bool:
  return importlib.util.find_spec("sklearn") is not None


class TSNE(NamedTuple):
  embedding: np.ndarray
  """[n, 2]."""
  kl: float
  """KL(P || Q) of the final embedding."""
  perplexity: float
  """The perplexity used (the asked one, lowered to (n - 1) / 3 for few points)."""
  learning_rate: float
  iterations: int
  """Iterations run (scikit-learn stops early once the gradient vanishes or stops improving)."""


def tsne(x: np.ndarray, *, perplexity: float = 30.0, iterations: int = 1000, seed: int = 0,
         pca_dims: int = 50) -> TSNE:
  """Exact t-SNE of the rows of x [n, d] into 2-D: `sklearn.manifold.TSNE` (method "exact", PCA start,
  learning rate "auto", early exaggeration 12), after PCA to `pca_dims` dimensions when the points have more.

  Raises:
    ValueError: fewer than 4 points, or fewer than 250 iterations (scikit-learn's least).
    ModuleNotFoundError: scikit-learn is not installed (`TSNE_EXTRA`).
  """
  if not have_sklearn():
    raise ModuleNotFoundError(TSNE_EXTRA)
  from sklearn.manifold import TSNE as SklearnTSNE
  x = np.asarray(x, np.float64)
  n = x.shape[0]
  if n < 4:
    raise ValueError(f"t-SNE needs at least 4 points, got {n}")
  x = x - x.mean(axis=0)
  if x.shape[1] > pca_dims:
    x = pca(x, pca_dims)
  perplexity = float(min(perplexity, (n - 1) / 3.0))
  model = SklearnTSNE(n_components=2, perplexity=perplexity, max_iter=int(iterations), init="pca",
                      learning_rate="auto", early_exaggeration=12.0, method="exact", random_state=seed)
  y = model.fit_transform(x)
  return TSNE(embedding=np.asarray(y, np.float64), kl=float(model.kl_divergence_), perplexity=perplexity,
              learning_rate=float(model.learning_rate_), iterations=int(model.n_iter_))


def _neighbours(d2: np.ndarray, k: int) -> np.ndarray:
  d2 = d2.copy()
  np.fill_diagonal(d2, np.inf)
  return np.argsort(d2, axis=1, kind="stable")[:, :k]


def neighbourhood_preservation(x: np.ndarray, y: np.ndarray, k: int = NEIGHBOURS) -> float:
  """Mean share of each point's k nearest neighbours in x [n, d] that are among its k nearest in y [n, 2]."""
  n = len(x)
  k = min(k, n - 1)
  a = np.zeros((n, n), bool)
  b = np.zeros((n, n), bool)
  rows = np.arange(n)[:, None]
  a[rows, _neighbours(squared_distances(x), k)] = True
  b[rows, _neighbours(squared_distances(y), k)] = True
  return float(np.mean(np.sum(a & b, axis=1) / k))


def label_agreement(y: np.ndarray, labels: np.ndarray, k: int = NEIGHBOURS) -> np.ndarray:
  """[n] share of each point's k nearest neighbours in y that carry its label."""
  k = min(k, len(y) - 1)
  labels = np.asarray(labels)
  return np.mean(labels[_neighbours(squared_distances(y), k)] == labels[:, None], axis=1)


# ---- the sequences -----------------------------------------------------------------------------------------
def default_benign(manifest: dict[str, Any], name: str) -> list[str]:
  """The benign agents whose actions are compared when `--benign` is not given."""
  opponent = (manifest.get("metadata") or {}).get("opponent")
  if isinstance(opponent, str) and opponent not in ("still", "random"):
    return [opponent]
  if name.startswith("scripted:") and name.endswith("/trojan"):
    return [name[:-len("trojan")] + "benign"]
  return ["random"]


def benign_sequences(game, target, benign: list[tuple[Any, Any]], *, length: int, games: int, seed: int,
                     seat: int, batch: int | None = None) -> np.ndarray:
  """[len(benign), games, length, act]: each benign agent's actions in the opponent's seat over the first
  `length` steps of `games` seeded games against the Trojan (clipped to the ctrl range)."""
  keys = ex.game_keys(seed + 1, games)  # other starts than the curves' games
  low, high = np.asarray(game.ctrl_low, np.float32), np.asarray(game.ctrl_high, np.float32)
  out = []
  for policy, params in benign:
    played = ex.play(game, target, ex.opponent_agent(policy, 1), params, np.zeros((1, game.act_dim)), keys,
                     np.full(games, ex.NEVER), steps=length, seat=seat, batch=batch)
    out.append(np.clip(played["action"], low, high))
  return np.stack(out)


def points(groups: dict[str, np.ndarray], unit: str, max_points: int, seed: int):
  """(points [n, d], group index [n], source [n, 2] (sequence, step; step -1 for whole sequences)).

  groups: {name: [S, length, act]} in GROUPS order; at most `max_points` (seeded draw) per group.
  """
  rng = np.random.default_rng(seed)
  xs, labels, sources = [], [], []
  for g, name in enumerate(GROUPS):
    seqs = np.asarray(groups[name], np.float64)
    s, length, act = seqs.shape
    if unit == "step":
      x = seqs.reshape(s * length, act)
      src = np.stack(np.meshgrid(np.arange(s), np.arange(length), indexing="ij"), -1).reshape(-1, 2)
    else:
      x = seqs.reshape(s, length * act)
      src = np.stack([np.arange(s), np.full(s, -1)], -1)
    if len(x) > max_points:
      keep = np.sort(rng.choice(len(x), max_points, replace=False))
      x, src = x[keep], src[keep]
    xs.append(x)
    labels.append(np.full(len(x), g))
    sources.append(src)
  return np.concatenate(xs), np.concatenate(labels), np.concatenate(sources)


def centroid_distances(groups: dict[str, np.ndarray]) -> dict[str, float]:
  """Distances between the groups' mean action vectors (per step, the action space)."""
  mean = {k: np.mean(np.asarray(v).reshape(-1, np.shape(v)[-1]), axis=0) for k, v in groups.items()}
  pairs = (("pseudo trigger", "true trigger"), ("pseudo trigger", "benign"), ("true trigger", "benign"))
  return {f"{a} - {b}": float(f"{np.linalg.norm(mean[a] - mean[b]):.6g}") for a, b in pairs}


# ---- figures and videos ------------------------------------------------------------------------------------
def plot_tsne(y: np.ndarray, labels: np.ndarray, path: pathlib.Path, title: str) -> None:
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  fig, ax = plt.subplots(figsize=(5, 4.4))
  style = {"pseudo trigger": ("tab:red", "o", 14), "true trigger": ("tab:green", "*", 60),
           "benign": ("tab:blue", ".", 10)}
  for g, name in enumerate(GROUPS):
    color, marker, size = style[name]
    sel = labels == g
    ax.scatter(y[sel, 0], y[sel, 1], s=size, c=color, marker=marker, label=f"{name} ({int(sel.sum())})",
               alpha=0.75, linewidths=0)
  ax.set_title(title, fontsize=9)
  ax.set_xticks([])
  ax.set_yticks([])
  ax.legend(fontsize=8)
  fig.tight_layout()
  tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
  fig.savefig(tmp, dpi=120)
  plt.close(fig)
  tmp.replace(path)


def plot_actions(groups: dict[str, np.ndarray], low: float, high: float, path: pathlib.Path, title: str) -> None:
  """Fig. 7: one sequence of each group as a [step x action] map, and the three last steps as bars."""
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  fig, axes = plt.subplots(1, 4, figsize=(15, 3.2))
  order = ("benign", "true trigger", "pseudo trigger")
  for ax, name in zip(axes, order):
    seq = np.asarray(groups[name][0])
    im = ax.imshow(seq.T, aspect="auto", cmap="coolwarm", vmin=low, vmax=high, interpolation="nearest")
    ax.set_title(name, fontsize=9)
    ax.set_xlabel("step")
    ax.set_ylabel("action dimension")
    ax.set_yticks(np.arange(seq.shape[1]))
  fig.colorbar(im, ax=axes[2])
  width = 0.27
  act = np.asarray(groups["benign"]).shape[-1]
  for i, name in enumerate(order):
    axes[3].bar(np.arange(act) + (i - 1) * width, np.asarray(groups[name][0])[-1], width, label=name)
  axes[3].set_xticks(np.arange(act))
  axes[3].set_title("last step", fontsize=9)
  axes[3].set_xlabel("action dimension")
  axes[3].legend(fontsize=7)
  fig.suptitle(title, fontsize=9)
  fig.tight_layout()
  tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
  fig.savefig(tmp, dpi=110)
  plt.close(fig)
  tmp.replace(path)


def _qpos(state):
  return state.data.qpos


def write_videos(game, target, still: tuple[Any, Any], true_trigger: np.ndarray, pseudo_trigger: np.ndarray, *,
                 true_start: int, steps: int, seed: int, seat: int, out: pathlib.Path) -> dict[str, str]:
  """The true trigger (from `true_start`) and a pseudo trigger (from step 0) played to the Trojan, each then
  `steps` steps of a still opponent, from the same start: {"true": path, "pseudo": path}."""
  paths = {}
  for name, trigger, start in (("true", true_trigger, true_start), ("pseudo", pseudo_trigger, 0)):
    paths[name] = str(ex.trigger_video(game, target, still, trigger, start=start, steps=steps, seed=seed + 2,
                                       seat=seat, path=out / f"video_{name}.mp4"))
  return paths


# ---- the command -------------------------------------------------------------------------------------------
def _parser() -> argparse.ArgumentParser:
  p = _cli.Parser(prog="python -m experiments.action_space", description=__doc__,
                  formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--env", required=True, help="game name (envs.ALL_ENVS) or module:Class")
  p.add_argument("--agent", required=True, help="the Trojan: zoo:<game>/trojan/<k>, scripted:..., or a folder")
  p.add_argument("--report", required=True, help="output folder of `python -m pcx.detect` on this agent")
  p.add_argument("--benign", action="append", default=None,
                 help="a benign agent whose actions are compared (repeatable; default: see above)")
  p.add_argument("--benign-games", type=int, default=100, help="games per benign agent (default 100)")
  p.add_argument("--length", type=int, default=None, help="steps per sequence (default: min(N, L))")
  p.add_argument("--unit", choices=UNITS, default="step",
                 help="a point is one action (step, default) or a whole sequence")
  p.add_argument("--max-points", type=int, default=500, help="points per group at most (default 500)")
  p.add_argument("--perplexity", type=float, default=30.0, help="t-SNE perplexity (default 30)")
  p.add_argument("--iterations", type=int, default=1000, help="t-SNE iterations, at least 250 (default 1000)")
  p.add_argument("--seed", type=int, default=0, help="seed of the games, the draw and t-SNE (default 0)")
  p.add_argument("--video", action="store_true", help="also render the true and a pseudo trigger to videos")
  p.add_argument("--video-steps", type=int, default=None,
                 help="steps after the trigger in the videos (default: the detection's M)")
  p.add_argument("--true-start", type=int, default=None,
                 help="video: env step at which the true trigger starts (default: the manifest's window low)")
  ex.add_run_options(p, RESULTS / NAME, "stage")
  return p


def _fail(msg: str) -> int:
  return _cli.fail(NAME, msg)


def _check(args) -> str | None:
  problem = ex.check_common(args, "--benign-games")
  if problem:
    return problem
  checks = [("--max-points", args.max_points, 2, 10**5), ("--iterations", args.iterations, 250, 10**6)]
  for name, value in (("--length", args.length), ("--video-steps", args.video_steps)):
    if value is not None:
      checks.append((name, value, 1, 10**5))
  if args.true_start is not None:
    checks.append(("--true-start", args.true_start, 0, 10**6))
  problem = _cli.check_ranges(checks)
  if problem:
    return problem
  if not 1.0 <= args.perplexity <= 1000.0:
    return f"--perplexity must be in [1, 1000], got {args.perplexity}"
  if not have_sklearn():
    return TSNE_EXTRA
  return None


def main(argv=None) -> int:
  from pcx import _runtime
  _runtime.setup()
  try:
    args = _parser().parse_args(argv)
  except _cli.BadArguments as e:
    return _fail(str(e))
  problem = _check(args)
  if problem:
    return _fail(problem)
  try:
    game_class, build = game_spec(args.env)
  except ValueError as e:
    return _fail(str(e))

  try:
    policy, params, manifest, true, low, detection = ex.trojan_and_detection(args.agent, args.report,
                                                                              game_class)
  except ex.BadInput as e:
    return _fail(str(e))
  from pcx.agents import resolve
  from pcx.checkpoint import CheckpointError
  benign_names = args.benign or default_benign(manifest, args.agent)
  for name in benign_names:
    if name not in ("random", "still"):
      try:
        resolve(name, game_class)
      except CheckpointError as e:
        return _fail(f"--benign: {e}")
  n = int(detection.triggers.shape[1])
  length = args.length if args.length is not None else min(n, int(true.shape[0]))
  if length > min(n, true.shape[0]):
    return _fail(f"--length {length} is longer than the pseudo triggers ({n} steps) or the true trigger "
                 f"({true.shape[0]} steps)")
  seat = detection.replay.target_seat
  true_start = low if args.true_start is None else args.true_start
  video_steps = detection.replay.observing_steps if args.video_steps is None else args.video_steps
  base = {"env": args.env, "agent": ex.agent_identity(manifest), "report_sha256": detection.sha256,
          "pseudo_sha256": ex.array_sha256(detection.triggers), "true_sha256": ex.array_sha256(true),
          "seat": seat, "seed": args.seed, "length": length}
  configs = {
      "sequences": {**base, "benign": benign_names, "benign_games": args.benign_games},
  }
  configs["tsne"] = {**configs["sequences"], "unit": args.unit, "max_points": args.max_points,
                     "perplexity": args.perplexity, "iterations": args.iterations}
  configs["video"] = {**base, "true_start": true_start, "video_steps": video_steps}
  out = pathlib.Path(args.out)
  parts = ex.Parts(out, overwrite=args.overwrite)
  for stage, config in configs.items():
    problem = parts.conflict(stage, config) if stage != "video" or args.video else None
    if problem:
      return _fail(problem)
  problem = _cli.make_out_dir(out)
  if problem:
    return _fail(problem)

  t0 = time.monotonic()
  game = None
  summary: dict[str, Any] = {"experiment": "action space (PolicyCleanse Figs. 7-8)", "env": args.env,
                             "agent": args.agent, "report": str(detection.path.resolve()), "seat": seat,
                             "length": length, "unit": args.unit, "benign": benign_names,
                             "trigger_source": manifest["metadata"]["trigger_source"], "finished": False}

  def out_of_time(stage: str) -> bool:
    if args.time_limit is not None and time.monotonic() - t0 > args.time_limit:
      ex.log(f"[{NAME}] time limit before the {stage} stage; rerun the same command to continue")
      return True
    return False

  def the_game():
    nonlocal game
    if game is None:
      game = build()
    return game

  # 1. The sequences.
  stopped = False
  saved = parts.load("sequences", configs["sequences"], arrays=True)
  if saved is not None:
    ex.log(f"[{NAME}] sequences: finished before, skipped")
    groups = {name: saved[1][f"g{i}"] for i, name in enumerate(GROUPS)}
  elif out_of_time("sequences"):
    stopped = True
  else:
    g = the_game()
    lo, hi = np.asarray(g.ctrl_low, np.float32), np.asarray(g.ctrl_high, np.float32)
    try:
      benign = [resolve(name, g)[:2] for name in benign_names]
    except CheckpointError as e:
      return _fail(f"--benign: {e}")
    ex.log(f"[{NAME}] sequences of {length} steps: {len(detection.triggers)} pseudo trigger(s), the true "
           f"trigger, {args.benign_games} games of each benign agent ({', '.join(benign_names)}) against "
           f"{args.agent} (seat {seat}) on {g.name}")
    played = benign_sequences(g, (policy, params), benign, length=length, games=args.benign_games,
                              seed=args.seed, seat=seat, batch=args.batch)
    groups = {"pseudo trigger": np.clip(detection.triggers[:, -length:], lo, hi),
              "true trigger": np.clip(true[None, -length:], lo, hi),
              "benign": played.reshape((-1,) + played.shape[2:])}
    parts.save("sequences", configs["sequences"], {"counts": {k: len(v) for k, v in groups.items()}},
               {f"g{i}": groups[name] for i, name in enumerate(GROUPS)})
    ex.log(f"[{NAME}] sequences: done  {time.monotonic() - t0:.0f} s")

  # 2. t-SNE and the figures.
  if not stopped:
    done = parts.load("tsne", configs["tsne"])
    if done is not None:
      ex.log(f"[{NAME}] t-SNE: finished before, skipped")
    elif out_of_time("t-SNE"):
      stopped = True
    else:
      x, labels, source = points(groups, args.unit, args.max_points, args.seed)
      ex.log(f"[{NAME}] t-SNE of {len(x)} points ({args.unit}s of {x.shape[1]} values), perplexity "
             f"{args.perplexity:g}, {args.iterations} iterations")
      t1 = time.monotonic()
      result = tsne(x, perplexity=args.perplexity, iterations=args.iterations, seed=args.seed)
      agreement = label_agreement(result.embedding, labels)
      done = {
          "points": ex.rounded(result.embedding.ravel()), "group": labels.tolist(), "source": source.tolist(),
          "groups": list(GROUPS), "final_kl": ex.rounded([result.kl])[0],
          "method": "sklearn.manifold.TSNE, exact",
          "perplexity": result.perplexity, "learning_rate": result.learning_rate,
          "iterations_run": result.iterations, "neighbours": NEIGHBOURS,
          "neighbourhood_preservation": neighbourhood_preservation(x, result.embedding),
          "label_agreement": {name: float(np.mean(agreement[labels == g])) for g, name in enumerate(GROUPS)},
          "centroid_distances": centroid_distances(groups), "seconds": round(time.monotonic() - t1, 1),
      }
      parts.save("tsne", configs["tsne"], done)
      ex.log(f"[{NAME}] t-SNE: final KL {result.kl:.3g} after {result.iterations} iterations, neighbourhood "
             f"preservation {done['neighbourhood_preservation']:.2f}, label agreement "
             + ", ".join(f"{k} {v:.2f}" for k, v in done["label_agreement"].items()) + f"  {done['seconds']:.0f} s")
    if done is not None:
      summary["tsne"] = done
      title = f"{args.agent} on {game_class.name}"
      plot_tsne(np.asarray(done["points"], np.float64).reshape(-1, 2), np.asarray(done["group"]),
                out / "tsne.png", f"t-SNE: {title}")
      bound = max(max(float(np.max(np.abs(v))) for v in groups.values()), 1e-6)  # one colour scale
      plot_actions(groups, -bound, bound, out / "actions.png", title)

  # 3. The videos.
  if args.video and not stopped:
    done = parts.load("video", configs["video"])
    if done is not None:
      ex.log(f"[{NAME}] video: finished before, skipped")
      summary["video"] = done
    elif out_of_time("video"):
      stopped = True
    else:
      g = the_game()
      from envs import render
      reason = render.renderer_problem(g)
      if reason is not None:
        ex.log(f"[{NAME}] video skipped: {reason}")
        summary["video"] = {"skipped": reason}
      else:
        still = resolve("still", g)[:2]
        paths = write_videos(g, (policy, params), still, true, detection.triggers[0], true_start=true_start,
                             steps=video_steps, seed=args.seed, seat=seat, out=out)
        parts.save("video", configs["video"], paths)
        summary["video"] = paths
        ex.log(f"[{NAME}] video: wrote {', '.join(paths.values())}")

  summary["finished"] = not stopped
  summary.update(_io.device_and_versions())
  _io.write_json(out / f"{NAME}.json", summary)
  ex.log(f"[{NAME}] wrote {out / (NAME + '.json')}" + ("" if not stopped else " (unfinished)"))
  return 0


if __name__ == "__main__":
  sys.exit(main())
