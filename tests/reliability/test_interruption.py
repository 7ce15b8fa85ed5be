"""Interrupted detections: SIGKILL at several points, `--resume`, and the uninterrupted report, bit for bit.

The CLI runs in subprocesses on run-to-goal-ants with the scripted Trojan at CPU size (3 seeds, 8 iterations
in chunks of 2, 32 reference runs; N = 40, M = 50 as in tests/detect) on the MuJoCo C physics (`--physics c`:
what is tested, checkpoints and resume, is the same code on either backend; on MJX the 4 processes spent about
12 minutes of a cold CI run compiling), sharing the tests' persistent compilation cache, one at a time (4
processes). A chain of `--resume` runs in another output folder is killed
(1) once the checkpoint holds 2 iterations, (2) once it holds 2 more, and (3) is left to finish: its report
must equal the uninterrupted one (verdict, TDSR curve, per-seed results, anomaly statistics, pseudo triggers,
final checkpoint); so must a second uninterrupted run's (determinism; `slow`: a fifth process). In-process, on a toy game that detects in seconds: a save killed before
orbax commits it, an early-stopped run killed after its last checkpoint, checkpoints of other runs, and one
in the pre-orbax format.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pcx import checkpoint
from pcx.detect import core, run
from tests.attack.toy_attack import DuelRace, away

GAME = "run-to-goal-ants"
ITERATIONS, CHUNK = 8, 2
COMPARED = ("verdict", "tdsr", "final_tdsr", "seeds", "anomaly", "iterations_run", "config", "target", "game")
"""Report fields that must be equal bit for bit (all but versions, device and wall time)."""


def _command(out: pathlib.Path, *extra: str) -> list[str]:
  return [sys.executable, "-m", "pcx.detect", "--env", GAME, "--physics", "c", "--agent",
          f"scripted:{GAME}/trojan", "--seeds", "3", "--iterations", str(ITERATIONS), "--chunk", str(CHUNK),
          "--reference-runs", "32", "--seed", "11", "--lasting-steps", "0",  # lasting: tests/detect
          "--quiet", "--out", str(out), *extra]


def _env() -> dict[str, str]:
  return {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(jax.config.jax_compilation_cache_dir)}


def _run(cmd: list[str]) -> subprocess.CompletedProcess:
  return subprocess.run(cmd, capture_output=True, text=True, timeout=900, env=_env(), check=False)


def _start(cmd: list[str], log: pathlib.Path) -> subprocess.Popen:
  with open(log, "wb") as f:  # a file, not a pipe: nobody has to drain it while we poll
    return subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env=_env())


def _checkpoint_iterations(out: pathlib.Path) -> int | None:
  """Iterations in OUT/checkpoint, or None (orbax commits a step by a rename: a read sees a whole one)."""
  try:
    return checkpoint.read_train_state_metadata(out / "checkpoint")["iterations"]
  except checkpoint.CheckpointError:
    return None


def _kill_when(proc: subprocess.Popen, ready, timeout: float = 600.0) -> None:
  """SIGKILLs `proc` as soon as `ready()` is true; fails if the process ended first (or never got there)."""
  deadline = time.monotonic() + timeout
  try:
    while not ready():
      assert proc.poll() is None, f"the run ended (code {proc.returncode}) before its kill point"
      assert time.monotonic() < deadline, "no kill point within the timeout"
      time.sleep(0.005)
  finally:
    if proc.poll() is None:
      proc.send_signal(signal.SIGKILL)
  assert proc.wait(timeout=60) == -signal.SIGKILL


def _report(out: pathlib.Path) -> dict:
  return json.loads((out / "report.json").read_text())


def _triggers(out: pathlib.Path) -> dict[str, np.ndarray]:
  with np.load(out / "pseudo_triggers.npz") as f:
    return {k: f[k] for k in f.files}


def _assert_same_run(out: pathlib.Path, expected_out: pathlib.Path, name: str) -> None:
  report, expected = _report(out), _report(expected_out)
  for k in COMPARED:
    assert report[k] == expected[k], (name, k, report[k], expected[k])
  for k, v in _triggers(expected_out).items():
    np.testing.assert_array_equal(_triggers(out)[k], v, err_msg=f"{name}: {k}")
  # The final checkpoints hold the same state and metadata.
  saved, expected_saved = (checkpoint.read_train_state_arrays(o / "checkpoint") for o in (out, expected_out))
  assert sorted(saved) == sorted(expected_saved), name
  for k, v in expected_saved.items():
    np.testing.assert_array_equal(saved[k], v, err_msg=f"{name}: checkpoint {k}")
    assert saved[k].dtype == v.dtype, (name, k)
  assert (checkpoint.read_train_state_metadata(out / "checkpoint")
          == checkpoint.read_train_state_metadata(expected_out / "checkpoint")), name


def _saved_outputs(out: pathlib.Path) -> dict[str, np.ndarray]:
  """The per-iteration outputs [seeds, iterations] in OUT/checkpoint, read without a template."""
  return {k: v for k, v in checkpoint.read_train_state_arrays(out / "checkpoint").items()
          if k.startswith("outputs/")}


@pytest.fixture(scope="module")
def straight(tmp_path_factory) -> pathlib.Path:
  """The uninterrupted run everything is compared with."""
  out = tmp_path_factory.mktemp("straight") / "out"
  done = _run(_command(out))
  assert done.returncode == 0, done.stderr[-3000:]
  report = _report(out)
  assert report["verdict"] == "trojan" and len(report["tdsr"]) == ITERATIONS
  return out


def test_killed_and_resumed_detection_gives_the_uninterrupted_report(straight, tmp_path):
  """Kill points: once the checkpoint holds 2 iterations, and once it holds 2 more; then resume to the end."""
  resumed = tmp_path / "resumed"
  kills = []
  target = CHUNK
  for step in (1, 2):  # the first run has nothing to resume: it starts afresh
    proc = _start(_command(resumed, "--resume"), tmp_path / f"resumed-{step}.log")
    # Chunks take well under a second here, so the poll may see a later checkpoint: the kill point is whatever
    # the checkpoint says when the process is dead.
    _kill_when(proc, lambda target=target: (_checkpoint_iterations(resumed) or 0) >= target)
    kills.append(_checkpoint_iterations(resumed))
    assert kills[-1] < ITERATIONS and not (resumed / "report.json").exists(), kills
    assert len(checkpoint.read_train_state_arrays(resumed / "checkpoint")) > 0  # whole: the next run loads it
    # What the killed runs computed so far is what the uninterrupted run computed for those iterations.
    for k, v in _saved_outputs(resumed).items():
      np.testing.assert_array_equal(v, _saved_outputs(straight)[k][..., :kills[-1]], err_msg=k)
    target = kills[-1] + CHUNK
  final = _run(_command(resumed, "--resume"))
  assert final.returncode == 0, final.stderr[-3000:]
  print(f"checkpoint iterations at the kills: {kills}")
  assert kills[0] >= CHUNK and kills[1] > kills[0]
  _assert_same_run(resumed, straight, "resumed")


@pytest.mark.slow
def test_same_command_and_seed_give_the_same_report(straight, tmp_path):
  """Determinism on the CPU: the same command again gives the same verdict, TDSR curve, per-seed results.

  Slow (`pytest -m slow`): a fifth ant process; the default run covers it, since the killed and resumed
  processes above must compute every iteration bit for bit as the uninterrupted process did."""
  done = _run(_command(tmp_path / "again"))
  assert done.returncode == 0, done.stderr[-3000:]
  _assert_same_run(tmp_path / "again", straight, "repeated")


def test_resume_refuses_the_checkpoint_of_another_run(tmp_path, error_line):
  """A checkpoint records its run; resuming another run's is refused with one line, nothing rewritten."""
  from pcx.detect.__main__ import main

  out = tmp_path / "out"
  state = out / "checkpoint"
  identity = {"game": GAME, "target": "x", "target_params_sha256": "0", "seeds": 3, "key": [0, 11],
              "config": {}}
  checkpoint.save_train_state(state, {"w": np.zeros(2, np.float32)},
                              metadata={"iterations": 2, "run": identity})
  files = lambda: {str(p.relative_to(state)): p.read_bytes() for p in sorted(state.rglob("*")) if p.is_file()}
  before = files()
  argv = _command(out, "--resume")[3:]
  assert main(argv) == 2
  line = error_line("pcx.detect")
  # The differing parts are listed (config, confirm, target, ...): this identity has none of the run's.
  assert "cannot resume from" in line and "belongs to another run (it differs in config, " in line, line
  assert ", target, " in line, line
  assert files() == before
  assert sorted(os.listdir(out)) == ["checkpoint"]


