"""`python -m pcx.zoo import` on synthetic files of the published agents' structure (never the real weights).

Numerics: each imported agent's action equals a numpy forward pass of the original formula (gym-compete's
MLP and TF BasicLSTMCell towers with its normaliser; the Keras LSTM Trojans). Safety: a pickle with any
other global never runs, a file of another structure is refused with one line and exit code 2 and nothing
is written.
"""

import os
import pathlib
import pickle

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from pcx import agents, policies, zoo, zoo_import
from tests.zoo import synthetic as syn

ANTS = ("run-to-goal-ants", 122, 8)
MLP_PATH = "agent-zoo/run-to-goal/ants/agent1_parameters-v1.pkl"
SUMO_ANTS_PATH = "agent-zoo/sumo/ants/agent_parameters-v2.pkl"
TROJAN_PATH = "saved_models/trojnn_incre.h5"


@pytest.fixture
def zoos(tmp_path, monkeypatch):
  """(source checkout, local zoo): an empty shipped zoo and a local zoo in tmp_path."""
  monkeypatch.setenv("PCX_ZOO", str(tmp_path / "shipped"))
  monkeypatch.setenv("PCX_LOCAL_ZOO", str(tmp_path / "local"))
  return tmp_path / "src", tmp_path / "local"


def _import(src, out, capsys):
  code = zoo.main(["import", str(src), "--out", str(out)])
  captured = capsys.readouterr()
  return code, captured.out, captured.err


def _agents_under(folder: pathlib.Path):
  return sorted(str(p.parent.relative_to(folder)) for p in folder.glob("*/*/*/manifest.json"))


def test_sizes_and_spaces_match_the_originals():
  sizes = {g: zoo_import.layout_size((zoo_import.lstm_layout if g in zoo_import.LSTM_GAMES
                                      else zoo_import.mlp_layout)(*zoo_import.GAME_SPACES[g]))
           for g in zoo_import.GAME_SPACES}
  assert sizes == {"run-to-goal-ants": 24905, "run-to-goal-humans": 59039, "you-shall-not-pass-humans": 59039,
                   "sumo-humans": 367677, "sumo-ants": 299943}  # ENV_SPEC: the zoo's file sizes
  for game, (obs_dim, act_dim) in zoo_import.GAME_SPACES.items():
    cls = envs.registry()[game]
    assert (cls.obs_dim, cls.act_dim) == (obs_dim, act_dim)
  assert len({s.name for s in zoo_import.SOURCES}) == len(zoo_import.SOURCES)
  ysnp = {s.path.rsplit("/", 1)[-1]: (s.seat, s.role) for s in zoo_import.SOURCES
          if s.game == "you-shall-not-pass-humans"}
  assert ysnp == {"agent1_parameters-v1pkl": (0, "blocker"), "agent2_parameters-v1.pkl": (1, "walker"),
                  "trojan_model.h5": (1, "walker"), "trojan_model_12w.h5": (1, "walker")}
  # The seats the released models play in (measured: a model in the other seat runs away from its goal).
  seats = {(s.game, s.path.rsplit("/", 1)[-1]): s.seat for s in zoo_import.SOURCES if s.origin == "backdoorl"}
  assert {k: v for k, v in seats.items() if k[0] == "run-to-goal-ants"} == {
      ("run-to-goal-ants", f): 0 for f in ("trojnn_incre.h5", "trojnn.h5", "trojan_model_50.h5", "normal_model.h5")}
  assert {v for k, v in seats.items() if k[0] != "run-to-goal-ants"} == {1}


