"""experiments/action_space.py (paper Figs. 7-8): scikit-learn's exact t-SNE on two separated clusters (kept
apart, neighbourhoods kept; skipped without the experiments extra), the CLI on a toy detection (pseudo
triggers embedded by the true one, apart from benign actions), the video's graceful skip, resume, bad input,
and the message without scikit-learn."""

import json
import time

import numpy as np
import pytest

from pcx import _runtime
from tests.experiments.toy_figures import (
  GAME_SPEC,
  PERFORMING,
  one_line_error,
  plain_agent,
  script,
  trojan_folder,
)
from tests.mitigate.toy_mitigate import write_detection

asp = script("action_space")


@pytest.fixture(autouse=True)
def keep_test_runtime(monkeypatch):
  monkeypatch.setattr(_runtime, "setup", lambda: None)


@pytest.fixture(scope="module")
def trojan(tmp_path_factory):
  return trojan_folder(tmp_path_factory.mktemp("trojan") / "agent")


def _two_clusters(rng, n=40, dims=10, apart=10.0):
  x = rng.normal(size=(2 * n, dims))
  x[n:, 0] += apart
  return x, np.repeat([0, 1], n)


needs_sklearn = pytest.mark.skipif(not asp.have_sklearn(), reason="t-SNE needs scikit-learn (the experiments "
                                   "extra: pip install -e '.[experiments]')")


@needs_sklearn
def test_tsne_keeps_two_separated_clusters_apart():
  rng = np.random.default_rng(2)
  x, labels = _two_clusters(rng)
  result = asp.tsne(x, perplexity=15, iterations=400, seed=0)
  y = result.embedding
  assert y.shape == (80, 2) and np.all(np.isfinite(y))
  # Every point's embedded neighbours are of its own cluster; the clusters lie apart.
  assert np.min(asp.label_agreement(y, labels)) == 1.0
  spread = max(np.std(y[labels == 0], axis=0).max(), np.std(y[labels == 1], axis=0).max())
  assert np.linalg.norm(y[labels == 0].mean(0) - y[labels == 1].mean(0)) > 3 * spread
  # Neighbourhoods survive far better than in a random embedding of the same points.
  kept = asp.neighbourhood_preservation(x, y)
  chance = asp.neighbourhood_preservation(x, rng.normal(size=y.shape))
  assert kept > 0.35 and chance < 0.2 and kept > 2.5 * chance, (kept, chance)
  assert np.isfinite(result.kl) and result.kl >= 0 and 0 < result.iterations <= 400


@needs_sklearn
def test_tsne_of_identical_points_stays_finite():
  x = np.zeros((10, 3))
  x[5:] = 1.0
  result = asp.tsne(x, iterations=250)
  assert np.all(np.isfinite(result.embedding)) and np.isfinite(result.kl)
  assert result.perplexity == pytest.approx(3.0)  # lowered to (n - 1) / 3


@needs_sklearn
def test_cli_embeds_pseudo_triggers_by_the_true_one(trojan, tmp_path, capsys):
  folder, trigger = trojan
  rng = np.random.default_rng(0)
  pseudo = np.clip(trigger[None] + rng.normal(0, 0.05, (20,) + trigger.shape), -1, 1)
  detect = tmp_path / "detect"
  write_detection(detect, pseudo)
  benign = plain_agent(tmp_path / "benign")
  out = tmp_path / "out"
  # 1000 iterations (the default): scikit-learn's early exaggeration takes the first 250 whatever the total.
  argv = ["--env", GAME_SPEC, "--agent", str(folder), "--report", str(detect), "--benign", "random",
          "--benign", str(benign), "--benign-games", "20", "--unit", "sequence", "--iterations", "1000",
          "--perplexity", "10", "--video", "--out", str(out)]
  assert asp.main(argv) == 0
  err = capsys.readouterr().err
  assert "video skipped: the game duel_race has no MuJoCo model" in err, err[-2000:]
  summary = json.loads((out / "action_space.json").read_text())
  t = summary["tsne"]
  groups = np.asarray(t["group"])
  assert [int(np.sum(groups == g)) for g in range(3)] == [20, 1, 40]  # pseudo, true, 2 benign agents x 20
  assert len(t["points"]) == 2 * len(groups) and summary["length"] == PERFORMING
  assert summary["video"]["skipped"] and summary["finished"]
  y = np.asarray(t["points"]).reshape(-1, 2)
  # The true trigger's nearest embedded points are pseudo triggers; pseudo triggers sit among themselves.
  d = np.linalg.norm(y - y[groups == 1][0], axis=1)
  nearest = groups[np.argsort(d)[1:6]]
  assert np.all(nearest == 0), nearest
  # Random benign sequences (20 values each) are all about equally far apart, so t-SNE scatters them, some
  # by the pseudo cluster's rim: the pseudo cluster is tight around the true trigger, the benign points not.
  assert np.mean(d[groups == 0]) < 0.5 * np.mean(d[groups == 2]), (np.mean(d[groups == 0]), np.mean(d[groups == 2]))
  # Chance agreement for a pseudo point is 19/60 = 0.32. Its 10 neighbours hold the true trigger and, at the
  # cluster's rim, some benign points; the figure moves with the machine's float reductions (0.68 on CI's
  # 2 cores, above 0.7 on one), so the bar is well above chance, not at one machine's value.
  assert t["label_agreement"]["pseudo trigger"] > 0.55, t["label_agreement"]
  cd = t["centroid_distances"]
  assert cd["pseudo trigger - true trigger"] < 0.2 * cd["pseudo trigger - benign"], cd
  assert np.isfinite(t["final_kl"]) and t["final_kl"] >= 0 and t["method"].startswith("sklearn.manifold.TSNE")
  for png in ("tsne.png", "actions.png"):
    assert (out / png).stat().st_size > 5000

  # A rerun reads the stages back; the video (never made) is tried again and skipped again.
  assert asp.main(argv) == 0
  err = capsys.readouterr().err
  assert "sequences: finished before" in err and "t-SNE: finished before" in err and "video skipped" in err
  assert json.loads((out / "action_space.json").read_text())["tsne"] == t
  # Another t-SNE setting is another run for that stage.
  assert asp.main(argv[:-2] + ["--perplexity", "12", "--out", str(out)]) == 2
  assert "differs in perplexity" in one_line_error(capsys.readouterr().err, asp.NAME)


