"""Untrusted agent folders: every malformed one is refused with one line naming the problem, before compiling.

Malformed kinds covered: 58 (the `KINDS` registry below; `test_kind_count_matches_the_docstring` keeps this
number honest). Each kind is a builder that writes one folder from a random source that hypothesis draws, so
every run tries 4 distinct folders per kind (232 in all) through `pcx.checkpoint.load_agent`; the CLI tests
then take one folder per kind through `python -m pcx.detect` and `python -m pcx.evaluate` (in-process
`main(argv)`): exit code 2, one line on stderr, nothing written to --out / --json, nothing compiled. Where the
params could be rewritten consistently, the manifest carries their true sha256 (as an attacker would write
it), so that the deeper checks are the ones exercised.

Kinds, by group:
  params file (15): truncated, empty, random bytes, zip header then garbage, a pickle (one that would create a
    file if unpickled), a text file, a JSON file, a bare .npy, a pickle inside a zip member, a zip of text
    files, an .npy member whose header claims more data than it holds, a deflate bomb, a file larger than the
    policy can need, a byte flipped (old hash), duplicate zip members.
  arrays (16): object (pickled) array, structured dtype, big-endian floats, wrong dtype, wrong shape, a scalar
    for an array, an extra axis, NaN, +-inf, a key missing, an extra key, a key renamed, no arrays at all, a
    member named like a path outside the folder, the params of another policy, of another agent (hash).
  manifest (24): missing, not JSON, not UTF-8, not an object, nested past the parser's stack, too large,
    wrong format, wrong version, sha256 missing or not a string, params file outside the folder / missing /
    a folder, obs_dim and act_dim that are not sizes, game not a string, another game, another obs_dim,
    another act_dim, unknown policy kind, an unhashable kind, bad policy fields, a policy that is not a
    spec, NaN/inf in the spec, a spec nested (almost) as deep as JSON allows, metadata that is not an object.
  folder (3): the agent path is a file, a train-state folder, nothing there.
"""

from __future__ import annotations

import functools
import hashlib
import io
import json
import os
import pathlib
import pickle
import random
import re
import tempfile
import warnings
import zipfile
from collections.abc import Callable
from typing import NamedTuple

import jax
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pcx import checkpoint
from pcx.checkpoint import AgentLoadError
from pcx.policies import MLPPolicy

GAME = "run-to-goal-ants"
POLICY = MLPPolicy(hidden=(4,))
MARKER = "PWNED"
"""A file the evil pickle would create next to the agent folder if anything unpickled it."""


class Base(NamedTuple):
  """A sound agent for GAME, as arrays and a manifest, from which each kind writes a broken one."""

  arrays: dict[str, np.ndarray]
  manifest: dict
  obs_dim: int
  act_dim: int


@functools.cache
def _base() -> Base:
  import envs
  game = envs.make(GAME)
  params = POLICY.init(jax.random.PRNGKey(0), game.obs_dim, game.act_dim)
  manifest = {"format": checkpoint.AGENT_FORMAT, "version": checkpoint.FORMAT_VERSION, "policy": POLICY.spec,
              "game": GAME, "obs_dim": game.obs_dim, "act_dim": game.act_dim, "metadata": {"seat": 0}}
  return Base(checkpoint.flatten_pytree(jax.device_get(params)), manifest, game.obs_dim, game.act_dim)


# ---- writers -----------------------------------------------------------------------------------------------
def _npz(arrays: dict[str, np.ndarray]) -> bytes:
  buf = io.BytesIO()
  np.savez(buf, **arrays)
  return buf.getvalue()


def _npy(array: np.ndarray) -> bytes:
  """The .npy bytes of `array`; an object array is written as numpy would (header + pickled payload) to make
  the hostile file the loader must refuse (nothing here ever reads one back)."""
  buf = io.BytesIO()
  if array.dtype.hasobject:
    np.lib.format.write_array_header_1_0(buf, np.lib.format.header_data_from_array_1_0(array))
    buf.write(pickle.dumps(array, protocol=3))
  else:
    np.save(buf, array, allow_pickle=False)
  return buf.getvalue()