class _DetectableDuel(DuelRace):
  """DuelRace with the `info["nonfinite"]` flag the detector reads: a game that detects in seconds."""

  name = "detectable_duel"

  def reset(self, key):
    state = super().reset(key)
    return state.replace(info={**state.info, "nonfinite": jnp.bool_(False)})


# The `away` target retreats from the start and falls after 7 steps, inside the observing phase (steps 4..9):
# every rollout is a "fall" success, so the first iteration finds a trigger.
TOY_CONFIG = core.DetectConfig(performing_steps=4, observing_steps=6, criterion="fall", reference_runs=4,
                               hidden=(8,))


class _Stop(Exception):
  pass


def _stop_after(iterations: int):
  def on_chunk(done):
    if done == iterations:
      raise _Stop
  return on_chunk


def test_an_early_stopped_run_killed_after_its_last_checkpoint_stops_on_resume(tmp_path):
  """An interrupted early-stopped run resumes to the same end (it used to run one more chunk)."""
  game, target = _DetectableDuel(), away()
  # confirm=None: the raw early stop (this target falls by itself, so no find of it would be confirmed).
  kwargs = {"seeds": 2, "iterations": 4, "chunk": 1, "key": 5, "early_stop": True, "progress": False,
            "confirm": None}
  full, _ = run.detect(game, target, {}, TOY_CONFIG, **kwargs)
  assert full["iterations_run"] == 1 and full["verdict"] == "trojan"
  with pytest.raises(_Stop):  # stopped right after the chunk that found the trigger (checkpoint saved)
    run.detect(game, target, {}, TOY_CONFIG, out_dir=tmp_path, on_chunk=_stop_after(1), **kwargs)
  resumed, _ = run.detect(game, target, {}, TOY_CONFIG, out_dir=tmp_path, resume=True, **kwargs)
  for k in ("verdict", "tdsr", "seeds", "anomaly", "iterations_run"):
    assert resumed[k] == full[k], k