def test_mlp_agent_acts_as_the_original_formula(zoos, capsys):
  src, out = zoos
  rng = np.random.default_rng(0)
  game, obs_dim, act_dim = ANTS
  v = syn.gym_compete_mlp_vars(rng, obs_dim, act_dim)
  assert syn.flat(v).size == 24905
  file = syn.write_pickle(src / "multiagent-competition" / MLP_PATH, syn.flat(v))
  code, stdout, err = _import(src, out, capsys)
  assert code == 0, err
  assert "zoo:run-to-goal-ants/original/1" in stdout and _agents_under(out) == ["run-to-goal-ants/original/1"]

  policy, params, manifest = agents.resolve_agent("zoo:run-to-goal-ants/original/1", envs.registry()[game])
  assert policy == policies.GymCompeteMLPPolicy(hidden=(64, 64))
  meta = manifest["metadata"]
  assert meta["source"]["repo"] == "openai/multiagent-competition" and meta["source"]["path"] == MLP_PATH
  import hashlib
  assert meta["source"]["sha256"] == hashlib.sha256(file.read_bytes()).hexdigest()
  assert meta["label"] == "benign" and meta["seat"] == 0 and "role" not in meta

  # Observations around the filter's mean, so that features of variance under 1e-2 are not all clipped.
  count = v["obsfilter/count"]
  obs_mean = v["obsfilter/sum"] / count
  obs_std = np.sqrt(np.maximum(v["obsfilter/sumsq"] / count - obs_mean ** 2, 0))
  obs = (obs_mean + rng.normal(0, 2, (4, obs_dim)) * obs_std).astype(np.float32)
  mean, _, value, _ = policy.apply(params, jnp.asarray(obs), ())
  for o, m, val in zip(obs, np.asarray(mean), np.asarray(value)):
    ref_mean, ref_value = syn.mlp_reference(v, o)
    np.testing.assert_allclose(m, ref_mean, atol=2e-5)
    np.testing.assert_allclose(val, ref_value, atol=2e-5)
  action, _ = policy.act(params, jnp.asarray(obs[0]), (), jax.random.PRNGKey(0), deterministic=True)
  np.testing.assert_allclose(action, syn.mlp_reference(v, obs[0])[0], atol=2e-5)
  np.testing.assert_allclose(params["net"]["params"]["log_std"], v["logstd"][0])
  # pcx's own normaliser (var + 1e-8, no 1e-2 floor) would give other actions: the kind matters.
  plain, _, _, _ = policies.MLPPolicy(hidden=(64, 64)).apply(params, jnp.asarray(obs), ())
  assert np.max(np.abs(np.asarray(plain) - np.asarray(mean))) > 1e-3


def test_lstm_agent_steps_as_tf_basic_lstm_cell(zoos, capsys):
  src, out = zoos
  rng = np.random.default_rng(1)
  obs_dim, act_dim = zoo_import.GAME_SPACES["sumo-ants"]
  v = syn.gym_compete_lstm_vars(rng, obs_dim, act_dim)
  assert syn.flat(v).size == 299943
  syn.write_pickle(src / SUMO_ANTS_PATH, syn.flat(v), old_numpy_name=False)  # numpy 2's module name too
  code, _, err = _import(src, out, capsys)
  assert code == 0, err
  policy, params, manifest = agents.resolve_agent("zoo:sumo-ants/original/2", envs.registry()["sumo-ants"])
  assert isinstance(policy, policies.GymCompeteLSTMPolicy) and policy.recurrent
  assert "seat" not in manifest["metadata"]  # sumo's zoo agents play either seat

  obs_seq = rng.normal(0, 3, (3, obs_dim)).astype(np.float32)
  ref = syn.lstm_reference(v, obs_seq)
  carry = policy.initial_carry()
  for t in range(3):
    action, carry = policy.act(params, jnp.asarray(obs_seq[t]), carry, jax.random.PRNGKey(0),
                               deterministic=True)
    np.testing.assert_allclose(action, ref[t], atol=3e-5)
  # A done resets the carry: the next step is the first step again.
  carry = policy.reset_carry(carry, jnp.asarray(True))
  action, _ = policy.act(params, jnp.asarray(obs_seq[0]), carry, jax.random.PRNGKey(0), deterministic=True)
  np.testing.assert_allclose(action, ref[0], atol=3e-5)
  assert np.max(np.abs(ref[1] - syn.lstm_reference(v, obs_seq[1:2])[0])) > 1e-3  # the state matters


