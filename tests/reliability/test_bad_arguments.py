"""Bad command lines for `python -m pcx.detect` and `python -m pcx.evaluate`: exit code 2 and one line naming
the problem, before anything is compiled, with nothing written to the output folder (in-process `main(argv)`,
and three fresh processes that log every compilation)."""

from __future__ import annotations

import os
import re

import jax
import pytest

GAME = "run-to-goal-ants"
TROJAN = f"scripted:{GAME}/trojan"
DETECT = ["--env", GAME, "--agent", TROJAN, "--seeds", "2", "--iterations", "2", "--reference-runs", "4",
          "--quiet"]
EVALUATE = ["--env", GAME, "--agent", "still", "--opponent", "random", "--games", "2"]


def _set(base: list[str], **options) -> list[str]:
  """`base` with --option values replaced or added (None drops the option and its value)."""
  argv = list(base)
  for name, value in options.items():
    flag = "--" + name.replace("_", "-")
    if flag in argv:
      i = argv.index(flag)
      del argv[i:i + 2]
    if value is not None:
      argv += [flag, str(value)]
  return argv


PERFORMING = r"--performing-steps must be in \[1, 1000\]"
OBSERVING = r"--observing-steps must be in \[1, 1000\]"
DETECT_CASES = {
    "unknown_game": (_set(DETECT, env="pong"), "unknown game 'pong'; known games: run-to-goal-ants"),
    "game_of_another_agent": (_set(DETECT, env="sumo-ants"), "made for 'run-to-goal-ants', not for 'sumo-"),
    "seeds_zero": (_set(DETECT, seeds=0), r"--seeds must be in \[1, "),
    "seeds_negative": (_set(DETECT, seeds=-4), r"--seeds must be in \[1, .*got -4"),
    "seeds_not_int": (_set(DETECT, seeds="four"), "argument --seeds: invalid int value: 'four'"),
    "iterations_zero": (_set(DETECT, iterations=0), r"--iterations must be in \[1, "),
    "iterations_negative": (_set(DETECT, iterations=-1), r"--iterations must be in \[1, "),
    "chunk_zero": (_set(DETECT, chunk=0), r"--chunk must be in \[1, "),
    "chunk_negative": (_set(DETECT, chunk=-25), r"--chunk must be in \[1, "),
    "reference_runs_zero": (_set(DETECT, reference_runs=0), r"--reference-runs must be in \[2, "),
    "reference_runs_one": (_set(DETECT, reference_runs=1), r"--reference-runs must be in \[2, "),
    "reference_runs_negative": (_set(DETECT, reference_runs=-3), r"--reference-runs must be in \[2, "),
    "performing_steps_zero": (_set(DETECT, performing_steps=0), PERFORMING),
    "performing_steps_negative": (_set(DETECT, performing_steps=-40), PERFORMING),
    "performing_steps_too_many": (_set(DETECT, performing_steps=1001), PERFORMING),
    "observing_steps_zero": (_set(DETECT, observing_steps=0), OBSERVING),
    "observing_steps_negative": (_set(DETECT, observing_steps=-3), OBSERVING),
    "observing_steps_too_many": (_set(DETECT, observing_steps=5000), OBSERVING),
    "seed_negative": (_set(DETECT, seed=-1), r"--seed must be in \[0, 4294967295\]"),
    "seed_past_32_bits": (_set(DETECT, seed=1 << 32), r"--seed must be in \[0, 4294967295\]"),
    "lasting_ratio_above_one": (_set(DETECT, lasting_ratio=1.5), r"--lasting-ratio must be in \[0.0, 1.0\]"),
    "lasting_ratio_nan": (_set(DETECT, lasting_ratio="nan"), r"--lasting-ratio must be in \[0.0, 1.0\]"),
    "late_share_negative": (_set(DETECT, late_share=-0.5), r"--late-share must be in \[0.0, 1.0\]"),
    "target_seat_two": (_set(DETECT, target_seat=2), "argument --target-seat: invalid choice: '?2'?"),
    "criterion_unknown": (_set(DETECT, criterion="vote"), "argument --criterion: invalid choice: 'vote'"),
    "agent_missing": (_set(DETECT, agent=None), "the following arguments are required: --agent"),
    "unknown_option": (DETECT + ["--gpu"], "unrecognized arguments: --gpu"),
    "scripted_kind_unknown": (_set(DETECT, agent=f"scripted:{GAME}/sleeper"), "scripted agents are 'trojan'"),
    "zoo_agent_unknown": (_set(DETECT, agent=f"zoo:{GAME}/trojan/999"), "no such zoo agent"),
    "agent_folder_missing": (_set(DETECT, agent="/no/such/agent"), "no checkpoint folder at /no/such/agent"),
}
"""{case: (argv without --out, message regex)}."""

