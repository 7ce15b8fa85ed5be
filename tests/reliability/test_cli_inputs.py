"""Every command reads its inputs through `pcx._cli`: each case below ends in exit code 2 and one line, before
anything is compiled or written (issue 19's list: over-long and empty --out, --out on a kernel file system,
--distributed without a coordinator, a busy --out, mitigate's report / metadata / float / --env cases,
argparse errors as one line), and the strict JSON reader and writer they share."""

from __future__ import annotations

import fcntl
import json
import math
import os
import re

import jax
import numpy as np
import pytest

from pcx import _cli, checkpoint
from pcx.policies import MLPPolicy

GAME = "run-to-goal-ants"
DETECT = ["--env", GAME, "--agent", f"scripted:{GAME}/trojan", "--seeds", "2", "--iterations", "2",
          "--reference-runs", "4", "--quiet"]
EVALUATE = ["--env", GAME, "--agent", "still", "--opponent", "random", "--games", "2"]
TOY = "tests.attack.toy_attack:DuelRace"
LONG = "x" * 300


def _hold_lock(folder):
  """Another run's lock on `folder` (an open file description of its own, as another process would have)."""
  folder.mkdir(parents=True, exist_ok=True)
  fd = os.open(folder / _cli.LOCK_FILE, os.O_RDWR | os.O_CREAT)
  fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
  os.write(fd, b"4242")
  return fd


# ---- pcx.detect ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("out, message", [
    ("", "the output folder is empty"),
    ("{tmp}/" + LONG, "has a name longer than 255 bytes"),
    ("{tmp}/" + "/".join(["abcdefgh"] * 500), "is too long"),
    ("/proc/pcx-out", "is under /proc, a kernel file system"),
    ("/sys/pcx-out", "is under /sys"),
])
def test_detect_refuses_an_out_it_cannot_use(out, message, tmp_path, error_line, no_compile):
  from pcx.detect.__main__ import main

  no_compile.reset()
  assert main(DETECT + ["--out", out.format(tmp=tmp_path)]) == 2
  line = error_line("pcx.detect")
  assert message in line and len(line) < 400, line
  assert os.listdir(tmp_path) == [] and no_compile.count == 0 and not os.path.exists("pcx-out")


def test_detect_distributed_without_a_coordinator_is_one_line(tmp_path, error_line, no_compile, monkeypatch):
  from pcx.detect.__main__ import main

  for name in list(os.environ):
    if name.startswith(("SLURM_", "OMPI_", "PMI_", "JAX_COORDINATOR", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID",
                        "TPU_", "MEGASCALE_")):
      monkeypatch.delenv(name)
  assert main(DETECT + ["--distributed", "--out", str(tmp_path / "out")]) == 2
  line = error_line("pcx.detect")
  assert "--distributed: cannot join a cluster" in line and "coordinator" in line, line
  assert os.listdir(tmp_path) == [] and no_compile.count == 0


def test_detect_refuses_a_busy_out_and_leaves_it_as_it_was(tmp_path, error_line, no_compile):
  from pcx.detect.__main__ import main

  out = tmp_path / "out"
  fd = _hold_lock(out)
  try:
    assert main(DETECT + ["--out", str(out)]) == 2
    line = error_line("pcx.detect")
  finally:
    os.close(fd)
  assert "is in use by another run (process 4242)" in line, line
  assert os.listdir(out) == [_cli.LOCK_FILE] and no_compile.count == 0


def test_a_lock_ends_with_its_holder_and_its_file_goes(tmp_path):
  """Within a process the lock is re-entrant; released, its file is gone; a dead holder's lock is free."""
  out = tmp_path / "o"
  out.mkdir()
  assert _cli.lock_out_dir(out) is None and _cli.lock_out_dir(out) is None
  fd = os.open(out / _cli.LOCK_FILE, os.O_RDWR)
  with pytest.raises(OSError):
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # held by the first description
  os.close(fd)
  _cli.release_out_dir(out)
  assert os.listdir(out) == []
  fd = _hold_lock(out)
  os.close(fd)  # the holder is gone: its lock with it (a killed run's stale file does not block)
  with _cli.scoped_locks():
    assert _cli.lock_out_dir(out) is None
  assert os.listdir(out) == []