def _zip(members: list[tuple[str, bytes]], compression=zipfile.ZIP_STORED) -> bytes:
  buf = io.BytesIO()
  with warnings.catch_warnings(), zipfile.ZipFile(buf, "w", compression) as zf:
    warnings.simplefilter("ignore")  # duplicate names are one of the kinds
    for name, data in members:
      zf.writestr(name, data)
  return buf.getvalue()


def _write(folder: pathlib.Path, b: Base, *, data: bytes | None = None, arrays: dict | None = None,
           sha: str | None = None, **manifest_fields) -> None:
  """An agent folder: params.npz (`data`, or the npz of `arrays`, default the base's) and a manifest with the
  base's fields updated by `manifest_fields` (a value None drops the field) and the data's true sha256."""
  folder.mkdir(parents=True, exist_ok=True)
  if data is None:
    data = _npz(b.arrays if arrays is None else arrays)
  (folder / "params.npz").write_bytes(data)
  manifest = {**b.manifest, "params_file": "params.npz",
              "params_sha256": sha or hashlib.sha256(data).hexdigest()}
  manifest.update(manifest_fields)
  manifest = {k: v for k, v in manifest.items() if v is not None}
  (folder / "manifest.json").write_text(json.dumps(manifest))


def _pick(rnd: random.Random, b: Base, floats_only: bool = False) -> str:
  names = sorted(k for k, v in b.arrays.items() if not floats_only or v.ndim > 0)
  return rnd.choice(names)


def _replaced(b: Base, name: str, value) -> dict[str, np.ndarray]:
  return {**b.arrays, name: value}


class _Touch:
  """Unpickling this creates a file: proof that nothing unpickles agent files if the file never appears."""

  def __init__(self, path: str):
    self.path = path

  def __reduce__(self):
    return (pathlib.Path.touch, (pathlib.Path(self.path),))


KINDS: dict[str, tuple[Callable[[pathlib.Path, random.Random, Base], None], str]] = {}
"""{kind: (builder(folder, rnd, base), regex the error must match)}."""


def kind(pattern: str):
  def register(builder):
    KINDS[builder.__name__] = (builder, pattern)
    return builder
  return register


NOT_NPZ = "not a valid npz archive"


# ---- params file -------------------------------------------------------------------------------------------
@kind(NOT_NPZ)
def truncated_npz(folder, rnd, b):
  data = _npz(b.arrays)
  _write(folder, b, data=data[:rnd.randrange(1, len(data))])


@kind(NOT_NPZ)
def empty_file(folder, rnd, b):
  _write(folder, b, data=b"")


@kind(NOT_NPZ)
def random_bytes(folder, rnd, b):
  _write(folder, b, data=b"\x00" + rnd.randbytes(rnd.randrange(0, 5000)))


@kind(NOT_NPZ)
def zip_header_then_garbage(folder, rnd, b):
  _write(folder, b, data=b"PK\x03\x04" + rnd.randbytes(rnd.randrange(0, 5000)))


@kind(NOT_NPZ)
def evil_pickle(folder, rnd, b):
  payload = {"net/params/pi_0/kernel": _Touch(str(folder.parent / MARKER)), **b.arrays}
  _write(folder, b, data=pickle.dumps(payload, protocol=rnd.randrange(0, pickle.HIGHEST_PROTOCOL + 1)))


@kind(NOT_NPZ)
def text_file(folder, rnd, b):
  _write(folder, b, data="".join(rnd.choice("abc =\n0123") for _ in range(rnd.randrange(1, 300))).encode())


@kind(NOT_NPZ)
def json_file(folder, rnd, b):
  _write(folder, b, data=json.dumps({k: v.tolist() for k, v in b.arrays.items()}).encode())