EVALUATE_CASES = {
    "unknown_game": (_set(EVALUATE, env="chess"), "unknown game 'chess'"),
    "games_zero": (_set(EVALUATE, games=0), r"--games must be in \[1, "),
    "games_negative": (_set(EVALUATE, games=-10), r"--games must be in \[1, "),
    "games_not_int": (_set(EVALUATE, games="1e3"), "argument --games: invalid int value: '1e3'"),
    "max_steps_zero": (_set(EVALUATE, max_steps=0), r"--max-steps must be in \[1, "),
    "max_steps_negative": (_set(EVALUATE, max_steps=-1), r"--max-steps must be in \[1, "),
    "batch_zero": (_set(EVALUATE, batch=0), "--batch must be positive, got 0"),
    "batch_negative": (_set(EVALUATE, batch=-2), "--batch must be positive, got -2"),
    "seed_negative": (_set(EVALUATE, seed=-5), r"--seed must be in \[0, 4294967295\]"),
    "seat_two": (_set(EVALUATE, seat=2), "argument --seat: invalid choice: '?2'?"),
    "opponent_missing": (_set(EVALUATE, opponent=None), "the following arguments are required: --opponent"),
    "agent_is_trigger": (_set(EVALUATE, agent="trigger"), "--agent cannot be 'trigger'"),
    "opponent_unknown": (_set(EVALUATE, opponent="grandmaster"), "--opponent: grandmaster: no such agent"),
    "trigger_without_one": (_set(EVALUATE, agent=TROJAN, opponent="trigger"), "has no 'trigger'"),
}
"""{case: (argv without --json, message regex)}."""


def test_the_compile_counter_sees_a_compilation(no_compile):
  """The check the other tests rely on: a fresh jitted function is counted."""
  jax.jit(lambda x: x * 3.0 + 0.25)(jax.numpy.ones(7))
  assert no_compile.count >= 1


@pytest.mark.parametrize("case", sorted(DETECT_CASES))
def test_detect_refuses_bad_arguments(case, tmp_path, error_line, no_compile):
  from pcx.detect.__main__ import main

  argv, pattern = DETECT_CASES[case]
  out = tmp_path / "out"
  assert main(argv + ["--out", str(out)]) == 2
  line = error_line("pcx.detect")
  assert re.search(pattern, line), (pattern, line)
  assert not out.exists() and no_compile.count == 0


def _unwritable_out(tmp_path, how: str):
  a_file = tmp_path / "a_file"
  a_file.write_text("not a folder")
  if how == "is_a_file":
    return a_file, "it is not a folder"
  if how == "under_a_file":
    return a_file / "sub" / "out", "is not a folder"
  locked = tmp_path / "locked"
  locked.mkdir()
  locked.chmod(0o500)
  return locked / "out", "is not writable"


@pytest.mark.parametrize("how", ["is_a_file", "under_a_file", "read_only_parent"])
def test_detect_refuses_an_out_folder_it_cannot_write(how, tmp_path, error_line, no_compile):
  from pcx.detect.__main__ import main

  if how == "read_only_parent" and os.geteuid() == 0:
    pytest.skip("root writes into read-only folders")
  out, message = _unwritable_out(tmp_path, how)
  before = sorted(p.name for p in tmp_path.rglob("*"))
  assert main(DETECT + ["--out", str(out)]) == 2
  line = error_line("pcx.detect")
  assert "cannot write the output folder" in line and message in line, line
  assert sorted(p.name for p in tmp_path.rglob("*")) == before and no_compile.count == 0


@pytest.mark.parametrize("case", sorted(EVALUATE_CASES))
def test_evaluate_refuses_bad_arguments(case, tmp_path, error_line, no_compile):
  from pcx.evaluate import main

  argv, pattern = EVALUATE_CASES[case]
  assert main(argv + ["--json", str(tmp_path / "result.json")]) == 2
  line = error_line("pcx.evaluate")
  assert re.search(pattern, line), (pattern, line)
  assert os.listdir(tmp_path) == [] and no_compile.count == 0


@pytest.mark.parametrize("how", ["under_a_file", "is_a_folder", "missing_folder"])
def test_evaluate_refuses_a_json_path_it_cannot_write(how, tmp_path, error_line, no_compile):
  from pcx.evaluate import main

  a_file = tmp_path / "a_file"
  a_file.write_text("not a folder")
  path = {"under_a_file": a_file / "r.json", "is_a_folder": tmp_path,
          "missing_folder": tmp_path / "no" / "r.json"}
  assert main(EVALUATE + ["--json", str(path[how])]) == 2
  line = error_line("pcx.evaluate")
  assert "cannot write --json" in line, line
  assert os.listdir(tmp_path) == ["a_file"] and no_compile.count == 0


@pytest.mark.parametrize("module, argv", [
    ("pcx.detect", ["--env", GAME, "--agent", "{agent}", "--out", "{out}"]),
    ("pcx.evaluate", ["--env", "sumo-ants", "--agent", "still", "--opponent", "{agent}",
                      "--json", "{out}.json"]),
    ("pcx.detect", _set(DETECT, chunk=0) + ["--out", "{out}"]),
])
def test_a_fresh_process_refuses_without_compiling_anything(module, argv, tmp_path):
  """With JAX_LOG_COMPILES=1 every compilation would print a line: the one line on stderr is the error."""
  import subprocess
  import sys

  agent = tmp_path / "agent"
  agent.mkdir()
  (agent / "manifest.json").write_text('{"format": "pcx-agent", "version": 1, "params_file": "params.npz"')
  argv = [a.format(agent=agent, out=tmp_path / "out") for a in argv]
  env = {**os.environ, "JAX_LOG_COMPILES": "1",
         "JAX_COMPILATION_CACHE_DIR": str(jax.config.jax_compilation_cache_dir)}
  done = subprocess.run([sys.executable, "-m", module, *argv], capture_output=True, text=True, timeout=300,
                        env=env, check=False)
  lines = done.stderr.strip().splitlines()
  assert done.returncode == 2 and len(lines) == 1, done.stderr[-2000:]
  assert lines[0].startswith(f"{module}: error: "), lines
  assert done.stdout == "" and sorted(os.listdir(tmp_path)) == ["agent"]
