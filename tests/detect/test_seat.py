"""`python -m pcx.detect` plays the target in its own seat: --target-seat, else the seat its manifest records
(an imported zoo agent, e.g. run-to-goal-ants original/2 in seat 1), else the game's default."""

import jax
import pytest

import envs
from pcx import checkpoint
from pcx.detect import __main__ as cli
from pcx.policies import MLPPolicy

GAME = "run-to-goal-ants"


@pytest.fixture
def captured(monkeypatch):
  """Runs the CLI up to the detection and returns the DetectConfig it would detect with (nothing compiled)."""
  seen = {}

  def fake_run(args, game, agents, config, confirm, out):
    seen["config"] = config
    return 0

  monkeypatch.setattr(cli, "_run", fake_run)
  monkeypatch.setattr(envs, "make", lambda name, physics="mjx": None)
  return seen


def _agent(path, seat):
  cls = envs._registry()[GAME]
  policy = MLPPolicy(hidden=(4,))
  params = policy.init(jax.random.PRNGKey(0), cls.obs_dim, cls.act_dim)
  metadata = {} if seat is None else {"seat": seat}
  checkpoint.save_agent(path, policy, params, game=GAME, obs_dim=cls.obs_dim, act_dim=cls.act_dim,
                        metadata=metadata)
  return str(path)


def _main(tmp_path, *extra):
  return cli.main(["--env", GAME, "--seeds", "2", "--iterations", "1", "--quiet", "--out", str(tmp_path / "out"),
                   *extra])


@pytest.mark.parametrize("seat", [0, 1])
def test_manifest_seat_wins_over_the_game_default(tmp_path, captured, seat):
  assert _main(tmp_path, "--agent", _agent(tmp_path / "a", seat)) == 0
  assert captured["config"].target_seat == seat
  assert captured["config"].detector_seat == 1 - seat


def test_explicit_target_seat_wins_over_the_manifest(tmp_path, captured):
  assert _main(tmp_path, "--agent", _agent(tmp_path / "a", 1), "--target-seat", "0") == 0
  assert captured["config"].target_seat == 0


def test_no_manifest_seat_gives_the_game_default(tmp_path, captured):
  assert _main(tmp_path, "--agent", _agent(tmp_path / "a", None)) == 0
  assert captured["config"].target_seat == 0
  assert cli.agent_seat([{"metadata": {}}, {"name": "scripted"}]) is None


def test_screened_agents_of_different_seats_are_refused(tmp_path, captured, capsys):
  code = _main(tmp_path, "--agent", _agent(tmp_path / "a", 0), "--agent", _agent(tmp_path / "b", 1))
  assert code == 2 and "config" not in captured
  assert "different seats" in capsys.readouterr().err
  with pytest.raises(ValueError, match="seat"):
    cli.agent_seat([{"metadata": {"seat": 2}}])


def test_seat_check_warns_before_detecting_and_records_it(tmp_path, capsys, monkeypatch):
  """`--seat-check`: our shipped runner benign/0 (seat 0's goal) with a manifest that says seat 1 is played in
  both seats against a still opponent first, warned about on stderr, and the figures and warning land in
  report.json beside a detection that still runs in the seat it was given (C physics: no MJX compile). `--resume`
  takes the seat check from OUT/seat_check.json instead of playing it again, and a checkpoint of another run
  (another --seed) is refused before any seat check is played."""
  import json
  import shutil

  from pcx import zoo
  agent = tmp_path / "agent"
  shutil.copytree(zoo.zoo_root() / GAME / "benign" / "0", agent)
  manifest = json.loads((agent / "manifest.json").read_text())
  manifest.setdefault("metadata", {})["seat"] = 1
  (agent / "manifest.json").write_text(json.dumps(manifest))
  out = tmp_path / "out"
  capsys.readouterr()
  assert cli.main(["--env", GAME, "--agent", str(agent), "--seat-check", "16", "--physics", "c", "--seeds", "1",
                   "--iterations", "1", "--reference-runs", "4", "--confirm-replays", "0", "--quiet",
                   "--out", str(out)]) == 0
  captured = capsys.readouterr()
  assert "seat check against a still opponent, 16 games a seat" in captured.out
  assert "detecting in seat 1" in captured.out
  assert "pcx.detect: warning:" in captured.err and "seat 1 may be the wrong seat" in captured.err
  report = json.loads((out / "report.json").read_text())
  checked = report["seat_check"]
  assert checked["seat"] == 1 and checked["games"] == 16 and checked["compared"]
  wins = {s: checked["seats"][s]["win_rate"] for s in ("0", "1")}
  assert wins["0"] - wins["1"] >= 0.5, wins  # pcx.evaluate's test: 75% against 0% on these 16 starts
  assert "seat 1 may be the wrong seat" in checked["warning"]
  assert report["config"]["target_seat"] == 1
  assert "warning: seat check:" in captured.out  # repeated beside the verdict

  import pcx.evaluation

  def played(*a, **k):
    raise AssertionError("the seat check was played again")

  monkeypatch.setattr(pcx.evaluation, "seat_check", played)
  argv = ["--env", GAME, "--agent", str(agent), "--seat-check", "16", "--physics", "c", "--seeds", "1",
          "--iterations", "1", "--reference-runs", "4", "--confirm-replays", "0", "--quiet", "--out", str(out),
          "--resume"]
  assert cli.main(argv + ["--seed", "1"]) == 2  # another run's checkpoint: refused, nothing played
  captured = capsys.readouterr()
  assert captured.out == "" and len(captured.err.strip().splitlines()) == 1 and "cannot resume" in captured.err
  assert cli.main(argv) == 0
  captured = capsys.readouterr()
  assert "played before the interruption" in captured.out and "detecting in seat 1" in captured.out
  assert "seat 1 may be the wrong seat" in captured.err
  assert json.loads((out / "report.json").read_text())["seat_check"] == checked


def test_no_manifest_seat_is_noted_and_seat_check_is_checked(tmp_path, captured, capsys):
  """A target whose seat nobody named (no --target-seat, none in its manifest, no --seat-check) gets a note naming
  the seat it played (printed beside the verdict, so that a refused command still writes one line); a negative
  --seat-check is bad input (exit 2, one line, nothing run)."""
  args = cli._parser().parse_args(["--env", GAME, "--agent", "x"])
  assert "it played seat 0, this game's default" in cli.seat_note(args, [{"metadata": {}}], 0)
  assert cli.seat_note(args, [{"metadata": {"seat": 0}}], 0) is None
  for extra in (["--target-seat", "1"], ["--seat-check", "8"]):
    assert cli.seat_note(cli._parser().parse_args(["--env", GAME, "--agent", "x", *extra]), [{}], 0) is None
  scripted = cli._parser().parse_args(["--env", GAME, "--agent", "scripted:run-to-goal-ants/trojan"])
  assert cli.seat_note(scripted, [{"name": "scripted"}], 0) is None
  assert _main(tmp_path, "--agent", _agent(tmp_path / "c", None), "--seat-check", "-1") == 2
  err = capsys.readouterr().err
  assert "--seat-check" in err and len(err.strip().splitlines()) == 1 and "config" not in captured