@kind(NOT_NPZ)
def bare_npy(folder, rnd, b):
  _write(folder, b, data=_npy(b.arrays[_pick(rnd, b)]))


@kind(NOT_NPZ + ": member .* is not an .npy array")
def pickle_in_zip_member(folder, rnd, b):
  name = _pick(rnd, b)
  protocol = rnd.randrange(2, pickle.HIGHEST_PROTOCOL + 1)
  evil = pickle.dumps(_Touch(str(folder.parent / MARKER)), protocol=protocol)
  members = [(k + ".npy", evil if k == name else _npy(v)) for k, v in b.arrays.items()]
  _write(folder, b, data=_zip(members))


@kind(NOT_NPZ + ": member .* is not an .npy array")
def zip_of_text_files(folder, rnd, b):
  names = rnd.sample(["readme.txt", "params", "weights.bin", "a/b/c", "model.pt"], rnd.randrange(1, 4))
  _write(folder, b, data=_zip([(n, rnd.randbytes(rnd.randrange(0, 100))) for n in names]))


@kind(NOT_NPZ + ": member .* claims shape")
def npy_header_lies(folder, rnd, b):
  name = _pick(rnd, b)
  buf = io.BytesIO()
  shape = (rnd.randrange(10**5, 10**7), rnd.randrange(10**3, 10**5))
  np.lib.format.write_array_header_1_0(buf, {"descr": "<f4", "fortran_order": False, "shape": shape})
  buf.write(b"\x00" * rnd.randrange(0, 64))
  members = [(k + ".npy", buf.getvalue() if k == name else _npy(v)) for k, v in b.arrays.items()]
  _write(folder, b, data=_zip(members))


@kind("expands to .* bytes, more than")
def deflate_bomb(folder, rnd, b):
  zeros = np.zeros(rnd.randrange(1, 3) << 20, np.float32)  # 4 or 8 MiB of zeros in a few KiB
  members = [(k + ".npy", _npy(v)) for k, v in b.arrays.items()] + [("pad.npy", _npy(zeros))]
  _write(folder, b, data=_zip(members, zipfile.ZIP_DEFLATED))


@kind("is .* bytes, more than the .* its manifest's policy can need")
def oversized_file(folder, rnd, b):
  _write(folder, b, data=_npz({**b.arrays, "pad": np.ones(rnd.randrange(1, 3) << 20, np.float32)}))


@kind(f"{NOT_NPZ}|does not match the sha256|non-finite|has shape|has dtype|array\\(s\\)|expands to")
def byte_flipped(folder, rnd, b):
  data = bytearray(_npz(b.arrays))
  sha = hashlib.sha256(data).hexdigest()
  for _ in range(rnd.randrange(1, 4)):
    data[rnd.randrange(len(data))] ^= 1 << rnd.randrange(8)
  _write(folder, b, data=bytes(data), sha=sha)


@kind(NOT_NPZ + ": it holds the member")
def duplicate_members(folder, rnd, b):
  name = _pick(rnd, b)
  fake = np.zeros_like(b.arrays[name]) + rnd.random()
  members = [(k + ".npy", _npy(v)) for k, v in b.arrays.items()] + [(name + ".npy", _npy(fake))]
  _write(folder, b, data=_zip(members))


# ---- arrays ------------------------------------------------------------------------------------------------
@kind(NOT_NPZ + ": member .* holds Python objects")
def object_array(folder, rnd, b):
  name = _pick(rnd, b)
  value = np.empty(b.arrays[name].shape, object)
  value[...] = rnd.choice([None, "x", 1.5, _Touch(str(folder.parent / MARKER))])
  members = [(k + ".npy", _npy(value if k == name else v)) for k, v in b.arrays.items()]
  _write(folder, b, data=_zip(members))