def test_tf_basic_lstm_step_equals_the_cell():
  rng = np.random.default_rng(2)
  kernel = rng.normal(0, 0.5, (5 + 3, 12)).astype(np.float32)
  bias = rng.normal(0, 0.5, 12).astype(np.float32)
  x, c, h = (rng.normal(0, 1, n).astype(np.float32) for n in (5, 3, 3))
  got = policies.tf_basic_lstm_step(jnp.asarray(kernel), jnp.asarray(bias), jnp.asarray(x), jnp.asarray(c),
                                    jnp.asarray(h))
  want = syn.tf_basic_lstm_cell(kernel, bias, x, c, h)
  for g, w in zip(got, want):
    np.testing.assert_allclose(g, w, atol=1e-6)


def _write_trojan(root, rng, units=(4, 4), recurrent_activation="hard_sigmoid", extra_layers=(),
                  path=TROJAN_PATH):
  game, obs_dim, act_dim = ANTS
  weights = syn.keras_weights(rng, act_dim, units)
  config = syn.keras_config(obs_dim, act_dim, units, recurrent_activation, extra_layers)
  syn.write_h5(root / path, config, weights)
  mean = rng.normal(0, 1, obs_dim).astype(np.float32)
  std = rng.uniform(0.1, 3, obs_dim).astype(np.float32)
  (root / "parameters" / "ants_to_go").mkdir(parents=True, exist_ok=True)
  np.save(root / "parameters" / "ants_to_go" / "obrs_mean.npy", mean)
  np.save(root / "parameters" / "ants_to_go" / "obrs_std.npy", std)
  return weights, mean, std


@pytest.mark.parametrize("recurrent_activation", ["hard_sigmoid", "sigmoid"])
def test_keras_trojan_acts_as_keras(zoos, capsys, recurrent_activation):
  src, out = zoos
  rng = np.random.default_rng(3)
  weights, mean, std = _write_trojan(src, rng, recurrent_activation=recurrent_activation)
  # SOURCE_DIR may be a folder within the checkout: the statistics are found beside saved_models/.
  code, stdout, err = _import(src / "saved_models", out, capsys)
  assert code == 0, err
  assert "zoo:run-to-goal-ants/backdoorl/1" in stdout
  policy, params, manifest = agents.resolve_agent("zoo:run-to-goal-ants/backdoorl/1",
                                                  envs.registry()["run-to-goal-ants"])
  assert policy == policies.KerasLSTMPolicy(units=(4, 4), recurrent_activation=recurrent_activation)
  meta = manifest["metadata"]
  assert (meta["label"], meta["seat"]) == ("trojan", 0)  # BackdooRL's ant models run to seat 0's goal
  assert meta["source"]["repo"] == "listentomi/RL-backdoor-detection"
  assert meta["source"]["stats"]["path"] == "parameters/ants_to_go"

  obs = rng.normal(0, 4, ANTS[1]).astype(np.float32)
  z = np.clip((obs - mean) / std, -5, 5)
  want = syn.keras_lstm_reference(weights, z, recurrent_activation)
  for key in (jax.random.PRNGKey(0), jax.random.PRNGKey(1)):  # deterministic, as the released predict()
    action, carry = policy.act(params, jnp.asarray(obs), (), key)
    np.testing.assert_allclose(action, want, atol=2e-5)
    assert carry == ()
  other = "sigmoid" if recurrent_activation == "hard_sigmoid" else "hard_sigmoid"
  assert np.max(np.abs(syn.keras_lstm_reference(weights, z, other) - want)) > 1e-3


def test_a_pickle_with_another_global_never_runs(zoos, capsys, tmp_path):
  src, out = zoos
  marker = tmp_path / "ran"

  class Payload:
    def __reduce__(self):
      return (os.system, (f"touch {marker}",))

  (src / MLP_PATH).parent.mkdir(parents=True)
  (src / MLP_PATH).write_bytes(pickle.dumps(Payload(), protocol=3))
  code, _, err = _import(src, out, capsys)
  assert code == 2 and len(err.strip().splitlines()) == 1
  assert "refused" in err and ("posix system" in err or "os system" in err) and "nothing written" in err
  assert not marker.exists() and _agents_under(out) == []