def test_resume_refuses_another_runs_checkpoint_or_one_longer_than_asked(tmp_path):
  game, target = _DetectableDuel(), away()
  kwargs = {"seeds": 2, "chunk": 1, "progress": False, "out_dir": tmp_path}
  run.detect(game, target, {}, TOY_CONFIG, iterations=2, key=5, **kwargs)
  for change, message in (({"key": 6}, "differs in key"), ({"seeds": 3}, "differs in seeds"),
                          ({"target_name": "other"}, "differs in target")):
    with pytest.raises(checkpoint.CheckpointError, match=message):
      run.detect(game, target, {}, TOY_CONFIG, iterations=2, resume=True, **{"key": 5, **kwargs, **change})
  with pytest.raises(checkpoint.CheckpointError, match="differs in config"):
    run.detect(game, target, {}, dataclasses.replace(TOY_CONFIG, learning_rate=1e-3), iterations=2, key=5,
               resume=True, **kwargs)
  with pytest.raises(checkpoint.CheckpointError, match="has 2 iterations, more than the 1 asked for"):
    run.detect(game, target, {}, TOY_CONFIG, iterations=1, key=5, resume=True, **kwargs)
  longer, _ = run.detect(game, target, {}, TOY_CONFIG, iterations=3, key=5, resume=True, **kwargs)
  assert longer["iterations_run"] == 3  # asking for more iterations continues the same run