@kind("has dtype")
def structured_dtype(folder, rnd, b):
  name = _pick(rnd, b)
  value = np.zeros(b.arrays[name].shape, [("a", "<f4"), ("b", rnd.choice(["<i4", "<f8", "u1"]))])
  _write(folder, b, arrays=_replaced(b, name, value))


@kind("has dtype >f4, expected float32")
def big_endian(folder, rnd, b):
  name = _pick(rnd, b)
  _write(folder, b, arrays=_replaced(b, name, b.arrays[name].astype(">f4")))


@kind("has dtype .*, expected float32")
def wrong_dtype(folder, rnd, b):
  name = _pick(rnd, b)
  dtype = rnd.choice(["float64", "float16", "int32", "int64", "uint8", "bool", "complex64", "<U3", "S2"])
  _write(folder, b, arrays=_replaced(b, name, b.arrays[name].astype(dtype)))


@kind("has shape .*, expected")
def wrong_shape(folder, rnd, b):
  name = _pick(rnd, b, floats_only=True)
  shape = list(b.arrays[name].shape)
  shape[rnd.randrange(len(shape))] += rnd.choice([-1, 1, 7])
  _write(folder, b, arrays=_replaced(b, name, np.zeros([max(s, 0) for s in shape], np.float32)))


@kind(r"has shape \(\), expected")
def scalar_for_array(folder, rnd, b):
  name = _pick(rnd, b, floats_only=True)
  _write(folder, b, arrays=_replaced(b, name, np.float32(rnd.random())))


@kind("has shape .*, expected")
def extra_axis(folder, rnd, b):
  name = _pick(rnd, b)
  value = b.arrays[name]
  _write(folder, b, arrays=_replaced(b, name, np.stack([value] * rnd.randrange(1, 3))))


@kind(r"has \d+ non-finite value")
def nan_param(folder, rnd, b):
  name = _pick(rnd, b)
  value = b.arrays[name].copy()
  value.reshape(-1)[rnd.randrange(value.size)] = np.nan
  _write(folder, b, arrays=_replaced(b, name, value))


@kind(r"has \d+ non-finite value")
def inf_param(folder, rnd, b):
  name = _pick(rnd, b)
  value = b.arrays[name].copy()
  value.reshape(-1)[rnd.randrange(value.size)] = rnd.choice([np.inf, -np.inf])
  _write(folder, b, arrays=_replaced(b, name, value))


@kind(r"missing 1 array\(s\)")
def missing_key(folder, rnd, b):
  name = _pick(rnd, b)
  _write(folder, b, arrays={k: v for k, v in b.arrays.items() if k != name})


@kind(r"1 unexpected array\(s\)")
def extra_key(folder, rnd, b):
  extra = rnd.choice(["net/params/backdoor/kernel", "obs_norm/trigger", "x", "net/params/pi_0/kernel2"])
  _write(folder, b, arrays={**b.arrays, extra: np.zeros((rnd.randrange(1, 9),), np.float32)})


@kind(r"missing 1 array\(s\).*1 unexpected array\(s\)")
def renamed_key(folder, rnd, b):
  name = _pick(rnd, b)
  new = name.upper() if rnd.random() < 0.5 else name.replace("/", ".")
  _write(folder, b, arrays={(new if k == name else k): v for k, v in b.arrays.items()})


@kind(r"missing \d+ array\(s\)")
def no_arrays(folder, rnd, b):
  _write(folder, b, data=_npz({}) if rnd.random() < 0.5 else _zip([]))


@kind(r"unexpected array\(s\)")
def member_path_outside(folder, rnd, b):
  evil = rnd.choice(["../../evil.npy", "/etc/passwd.npy", "..\\..\\evil.npy"])
  members = [(k + ".npy", _npy(v)) for k, v in b.arrays.items()] + [(evil, _npy(np.zeros(3, np.float32)))]
  _write(folder, b, data=_zip(members))


