"""benchmarks/train_throughput.py at its smallest, on the toy PointRace in a subprocess: the JSON names the
device and its numbers agree with each other (steps/s from the recorded counts and times, ratio =
train/raw)."""

import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
SEEDS, ENVS, STEPS, UPDATES, REPS = (1, 2), 2, 4, 1, 2


def test_train_throughput_json_is_consistent(tmp_path):
  out = tmp_path / "train_throughput.json"
  cmd = [sys.executable, "-m", "benchmarks.train_throughput", "--games", "tests.ppo.toy_game:PointRace",
         "--dense-key", "reward/progress", "--seeds", *map(str, SEEDS), "--num-envs", str(ENVS),
         "--rollout-steps", str(STEPS), "--hidden", "8",
         "--minibatches", "2", "--epochs", "1", "--updates", str(UPDATES), "--reps", str(REPS),
         "--raw-reps", "2", "--out", str(out)]
  env = {**os.environ, "JAX_PLATFORMS": "cpu"}
  done = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600, check=False)
  assert done.returncode == 0, done.stderr[-3000:]
  assert f"wrote {out}" in done.stdout
  results = json.loads(out.read_text())
  assert results["benchmark"] == "train_throughput"
  assert results["device"]["platform"] == "cpu" and results["device"]["device_kind"]
  game = results["games"]["point_race"]
  assert game["policy"] == {"kind": "mlp", "hidden": [8]} and not game["two_roles"]
  assert game["ppo"]["num_envs"] == ENVS and game["ppo"]["rollout_steps"] == STEPS
  assert [p["seeds"] for p in game["points"]] == list(SEEDS)
  for p in game["points"]:
    s = p["seeds"]
    assert p["learners_per_seed"] == 1 and p["total_envs"] == s * ENVS
    assert p["env_steps_per_call"] == s * ENVS * STEPS * UPDATES
    assert len(p["times_s"]) == REPS and p["seconds_per_call"] == pytest.approx(np.median(p["times_s"]))
    assert p["seconds_per_update"] == pytest.approx(p["seconds_per_call"] / UPDATES)
    assert p["train_env_steps_per_s"] > 0
    assert p["train_env_steps_per_s"] == pytest.approx(p["env_steps_per_call"] / p["seconds_per_call"])
    assert p["learner_samples_per_s"] == pytest.approx(2 * p["train_env_steps_per_s"])  # self-play: 2 seats
    assert p["compile_s"] > 0 and p["init_compile_s"] > 0 and p["nonfinite_gradient_steps"] == 0
    raw = p["raw"]
    assert raw["batch"] == p["total_envs"] and raw["steps"] == STEPS
    assert raw["env_steps_per_s"] == pytest.approx(raw["batch"] * raw["steps"] / raw["seconds"])
    assert p["raw_env_steps_per_s"] == raw["env_steps_per_s"] > 0 and raw["compile_s"] > 0
    assert p["ratio_train_to_raw"] == pytest.approx(p["train_env_steps_per_s"] / p["raw_env_steps_per_s"])
  assert results["wall_time_s"] > 0 and results["aim_ratio_train_to_raw"] == 0.5