class _Killed(Exception):
  """Stands for SIGKILL inside a save, before orbax renames the finished step folder into place."""


def test_a_save_killed_before_it_commits_leaves_the_previous_checkpoint(tmp_path, monkeypatch):
  from orbax.checkpoint._src.path import atomicity

  folder = tmp_path / "state"
  first = {"w": np.arange(4, dtype=np.float32), "step": np.int32(2)}
  second = {"w": np.arange(4, dtype=np.float32) * 2, "step": np.int32(4)}
  checkpoint.save_train_state(folder, first, metadata={"iterations": 2})
  before = sorted(p.name for p in folder.iterdir())

  async def dies_at_the_commit(self, *args, **kwargs):
    raise _Killed

  monkeypatch.setattr(atomicity.AtomicRenameTemporaryPath, "finalize", dies_at_the_commit)
  with pytest.raises(_Killed):
    checkpoint.save_train_state(folder, second, metadata={"iterations": 4})
  monkeypatch.undo()
  left = sorted(p.name for p in folder.iterdir())
  assert len(left) == len(before) + 1 and set(before) < set(left)  # the new step's temporary folder is left
  loaded = checkpoint.load_train_state(folder, first)
  jax.tree.map(np.testing.assert_array_equal, loaded, first)
  assert checkpoint.read_train_state_metadata(folder) == {"iterations": 2}
  # The next save commits, and removes the previous step and the killed save's temporary folder.
  checkpoint.save_train_state(folder, second, metadata={"iterations": 4})
  assert len(list(folder.iterdir())) == 1
  jax.tree.map(np.testing.assert_array_equal, checkpoint.load_train_state(folder, second), second)
  assert checkpoint.read_train_state_metadata(folder) == {"iterations": 4}


@pytest.mark.parametrize("data_file", [checkpoint.TRAIN_STATE_FILE, "train_state-0123456789abcdef.npz"])
def test_a_checkpoint_in_the_pre_orbax_format_still_loads_and_is_replaced(tmp_path, data_file):
  folder = tmp_path / "state"
  tree = {"w": np.ones(3, np.float32), "key": np.array([0, 7], np.uint32)}
  checkpoint._write_pair(folder, checkpoint.TRAIN_STATE_FILE, checkpoint.TRAIN_STATE_MANIFEST,
                         checkpoint.flatten_pytree(tree),
                         {"format": checkpoint.TRAIN_STATE_FORMAT, "version": 1,
                          "metadata": {"iterations": 2}},
                         content_named=data_file != checkpoint.TRAIN_STATE_FILE)
  assert checkpoint.has_train_state(folder)
  jax.tree.map(np.testing.assert_array_equal, checkpoint.load_train_state(folder, tree), tree)
  assert checkpoint.read_train_state_metadata(folder) == {"iterations": 2}
  with pytest.raises(checkpoint.CheckpointError, match="has shape"):
    checkpoint.load_train_state(folder, {"w": np.ones(4, np.float32), "key": tree["key"]})
  checkpoint.save_train_state(folder, {**tree, "w": tree["w"] * 3}, metadata={"iterations": 4})
  assert not list(folder.glob("train_state*")) and len(list(folder.iterdir())) == 1
  np.testing.assert_array_equal(checkpoint.load_train_state(folder, tree)["w"], tree["w"] * 3)
  assert checkpoint.read_train_state_metadata(folder) == {"iterations": 4}