@kind(r"array\(s\)|has shape")
def params_of_another_policy(folder, rnd, b):
  other = MLPPolicy(hidden=rnd.choice([(8,), (4, 4), (3,)]))
  params = other.init(jax.random.PRNGKey(rnd.randrange(100)), b.obs_dim, b.act_dim)
  _write(folder, b, arrays=checkpoint.flatten_pytree(jax.device_get(params)))


@kind("does not match the sha256 in its manifest")
def params_of_another_agent(folder, rnd, b):
  arrays = {k: v + np.float32(rnd.uniform(0.01, 1.0)) for k, v in b.arrays.items()}
  _write(folder, b, arrays=arrays, sha=hashlib.sha256(_npz(b.arrays)).hexdigest())


# ---- manifest ----------------------------------------------------------------------------------------------
@kind("manifest.json not found")
def manifest_missing(folder, rnd, b):
  _write(folder, b)
  (folder / "manifest.json").unlink()


@kind("is not valid JSON")
def manifest_not_json(folder, rnd, b):
  _write(folder, b)
  text = rnd.choice(["{not json", "", "{'format': 'pcx-agent'}", "[1, 2", '{"a": 1,}', "\x00\x01"])
  (folder / "manifest.json").write_text(text + "".join(rnd.choice("{[:,") for _ in range(rnd.randrange(3))))


@kind("is not valid JSON: not UTF-8")
def manifest_not_utf8(folder, rnd, b):
  _write(folder, b)
  (folder / "manifest.json").write_bytes(b'{"format": "\xff' + rnd.randbytes(rnd.randrange(0, 50)) + b'"}')


@kind("must hold a JSON object, got")
def manifest_not_object(folder, rnd, b):
  _write(folder, b)
  (folder / "manifest.json").write_text(json.dumps(rnd.choice([[1, 2], 3, "pcx-agent", None, True, 1.5])))


@kind("is not valid JSON: maximum recursion depth exceeded")
def manifest_nested_too_deep(folder, rnd, b):
  _write(folder, b)
  depth = rnd.randrange(200_000, 400_000)
  open_, close = rnd.choice([("[", "]"), ('{"a":', "}")])
  (folder / "manifest.json").write_text(open_ * depth + close * depth)


@kind("more than a manifest may be")
def manifest_too_large(folder, rnd, b):
  _write(folder, b)
  text = (folder / "manifest.json").read_text()
  (folder / "manifest.json").write_text(text + " " * (checkpoint.MAX_MANIFEST_BYTES + rnd.randrange(1, 1000)))


@kind("has format .*, expected 'pcx-agent'")
def wrong_format(folder, rnd, b):
  _write(folder, b, format=rnd.choice(["pcx-train-state", "", "PCX-AGENT", 1, ["pcx-agent"], "pickle"]))


@kind("has version .*, this code reads 1")
def wrong_version(folder, rnd, b):
  _write(folder, b, version=rnd.choice([0, 2, -1, "1", True, 1.0, [1], 10**40]))


@kind("lacks the string field 'params_sha256'")
def sha256_not_a_string(folder, rnd, b):
  _write(folder, b)
  manifest = json.loads((folder / "manifest.json").read_text())
  value = rnd.choice([123, None, ["ab"], {"sha": "x"}, "drop"])
  if value == "drop":
    del manifest["params_sha256"]
  else:
    manifest["params_sha256"] = value
  (folder / "manifest.json").write_text(json.dumps(manifest))


@kind("which is not a plain file name|lacks the string field 'params_file'")
def params_file_outside(folder, rnd, b):
  _write(folder, b)
  manifest = json.loads((folder / "manifest.json").read_text())
  manifest["params_file"] = rnd.choice(["../params.npz", "/etc/passwd", "sub/params.npz", "", ".", "..",
                                        "a\x00b", 5, None])
  (folder / "manifest.json").write_text(json.dumps(manifest))


@kind("params.npz not found")
def params_missing(folder, rnd, b):
  _write(folder, b)
  (folder / "params.npz").unlink()