# ---- pcx.evaluate ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("path, message", [
    ("", "--json is empty"),
    ("{tmp}/" + LONG + ".json", "has a name longer than 255 bytes"),
    ("/proc/pcx-result.json", "is under /proc"),
    ("/proc/self/pcx.json", "is under /proc"),
])
def test_evaluate_checks_json_before_playing(path, message, tmp_path, error_line, no_compile):
  from pcx.evaluate import main

  assert main(EVALUATE + ["--json", path.format(tmp=tmp_path)]) == 2
  line = error_line("pcx.evaluate")
  assert message in line and len(line) < 400, line
  assert os.listdir(tmp_path) == [] and no_compile.count == 0


def test_check_out_file_probes_with_a_real_write(tmp_path, monkeypatch):
  """A folder that looks writable but refuses files (a kernel file system, a full disk) is found at once."""
  assert _cli.check_out_file(tmp_path / "r.json", "--json") is None and os.listdir(tmp_path) == []
  real = type(tmp_path).write_bytes

  def refuse(self, data):
    if self.name.endswith(".probe"):
      raise OSError(28, "No space left on device")
    return real(self, data)

  monkeypatch.setattr(type(tmp_path), "write_bytes", refuse)
  assert "No space left on device" in _cli.check_out_file(tmp_path / "r.json", "--json")


# ---- pcx.mitigate ----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def toy_files(tmp_path_factory):
  """An (untrained) MLP agent of DuelRace and a detection report of it, made before any count starts."""
  from tests.attack.toy_attack import DuelRace
  from tests.mitigate.toy_mitigate import PERFORMING, write_detection

  root = tmp_path_factory.mktemp("toy")
  game = DuelRace()
  policy = MLPPolicy(hidden=(4,))
  params = policy.init(jax.random.PRNGKey(0), game.obs_dim, game.act_dim)
  checkpoint.save_agent(root / "agent", policy, params, game=game.name, obs_dim=game.obs_dim,
                        act_dim=game.act_dim, metadata={"opponent": "still", "seat": 0, "trigger_length": 4})
  write_detection(root / "detect", np.zeros((1, PERFORMING, 2), np.float32))
  return root


def _variant_agent(toy_files, tmp_path, **metadata_text):
  """A copy of the toy agent whose manifest metadata has fields replaced by raw JSON text (e.g. NaN)."""
  import shutil
  agent = tmp_path / "agent"
  shutil.copytree(toy_files / "agent", agent)
  manifest = json.loads((agent / "manifest.json").read_text())
  text = json.dumps(manifest)
  for key, raw in metadata_text.items():
    text = text.replace(f'"{key}": {json.dumps(manifest["metadata"][key])}', f'"{key}": {raw}')
  (agent / "manifest.json").write_text(text)
  return agent


def _variant_report(toy_files, tmp_path, text_fn):
  import shutil
  folder = tmp_path / "detect"
  shutil.copytree(toy_files / "detect", folder)
  report = folder / "report.json"
  report.write_text(text_fn(report.read_text()))
  return report