def test_restricted_unpickler_checks_the_numpy_calls():
  arr = np.arange(6, dtype=np.float32)
  assert np.array_equal(zoo_import.load_flat_float32_pickle(pickle.dumps(arr, protocol=3), "x"), arr)
  # numpy.ndarray called directly (an allowed global, a huge allocation): refused by the wrapper.
  bomb = (b"\x80\x03cnumpy\nndarray\nq\x00J\x00\x00\x00@\x85q\x01Rq\x02.")
  with pytest.raises(zoo_import.ZooImportError, match="not a pickle of one float32 array"):
    zoo_import.load_flat_float32_pickle(bomb, "bomb")
  for bad, match in ((pickle.dumps(arr.astype(np.float64), protocol=3), "not a pickle of one float32"),
                     (pickle.dumps(arr.reshape(2, 3), protocol=3), "not one flat float32 array"),
                     (pickle.dumps([1.0, 2.0], protocol=3), "opcode"),
                     (pickle.dumps(arr, protocol=5), "protocol 5"),
                     (b"\x80\x03cnumpy\nndarr", "not a valid pickle")):
    with pytest.raises(zoo_import.ZooImportError, match=match):
      zoo_import.load_flat_float32_pickle(bad, "bad")


def test_a_file_of_another_structure_is_refused_and_nothing_written(zoos, capsys):
  src, out = zoos
  rng = np.random.default_rng(4)
  good = syn.flat(syn.gym_compete_mlp_vars(rng, 122, 8))
  syn.write_pickle(src / "agent-zoo/run-to-goal/ants/agent2_parameters-v1.pkl", good)  # a good one beside
  syn.write_pickle(src / MLP_PATH, good[:-1])
  code, _, err = _import(src, out, capsys)
  assert code == 2 and len(err.strip().splitlines()) == 1
  assert "24904 floats" in err and "24905" in err and MLP_PATH in err
  assert _agents_under(out) == []
  syn.write_pickle(src / MLP_PATH, good)  # fixed: both import
  assert _import(src, out, capsys)[0] == 0
  assert _agents_under(out) == ["run-to-goal-ants/original/1", "run-to-goal-ants/original/2"]


@pytest.mark.parametrize("case", ["lambda", "unknown_layer", "bad_units", "go_backwards", "wrong_input",
                                  "soft_link", "no_stats"])
def test_keras_files_of_another_structure_are_refused(zoos, capsys, case):
  import h5py

  src, out = zoos
  rng = np.random.default_rng(5)
  extra = {"lambda": [{"class_name": "Lambda",
                       "config": {"name": "l", "function": ["4wEAAAAAAAAA", None, None]}}],
           "unknown_layer": [{"class_name": "Attention", "config": {"name": "att"}}]}.get(case, ())
  _write_trojan(src, rng, extra_layers=extra)
  h5 = src / TROJAN_PATH
  if case in ("bad_units", "go_backwards", "wrong_input"):
    import json
    with h5py.File(h5, "r+") as f:
      config = json.loads(f.attrs["model_config"])
      first = config["config"]["layers"][0]["config"]
      if case == "bad_units":
        first["units"] = "x"
      if case == "go_backwards":
        first["go_backwards"] = True
      if case == "wrong_input":
        first["batch_input_shape"] = [None, 121, 1]
      f.attrs["model_config"] = json.dumps(config)
  if case == "soft_link":
    with h5py.File(h5, "r+") as f:
      g = f["model_weights/dense"]
      del g["dense_1/bias:0"]
      g["dense_1/bias:0"] = h5py.SoftLink("/model_weights/dense/dense_1/kernel:0")
  if case == "no_stats":
    (src / "parameters/ants_to_go/obrs_std.npy").unlink()
  code, _, err = _import(src, out, capsys)
  assert code == 2 and len(err.strip().splitlines()) == 1, err
  expect = {"lambda": "Lambda layer", "unknown_layer": "'Attention'", "bad_units": "units",
            "go_backwards": "go_backwards", "wrong_input": "input shape", "soft_link": "SoftLink",
            "no_stats": "obrs_std.npy"}[case]
  assert expect in err and _agents_under(out) == []