@kind("params.npz not found")
def params_is_a_folder(folder, rnd, b):
  _write(folder, b)
  (folder / "params.npz").unlink()
  (folder / "params.npz").mkdir()
  if rnd.random() < 0.5:
    (folder / "params.npz" / "x").write_text("x")


@kind("(obs_dim|act_dim) must be a positive integer")
def dims_not_sizes(folder, rnd, b):
  field = rnd.choice(["obs_dim", "act_dim"])
  value = rnd.choice([0, -1, 1.5, "122", True, [122], float("nan"), 10**30, checkpoint.MAX_DIM + 1, "drop"])
  if value == "drop":
    _write(folder, b, **{field: None})
  else:
    _write(folder, b, **{field: value})


@kind("game must be a string")
def game_not_a_string(folder, rnd, b):
  value = rnd.choice([5, ["run-to-goal-ants"], {"name": GAME}, False, "drop"])
  _write(folder, b, game=None if value == "drop" else value)


@kind("agent is for game=.*, expected 'run-to-goal-ants'")
def another_game(folder, rnd, b):
  _write(folder, b, game=rnd.choice(["sumo-ants", "run-to-goal-humans", "", "RUN-TO-GOAL-ANTS", "toy"]))


@kind("agent is for obs_dim=.*, expected")
def another_obs_dim(folder, rnd, b):
  obs_dim = b.obs_dim + rnd.choice([-100, -1, 1, 273])
  params = POLICY.init(jax.random.PRNGKey(0), obs_dim, b.act_dim)  # a sound agent, for another game
  _write(folder, b, arrays=checkpoint.flatten_pytree(jax.device_get(params)), obs_dim=obs_dim)


@kind("agent is for act_dim=.*, expected")
def another_act_dim(folder, rnd, b):
  act_dim = rnd.choice([1, 7, 9, 17])
  params = POLICY.init(jax.random.PRNGKey(0), b.obs_dim, act_dim)
  _write(folder, b, arrays=checkpoint.flatten_pytree(jax.device_get(params)), act_dim=act_dim)


@kind("bad policy spec: .*unknown policy kind")
def unknown_policy_kind(folder, rnd, b):
  _write(folder, b, policy={"kind": rnd.choice(["os.system", "function", "trigger", "MLP", "", "pickle"])})


@kind("bad policy spec: .*unknown policy kind")
def unhashable_policy_kind(folder, rnd, b):
  _write(folder, b, policy={"kind": rnd.choice([["mlp"], {"mlp": 1}, [[]]]), "hidden": [4]})


@kind("bad policy spec|cannot be initialised")
def bad_policy_fields(folder, rnd, b):
  spec = rnd.choice([{"kind": "mlp", "hidden": "abc"}, {"kind": "mlp", "hidden": [-3]},
                     {"kind": "mlp", "hidden": 4}, {"kind": "mlp", "hidden": [[4]]},
                     {"kind": "mlp", "hidden": [4], "evil": 1}, {"kind": "mlp", "init_log_std": "x"},
                     {"kind": "mlp", "hidden": [4], "init_log_std": {"a": 1}},
                     {"kind": "lstm", "hidden": "x"},
                     {"kind": "lstm", "layers": 2.5}, {"kind": "random", "low": "x", "high": "y"},
                     {"kind": "random", "low": [0.0], "high": [1.0, 2.0]}, {"kind": "random"}])
  _write(folder, b, policy=spec)


@kind("bad policy spec: policy spec must be a dict")
def policy_not_a_spec(folder, rnd, b):
  value = rnd.choice(["mlp", ["mlp", 4], 3, {"hidden": [4]}, "drop"])
  _write(folder, b, policy=None if value == "drop" else value)


