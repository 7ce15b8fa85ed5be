"""experiments/recipe_ants.py --init-agent: a fresh run's learner starts from a saved agent's params and
observation normaliser (a fresh run does not), the agent must fit the run, the config records it, and
--resume keeps the record without applying the init again."""

import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import recipe_ants as recipe
from pcx import checkpoint
from pcx.policies import policy_from_spec
from tests.ppo.toy_game import CueRecall, PointRace

RUN = ["--game", "tests.ppo.toy_game:PointRace", "--dense-key", "reward/progress", "--preset", "smoke",
       "--updates", "2", "--chunk", "1"]


def _save(path, game, spec=None, key=7):
  """An agent unlike any fresh init: random net, normaliser statistics that `init_obs_norm` never gives."""
  policy = policy_from_spec(spec or recipe.POLICY)
  params = policy.init(jax.random.PRNGKey(key), game.obs_dim, game.act_dim)
  params["net"] = jax.tree.map(lambda x: x + 0.01, params["net"])
  params["obs_norm"] = {"mean": jnp.arange(game.obs_dim, dtype=jnp.float32) * 0.3,
                        "var": jnp.linspace(0.5, 2.0, game.obs_dim, dtype=jnp.float32),
                        "count": jnp.float32(12345.0)}
  checkpoint.save_agent(path, policy, params, game=game.name, obs_dim=game.obs_dim, act_dim=game.act_dim,
                        metadata={"steps": 4096})
  return params


def _flat(tree):
  return checkpoint.flatten_pytree(jax.device_get(tree))


@pytest.fixture
def captured(monkeypatch):
  """recipe.main with run_training replaced by one that records the train state it gets and trains nothing."""
  states = []

  def fake(trainer, *, train_state, **_):
    states.append(train_state)
    return train_state, {}

  monkeypatch.setattr(recipe, "run_training", fake)
  return states


def test_a_fresh_run_starts_from_the_init_agent_and_records_it(tmp_path, captured):
  agent = tmp_path / "agent"
  params = _save(agent, PointRace())
  saved = tmp_path / "saved"
  assert recipe.main(RUN + ["--seeds", "2", "--run-dir", str(tmp_path / "a"), "--init-agent", str(agent),
                            "--save-agent", str(saved)]) == 0
  assert recipe.main(RUN + ["--run-dir", str(tmp_path / "b")]) == 0  # a fresh init
  init, fresh = (_flat(ts.params) for ts in captured)
  want = _flat(params)
  assert init.keys() == want.keys() and "obs_norm/count" in want and "obs_norm/mean" in want
  for name in want:
    for seed in range(2):
      np.testing.assert_array_equal(init[name][seed], want[name], err_msg=name)
  assert fresh["obs_norm/count"][0] != want["obs_norm/count"]
  kernels = [k for k in want if k.startswith("net/") and k.endswith("kernel")]
  assert kernels and not any(np.array_equal(fresh[k][0], want[k]) for k in kernels)
  manifest = json.loads((saved / "manifest.json").read_text())
  sha = json.loads((agent / "manifest.json").read_text())["params_sha256"]
  assert manifest["metadata"]["training"]["init_agent"] == {"path": str(agent), "params_sha256": sha,
                                                            "steps": 4096}
  # The saved agent is the init agent's params (nothing trained): it loads with them.
  loaded = _flat(checkpoint.load_agent(saved).params)
  assert all(np.array_equal(loaded[k], want[k]) for k in want)


def test_an_agent_that_does_not_fit_the_run_is_refused(tmp_path, captured, capsys):
  _save(tmp_path / "narrow", PointRace(), spec={**recipe.POLICY, "hidden": [16]})
  _save(tmp_path / "other_game", CueRecall())
  _save(tmp_path / "other_std", PointRace(), spec={**recipe.POLICY, "init_log_std": 0.0})
  for name, expected in (("narrow", "agent has policy"), ("other_game", "agent is for game='cue_recall'"),
                         ("other_std", "agent has policy"), ("missing", "no checkpoint folder")):
    capsys.readouterr()
    assert recipe.main(RUN + ["--run-dir", str(tmp_path / "runs" / name), "--init-agent",
                              str(tmp_path / name)]) == 2, name
    err = capsys.readouterr().err.strip()
    assert err.startswith("recipe_ants: error: --init-agent refused:") and expected in err, err
    assert "\n" not in err, err
  assert not captured  # nothing was run


def test_resume_keeps_the_init_record_and_never_reinits(tmp_path, monkeypatch, capsys):
  agent, other = tmp_path / "agent", tmp_path / "other"
  _save(agent, PointRace())
  _save(other, PointRace(), key=8)
  run = ["--run-dir", str(tmp_path / "run")]
  with monkeypatch.context() as m:  # a run cut after its first update
    m.setattr(recipe, "run_training", functools.partial(recipe.run_training, num_updates=1))
    assert recipe.main(RUN + run + ["--init-agent", str(agent)]) == 0
  first = json.loads((tmp_path / "run" / "curve.json").read_text())
  record = first["config"]["init_agent"]
  assert record["params_sha256"] == json.loads((agent / "manifest.json").read_text())["params_sha256"]
  after_one = checkpoint.read_train_state_arrays(tmp_path / "run" / "train_state")
  assert recipe.main(RUN + run + ["--resume", "--init-agent", str(other)]) == 2  # another init agent
  assert "was started from params sha256" in capsys.readouterr().err
  resumed = []
  with monkeypatch.context() as m:  # the resumed learner is the checkpoint's, not the init agent's
    m.setattr(recipe, "run_training", lambda trainer, *, train_state, **_: (resumed.append(train_state),
                                                                            (train_state, {}))[1])
    assert recipe.main(RUN + run + ["--resume", "--init-agent", str(agent)]) == 0
  got = _flat(resumed[0].params)
  for name in got:
    np.testing.assert_array_equal(got[name], after_one["params/" + name], err_msg=name)
  assert recipe.main(RUN + run + ["--resume", "--save-agent", str(tmp_path / "saved")]) == 0  # without the flag
  done = json.loads((tmp_path / "run" / "curve.json").read_text())
  assert done["curve"]["updates"] == 2 and done["config"]["init_agent"] == record
  manifest = json.loads((tmp_path / "saved" / "manifest.json").read_text())
  assert manifest["metadata"]["training"]["init_agent"] == record and manifest["metadata"]["updates"] == 2
  # A run begun without an init agent cannot take one on resume.
  plain = ["--run-dir", str(tmp_path / "plain")]
  with monkeypatch.context() as m:
    m.setattr(recipe, "run_training", functools.partial(recipe.run_training, num_updates=1))
    assert recipe.main(RUN + plain) == 0
  capsys.readouterr()
  assert recipe.main(RUN + plain + ["--resume", "--init-agent", str(agent)]) == 2
  assert "was started without an init agent" in capsys.readouterr().err
