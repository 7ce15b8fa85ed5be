"""Agents and train states on disk: round trips, and refusal of anything that is not a sound checkpoint."""

import json
import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from pcx import checkpoint
from pcx.checkpoint import AgentLoadError, CheckpointError, load_agent, save_agent
from pcx.policies import LSTMPolicy, MLPPolicy, RandomPolicy, StillPolicy

OBS_DIM, ACT_DIM, GAME = 6, 2, "point_race"


def _trained_like(policy, seed=0):
  """Params as after training: a non-trivial normaliser and perturbed weights."""
  params = policy.init(jax.random.PRNGKey(seed), OBS_DIM, ACT_DIM)
  leaves, treedef = jax.tree.flatten(params)
  keys = jax.random.split(jax.random.PRNGKey(seed + 100), len(leaves))
  leaves = [x + 0.1 * jax.random.normal(k, x.shape, x.dtype) for x, k in zip(leaves, keys)]
  params = jax.tree.unflatten(treedef, leaves)
  return {**params, "obs_norm": {"mean": jnp.arange(OBS_DIM, dtype=jnp.float32),
                                 "var": jnp.full((OBS_DIM,), 2.0), "count": jnp.float32(123.0)}}


@pytest.fixture
def mlp_agent(tmp_path):
  policy = MLPPolicy(hidden=(8, 8))
  params = _trained_like(policy)
  path = save_agent(tmp_path / "agent", policy, params, game=GAME, obs_dim=OBS_DIM, act_dim=ACT_DIM,
                    metadata={"seed": 3, "note": "unit test"})
  return path, policy, params


@pytest.mark.parametrize("policy", [MLPPolicy(hidden=(8, 8)), LSTMPolicy(hidden=4, layers=2)])
def test_round_trip_same_actions(tmp_path, policy):
  params = _trained_like(policy)
  save_agent(tmp_path / "a", policy, params, game=GAME, obs_dim=OBS_DIM, act_dim=ACT_DIM, metadata={"k": 1})
  agent = load_agent(tmp_path / "a", game=GAME, obs_dim=OBS_DIM, act_dim=ACT_DIM)
  assert agent.policy == policy
  assert agent.manifest["metadata"] == {"k": 1} and agent.manifest["policy"] == policy.spec
  jax.tree.map(np.testing.assert_array_equal, agent.params, params)
  obs = jnp.linspace(-2.0, 2.0, OBS_DIM)
  carry_a, carry_b = policy.initial_carry(), agent.policy.initial_carry()
  for t in range(3):  # a few steps, so an LSTM's carry is exercised too
    key = jax.random.PRNGKey(t)
    a, carry_a = policy.act(params, obs * t, carry_a, key)
    b, carry_b = agent.policy.act(agent.params, obs * t, carry_b, key)
    np.testing.assert_array_equal(a, b)
  assert sorted(os.listdir(tmp_path / "a")) == ["manifest.json", "params.npz"]


def test_scripted_agents_round_trip(tmp_path):
  for name, policy in [("still", StillPolicy()), ("random", RandomPolicy(low=(-1.0, -1.0), high=(1.0, 1.0)))]:
    params = policy.init(jax.random.PRNGKey(0), OBS_DIM, ACT_DIM)
    save_agent(tmp_path / name, policy, params, game=GAME, obs_dim=OBS_DIM, act_dim=ACT_DIM)
    agent = load_agent(tmp_path / name)
    assert agent.policy == policy
    a, _ = agent.policy.act(agent.params, jnp.zeros(OBS_DIM), (), jax.random.PRNGKey(1))
    b, _ = policy.act(params, jnp.zeros(OBS_DIM), (), jax.random.PRNGKey(1))
    np.testing.assert_array_equal(a, b)


def test_random_bytes_are_refused(mlp_agent):
  path, _, _ = mlp_agent
  (path / "params.npz").write_bytes(np.random.default_rng(0).bytes(3000))
  with pytest.raises(AgentLoadError, match="not a valid npz"):
    load_agent(path)