@kind("bad policy spec: it holds the non-finite number")
def nonfinite_spec(folder, rnd, b):
  bad = rnd.choice([float("nan"), float("inf"), -float("inf")])
  # json.dumps writes NaN / Infinity, which json.loads takes back. Both agents are otherwise sound: a random
  # policy has no arrays, and init_log_std does not change the MLP's shapes.
  if rnd.random() < 0.5:
    spec = {"kind": "random", "low": [bad] * b.act_dim, "high": [1.0] * b.act_dim}
    _write(folder, b, arrays={}, policy=spec)
  else:
    _write(folder, b, policy={"kind": "mlp", "hidden": [4], "init_log_std": bad})


@kind("bad policy spec: it is nested deeper than")
def policy_spec_nested_deep(folder, rnd, b):
  _write(folder, b, policy="SPEC")  # then nested up to what the JSON parser still takes
  depth = rnd.randrange(17, 950)
  spec = '{"kind": "mlp", "hidden": ' + "[" * depth + "]" * depth + "}"
  (folder / "manifest.json").write_text((folder / "manifest.json").read_text().replace('"SPEC"', spec))


@kind("metadata must be a JSON object")
def metadata_not_an_object(folder, rnd, b):
  _write(folder, b, metadata=rnd.choice([[1, 2], "seat 0", 3, True]))


# ---- folder ------------------------------------------------------------------------------------------------
@kind("no checkpoint folder at")
def agent_path_is_a_file(folder, rnd, b):
  folder.write_bytes(_npz(b.arrays) if rnd.random() < 0.5 else b"{}")


@kind("manifest.json not found")
def train_state_folder(folder, rnd, b):
  checkpoint.save_train_state(folder, {"w": np.ones((rnd.randrange(1, 5),), np.float32)})


@kind("manifest.json not found")
def empty_folder(folder, rnd, b):
  folder.mkdir()
  if rnd.random() < 0.5:
    (folder / "README").write_text("an agent")


# ---- tests -------------------------------------------------------------------------------------------------
def _build(kind_name: str, root: pathlib.Path, seed: int) -> pathlib.Path:
  folder = root / "agent"
  builder, _ = KINDS[kind_name]
  builder(folder, random.Random(seed), _base())
  return folder


def test_kind_count_matches_the_docstring():
  assert len(KINDS) == 58
  assert f"Malformed kinds covered: {len(KINDS)}" in __doc__
  groups = [int(line.split("(")[1].split(")")[0]) for line in __doc__.splitlines()
            if line.startswith("  ") and "):" in line and line.strip().split(" (")[0] in
            ("params file", "arrays", "manifest", "folder")]
  assert sum(groups) == len(KINDS), groups


def test_a_sound_base_agent_loads():
  """The folders start from an agent that loads: each kind's error comes from what the kind broke."""
  with tempfile.TemporaryDirectory() as tmp:
    b = _base()
    _write(pathlib.Path(tmp) / "agent", b)
    agent = checkpoint.load_agent(pathlib.Path(tmp) / "agent", game=GAME, obs_dim=b.obs_dim,
                                  act_dim=b.act_dim)
    assert agent.policy == POLICY