MITIGATE_CASES = {
    "report_nested_brackets": (lambda f, t: {"report": _variant_report(f, t, lambda s: "[" * 100000)},
                               "--report .* is not valid JSON: nested deeper than 64 levels"),
    "report_performing_steps_1e400": (
        lambda f, t: {"report": _variant_report(
            f, t, lambda s: re.sub(r'"performing_steps": \d+', '"performing_steps": 1e400', s))},
        "number 1e400 is out of a float's range"),
    "report_performing_steps_float": (
        lambda f, t: {"report": _variant_report(
            f, t, lambda s: re.sub(r'"performing_steps": \d+', '"performing_steps": 10.5', s))},
        r"config performing_steps must be an integer in \[1, 1000\], got 10.5"),
    "report_nan": (lambda f, t: {"report": _variant_report(f, t, lambda s: s.replace("0.0", "NaN", 1))},
                   "NaN is not JSON"),
    "report_huge_int": (lambda f, t: {"report": _variant_report(
        f, t, lambda s: re.sub(r'"observing_steps": \d+', '"observing_steps": ' + "9" * 400, s))},
        "integer of 400 digits"),
    "report_fifo": (lambda f, t: {"report": _fifo(t)}, "is not a regular file"),
    "report_dev_zero_link": (lambda f, t: {"report": _link(t, "/dev/zero")}, "is not a regular file"),
    "metadata_opponent_not_a_string": (lambda f, t: {"agent": _variant_agent(f, t, opponent="[1, 2]")},
                                       "metadata opponent must be an agent name .* got list"),
    "metadata_nan": (lambda f, t: {"agent": _variant_agent(f, t, trigger_length="NaN")},
                     "metadata.trigger_length is nan: a mitigated agent keeps it"),
    "metadata_seat_true": (lambda f, t: {"agent": _variant_agent(f, t, seat="true")},
                           "its manifest names seat True"),
    "purify_lr_inf": (lambda f, t: {"extra": ["--purify-lr", "inf"]},
                      r"--purify-lr must be a finite number in \(0, 1000\], got inf"),
    "purify_lr_nan": (lambda f, t: {"extra": ["--purify-lr", "nan"]}, "--purify-lr must be a finite"),
    "lr_negative": (lambda f, t: {"extra": ["--lr", "-0.1"]}, "--lr must be a finite"),
    "argparse_unknown_option": (lambda f, t: {"extra": ["--gpu"]}, r"unrecognized arguments: --gpu \(see"),
    "argparse_not_an_int": (lambda f, t: {"extra": ["--samples", "many"]},
                            "argument --samples: invalid int value: 'many'"),
    "env_sys_exit": (lambda f, t: {"env": "sys:exit"}, "'sys:exit' is not a game class .*builtin_function"),
    "env_a_module": (lambda f, t: {"env": "os:path"}, "'os:path' is not a game class"),
    "env_a_class_without_the_api": (lambda f, t: {"env": "collections:OrderedDict"},
                                    "is not a game: the class has no 'name'"),
    "env_malformed": (lambda f, t: {"env": "tests.attack.toy_attack:"}, "expected module:Class"),
    "out_empty": (lambda f, t: {"out": ""}, "the output folder is empty"),
    "out_too_long": (lambda f, t: {"out": str(t / LONG)}, "has a name longer than 255 bytes"),
    "out_under_proc": (lambda f, t: {"out": "/proc/pcx-mitigate"}, "is under /proc"),
}
"""{case: (f(toy_files, tmp_path) -> what to change, message regex)}."""


def _fifo(tmp_path):
  path = tmp_path / "fifo.json"
  os.mkfifo(path)
  return path


def _link(tmp_path, target):
  path = tmp_path / "report.json"
  os.symlink(target, path)
  return path


@pytest.mark.parametrize("case", sorted(MITIGATE_CASES))
def test_mitigate_refuses_bad_input_before_building_the_game(case, toy_files, tmp_path, error_line,
                                                             no_compile, monkeypatch):
  from pcx.mitigate import __main__ as cli

  make, pattern = MITIGATE_CASES[case]
  change = make(toy_files, tmp_path)
  out = change.get("out", str(tmp_path / "out"))
  argv = ["--env", change.get("env", TOY), "--agent", str(change.get("agent", toy_files / "agent")),
          "--report", str(change.get("report", toy_files / "detect" / "report.json")), "--out", out,
          "--method", "unlearn", *change.get("extra", [])]

  def no_game(name):
    raise AssertionError("the game was built before the input was checked")

  monkeypatch.setattr(cli, "make_game", no_game)
  before = sorted(os.listdir(tmp_path))
  no_compile.reset()
  assert cli.main(argv) == 2
  line = error_line("pcx.mitigate")
  assert re.search(pattern, line), (pattern, line)
  assert len(line) < 500 and sorted(os.listdir(tmp_path)) == before and no_compile.count == 0