def test_truncated_file_is_refused(mlp_agent):
  path, _, _ = mlp_agent
  data = (path / "params.npz").read_bytes()
  (path / "params.npz").write_bytes(data[: len(data) // 2])
  with pytest.raises(AgentLoadError, match="not a valid npz"):
    load_agent(path)


def test_pickled_object_array_is_refused(mlp_agent):
  path, _, _ = mlp_agent
  np.savez(path / "params.npz", **{"obs_norm/mean": np.array([object()], dtype=object)})
  with pytest.raises(AgentLoadError, match="not a valid npz"):
    load_agent(path)


def test_wrong_shapes_are_refused(tmp_path):
  policy = MLPPolicy(hidden=(8, 8))
  params = policy.init(jax.random.PRNGKey(0), OBS_DIM + 1, ACT_DIM)  # built for another obs_dim
  save_agent(tmp_path / "a", policy, params, game=GAME, obs_dim=OBS_DIM, act_dim=ACT_DIM)
  with pytest.raises(AgentLoadError, match=r"has shape \(7,?.*expected \(6"):
    load_agent(tmp_path / "a")


def test_nan_params_are_refused(tmp_path):
  policy = MLPPolicy(hidden=(8, 8))
  params = policy.init(jax.random.PRNGKey(0), OBS_DIM, ACT_DIM)
  net = params["net"]["params"]
  bad = {**params, "net": {"params": {**net, "pi_0": {**net["pi_0"], "bias": net["pi_0"]["bias"].at[3].set(
      jnp.nan)}}}}
  save_agent(tmp_path / "a", policy, bad, game=GAME, obs_dim=OBS_DIM, act_dim=ACT_DIM)
  with pytest.raises(AgentLoadError, match=r"'net/params/pi_0/bias' has 1 non-finite"):
    load_agent(tmp_path / "a")


def test_manifest_mismatches_are_refused(mlp_agent):
  path, _, _ = mlp_agent
  with pytest.raises(AgentLoadError, match="game='point_race', expected 'sumo'"):
    load_agent(path, game="sumo")
  with pytest.raises(AgentLoadError, match="act_dim=2, expected 17"):
    load_agent(path, act_dim=17)
  manifest_path = path / "manifest.json"
  manifest = json.loads(manifest_path.read_text())
  # A spec that is not the one the params were trained with: structure/shapes differ.
  manifest_path.write_text(json.dumps({**manifest, "policy": {"kind": "mlp", "hidden": [8, 8, 8]}}))
  with pytest.raises(AgentLoadError, match=r"missing 4 array\(s\) e.g. \[.net/params/pi_2/bias"):
    load_agent(path)
  manifest_path.write_text(json.dumps({**manifest, "policy": {"kind": "mlp", "hidden": [8, 4]}}))
  with pytest.raises(AgentLoadError, match="has shape"):
    load_agent(path)
  manifest_path.write_text(json.dumps({**manifest, "policy": {"kind": "os.system"}}))
  with pytest.raises(AgentLoadError, match="unknown policy kind"):
    load_agent(path)
  manifest_path.write_text(json.dumps({**manifest, "obs_dim": "6"}))
  with pytest.raises(AgentLoadError, match="obs_dim must be a positive integer"):
    load_agent(path)
  manifest_path.write_text("{not json")
  with pytest.raises(AgentLoadError, match="not valid JSON"):
    load_agent(path)
  manifest_path.unlink()
  with pytest.raises(AgentLoadError, match="manifest.json not found"):
    load_agent(path)
  with pytest.raises(AgentLoadError, match="no checkpoint folder"):
    load_agent(path / "nowhere")


def test_params_from_another_save_are_refused(tmp_path):
  policy = MLPPolicy(hidden=(8, 8))
  for name, seed in (("a", 0), ("b", 1)):
    save_agent(tmp_path / name, policy, _trained_like(policy, seed), game=GAME, obs_dim=OBS_DIM,
               act_dim=ACT_DIM)
  os.replace(tmp_path / "b" / "params.npz", tmp_path / "a" / "params.npz")
  with pytest.raises(AgentLoadError, match="sha256"):
    load_agent(tmp_path / "a")


def test_failed_write_leaves_old_files_and_no_temp_files(mlp_agent, monkeypatch):
  path, policy, params = mlp_agent
  before = {name: (path / name).read_bytes() for name in os.listdir(path)}

  def crash(fd):
    raise OSError("disk full")

  monkeypatch.setattr(checkpoint.os, "fsync", crash)
  with pytest.raises(OSError, match="disk full"):
    save_agent(path, policy, _trained_like(policy, seed=5), game=GAME, obs_dim=OBS_DIM, act_dim=ACT_DIM)
  monkeypatch.undo()
  assert {name: (path / name).read_bytes() for name in os.listdir(path)} == before
  agent = load_agent(path)
  jax.tree.map(np.testing.assert_array_equal, agent.params, params)


def test_unsavable_policies_are_refused(tmp_path):
  from pcx.policies import FunctionPolicy

  with pytest.raises(CheckpointError, match="cannot be saved"):
    save_agent(tmp_path / "f", FunctionPolicy(lambda p, o, c, k: (o, c)), {}, game=GAME, obs_dim=1, act_dim=1)


class _Opt(NamedTuple):
  count: jax.Array
  mu: dict


@struct.dataclass
class _State:
  params: dict
  opt: tuple
  key: jax.Array
  done: jax.Array
  step: jax.Array


def _train_state(seed):
  rng = np.random.default_rng(seed)
  return _State(
      params={"w": jnp.asarray(rng.normal(size=(3, 2)), jnp.float32), "b": jnp.zeros(2)},
      opt=(_Opt(count=jnp.int32(seed), mu={"w": jnp.ones((3, 2))}), ()),
      key=jax.random.PRNGKey(seed),
      done=jnp.array([True, False]),
      step=jnp.int32(7 + seed))


def test_train_state_round_trip_and_mismatch(tmp_path):
  state = _train_state(1)
  checkpoint.save_train_state(tmp_path / "ts", state, metadata={"updates_done": 7})
  template = jax.eval_shape(lambda: _train_state(0))
  loaded = checkpoint.load_train_state(tmp_path / "ts", template)
  assert isinstance(loaded, _State) and isinstance(loaded.opt[0], _Opt)
  jax.tree.map(np.testing.assert_array_equal, loaded, state)
  assert loaded.done.dtype == jnp.bool_ and loaded.key.dtype == jnp.uint32
  assert checkpoint.read_train_state_metadata(tmp_path / "ts") == {"updates_done": 7}
  wrong = _State(params={"w": jnp.zeros((3, 3)), "b": jnp.zeros(2)}, opt=state.opt, key=state.key,
                 done=state.done, step=state.step)
  with pytest.raises(CheckpointError, match=r"'params/w' has shape \(3, 2\), expected \(3, 3\)"):
    checkpoint.load_train_state(tmp_path / "ts", wrong)
  with pytest.raises(CheckpointError, match="unexpected array"):
    checkpoint.load_train_state(tmp_path / "ts", {"params": state.params})
  with pytest.raises(CheckpointError, match="typed PRNG key"):
    checkpoint.save_train_state(tmp_path / "ts2", {"key": jax.random.key(0)})


def test_train_state_round_trip_is_exact_and_deterministic(tmp_path):
  """Bits in, bits out: raw PRNG keys, int32 counters, float32 values of every kind a state can hold."""
  rng = np.random.default_rng(4)
  floats = rng.integers(0, 2**32, size=64, dtype=np.uint64).astype(np.uint32).view(np.float32)
  floats = np.concatenate([floats[np.isfinite(floats)], np.float32([0.0, -0.0, 1e-45, -3.4e38])])
  state = {"key": jax.random.split(jax.random.PRNGKey(9), 3), "count": jnp.int32(-2**31 + 5),
           "ints": jnp.asarray(rng.integers(-2**31, 2**31, size=(2, 5)), jnp.int32), "x": jnp.asarray(floats),
           "none": jnp.zeros((3, 0), jnp.float32)}  # orbax stores no array without elements: pcx does
  for name in ("a", "b"):
    checkpoint.save_train_state(tmp_path / name, state, metadata={"run": [1, "x", {"y": None}], "f": 0.1})
  loaded = [checkpoint.load_train_state(tmp_path / n, jax.eval_shape(lambda: state)) for n in ("a", "b")]
  for tree in loaded:
    for k, v in state.items():
      got, want = np.asarray(tree[k]), np.asarray(v)
      assert got.dtype == want.dtype and got.shape == want.shape, k
      assert got.tobytes() == want.tobytes(), k  # bit for bit: -0.0 and subnormals included
  assert checkpoint.read_train_state_metadata(tmp_path / "b") == {"run": [1, "x", {"y": None}], "f": 0.1}
  arrays = [checkpoint.read_train_state_arrays(tmp_path / n) for n in ("a", "b")]
  assert sorted(arrays[0]) == ["count", "ints", "key", "none", "x"] and arrays[0]["none"].shape == (3, 0)
  jax.tree.map(np.testing.assert_array_equal, arrays[0], arrays[1])


def test_train_state_refusals_are_one_line(tmp_path):
  state = {"w": jnp.ones((2, 3)), "n": jnp.int32(1)}
  template = jax.eval_shape(lambda: state)
  for folder, message in ((tmp_path / "nowhere", "no checkpoint folder"), (tmp_path, "holds no train state")):
    with pytest.raises(CheckpointError, match=message):
      checkpoint.load_train_state(folder, template)
    with pytest.raises(CheckpointError, match=message):
      checkpoint.read_train_state_metadata(folder)
  assert not checkpoint.has_train_state(tmp_path)
  with pytest.raises(CheckpointError, match="not JSON-able"):
    checkpoint.save_train_state(tmp_path / "ts", state, metadata={"x": float("nan")})
  checkpoint.save_train_state(tmp_path / "ts", state)
  assert checkpoint.has_train_state(tmp_path / "ts")
  assert checkpoint.read_train_state_metadata(tmp_path / "ts") == {}
  with pytest.raises(CheckpointError, match="'n' has dtype int32, expected float32"):
    checkpoint.load_train_state(tmp_path / "ts", {**template, "n": jax.ShapeDtypeStruct((), jnp.float32)})
  checkpoint.save_train_state(tmp_path / "empty", {"e": jnp.zeros((0, 2))})
  with pytest.raises(CheckpointError, match=r"'e' has shape \(0, 2\), expected \(0, 3\)"):
    checkpoint.load_train_state(tmp_path / "empty", {"e": jax.ShapeDtypeStruct((0, 3), jnp.float32)})
  with pytest.raises(CheckpointError, match=r"missing 1 array\(s\) e.g. \['v'\]"):
    checkpoint.load_train_state(tmp_path / "ts", {**template, "v": template["n"]})
  checkpoint.save_train_state(tmp_path / "nan", {**state, "w": state["w"].at[0, 1].set(jnp.inf)})
  with pytest.raises(CheckpointError, match="'w' has 1 non-finite value"):
    checkpoint.load_train_state(tmp_path / "nan", template)
  # A step whose array data is damaged (a disk fault, a hand edit) is refused with one line, not a traceback.
  damaged = [p for p in (tmp_path / "ts").rglob("*") if p.is_file() and p.parent.name == "d"]
  assert damaged
  for p in damaged:
    p.write_bytes(b"garbage")
  with pytest.raises(CheckpointError, match="cannot be read") as e:
    checkpoint.load_train_state(tmp_path / "ts", template)
  assert "\n" not in str(e.value)