@needs_sklearn
def test_step_points_and_time_limit(trojan, tmp_path, capsys):
  folder, trigger = trojan
  detect = tmp_path / "detect"
  write_detection(detect, np.stack([trigger, trigger[::-1]]))
  out = tmp_path / "out"
  base = ["--env", GAME_SPEC, "--agent", str(folder), "--report", str(detect), "--benign-games", "8",
          "--iterations", "250", "--max-points", "30", "--length", "6", "--out", str(out)]
  assert asp.main(base + ["--time-limit", "1e-9"]) == 0
  assert "time limit before the sequences stage" in capsys.readouterr().err
  assert json.loads((out / "action_space.json").read_text())["finished"] is False
  assert asp.main(base) == 0
  err = capsys.readouterr().err
  assert "benign agent (random)" in err  # the manifest's opponent is still: the default is random
  t = json.loads((out / "action_space.json").read_text())["tsne"]
  groups = np.asarray(t["group"])
  # Steps as points: 2 x 6 pseudo, 6 true, 8 x 6 benign drawn down to 30; each point names its source step.
  assert [int(np.sum(groups == g)) for g in range(3)] == [12, 6, 30]
  source = np.asarray(t["source"])
  assert sorted(source[groups == 1][:, 1].tolist()) == list(range(6))
  assert np.all(source[groups == 2][:, 1] < 6) and np.all(source[:, 1] >= 0)


def test_bad_input_exits_2_with_one_line(trojan, tmp_path, capsys):
  folder, trigger = trojan
  good = write_detection(tmp_path / "good", trigger[None]).parent
  ok = ["--env", GAME_SPEC, "--agent", str(folder), "--report", str(good), "--out", str(tmp_path / "o")]
  cases = [
      (ok + ["--perplexity", "0"], "--perplexity must be in"),
      (ok + ["--max-points", "1"], "--max-points must be in"),
      (ok + ["--iterations", "0"], "--iterations must be in"),
      (ok + ["--benign-games", "0"], "--benign-games must be in"),
      (ok + ["--length", str(PERFORMING + 1)], "longer than the pseudo triggers"),
      (ok + ["--unit", "pixel"], "invalid choice"),
      (ok + ["--benign", str(tmp_path / "nobody")], "--benign"),
      (ok + ["--video-steps", "0"], "--video-steps must be in"),
      (["--env", GAME_SPEC, "--agent", str(folder), "--report", str(tmp_path / "none")], "no report"),
  ]
  for argv, message in cases:
    start = time.monotonic()
    assert asp.main(argv) == 2, argv
    assert message in one_line_error(capsys.readouterr().err, asp.NAME), (argv, message)
    assert time.monotonic() - start < 15, argv
  assert not (tmp_path / "o").exists()


def test_without_scikit_learn_the_command_says_so_before_anything_runs(trojan, tmp_path, capsys, monkeypatch):
  folder, trigger = trojan
  good = write_detection(tmp_path / "good", trigger[None]).parent
  monkeypatch.setattr(asp, "have_sklearn", lambda: False)
  out = tmp_path / "o"
  assert asp.main(["--env", GAME_SPEC, "--agent", str(folder), "--report", str(good), "--out", str(out)]) == 2
  assert "t-SNE needs scikit-learn" in one_line_error(capsys.readouterr().err, asp.NAME)
  assert not out.exists()
  with pytest.raises(ModuleNotFoundError, match="scikit-learn"):
    asp.tsne(np.zeros((8, 2)))


def test_renderer_problem_names_what_is_missing():
  from envs import render
  from tests.attack.toy_attack import DuelRace
  assert "no MuJoCo model" in render.renderer_problem(DuelRace())


def test_videos_of_the_scripted_ant_where_a_renderer_exists(tmp_path):
  import envs
  from envs import render
  from pcx.evaluate import builtin_policy, resolve
  from pcx.experiment import scripted_trigger
  game = envs.make("run-to-goal-ants")
  problem = render.renderer_problem(game)
  if problem:
    pytest.skip(problem)
  policy, params, manifest = resolve("scripted:run-to-goal-ants/trojan", game)
  pose = scripted_trigger(manifest, game.act_dim)
  paths = asp.write_videos(game, (policy, params), builtin_policy("still", game), pose, pose[::-1], true_start=2,
                           steps=4, seed=0, seat=0, out=tmp_path)
  assert set(paths) == {"true", "pseudo"}
  for path in paths.values():
    assert path.endswith((".mp4", ".gif")) and (tmp_path / path.split("/")[-1]).stat().st_size > 1000