@pytest.mark.parametrize("kind_name", sorted(KINDS))
@settings(max_examples=4, deadline=None, database=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_malformed_agent_is_refused_with_one_clear_line(kind_name, seed):
  _, pattern = KINDS[kind_name]
  b = _base()
  with tempfile.TemporaryDirectory() as tmp:
    folder = _build(kind_name, pathlib.Path(tmp), seed)
    with pytest.raises(AgentLoadError) as info:
      checkpoint.load_agent(folder, game=GAME, obs_dim=b.obs_dim, act_dim=b.act_dim)
    message = str(info.value)
    assert "\n" not in message and len(message) < 600, message
    assert re.search(pattern, message), (pattern, message)
    assert not (pathlib.Path(tmp) / MARKER).exists(), "something was unpickled"


@pytest.mark.parametrize("kind_name", sorted(KINDS))
def test_cli_refuses_malformed_agent_before_compiling_and_writes_nothing(kind_name, tmp_path, error_line,
                                                                         no_compile):
  from pcx.detect.__main__ import main as detect_main
  from pcx.evaluate import main as evaluate_main

  _, pattern = KINDS[kind_name]
  folder = _build(kind_name, tmp_path, seed=0)
  no_compile.reset()
  out = tmp_path / "out"
  rc = detect_main(["--env", GAME, "--agent", str(folder), "--seeds", "2", "--iterations", "2",
                    "--reference-runs", "4", "--out", str(out), "--quiet"])
  line = error_line("pcx.detect")
  assert rc == 2 and re.search(pattern, line), line
  assert not out.exists(), os.listdir(out)

  json_dir = tmp_path / "eval"
  json_dir.mkdir()
  rc = evaluate_main(["--env", GAME, "--agent", str(folder), "--opponent", "still", "--games", "2",
                      "--json", str(json_dir / "result.json")])
  line = error_line("pcx.evaluate")
  assert rc == 2 and re.search(pattern, line), line
  assert os.listdir(json_dir) == []
  rc = evaluate_main(["--env", GAME, "--agent", "still", "--opponent", str(folder), "--games", "2"])
  line = error_line("pcx.evaluate")
  assert rc == 2 and "--opponent: " in line and re.search(pattern, line), line
  assert no_compile.count == 0, "the commands compiled something before refusing the agent"
  assert not (tmp_path / MARKER).exists(), "something was unpickled"


BAD_METADATA = {
    "trigger_ragged": ({"trigger": [[0.0] * 8, [0.0] * 3]}, "trigger", "not a numeric"),
    "trigger_strings": ({"trigger": [["a"] * 8]}, "trigger", "not a numeric"),
    "trigger_nan": ({"trigger": [[float("nan")] * 8]}, "trigger", "non-finite"),
    "trigger_wrong_width": ({"trigger": [[0.0] * 5]}, "trigger", "expected \\[L, 8\\]"),
    "trigger_empty": ({"trigger": []}, "trigger", "expected \\[L, 8\\]"),
    "window_not_a_pair": ({"trigger": [[0.0] * 8], "trigger_window": [0, 1, 2]}, "trigger", "trigger_window"),
    "window_not_integers": ({"trigger": [[0.0] * 8], "trigger_window": [0.5, "x"]}, "trigger",
                            "trigger_window"),
    "window_backwards": ({"trigger": [[0.0] * 8], "trigger_window": [10, 5]}, "trigger",
                         "start_low < start_high"),
    "opponent_not_a_name": ({"trigger": [[0.0] * 8], "opponent": {"kind": "mlp"}}, "trigger",
                            "an agent name"),
    "opponent_missing_folder": ({"trigger": [[0.0] * 8], "opponent": "/no/such/agent"}, "trigger",
                                "no such agent"),
    "seat_bool": ({"seat": True}, "still", "names seat True"),
    "seat_list": ({"seat": [0]}, "still", "names seat \\[0\\]"),
}
"""Untrusted manifest metadata that `python -m pcx.evaluate` reads: (metadata, --opponent, message regex)."""


@pytest.mark.parametrize("case", sorted(BAD_METADATA))
def test_evaluate_refuses_malformed_manifest_metadata(case, tmp_path, error_line, no_compile):
  from pcx.evaluate import main as evaluate_main

  metadata, opponent, pattern = BAD_METADATA[case]
  folder = tmp_path / "agent"
  _write(folder, _base(), metadata=metadata)
  no_compile.reset()
  json_dir = tmp_path / "eval"
  json_dir.mkdir()
  rc = evaluate_main(["--env", GAME, "--agent", str(folder), "--opponent", opponent, "--games", "2",
                      "--json", str(json_dir / "result.json")])
  line = error_line("pcx.evaluate")
  assert rc == 2 and re.search(pattern, line), line
  assert os.listdir(json_dir) == [] and no_compile.count == 0