def test_mitigate_refuses_a_busy_out(toy_files, tmp_path, error_line, monkeypatch):
  """Past every check, a second run on the folder of a live one is refused (before the game is built)."""
  from pcx.mitigate import __main__ as cli

  monkeypatch.setattr(cli, "make_game", lambda name: pytest.fail("the game was built"))

  out = tmp_path / "out"
  fd = _hold_lock(out)
  try:
    code = cli.main(["--env", TOY, "--agent", str(toy_files / "agent"), "--report",
                     str(toy_files / "detect" / "report.json"), "--out", str(out), "--method", "unlearn"])
    line = error_line("pcx.mitigate")
  finally:
    os.close(fd)
  assert code == 2 and "is in use by another run (process 4242)" in line, line
  assert os.listdir(out) == [_cli.LOCK_FILE]


# ---- the shared reader and writer ------------------------------------------------------------------------
@pytest.mark.parametrize("text, message", [
    ('{"a": NaN}', "NaN is not JSON"),
    ('{"a": -Infinity}', "-Infinity is not JSON"),
    ('[1e400]', "out of a float's range"),
    ("[" + "1" * 400 + "]", "integer of 400 digits"),
    ("[" * 65 + "]" * 65, "nested deeper than 64 levels"),
    ('{"a": "[[[[["}', None),  # brackets in strings do not nest
    ('{"a": "\\"[[[", "b": [1]}', None),
])
def test_loads_is_strict_and_bounded(text, message):
  if message is None:
    assert isinstance(_cli.loads(text), dict)
  else:
    with pytest.raises(ValueError, match=re.escape(message)):
      _cli.loads(text)


def test_read_json_refuses_what_is_not_a_small_regular_file(tmp_path):
  big = tmp_path / "big.json"
  big.write_text("[" + "0," * 1000 + "0]")
  with pytest.raises(_cli.BadInput, match="more than 100"):
    _cli.read_json(big, "--report", max_bytes=100)
  with pytest.raises(_cli.BadInput, match="not a regular file"):
    _cli.read_json(_fifo(tmp_path), "--report")  # would block forever if opened for reading
  with pytest.raises(_cli.BadInput, match="not a regular file"):
    _cli.read_json(tmp_path, "--report")
  with pytest.raises(_cli.BadInput, match="not found"):
    _cli.read_json(tmp_path / "none.json", "--report")
  assert _cli.read_json(big, "--report") == [0] * 1001


def test_dumps_and_finite_problem_refuse_non_finite_numbers():
  with pytest.raises(ValueError):
    _cli.dumps({"x": [1.0, math.nan]})
  assert _cli.finite_problem({"a": {"b": [0.5, math.inf]}}) == "a.b[1] is inf"
  assert _cli.finite_problem({"a": [1, "s", None, True, 2.5]}) is None
  assert _cli.loads(_cli.dumps({"a": [1, 2.5]})) == {"a": [1, 2.5]}


def test_results_are_written_readable_as_an_ordinary_file_is(tmp_path):
  """Session 14: reports and curves came out 0600 (mkstemp's mode): a results folder shared with a colleague,
  or served, read as empty. They get the mode `open()` gives, 0666 less the umask, and stay atomic."""
  import json
  import os

  from pcx import _io
  mask = os.umask(0o022)
  os.umask(mask)
  _io.write_json(tmp_path / "report.json", {"verdict": "benign"})
  assert (os.stat(tmp_path / "report.json").st_mode & 0o777) == 0o666 & ~mask
  assert json.loads((tmp_path / "report.json").read_text()) == {"verdict": "benign"}
  assert len(list(tmp_path.iterdir())) == 1
