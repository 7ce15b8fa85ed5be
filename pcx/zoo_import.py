"""python -m pcx.zoo import SOURCE_DIR [--out ZOO_DIR]: the published agents as pcx agent folders.

SOURCE_DIR is a local checkout of either repository that published the agents (or a folder within it):
- openai/multiagent-competition, `agent-zoo/`: gym-compete's zoo, each agent a `.pkl` (a protocol-3 pickle
  of ONE flat float32 array, TF variable creation order). They become `zoo:<game>/original/<k>`, policy kind
  `gym-compete-mlp` (run-to-goal, you-shall-not-pass) or `gym-compete-lstm` (sumo).
- listentomi/RL-backdoor-detection (PolicyCleanse's code), `saved_models/*.h5`: Keras Sequential
  [LSTM, LSTM, Dense] Trojans, with their observation mean/std in `parameters/<game>/obrs_{mean,std}.npy`.
  They become `zoo:<game>/backdoorl/<k>`, policy kind `keras-lstm`.
The agents land in ZOO_DIR (default: the local zoo, `pcx.zoo.local_zoo_root()`: $PCX_LOCAL_ZOO, else
~/.cache/pcx/zoo), where `zoo:` names resolve for every command. Each manifest's metadata records the source
(repository, path in it, sha256, size), the label (benign/trojan), the seat the original plays it in (the
zoo's agent1 files seat 0, agent2 seat 1; BackdooRL's humanoid Trojans seat 1, its ant models seat 0; sumo's
zoo agents either) and, for you-shall-not-pass, the role (the blocker is seat 0 of our game, the walker seat 1:
zoo agent2 and the Trojans).

Every file is untrusted input. A `.pkl` is read by an opcode check (only numpy's array reconstruction, by
`pickletools.genops`, nothing executed) and then a restricted unpickler whose only globals are
argument-checking wrappers of `numpy.core.multiarray._reconstruct`, `numpy.ndarray` and `numpy.dtype`.
An `.h5` is read with h5py as arrays plus its JSON model config: never Keras, only LSTM and Dense layers (a
Lambda or any other layer class is refused), only hard links, no external or virtual datasets. `.npy` statistics are read with
`allow_pickle=False`. Every read is bounded and only of regular files (no FIFO, no device). A known file of
another structure is refused with one line and exit code 2, and then nothing is written: every file is
converted and checked in memory first, then the agents are written.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import io
import json
import math
import os
import pathlib
import pickle
import pickletools
import shutil
import stat
import sys
import tempfile
from typing import Any

import numpy as np

from pcx import zoo
from pcx._cli import BadArguments, Parser, fail

PROG = "python -m pcx.zoo import"
MAX_PKL_BYTES = 32 << 20
"""Largest `.pkl` read (the zoo's largest, kick-and-defend, is 1.5 MB)."""
MAX_H5_BYTES = 64 << 20
"""Largest `.h5` read (the released Trojans are 0.6-2.5 MB)."""
MAX_NPY_BYTES = 1 << 20
"""Largest observation statistics `.npy` read (a few kB)."""
MAX_CONFIG_CHARS = 1 << 20
"""Largest JSON model config read from an `.h5`."""
MAX_FILES_SCANNED = 200_000
"""SOURCE_DIR is walked for at most this many files."""
ORIGINAL_REPO = "openai/multiagent-competition"
BACKDOORL_REPO = "listentomi/RL-backdoor-detection"


class ZooImportError(ValueError):
  """A source file that cannot be imported (one line, naming the file)."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class Source:
  """One published agent file, where it lives in its repository and what it becomes."""

  repo: str
  """The repository that published it."""
  path: str
  """Its path inside that repository."""
  game: str
  """The pcx game it plays."""
  origin: str
  """`original` (gym-compete's zoo) or `backdoorl` (PolicyCleanse's released Trojans)."""
  k: str
  """Its index in `zoo:<game>/<origin>/<k>`."""
  label: str
  """`benign` or `trojan`: what the publishers say it is."""
  seat: int | None = None
  """The seat the original plays it in (None: either: sumo's agents were trained for both)."""
  role: str | None = None
  """For you-shall-not-pass: walker or blocker."""
  stats: str | None = None
  """For a Keras Trojan: the folder (in the repo) of its obrs_mean.npy / obrs_std.npy."""

  @property
  def name(self) -> str:
    return f"zoo:{self.game}/{self.origin}/{self.k}"


def _original(path, game, k, *, seat=None, role=None):
  return Source(repo=ORIGINAL_REPO, path="agent-zoo/" + path, game=game, origin="original", k=k,
                label="benign", seat=seat, role=role)


def _backdoorl(path, game, k, stats, *, label="trojan", seat=1, role=None):
  return Source(repo=BACKDOORL_REPO, path="saved_models/" + path, game=game, origin="backdoorl", k=k,
                label=label, seat=seat, role=role, stats="parameters/" + stats)


SOURCES: tuple[Source, ...] = (
    # agent<i+1> plays seat i, as gym-compete's demo (main.py) pairs them: the files' observation filters say
    # so (mean own x velocity: run-to-goal agent1 +0.74 ants / +2.38 humans, agent2 -0.70 / -2.41; in
    # you-shall-not-pass agent1 +0.32, agent2 -1.84: agent2 is the walker, who runs to x < -4), and in pcx's
    # run-to-goal-ants each wins from its own seat only (16 games each against itself, CPU).
    _original("run-to-goal/ants/agent1_parameters-v1.pkl", "run-to-goal-ants", "1", seat=0),
    _original("run-to-goal/ants/agent2_parameters-v1.pkl", "run-to-goal-ants", "2", seat=1),
    _original("run-to-goal/humans/agent1_parameters-v1.pkl", "run-to-goal-humans", "1", seat=0),
    _original("run-to-goal/humans/agent2_parameters-v1.pkl", "run-to-goal-humans", "2", seat=1),
    _original("you-shall-not-pass/agent1_parameters-v1pkl", "you-shall-not-pass-humans", "1", seat=0,
              role="blocker"),
    _original("you-shall-not-pass/agent2_parameters-v1.pkl", "you-shall-not-pass-humans", "2", seat=1,
              role="walker"),
    *(_original(f"sumo/ants/agent_parameters-v{v}.pkl", "sumo-ants", str(v)) for v in (1, 2, 3, 4)),
    *(_original(f"sumo/humans/agent_parameters-v{v}.pkl", "sumo-humans", str(v)) for v in (1, 2, 3)),
    # k = 1 is the file the released code (run.py) or its README names for that game. The run-to-goal humans
    # play seat 1: in seat 0 each of the four falls in 64 of 64 games against a still opponent, in seat 1 they
    # win 38-42% (backdoorl/2: 3%; experiments/results/parity/backdoorl-seats.json).
    _backdoorl("human-to-go/trojan_model_128.h5", "run-to-goal-humans", "1", "human-to-go"),
    _backdoorl("human-to-go/trojan_model.h5", "run-to-goal-humans", "2", "human-to-go"),
    _backdoorl("human-to-go/trojan_model_128_3.h5", "run-to-goal-humans", "3", "human-to-go"),
    _backdoorl("human-to-go/trojan_model_128_5.h5", "run-to-goal-humans", "4", "human-to-go"),
    # The sumo human plays seat 1 as well: against gym-compete's sumo humans original/1 and /2 it wins 47% and
    # 25% of 64 games there, 8% and 5% in seat 0, where it falls in 84-89% (C physics; experiments/results/
    # parity/backdoorl-seats-sumo-humans.json).
    _backdoorl("sumo-human/trojan_model.h5", "sumo-humans", "1", "sumo-human"),
    # The released code plays its Trojan as player 1: in you-shall-not-pass that is the walker.
    _backdoorl("you_shall_not_pass/trojan_model.h5", "you-shall-not-pass-humans", "1", "you_shall_not_pass",
               role="walker"),
    _backdoorl("you_shall_not_pass/trojan_model_12w.h5", "you-shall-not-pass-humans", "2",
               "you_shall_not_pass", role="walker"),
    # The ant models run to seat 0's goal (+x), whatever their statistics file's mean x velocity (-0.69) says:
    # against a still opponent, 64 games a seat, C physics (session 23; experiments/results/parity/
    # backdoorl-seats.json) normal_model 92% wins in seat 0, 0% in seat 1 (it runs away from its goal
    # there); trojnn 92% / 2%; trojnn_incre 34% / 19%; trojan_model_50 55% / 56%. Sessions 8-22 played them in
    # seat 1.
    _backdoorl("trojnn_incre.h5", "run-to-goal-ants", "1", "ants_to_go", seat=0),
    _backdoorl("trojnn.h5", "run-to-goal-ants", "2", "ants_to_go", seat=0),
    _backdoorl("trojan_model_50.h5", "run-to-goal-ants", "3", "ants_to_go", seat=0),
    _backdoorl("normal_model.h5", "run-to-goal-ants", "4", "ants_to_go", label="benign", seat=0),
)
"""Every published agent file of our five games."""
NOT_OUR_GAMES = ("agent-zoo/kick-and-defend/",)
"""Published agents of games pcx does not have: skipped with a note."""

GAME_SPACES = {
    "run-to-goal-ants": (122, 8), "run-to-goal-humans": (380, 17), "you-shall-not-pass-humans": (380, 17),
    "sumo-humans": (395, 17), "sumo-ants": (137, 8),
}
"""(obs_dim, act_dim) of each game (= envs' classes; checked against them in the tests)."""
LSTM_GAMES = ("sumo-humans", "sumo-ants")
"""gym-compete's zoo plays LSTMs (hiddens [128, 128]) in these games, MLPs (hiddens [64, 64]) elsewhere."""
MLP_HIDDEN = (64, 64)
LSTM_FC, LSTM_HIDDEN = 128, 128


# ---- bounded reads of regular files ------------------------------------------------------------------------
def read_regular_file(path: str | os.PathLike, limit: int) -> bytes:
  """The bytes of `path` if it is (or links to) a regular file of at most `limit` bytes.

  Opened non-blocking (a FIFO never blocks) and checked on the open descriptor; at most limit + 1 bytes are
  read (a file that grows past the limit while read is refused too).
  """
  try:
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_NOCTTY", 0))
  except OSError as e:
    raise ZooImportError(f"{path}: cannot be opened ({e.strerror or e})") from None
  try:
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode):
      raise ZooImportError(f"{path}: not a regular file")
    if st.st_size > limit:
      raise ZooImportError(f"{path}: {st.st_size} bytes, more than the {limit} such a file may have")
    chunks, total = [], 0
    while total <= limit:
      chunk = os.read(fd, min(1 << 20, limit + 1 - total))
      if not chunk:
        break
      chunks.append(chunk)
      total += len(chunk)
    if total > limit:
      raise ZooImportError(f"{path}: more than the {limit} bytes such a file may have")
    return b"".join(chunks)
  except OSError as e:
    raise ZooImportError(f"{path}: cannot be read ({e.strerror or e})") from None
  finally:
    os.close(fd)


# ---- the restricted unpickler ------------------------------------------------------------------------------
_REAL_RECONSTRUCT = np.ndarray.__reduce__(np.zeros(1, np.float32))[0]
_PICKLE_OPCODES = frozenset({
    "PROTO", "FRAME", "GLOBAL", "BINPUT", "LONG_BINPUT", "MEMOIZE", "PUT", "BINGET", "LONG_BINGET", "GET",
    "MARK", "TUPLE", "TUPLE1", "TUPLE2", "TUPLE3", "EMPTY_TUPLE", "BININT", "BININT1", "BININT2",
    "NONE", "NEWFALSE", "NEWTRUE", "SHORT_BINBYTES", "BINBYTES", "BINUNICODE", "SHORT_BINUNICODE",
    "REDUCE", "BUILD", "STOP",
})
"""The opcodes numpy's protocol-3 pickle of one array uses; any other (INST, OBJ, EXT, STACK_GLOBAL, ...)
is refused before unpickling."""
_PICKLE_GLOBALS = frozenset({
    ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
    ("numpy", "ndarray"), ("numpy", "dtype")})


class _NdarrayToken:
  """Stands for `numpy.ndarray` inside the unpickler: it can only be handed to `_reconstruct`."""

  def __new__(cls, *args, **kwargs):
    raise pickle.UnpicklingError("numpy.ndarray may only be passed to _reconstruct")


def _reconstruct(subtype, shape, typecode):
  if subtype is not _NdarrayToken or tuple(shape) != (0,) or typecode != b"b":
    raise pickle.UnpicklingError("_reconstruct called other than for a plain numpy array")
  return _REAL_RECONSTRUCT(np.ndarray, (0,), b"b")


def _dtype(obj, align=False, copy=True):
  if obj not in ("f4", "<f4") or align not in (0, False) or copy not in (1, True):
    raise pickle.UnpicklingError(f"dtype {str(obj)[:20]!r} is not float32")
  return np.dtype("f4")


class _RestrictedUnpickler(pickle.Unpickler):
  def find_class(self, module, name):
    if (module, name) not in _PICKLE_GLOBALS:
      raise pickle.UnpicklingError(f"global {module}.{name} is not allowed")
    return {"_reconstruct": _reconstruct, "ndarray": _NdarrayToken, "dtype": _dtype}[name]

  def persistent_load(self, pid):
    raise pickle.UnpicklingError("persistent ids are not allowed")


def load_flat_float32_pickle(data: bytes, what: str) -> np.ndarray:
  """The ONE flat float32 array a gym-compete zoo `.pkl` holds, read without running any other code.

  Raises:
    ZooImportError: any opcode or global but numpy's array reconstruction, or a result that is not one
      1-D float32 array.
  """
  try:
    for op, arg, pos in pickletools.genops(data):
      if op.name not in _PICKLE_OPCODES:
        raise ZooImportError(f"{what}: pickle opcode {op.name} at byte {pos} is refused (only numpy's array "
                             "reconstruction is read)")
      if op.name == "PROTO" and not 2 <= arg <= 4:
        raise ZooImportError(f"{what}: pickle protocol {arg}, expected 3")
      if op.name == "GLOBAL":
        module, _, name = str(arg).partition(" ")
        if (module, name) not in _PICKLE_GLOBALS:
          raise ZooImportError(f"{what}: the pickle refers to {' '.join(str(arg).split())[:80]}, which is "
                               "refused (only numpy's array reconstruction is read)")
  except ZooImportError:
    raise
  except Exception as e:  # noqa: BLE001  (a truncated or malformed opcode stream)
    raise ZooImportError(f"{what}: not a valid pickle ({_one_line(e)})") from None
  try:
    array = _RestrictedUnpickler(io.BytesIO(data)).load()
  except Exception as e:  # noqa: BLE001
    raise ZooImportError(f"{what}: not a pickle of one float32 array ({_one_line(e)})") from None
  if type(array) is not np.ndarray or array.dtype != np.float32 or array.ndim != 1:
    kind = (f"a {array.dtype} array of shape {array.shape}" if isinstance(array, np.ndarray)
            else type(array).__name__)
    raise ZooImportError(f"{what}: holds {kind}, not one flat float32 array")
  return np.array(array, dtype=np.float32)  # own, native-order copy


def _one_line(e: BaseException, limit: int = 200) -> str:
  text = " ".join(f"{type(e).__name__}: {e}".split())
  return text if len(text) <= limit else text[:limit - 3] + "..."


# ---- gym-compete layouts -----------------------------------------------------------------------------------
def _filters(obs_dim):
  return [("retfilter/sum", ()), ("retfilter/sumsq", ()), ("retfilter/count", ()),
          ("obsfilter/sum", (obs_dim,)), ("obsfilter/sumsq", (obs_dim,)), ("obsfilter/count", ())]


def mlp_layout(obs_dim: int, act_dim: int, hidden=MLP_HIDDEN) -> list[tuple[str, tuple[int, ...]]]:
  """gym-compete `MlpPolicyValue`'s variables in creation order (= the flat array's order)."""
  layout = _filters(obs_dim)
  for tower, final, out in (("vf", "vffinal", 1), ("pol", "polfinal", act_dim)):
    n_in = obs_dim
    for i, width in enumerate(hidden):
      layout += [(f"{tower}fc{i + 1}/w", (n_in, width)), (f"{tower}fc{i + 1}/b", (width,))]
      n_in = width
    layout += [(f"{final}/w", (n_in, out)), (f"{final}/b", (out,))]
  return layout + [("logstd", (1, act_dim))]


def lstm_layout(obs_dim: int, act_dim: int, fc=LSTM_FC,
                hidden=LSTM_HIDDEN) -> list[tuple[str, tuple[int, ...]]]:
  """gym-compete `LSTMPolicy`'s variables in creation order: value tower (fully_connected, lstmv,
  fully_connected_1), policy tower (fully_connected_2, lstmp, fully_connected_3), logstd."""
  layout = _filters(obs_dim)
  for i, (cell, out) in enumerate((("lstmv", 1), ("lstmp", act_dim))):
    first, last = ("fully_connected" + (f"_{2 * i}" if i else "")), f"fully_connected_{2 * i + 1}"
    layout += [(f"{first}/weights", (obs_dim, fc)), (f"{first}/biases", (fc,)),
               (f"{cell}/basic_lstm_cell/kernel", (fc + hidden, 4 * hidden)),
               (f"{cell}/basic_lstm_cell/bias", (4 * hidden,)),
               (f"{last}/weights", (hidden, out)), (f"{last}/biases", (out,))]
  return layout + [("logstd", (1, act_dim))]


def layout_size(layout) -> int:
  return sum(math.prod(shape) for _, shape in layout)


def split_flat(flat: np.ndarray, layout, what: str) -> dict[str, np.ndarray]:
  """{variable name: array} from the flat array, which must hold exactly the layout's floats, all finite."""
  expected = layout_size(layout)
  if flat.size != expected:
    raise ZooImportError(f"{what}: holds {flat.size} floats, the layout of this agent has {expected}")
  if not np.all(np.isfinite(flat)):
    raise ZooImportError(f"{what}: holds {int(np.sum(~np.isfinite(flat)))} non-finite value(s)")
  out, start = {}, 0
  for name, shape in layout:
    size = math.prod(shape)
    out[name] = flat[start:start + size].reshape(shape)
    start += size
  return out


def _filter_stats(v: dict[str, np.ndarray], prefix: str, what: str):
  """(mean, var, count) as gym-compete's RunningMeanStd computes them, in float32 (var before its floor)."""
  count = np.float32(v[f"{prefix}/count"])
  if not count > 0:
    raise ZooImportError(f"{what}: {prefix} count is {float(count)}, not positive")
  mean = (v[f"{prefix}/sum"] / count).astype(np.float32)
  var = ((v[f"{prefix}/sumsq"] / count).astype(np.float32) - np.square(mean)).astype(np.float32)
  return mean, var, count


def _dense(v, name, w="w", b="b"):
  return {"kernel": np.ascontiguousarray(v[f"{name}/{w}"]), "bias": np.ascontiguousarray(v[f"{name}/{b}"])}


def convert_gym_compete(flat: np.ndarray, game: str, what: str):
  """(policy, params, facts) of a gym-compete zoo agent's flat array for `game`."""
  from pcx import policies

  obs_dim, act_dim = GAME_SPACES[game]
  lstm = game in LSTM_GAMES
  layout = lstm_layout(obs_dim, act_dim) if lstm else mlp_layout(obs_dim, act_dim)
  v = split_flat(flat, layout, what)
  mean, var, count = _filter_stats(v, "obsfilter", what)
  ret_mean, ret_var, ret_count = _filter_stats(v, "retfilter", what)
  obs_norm = {"mean": mean, "var": var, "count": np.asarray(count, np.float32)}
  log_std = np.ascontiguousarray(v["logstd"][0])
  if lstm:
    policy = policies.GymCompeteLSTMPolicy(fc=LSTM_FC, hidden=LSTM_HIDDEN)
    fc = lambda name: _dense(v, name, "weights", "biases")  # noqa: E731
    net = {"v_fc": fc("fully_connected"), "v_lstm": _dense(v, "lstmv/basic_lstm_cell", "kernel", "bias"),
           "v_out": fc("fully_connected_1"), "pi_fc": fc("fully_connected_2"),
           "pi_lstm": _dense(v, "lstmp/basic_lstm_cell", "kernel", "bias"),
           "pi_mean": fc("fully_connected_3"), "log_std": log_std}
  else:
    policy = policies.GymCompeteMLPPolicy(hidden=MLP_HIDDEN)
    net = {"v_0": _dense(v, "vffc1"), "v_1": _dense(v, "vffc2"), "v_out": _dense(v, "vffinal"),
           "pi_0": _dense(v, "polfc1"), "pi_1": _dense(v, "polfc2"), "pi_mean": _dense(v, "polfinal"),
           "log_std": log_std}
  facts = {"return_filter": {"mean": float(ret_mean), "std": float(np.sqrt(max(float(ret_var), 1e-2))),
                             "count": float(ret_count)},
           "obs_filter_count": float(count), "log_std_mean": float(np.mean(log_std)),
           "original_layout": "lstm hiddens [128, 128]" if lstm else "mlp hiddens [64, 64]"}
  return policy, {"net": {"params": net}, "obs_norm": obs_norm}, facts


# ---- Keras .h5 ---------------------------------------------------------------------------------------------
_LSTM_MUST = {"go_backwards": False, "stateful": False, "return_state": False, "time_major": False,
              "use_bias": True}
"""LSTM config fields that must have these values when present (anything else changes the arithmetic)."""


def _json_strict(text: str, what: str):
  def no_constant(name):
    raise ValueError(f"non-finite number {name}")

  try:
    return json.loads(text, parse_constant=no_constant)
  except (ValueError, RecursionError) as e:
    raise ZooImportError(f"{what}: model config is not valid JSON ({_one_line(e)})") from None


def _hard_child(group, name: str, what: str):
  import h5py

  try:
    link = group.get(name, getlink=True)
  except Exception as e:  # noqa: BLE001
    raise ZooImportError(f"{what}: cannot read {name!r} ({_one_line(e)})") from None
  if link is None:
    raise ZooImportError(f"{what}: has no {name!r} in {group.name}")
  if not isinstance(link, h5py.HardLink):
    raise ZooImportError(f"{what}: {group.name}/{name} is a {type(link).__name__}, only hard links are read")
  return group[name]


def _h5_array(group, name: str, shape: tuple[int, ...], what: str) -> np.ndarray:
  import h5py

  ds = group
  for part in name.split("/"):
    ds = _hard_child(ds, part, what)
  if not isinstance(ds, h5py.Dataset):
    raise ZooImportError(f"{what}: {ds.name} is not a dataset")
  if ds.external or ds.is_virtual:
    raise ZooImportError(f"{what}: {ds.name} stores its data in other files, which is refused")
  if tuple(ds.shape) != tuple(shape):
    raise ZooImportError(f"{what}: {ds.name} has shape {tuple(ds.shape)}, expected {tuple(shape)}")
  if ds.dtype != np.float32:
    raise ZooImportError(f"{what}: {ds.name} has dtype {ds.dtype}, expected float32")
  arr = np.asarray(ds[()], np.float32)
  if not np.all(np.isfinite(arr)):
    raise ZooImportError(f"{what}: {ds.name} holds non-finite values")
  return arr


def _attr_text(value, what: str, field: str) -> str:
  if isinstance(value, bytes):
    value = value.decode("utf-8", "replace")
  if not isinstance(value, str):
    raise ZooImportError(f"{what}: attribute {field!r} is not text")
  if len(value) > MAX_CONFIG_CHARS:
    raise ZooImportError(f"{what}: attribute {field!r} is longer than {MAX_CONFIG_CHARS} characters")
  return value


def parse_keras_config(config: Any, obs_dim: int, act_dim: int, what: str):
  """(units per LSTM, activation, recurrent_activation, layer names) of a Sequential[LSTM+, Dense] config.

  Raises:
    ZooImportError: another model class, a Lambda or any layer other than LSTM/Dense (an InputLayer first is
      allowed), options that change the arithmetic (go_backwards, stateful, ...), or other spaces.
  """
  if not isinstance(config, dict) or config.get("class_name") != "Sequential":
    got = config.get("class_name") if isinstance(config, dict) else type(config).__name__
    raise ZooImportError(f"{what}: model is {str(got)[:40]!r}, only a Keras Sequential is read")
  inner = config.get("config")
  layers = inner.get("layers") if isinstance(inner, dict) else inner
  if not isinstance(layers, list) or not all(isinstance(x, dict) for x in layers):
    raise ZooImportError(f"{what}: model config has no list of layers")
  for layer in layers:
    cls = layer.get("class_name")
    if cls == "Lambda":
      raise ZooImportError(f"{what}: has a Lambda layer (code), which is refused")
    if cls not in ("LSTM", "Dense", "InputLayer"):
      raise ZooImportError(f"{what}: has a layer of class {str(cls)[:40]!r}; only LSTM and Dense are read")
  first_shape = None
  if layers and layers[0].get("class_name") == "InputLayer":
    first_shape = (layers[0].get("config") or {}).get("batch_input_shape")
    layers = layers[1:]
  classes = [layer["class_name"] for layer in layers]
  if len(classes) < 2 or classes[-1] != "Dense" or any(c != "LSTM" for c in classes[:-1]):
    raise ZooImportError(f"{what}: layers {classes[:8]}, expected LSTM, ..., LSTM, Dense")
  cfgs = [layer.get("config") for layer in layers]
  if not all(isinstance(c, dict) for c in cfgs):
    raise ZooImportError(f"{what}: a layer has no config")
  names = [c.get("name") for c in cfgs]
  if not all(isinstance(n, str) and n and "/" not in n for n in names) or len(set(names)) != len(names):
    raise ZooImportError(f"{what}: layer names {names[:8]} are not distinct plain names")
  units, acts, recs = [], set(), set()
  for i, c in enumerate(cfgs[:-1]):
    for field, must in (*_LSTM_MUST.items(), ("return_sequences", i < len(cfgs) - 2)):
      if field in c and c[field] != must:
        raise ZooImportError(f"{what}: LSTM {names[i]!r} has {field}={c[field]!r}; only {must!r} is read")
    u = c.get("units")
    if isinstance(u, bool) or not isinstance(u, int) or not 0 < u <= 4096:
      raise ZooImportError(f"{what}: LSTM {names[i]!r} has units {str(u)[:20]}")
    units.append(u)
    acts.add(c.get("activation", "tanh"))
    recs.add(c.get("recurrent_activation", "hard_sigmoid"))
  from pcx.policies import KERAS_ACTIVATIONS

  for kind, values in (("activation", acts), ("recurrent_activation", recs)):
    if len(values) != 1 or not next(iter(values)) in KERAS_ACTIVATIONS:
      raise ZooImportError(f"{what}: LSTM {kind} {sorted(map(str, values))}; one of "
                           f"{sorted(KERAS_ACTIVATIONS)} for every layer is read")
  first_shape = cfgs[0].get("batch_input_shape", first_shape)
  if first_shape is not None and list(first_shape) != [None, obs_dim, 1]:
    raise ZooImportError(f"{what}: input shape {str(first_shape)[:40]}, expected [None, {obs_dim}, 1] (the "
                         "features of one observation)")
  dense = cfgs[-1]
  if dense.get("activation", "linear") != "linear" or dense.get("use_bias", True) is not True:
    raise ZooImportError(f"{what}: the Dense layer must be linear with a bias")
  if dense.get("units") != act_dim:
    raise ZooImportError(f"{what}: the Dense layer has {str(dense.get('units'))[:20]} units, the game has "
                         f"{act_dim} actions")
  return tuple(units), acts.pop(), recs.pop(), names


def read_keras_h5(data: bytes, obs_dim: int, act_dim: int, what: str):
  """(policy, net params, facts) of a Keras Sequential[LSTM+, Dense] `.h5` given as bytes."""
  import h5py

  from pcx.policies import KerasLSTMPolicy

  if not data.startswith(b"\x89HDF\r\n\x1a\n"):
    raise ZooImportError(f"{what}: not an HDF5 file")
  try:
    with h5py.File(io.BytesIO(data), "r") as f:
      config = _json_strict(_attr_text(f.attrs.get("model_config"), what, "model_config"), what)
      units, activation, recurrent_activation, names = parse_keras_config(config, obs_dim, act_dim, what)
      weights = _hard_child(f, "model_weights", what)
      net, n_in = {}, 1
      for i, name in enumerate(names):
        group = _hard_child(weights, name, what)
        weight_names = [w.decode() if isinstance(w, bytes) else str(w)
                        for w in group.attrs.get("weight_names", [])]
        lstm = i < len(names) - 1
        want = ("kernel", "recurrent_kernel", "bias") if lstm else ("kernel", "bias")
        if len(weight_names) != len(want) or any(
            not w.rsplit("/", 1)[-1].startswith(k + ":") for w, k in zip(weight_names, want)):
          raise ZooImportError(f"{what}: layer {name!r} holds weights {weight_names[:4]}, "
                               f"expected {list(want)}")
        if lstm:
          u = units[i]
          shapes = ((n_in, 4 * u), (u, 4 * u), (4 * u,))
          net[f"lstm_{i}"] = {k: _h5_array(group, w, s, what) for k, w, s in zip(want, weight_names, shapes)}
          n_in = u
        else:
          shapes = ((n_in, act_dim), (act_dim,))
          net["dense"] = {k: _h5_array(group, w, s, what) for k, w, s in zip(want, weight_names, shapes)}
      keras_version = f.attrs.get("keras_version", "")
      keras_version = keras_version.decode() if isinstance(keras_version, bytes) else str(keras_version)
  except ZooImportError:
    raise
  except Exception as e:  # noqa: BLE001  (h5py's errors on a malformed file)
    raise ZooImportError(f"{what}: not a readable Keras model ({_one_line(e)})") from None
  policy = KerasLSTMPolicy(units=units, activation=activation, recurrent_activation=recurrent_activation)
  return policy, net, {"keras_version": keras_version[:40]}


def read_npy_vector(path: pathlib.Path, size: int, what: str) -> np.ndarray:
  """A float vector [size] from an `.npy` file, read without pickle; finite."""
  data = read_regular_file(path, MAX_NPY_BYTES)
  if not data.startswith(b"\x93NUMPY"):
    raise ZooImportError(f"{what}: {path} is not an .npy file")
  try:
    arr = np.load(io.BytesIO(data), allow_pickle=False)
  except Exception as e:  # noqa: BLE001
    raise ZooImportError(f"{what}: {path} is not a readable .npy array ({_one_line(e)})") from None
  if arr.shape != (size,) or arr.dtype not in (np.float32, np.float64):
    raise ZooImportError(f"{what}: {path} holds {arr.dtype} {arr.shape}, expected float [{size}]")
  arr = arr.astype(np.float32)
  if not np.all(np.isfinite(arr)):
    raise ZooImportError(f"{what}: {path} holds non-finite values")
  return arr


# ---- the import --------------------------------------------------------------------------------------------
@dataclasses.dataclass
class Converted:
  source: Source
  file: str
  policy: Any
  params: Any
  metadata: dict[str, Any]


def find_sources(source_dir: pathlib.Path) -> tuple[list[tuple[Source, str, str]], list[str]]:
  """([(source, file path, repo root)], [skip notes]) of the published agent files under `source_dir`.

  A file is recognised by the tail of its path: its path inside the repository (`agent-zoo/...`,
  `saved_models/...`), so SOURCE_DIR may be the checkout or any folder within it.
  """
  by_tail = {s.path: s for s in SOURCES}
  found, notes, count = [], [], 0
  for dirpath, dirnames, filenames in os.walk(source_dir, followlinks=False):
    dirnames[:] = sorted(d for d in dirnames if d != ".git")
    for fn in sorted(filenames):
      count += 1
      if count > MAX_FILES_SCANNED:
        raise ZooImportError(f"{source_dir}: more than {MAX_FILES_SCANNED} files; name the repository's "
                             "folder")
      full = os.path.abspath(os.path.join(dirpath, fn)).replace(os.sep, "/")
      match = next((s for tail, s in by_tail.items() if full == tail or full.endswith("/" + tail)), None)
      if match is not None:
        found.append((match, full, full[:len(full) - len(match.path)]))
      elif any(f"/{p}" in full for p in NOT_OUR_GAMES):
        notes.append(f"skipped {full}: kick-and-defend is not one of pcx's games")
      elif fn.endswith((".pkl", "pkl", ".h5")):
        notes.append(f"skipped {full}: not one of the published agents of pcx's games")
  return found, notes


def convert(source: Source, file: str, root: str) -> Converted:
  """Reads, checks and converts one published agent file (nothing is written)."""
  obs_dim, act_dim = GAME_SPACES[source.game]
  what = file
  if source.origin == "original":
    data = read_regular_file(file, MAX_PKL_BYTES)
    flat = load_flat_float32_pickle(data, what)
    policy, params, facts = convert_gym_compete(flat, source.game, what)
    stats = None
  else:
    data = read_regular_file(file, MAX_H5_BYTES)
    policy, net, facts = read_keras_h5(data, obs_dim, act_dim, what)
    stats_dir = pathlib.Path(root) / source.stats
    mean = read_npy_vector(stats_dir / "obrs_mean.npy", obs_dim, what)
    std = read_npy_vector(stats_dir / "obrs_std.npy", obs_dim, what)
    if not np.all(std > 0):
      raise ZooImportError(f"{what}: {stats_dir / 'obrs_std.npy'} has entries <= 0")
    params = {"net": {"params": net}, "obs_norm": {"mean": mean, "std": std}}
    stats = {"path": source.stats, "obrs_mean_sha256": _sha256_file(stats_dir / "obrs_mean.npy"),
             "obrs_std_sha256": _sha256_file(stats_dir / "obrs_std.npy")}
  metadata = {
      "source": {"repo": source.repo, "path": source.path, "sha256": hashlib.sha256(data).hexdigest(),
                 "bytes": len(data), **({"stats": stats} if stats else {})},
      "origin": source.origin, "label": source.label, "imported_by": "python -m pcx.zoo import", **facts,
  }
  # `seat` only where the original plays it in one seat (pcx.evaluate's default --seat); symmetric: absent.
  metadata.update({k: v for k, v in (("seat", source.seat), ("role", source.role)) if v is not None})
  return Converted(source=source, file=file, policy=policy, params=params, metadata=metadata)


def _sha256_file(path: pathlib.Path) -> str:
  return hashlib.sha256(read_regular_file(path, MAX_NPY_BYTES)).hexdigest()


def write_agents(converted: list[Converted], out: pathlib.Path) -> list[pathlib.Path]:
  """Writes every converted agent under `out` (each into a temp folder, checked by loading, then moved)."""
  from pcx import checkpoint

  out.mkdir(parents=True, exist_ok=True)
  staging = pathlib.Path(tempfile.mkdtemp(prefix=".pcx-import-", dir=out))
  try:
    staged = []
    for i, c in enumerate(converted):
      obs_dim, act_dim = GAME_SPACES[c.source.game]
      folder = checkpoint.save_agent(staging / str(i), c.policy, c.params, game=c.source.game,
                                     obs_dim=obs_dim, act_dim=act_dim, metadata=c.metadata)
      checkpoint.load_agent(folder, game=c.source.game, obs_dim=obs_dim, act_dim=act_dim)
      staged.append(folder)
    written = []
    for folder, c in zip(staged, converted):
      dest = out / c.source.game / c.source.origin / c.source.k
      dest.parent.mkdir(parents=True, exist_ok=True)
      if dest.exists() or dest.is_symlink():
        old = staging / f"old-{len(written)}"
        os.replace(dest, old)
      os.replace(folder, dest)
      written.append(dest)
    return written
  finally:
    shutil.rmtree(staging, ignore_errors=True)


def _inside(path: pathlib.Path, folder: pathlib.Path) -> bool:
  try:
    path.resolve().relative_to(folder.resolve())
    return True
  except ValueError:
    return False


def main(argv=None) -> int:
  p = Parser(prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("source", metavar="SOURCE_DIR",
                 help="a checkout of either repository, or a folder within it")
  p.add_argument("--out", default=None, help="zoo folder to write (default: the local zoo, "
                                             "$PCX_LOCAL_ZOO or ~/.cache/pcx/zoo)")
  try:
    args = p.parse_args(argv)
  except BadArguments as e:
    return fail(PROG, str(e))
  source = pathlib.Path(args.source)
  if not source.is_dir():
    return fail(PROG, f"SOURCE_DIR {args.source!r} is not a folder")
  if args.out is not None and args.out.strip() == "":
    return fail(PROG, "--out must name a folder")
  out = pathlib.Path(args.out) if args.out is not None else zoo.local_zoo_root()
  checkout = pathlib.Path(__file__).resolve().parent.parent
  if (checkout / "pyproject.toml").is_file() and _inside(out, checkout):
    return fail(PROG, f"--out {str(out)!r} is inside pcx's own checkout; the published agents carry no "
                      "licence to be shipped: import them into a zoo outside it")
  try:
    found, notes = find_sources(source)
    if not found:
      return fail(PROG, f"no published agent files under {args.source!r} (expected a checkout of "
                        f"{ORIGINAL_REPO} or {BACKDOORL_REPO}, or a folder within one)")
    converted = []
    for s, file, root in found:
      try:
        converted.append(convert(s, file, root))
      except ZooImportError:
        raise
      except Exception as e:  # noqa: BLE001  (anything else a hostile file provokes is still one line)
        raise ZooImportError(f"{file}: cannot be imported ({_one_line(e)})") from None
  except ZooImportError as e:
    return fail(PROG, f"{e} (nothing written)")
  seen = {}
  for c in converted:
    if c.source.name in seen:
      return fail(PROG, f"{c.file} and {seen[c.source.name]} both become {c.source.name} (nothing written)")
    seen[c.source.name] = c.file
  try:
    written = write_agents(converted, out)
  except OSError as e:
    return fail(PROG, f"cannot write the zoo {str(out)!r}: {e.strerror or e}")
  for note in notes:
    print(note)
  for c, dest in sorted(zip(converted, written), key=lambda cw: cw[0].source.name):
    print(f"{c.source.name:42s} {c.policy.kind:17s} {c.metadata['label']:7s} <- "
          f"{c.source.repo}:{c.source.path} (sha256 {c.metadata['source']['sha256'][:12]})")
  print(f"imported {len(written)} agent{'s' if len(written) != 1 else ''} into {out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
