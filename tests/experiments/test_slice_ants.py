"""experiments/slice_ants.py refuses bad input before anything is compiled (its run takes CPU minutes: its
figures are committed in experiments/results/slice/, not re-made here)."""

import importlib

import pytest



def _script():
  return importlib.import_module("experiments.slice_ants")


@pytest.mark.parametrize("change, message", [
    (["--rounds", "0"], "--rounds must be in [1, 1000], got 0"),
    (["--games-per-round", "8"], "--games-per-round must be in [16, 65536], got 8"),
    (["--episode-steps", "50"], "--episode-steps must be in [66, 500], got 50"),
])
def test_bad_input_exits_2_with_one_line_and_writes_nothing(tmp_path, capsys, change, message):
  out = tmp_path / "out"
  assert _script().main(["--out", str(out)] + change) == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert err == [f"slice_ants: error: {message}"], err
  assert not out.exists()


def test_an_out_that_is_a_file_is_refused(tmp_path, capsys):
  out = tmp_path / "file"
  out.write_text("keep me")
  assert _script().main(["--out", str(out)]) == 2
  assert "is not a folder" in capsys.readouterr().err and out.read_text() == "keep me"