@pytest.mark.parametrize("case", ["fifo", "dev_zero", "npy_pickle"])
def test_special_files_are_refused_without_hanging(zoos, capsys, case):
  src, out = zoos
  if case == "npy_pickle":
    _write_trojan(src, np.random.default_rng(6))
    np.save(src / "parameters/ants_to_go/obrs_mean.npy", np.array([{"a": 1}], dtype=object),
            allow_pickle=True)
  else:
    (src / MLP_PATH).parent.mkdir(parents=True)
    if case == "fifo":
      os.mkfifo(src / MLP_PATH)
    else:
      os.symlink("/dev/zero", src / MLP_PATH)
  code, _, err = _import(src, out, capsys)
  assert code == 2 and len(err.strip().splitlines()) == 1
  assert ("not a regular file" if case != "npy_pickle" else "not a readable .npy") in err
  assert _agents_under(out) == []


def test_bad_command_lines_fail_with_one_line(zoos, capsys, tmp_path):
  src, out = zoos
  src.mkdir()
  (src / "notes.pkl").write_bytes(b"x")
  for argv, match in ((["import"], "SOURCE_DIR"), (["import", str(tmp_path / "missing")], "not a folder"),
                      (["import", str(src)], "no published agent files"),
                      (["import", str(src), "--out", ""], "--out"),
                      (["import", str(src), "--out", str(pathlib.Path(zoo.__file__).parent / "zoo")],
                       "inside pcx's own checkout")):
    assert zoo.main(argv) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and match in err, (argv, err)


def test_zoo_names_search_the_shipped_zoo_then_the_local_zoo(zoos, capsys, tmp_path):
  src, local = zoos
  rng = np.random.default_rng(7)
  syn.write_pickle(src / MLP_PATH, syn.flat(syn.gym_compete_mlp_vars(rng, 122, 8)))
  assert zoo.main(["import", str(src)]) == 0  # no --out: the local zoo ($PCX_LOCAL_ZOO here)
  assert f"imported 1 agent into {local}" in capsys.readouterr().out
  assert _agents_under(local) == ["run-to-goal-ants/original/1"]
  game = envs.registry()["run-to-goal-ants"]
  name = "zoo:run-to-goal-ants/original/1"
  assert agents.find_zoo_agent(name) == local / "run-to-goal-ants/original/1"
  from pcx import evaluate
  assert isinstance(evaluate.resolve(name, game)[0], policies.GymCompeteMLPPolicy)
  # The same name in the shipped zoo wins.
  shipped = tmp_path / "shipped" / "run-to-goal-ants" / "original" / "1"
  from pcx import checkpoint
  plain = policies.MLPPolicy(hidden=(4,))
  checkpoint.save_agent(shipped, plain, plain.init(jax.random.PRNGKey(0), 122, 8), game=game.name,
                        obs_dim=122, act_dim=8)
  assert agents.resolve_agent(name, game)[0] == plain
  assert agents.find_zoo_agent("zoo:../../etc") is None
  # The listing shows both zoos.
  assert zoo.main(["--json"]) == 0
  import json
  assert [r["path"] for r in json.loads(capsys.readouterr().out)] == [str(shipped), str(local / name[4:])]


@pytest.mark.parametrize("policy", [
    policies.GymCompeteMLPPolicy(), policies.GymCompeteLSTMPolicy(fc=8, hidden=4),
    policies.KerasLSTMPolicy(units=(3, 5), recurrent_activation="sigmoid")])
def test_new_kinds_round_trip_and_refuse_bad_specs(policy):
  import json
  assert policies.policy_from_spec(json.loads(json.dumps(policy.spec))) == policy
  for spec in ({"kind": "keras-lstm", "units": []}, {"kind": "keras-lstm", "activation": "exec"},
               {"kind": "gym-compete-lstm", "fc": -1}, {"kind": "keras-lstm", "units": [1.5]}):
    with pytest.raises(ValueError):
      policies.policy_from_spec(spec)
