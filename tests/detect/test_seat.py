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
