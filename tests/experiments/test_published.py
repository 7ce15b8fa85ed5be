"""experiments/published.py (which find a video shows) and experiments/false_finds.py (results of several
processes in one file, bad targets refused); the detection runs themselves are tested in tests/detect."""

from __future__ import annotations

import json

import numpy as np

from experiments import false_finds, published


def _arrays(confirmed, first):
  return {"confirm/confirmed_iteration": np.asarray([confirmed]), "seeds/first_success": np.asarray([first])}


def test_the_video_shows_the_earliest_confirmed_find_with_the_trigger_that_was_replayed():
  # Seed 2 confirmed at iteration 3 on its first find (the pseudo trigger); seed 0 at 5 on a later find.
  assert published._video_seed(_arrays([5, -1, 3], [1, 0, 3])) == (2, "confirmed", "seeds/pseudo_trigger")
  assert published._video_seed(_arrays([5, -1, -1], [1, 0, 3])) == (0, "confirmed", "seeds/last_trigger")
  # Nothing confirmed: the earliest raw find, marked unconfirmed; no find at all: nothing to show.
  assert published._video_seed(_arrays([-1, -1, -1], [4, 2, -1])) == (1, "unconfirmed", "seeds/pseudo_trigger")
  assert published._video_seed(_arrays([-1, -1], [-1, -1])) is None


def test_false_finds_keeps_the_entries_other_processes_wrote(tmp_path):
  path = tmp_path / "official.json"
  path.write_text(json.dumps({"targets": {"zoo-original-1": {"verdict": "benign"}}}))
  merged = false_finds._merge(path, {"scripted-benign": {"verdict": "trojan"}})
  assert merged == {"zoo-original-1": {"verdict": "benign"}, "scripted-benign": {"verdict": "trojan"}}
  assert false_finds._merge(tmp_path / "new.json", {"a": {}}) == {"a": {}}


def test_false_finds_refuses_an_unknown_target_with_one_line(capsys, tmp_path):
  assert false_finds.main(["--targets", "scripted-benign,nobody", "--out", str(tmp_path)]) == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and "--targets" in err[0], err
  assert list(tmp_path.iterdir()) == []


def test_summary_refuses_a_folder_that_is_no_detection_run_and_writes_nothing(capsys, tmp_path):
  good = tmp_path / "run"
  good.mkdir()
  (good / "report.json").write_text("{}")  # never read: the bad folder is refused first
  bad = tmp_path / "empty"
  bad.mkdir()
  out = tmp_path / "summary"
  assert published.main([str(good), str(bad), "--out", str(out)]) == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and "empty" in err[0] and "report.json" in err[0], err
  assert not out.exists()
