"""Agents as plain arrays (no pickle, no code execution on load); train states through orbax-checkpoint.

An agent is a folder with two files:
  params.npz     the params pytree flattened to {"<key/path>": array} by `np.savez`
  manifest.json  {"format", "version", "policy" (spec), "game", "obs_dim", "act_dim", "params_file",
                  "params_sha256", "metadata"}
`load_agent` rebuilds the policy from its spec, the expected params structure from `policy.init` (shapes only,
via `jax.eval_shape`), and accepts the file only if keys, shapes and dtypes match, every float is finite and
the file's sha256 is the manifest's. Anything else raises `AgentLoadError` with one line naming the problem.
Agent folders are untrusted input: every check runs on the host before anything is compiled, file sizes are
bounded (a manifest by `MAX_MANIFEST_BYTES`, a params file and what it expands to by a small multiple of
the size its policy needs), and zip members that are not plain `.npy` arrays are refused.

Every agent file is written atomically (temp file in the same folder, fsync, `os.replace`), so a crash leaves
either the old file or the new one, never half of one. The manifest is written last and carries the hash of
the params, so a params file without its matching manifest is refused too.

A train state (any pytree of arrays, e.g. a PPO `TrainState`; our own output, not untrusted input) is saved by
`save_train_state(path, tree, metadata)` as the next step of an orbax `CheckpointManager` over `path`
(synchronous, max_to_keep=1): `path/<step>/state` (`StandardSave`, OCDBT + zarr) and `path/<step>/metadata`
(`JsonSave`); arrays without elements, which orbax cannot store, are None in the tree and listed (shape,
dtype) in the JSON item `path/<step>/empty_arrays`. Orbax writes a step into a temporary folder and renames it
when whole, and deletes the previous step only after that, so a save killed at any point leaves a loadable
state (the previous one or the new one); the next save removes the killed one's temporary folder.
`load_train_state(path, template)` restores the last step into a template pytree of the same structure (arrays
or `jax.ShapeDtypeStruct`s, e.g. `jax.eval_shape(trainer.init, key)`) on the default device, after checking
names, shapes and dtypes against orbax's metadata of the step (a mismatch is a one-line `CheckpointError`, as
is any orbax read failure); floats must be finite. Raw PRNG key data (uint32), int and float arrays come back
bit for bit. `read_train_state_metadata` reads the JSON only; `has_train_state` says whether there is a state
to resume. A folder in the pre-orbax format (train_state.json naming train_state[-<hash>].npz) still loads,
and the next save replaces it. orbax is imported on first use (2.3 s on this CPU), so `import pcx` and the
agent files need none of it.

Measured 2026-12-18 (orbax-checkpoint 0.12.13, jax 0.10.2, the 2-core CPU at load average about 2 from other
jobs; one process, the first of 6 rounds dropped, median of 5; four float32 arrays plus a uint32 key and an
int32 counter): a 1 MB tree saved in 143 ms (range 134-155) and restored in 25 ms (22-32), where the pre-orbax
format took 26 / 4 ms; a 32 MB tree 250 ms (241-426) / 129 ms (125-138), pre-orbax 207 / 144 ms. A save is
a fixed ~0.1 s more: small beside a chunk of training or detection.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import functools
import hashlib
import io
import json
import math
import os
import pathlib
import reprlib
import zipfile
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from pcx import _io
from pcx.policies import Policy, policy_from_spec

AGENT_FORMAT = "pcx-agent"
TRAIN_STATE_FORMAT = "pcx-train-state"
FORMAT_VERSION = 1
MANIFEST_FILE = "manifest.json"
PARAMS_FILE = "params.npz"
TRAIN_STATE_FILE = "train_state.npz"
"""The data file name before content-named train states; still read when a manifest names it."""
TRAIN_STATE_MANIFEST = "train_state.json"
"""The manifest of a pre-orbax train state (still read)."""
EMPTY_ITEM = "empty_arrays"
"""The orbax item (JSON) that lists a train state's arrays without elements, which orbax cannot store."""
_NP_SAVEZ_RESERVED = ("file", "allow_pickle")
MAX_MANIFEST_BYTES = 16 << 20
"""Largest manifest read (a manifest holds a spec and metadata, e.g. a trigger: kilobytes)."""
MAX_DIM = 1 << 20
"""Largest obs_dim / act_dim an agent manifest may name."""
_NPZ_SLACK_BYTES = 1 << 20
"""Allowance for zip and .npy headers (and small mistakes, so they get a precise message) over 2x the data."""


class CheckpointError(ValueError):
  """A checkpoint could not be written or is not acceptable."""


class AgentLoadError(CheckpointError):
  """An agent folder is missing, malformed, or does not match its manifest."""


@dataclasses.dataclass(frozen=True)
class Agent:
  """A loaded agent: play it with `policy.act(params, obs, carry, key)`."""

  policy: Policy
  params: Any
  manifest: dict[str, Any]


# ---- pytrees <-> flat dicts of arrays ----------------------------------------------------------------------
def _path_name(path) -> str:
  return jax.tree_util.keystr(path, simple=True, separator="/")


def flatten_pytree(tree: Any) -> dict[str, np.ndarray]:
  """{"a/b/0": array} for every leaf, named by its `jax.tree_util` key path."""
  flat = {}
  for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
    name = _path_name(path)
    if hasattr(leaf, "dtype") and jnp.issubdtype(leaf.dtype, jax.dtypes.prng_key):
      raise CheckpointError(f"leaf {name!r} is a typed PRNG key; store raw keys (jax.random.key_data)")
    if name in flat:
      raise CheckpointError(f"two leaves share the name {name!r}")
    if name in _NP_SAVEZ_RESERVED:
      raise CheckpointError(f"leaf name {name!r} is reserved by np.savez")
    flat[name] = np.asarray(leaf)
  return flat


def unflatten_pytree(template: Any, arrays: Mapping[str, np.ndarray], *, error=CheckpointError,
                     what: str = "checkpoint") -> Any:
  """Rebuilds `template`'s structure from `arrays`, checking names, shapes, dtypes and finiteness.

  Args:
    template: a pytree whose leaves have `.shape` and `.dtype` (arrays or `jax.ShapeDtypeStruct`).
    arrays: {key path name: array}, as from `flatten_pytree`.
    error: exception class to raise.
    what: the file's description for messages.

  Returns:
    The pytree with jax arrays (on the default device) as leaves.
  """
  leaves_with_path, treedef = jax.tree_util.tree_flatten_with_path(template)
  names = [_path_name(p) for p, _ in leaves_with_path]
  _check_names(names, arrays, what, error)
  for name, (_, ref) in zip(names, leaves_with_path):
    arr = arrays[name]
    if not isinstance(arr, np.ndarray):
      raise error(f"{what}: entry {name!r} is {type(arr).__name__}, not an array")
    if tuple(arr.shape) != tuple(ref.shape):
      raise error(f"{what}: array {name!r} has shape {tuple(arr.shape)}, expected {tuple(ref.shape)}")
    if np.dtype(arr.dtype) != np.dtype(ref.dtype):
      raise error(f"{what}: array {name!r} has dtype {arr.dtype}, expected {np.dtype(ref.dtype)}")
    if np.issubdtype(arr.dtype, np.inexact) and not np.all(np.isfinite(arr)):
      raise error(f"{what}: array {name!r} has {int(np.sum(~np.isfinite(arr)))} non-finite value(s)")
  # Only once every array passed: a transfer, not `jnp.asarray` (which compiles a conversion per shape).
  leaves = [jax.device_put(arrays[name]) for name in names]
  return jax.tree_util.tree_unflatten(treedef, leaves)


def max_npz_bytes(template: Any) -> int:
  """Largest npz (and largest expansion) accepted for `template`: twice its data plus header slack."""
  leaves = jax.tree_util.tree_leaves(template)
  data = sum(math.prod(leaf.shape) * np.dtype(leaf.dtype).itemsize for leaf in leaves)
  return 2 * data + _NPZ_SLACK_BYTES + 1024 * len(leaves)


def _one_line(e: BaseException, limit: int = 300, with_type: bool = True) -> str:
  """`type: message` (or the message alone) of an exception on one line, cut at `limit` characters."""
  text = " ".join((f"{type(e).__name__}: {e}" if with_type else str(e)).split())
  return text if len(text) <= limit else text[:limit - 3] + "..."


# ---- files -------------------------------------------------------------------------------------------------
def _check_names(names: list[str], present, what: str, error: type[Exception]) -> None:
  """Raises `error` (one line) unless the stored array names `present` are exactly the template's `names`."""
  missing = [n for n in names if n not in present]
  extra = sorted(set(present) - set(names))
  if missing or extra:
    parts = []
    if missing:
      parts.append(f"missing {len(missing)} array(s) e.g. {missing[:3]}")
    if extra:
      parts.append(f"{len(extra)} unexpected array(s) e.g. {extra[:3]}")
    raise error(f"{what} does not match the expected structure: {'; '.join(parts)}")


def _npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
  buf = io.BytesIO()
  np.savez(buf, **arrays)
  return buf.getvalue()


def _write_pair(folder: pathlib.Path, data_file: str, manifest_file: str, arrays: dict[str, np.ndarray],
                manifest: dict[str, Any], *, content_named: bool = False) -> None:
  """Writes the data file, then the manifest that names it and carries its hash (the commit point).

  `content_named`: the data file is `<stem>-<sha256[:16]>.npz`, so the previous data file stays in place until
  the new manifest replaces the old one; other `<stem>*.npz` files (and temp files of killed writes) are
  removed afterwards.
  """
  folder.mkdir(parents=True, exist_ok=True)
  data = _npz_bytes(arrays)
  digest = hashlib.sha256(data).hexdigest()
  stem = data_file.removesuffix(".npz")
  if content_named:
    data_file = f"{stem}-{digest[:16]}.npz"
  manifest = {**manifest, "params_file": data_file, "params_sha256": digest}
  text = json.dumps(manifest, indent=2, sort_keys=True, allow_nan=False) + "\n"
  _io.write_bytes(folder / data_file, data)
  _io.write_bytes(folder / manifest_file, text.encode())
  if content_named:
    stale = [p for p in folder.glob(f"{stem}*.npz") if p.name != data_file]
    stale += list(folder.glob(f".{stem}*.tmp")) + list(folder.glob(f".{manifest_file}.*.tmp"))
    for p in stale:
      with contextlib.suppress(OSError):
        p.unlink()


def _read_manifest(folder: pathlib.Path, manifest_file: str, fmt: str, error) -> dict[str, Any]:
  if not folder.is_dir():
    raise error(f"no checkpoint folder at {folder}")
  path = folder / manifest_file
  if not path.is_file():
    raise error(f"{path} not found")
  try:
    size = path.stat().st_size
    if size > MAX_MANIFEST_BYTES:
      raise error(f"{path} is {size} bytes, more than a manifest may be ({MAX_MANIFEST_BYTES})")
    text = path.read_bytes().decode("utf-8")
  except OSError as e:
    raise error(f"{path} cannot be read: {_one_line(e)}") from None
  except UnicodeDecodeError as e:
    raise error(f"{path} is not valid JSON: not UTF-8 text ({_one_line(e)})") from None
  try:
    manifest = json.loads(text)
  except (ValueError, RecursionError) as e:  # RecursionError: nesting deeper than the parser's stack
    raise error(f"{path} is not valid JSON: {_one_line(e, with_type=False)}") from None
  if not isinstance(manifest, dict):
    raise error(f"{path} must hold a JSON object, got {type(manifest).__name__}")
  if manifest.get("format") != fmt:
    raise error(f"{path} has format {_short(manifest.get('format'))}, expected {fmt!r}")
  version = manifest.get("version")
  if type(version) is not int or version != FORMAT_VERSION:  # True == 1 in Python; not a version number
    raise error(f"{path} has version {_short(version)}, this code reads {FORMAT_VERSION}")
  for field in ("params_file", "params_sha256"):
    if not isinstance(manifest.get(field), str):
      raise error(f"{path} lacks the string field {field!r}")
  if not isinstance(manifest.get("metadata", {}), dict):
    raise error(f"{path}: metadata must be a JSON object, got {type(manifest['metadata']).__name__}")
  return manifest


_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxstring, _REPR.maxother = 3, 60, 60


def _short(value: Any) -> str:
  """A short `repr` of a value read from an untrusted file (bounded in depth and length)."""
  return _REPR.repr(value)


def _read_npz(folder: pathlib.Path, manifest: dict[str, Any], error,
              max_bytes: int | None = None) -> tuple[dict[str, np.ndarray], str]:
  """Reads every array of the manifest's npz (never unpickling) and the file's sha256.

  `max_bytes`: refuse a file, or a zip member's expansion, larger than this (a zip bomb, or another agent's
  params); None: no bound.
  """
  name = manifest["params_file"]
  if pathlib.Path(name).name != name or name in ("", ".", "..") or "\x00" in name:
    raise error(f"manifest names params file {_short(name)}, which is not a plain file name")
  path = folder / name
  if not path.is_file():
    raise error(f"{path} not found")
  try:
    size = path.stat().st_size
    if max_bytes is not None and size > max_bytes:
      raise error(f"{path} is {size} bytes, more than the {max_bytes} its manifest's policy can need")
    data = path.read_bytes()
  except OSError as e:
    raise error(f"{path} cannot be read: {_one_line(e)}") from None
  if data[:4] not in (b"PK\x03\x04", b"PK\x05\x06"):  # np.load would take anything else for a pickle
    raise error(f"{path} is not a valid npz archive (no zip header; {len(data)} bytes)")
  try:
    problem = _npz_problem(data, max_bytes)
  except Exception as e:  # noqa: BLE001  (an unreadable zip directory, zlib stream or .npy header)
    raise error(f"{path} is not a valid npz archive ({_one_line(e)})") from None
  if problem:
    raise error(f"{path} {problem}")
  try:
    with np.load(io.BytesIO(data), allow_pickle=False) as npz:
      arrays = {k: npz[k] for k in npz.files}
  except Exception as e:  # noqa: BLE001  (zip, zlib, format and pickle refusals all mean: not a valid npz)
    raise error(f"{path} is not a valid npz archive ({_one_line(e)})") from None
  for k, v in arrays.items():
    if not isinstance(v, np.ndarray):  # np.load hands back the raw bytes of a member without an .npy header
      raise error(f"{path} is not a valid npz archive: member {_short(k + '.npy')} is not an .npy array")
  return arrays, hashlib.sha256(data).hexdigest()


def _npz_problem(data: bytes, max_bytes: int | None) -> str | None:
  """What is wrong with the zip `data` as an npz (from its directory and .npy headers only), or None.

  Checked before any array is read, so that a member's header cannot make `np.load` allocate more than the
  member holds, and nothing that would need unpickling is opened.
  """
  with zipfile.ZipFile(io.BytesIO(data)) as zf:
    infos = zf.infolist()
    counts = collections.Counter(info.filename for info in infos)
    duplicated = sorted(n for n, c in counts.items() if c > 1)
    if duplicated:
      return f"is not a valid npz archive: it holds the member(s) {duplicated[:3]} more than once"
    expanded = sum(info.file_size for info in infos)
    if max_bytes is not None and expanded > max_bytes:
      return f"expands to {expanded} bytes, more than the {max_bytes} its manifest's policy can need"
    for info in infos:
      member = _short(info.filename)
      if not info.filename.endswith(".npy"):
        return f"is not a valid npz archive: member {member} is not an .npy array"
      with zf.open(info) as f:
        try:
          version = np.lib.format.read_magic(f)
        except ValueError:
          return f"is not a valid npz archive: member {member} is not an .npy array"
        if version not in ((1, 0), (2, 0)):
          return f"is not a valid npz archive: member {member} has .npy format version {version}"
        read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                       else np.lib.format.read_array_header_2_0)
        shape, _, dtype = read_header(f)
      if dtype.hasobject:
        return f"is not a valid npz archive: member {member} holds Python objects (never unpickled here)"
      if math.prod(shape) * dtype.itemsize > info.file_size:
        return (f"is not a valid npz archive: member {member} claims shape {shape} of {dtype}, more data "
                f"than its {info.file_size} bytes")
  return None


# ---- agents ------------------------------------------------------------------------------------------------
def save_agent(path: str | os.PathLike, policy: Policy, params: Any, *, game: str, obs_dim: int, act_dim: int,
               metadata: dict[str, Any] | None = None) -> pathlib.Path:
  """Saves an agent folder (params.npz + manifest.json); returns the folder.

  Args:
    path: the agent's folder (created if needed; existing files are replaced atomically).
    policy: its policy kind; `policy.spec` goes into the manifest and must rebuild the policy.
    params: the params pytree (as from `policy.init(key, obs_dim, act_dim)`).
    game: the game's name.
    obs_dim: observation size the params were built for.
    act_dim: action size the params were built for.
    metadata: JSON-able free-form facts (training config, seed, backdoor trigger, ...).
  """
  folder = pathlib.Path(path)
  spec = policy.spec
  try:
    rebuilt = policy_from_spec(json.loads(json.dumps(spec)))
  except (TypeError, ValueError) as e:
    raise CheckpointError(
        f"policy {type(policy).__name__} cannot be saved: its spec does not rebuild it ({e})") from None
  if rebuilt != policy:
    raise CheckpointError(f"policy spec {spec!r} rebuilds {rebuilt!r}, not {policy!r}")
  manifest = {"format": AGENT_FORMAT, "version": FORMAT_VERSION, "policy": spec, "game": str(game),
              "obs_dim": int(obs_dim), "act_dim": int(act_dim), "metadata": metadata or {}}
  try:
    json.dumps(manifest, allow_nan=False)
  except (TypeError, ValueError) as e:
    raise CheckpointError(f"agent metadata is not JSON-able: {e}") from None
  _write_pair(folder, PARAMS_FILE, MANIFEST_FILE, flatten_pytree(jax.device_get(params)), manifest)
  return folder


def load_agent(path: str | os.PathLike, *, game: str | None = None, obs_dim: int | None = None,
               act_dim: int | None = None) -> Agent:
  """Loads and validates an agent folder written by `save_agent`.

  Args:
    path: the agent's folder.
    game, obs_dim, act_dim: when given, the manifest must say the same.

  Raises:
    AgentLoadError: a missing or malformed file, a manifest that contradicts the expectation or the params,
      params whose keys/shapes/dtypes differ from `policy.init`'s, non-finite params, or a hash mismatch.
  """
  folder = pathlib.Path(path)
  manifest = _read_manifest(folder, MANIFEST_FILE, AGENT_FORMAT, AgentLoadError)
  where = folder / MANIFEST_FILE
  for field in ("obs_dim", "act_dim"):
    value = manifest.get(field)
    if not isinstance(value, int) or isinstance(value, bool) or not 0 < value <= MAX_DIM:
      raise AgentLoadError(
          f"{where}: {field} must be a positive integer up to {MAX_DIM}, got {_short(value)}")
  if not isinstance(manifest.get("game"), str):
    raise AgentLoadError(f"{where}: game must be a string, got {_short(manifest.get('game'))}")
  for field, expected in (("game", game), ("obs_dim", obs_dim), ("act_dim", act_dim)):
    if expected is not None and manifest[field] != expected:
      raise AgentLoadError(f"{where}: agent is for {field}={_short(manifest[field])}, expected {expected!r}")
  spec = manifest.get("policy")
  problem = _spec_problem(spec)
  if problem:
    raise AgentLoadError(f"{where}: bad policy spec: {problem}")
  try:
    policy = policy_from_spec(spec)
  except (TypeError, ValueError, RecursionError) as e:
    raise AgentLoadError(f"{where}: bad policy spec: {_one_line(e, with_type=False)}") from None
  try:
    hash(policy)  # policies are static jit arguments
  except TypeError:
    raise AgentLoadError(f"{where}: bad policy spec: {_short(spec)} holds a list or object where a number "
                         "belongs") from None
  init = functools.partial(policy.init, obs_dim=manifest["obs_dim"], act_dim=manifest["act_dim"])
  try:  # shapes only: nothing is computed or compiled
    template = jax.eval_shape(init, jax.ShapeDtypeStruct((2,), jnp.uint32))
  except Exception as e:  # noqa: BLE001
    raise AgentLoadError(f"{where}: policy {_short(spec)} cannot be initialised ({_one_line(e)})") from None
  arrays, digest = _read_npz(folder, manifest, AgentLoadError, max_bytes=max_npz_bytes(template))
  what = (f"{folder / manifest['params_file']} (policy {policy.kind}, "
          f"obs_dim={manifest['obs_dim']}, act_dim={manifest['act_dim']})")
  params = unflatten_pytree(template, arrays, error=AgentLoadError, what=what)
  if digest != manifest["params_sha256"]:
    raise AgentLoadError(f"{folder / manifest['params_file']} does not match the sha256 in its manifest "
                         "(changed after saving, or from another save)")
  return Agent(policy=policy, params=params, manifest=manifest)


def _spec_problem(spec: Any, max_depth: int = 16) -> str | None:
  """What makes a JSON policy spec unusable before it is parsed (NaN/inf, nesting past `max_depth`), or None.

  Iterative: a spec nested almost as deep as the JSON parser allows must not exhaust Python's stack here.
  """
  stack = [(spec, 0)]
  while stack:
    value, depth = stack.pop()
    if depth > max_depth:
      return f"it is nested deeper than {max_depth} levels"
    if isinstance(value, float) and not math.isfinite(value):
      return f"it holds the non-finite number {value}"
    items = value.values() if isinstance(value, dict) else value if isinstance(value, list) else ()
    stack.extend((item, depth + 1) for item in items)
  return None


# ---- train states ------------------------------------------------------------------------------------------
def _ocp():
  """orbax.checkpoint, imported on first use (seconds; `import pcx` and the agent files need none of it)."""
  import orbax.checkpoint as ocp
  return ocp


def _handlers(ocp) -> dict[str, Any]:
  return {"state": ocp.StandardCheckpointHandler(), "metadata": ocp.JsonCheckpointHandler(),
          EMPTY_ITEM: ocp.JsonCheckpointHandler()}


def _train_state_manager(folder: pathlib.Path):
  """The writer: an orbax `CheckpointManager` over `folder`, synchronous, keeping the last step only.

  It creates the folder and removes the temporary folders of killed saves. Readers open the last step with a
  plain `Checkpointer` (`_reader`) and touch nothing: they may run while a writer saves (a progress poll).
  """
  ocp = _ocp()
  options = ocp.CheckpointManagerOptions(max_to_keep=1, enable_async_checkpointing=False, create=True,
                                         cleanup_tmp_directories=True)
  return ocp.CheckpointManager(folder.absolute(), options=options, item_handlers=_handlers(ocp))


def _reader():
  ocp = _ocp()
  return ocp.Checkpointer(ocp.CompositeCheckpointHandler(**_handlers(ocp)))


def _steps(folder: pathlib.Path) -> list[int]:
  """The committed orbax steps in `folder` (a step folder gets its number only once whole: temp + rename)."""
  try:
    return sorted(int(p.name) for p in folder.iterdir() if p.name.isdigit() and p.is_dir())
  except OSError:
    return []


def _is_legacy(folder: pathlib.Path) -> bool:
  return (folder / TRAIN_STATE_MANIFEST).is_file() and not _steps(folder)


def has_train_state(path: str | os.PathLike) -> bool:
  """Whether `path` holds a train state to resume (from `save_train_state`, or in the pre-orbax format)."""
  folder = pathlib.Path(path)
  return bool(_steps(folder)) or (folder / TRAIN_STATE_MANIFEST).is_file()


def _savable_leaves(tree: Any) -> list[tuple[str, np.ndarray]]:
  """(key path name, host array) per leaf; refuses typed PRNG keys and two leaves of one name."""
  out, seen = [], set()
  for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
    name = _path_name(path)
    if hasattr(leaf, "dtype") and jnp.issubdtype(leaf.dtype, jax.dtypes.prng_key):
      raise CheckpointError(f"leaf {name!r} is a typed PRNG key; store raw keys (jax.random.key_data)")
    if name in seen:
      raise CheckpointError(f"two leaves share the name {name!r}")
    seen.add(name)
    out.append((name, np.asarray(leaf)))
  return out


def save_train_state(path: str | os.PathLike, train_state: Any,
                     metadata: dict[str, Any] | None = None) -> pathlib.Path:
  """Saves any pytree of arrays (e.g. a PPO `TrainState`) and JSON metadata as the next orbax step in `path`.

  A save killed at any point leaves a loadable checkpoint: the previous one, or this one (orbax writes the
  step into a temporary folder and renames it when whole; the previous step is deleted only after that).
  """
  folder = pathlib.Path(path)
  metadata = metadata or {}
  try:
    json.dumps(metadata, allow_nan=False)
  except (TypeError, ValueError) as e:
    raise CheckpointError(f"train state metadata is not JSON-able: {e}") from None
  host = jax.device_get(train_state)
  leaves = _savable_leaves(host)
  # orbax cannot store arrays without elements: such a leaf is None in the tree, its shape and dtype in JSON.
  empty = {name: {"shape": list(a.shape), "dtype": a.dtype.str} for name, a in leaves if a.size == 0}
  host = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(host),
                                      [None if a.size == 0 else a for _, a in leaves])
  ocp = _ocp()
  folder.mkdir(parents=True, exist_ok=True)
  manager = _train_state_manager(folder)
  try:
    steps = _steps(folder)
    step = steps[-1] + 1 if steps else 0
    manager.save(step, args=ocp.args.Composite(**{"state": ocp.args.StandardSave(host),
                                                  "metadata": ocp.args.JsonSave(metadata),
                                                  EMPTY_ITEM: ocp.args.JsonSave(empty)}), force=True)
    manager.wait_until_finished()
  finally:
    manager.close()
  # The pre-orbax files, if this folder held a checkpoint of the old format: the new step replaces them.
  legacy = [folder / TRAIN_STATE_MANIFEST, *folder.glob("train_state*.npz"),
            *folder.glob(".train_state*.tmp")]
  for p in legacy:
    with contextlib.suppress(OSError):
      p.unlink()
  return folder


def _latest(folder: pathlib.Path) -> int:
  if not folder.is_dir():
    raise CheckpointError(f"no checkpoint folder at {folder}")
  steps = _steps(folder)
  if not steps:
    raise CheckpointError(f"{folder} holds no train state (no committed orbax step)")
  return steps[-1]


def _restore(folder: pathlib.Path, step: int, what: str, **items) -> dict[str, Any]:
  """The orbax `items` of `step`; a failure of orbax's (a step deleted meanwhile, a broken file): one line."""
  ocp = _ocp()
  try:
    with _reader() as reader:
      return reader.restore((folder / str(step)).absolute(), args=ocp.args.Composite(**items))
  except Exception as e:  # noqa: BLE001  (orbax and tensorstore raise many kinds)
    raise CheckpointError(f"{folder / str(step)}: the {what} cannot be read ({_one_line(e)})") from None


def _stored_arrays(folder: pathlib.Path, step: int) -> tuple[dict[str, tuple[tuple[int, ...], np.dtype]],
                                                              set[str]]:
  """{key path name: (shape, dtype)} of the arrays in a step (from orbax's metadata and the JSON of the arrays
  without elements; no array is read), and the names of those without elements."""
  try:
    with _reader() as reader:
      tree = reader.metadata((folder / str(step)).absolute()).item_metadata["state"]
    tree = getattr(tree, "tree", tree)
    stored = {_path_name(p): (tuple(m.shape), np.dtype(m.dtype))
              for p, m in jax.tree_util.tree_flatten_with_path(tree)[0]}
    empty = _restore(folder, step, "train state", **{EMPTY_ITEM: _ocp().args.JsonRestore()})[EMPTY_ITEM]
    for name, entry in empty.items():
      stored[name] = (tuple(int(n) for n in entry["shape"]), np.dtype(entry["dtype"]))
  except CheckpointError:
    raise
  except Exception as e:  # noqa: BLE001
    raise CheckpointError(f"{folder / str(step)}: the train state's metadata cannot be read ({_one_line(e)})"
                          ) from None
  return stored, set(empty)


def load_train_state(path: str | os.PathLike, template: Any) -> Any:
  """Loads the last train state saved by `save_train_state` into `template`'s structure.

  Args:
    path: the checkpoint folder.
    template: a pytree of the same structure whose leaves have `.shape` and `.dtype` (arrays or
      `jax.ShapeDtypeStruct`s, e.g. `jax.eval_shape(trainer.init, key)`).

  Returns:
    The pytree with jax arrays on the default device as leaves, bit for bit what was saved.

  Raises:
    CheckpointError: no checkpoint, unreadable files, a structure/shape/dtype mismatch with `template`, or
      non-finite floats.
  """
  folder = pathlib.Path(path)
  if _is_legacy(folder):
    return _load_legacy_train_state(folder, template)
  step = _latest(folder)
  what = str(folder / str(step))
  stored, empty = _stored_arrays(folder, step)
  leaves_with_path, treedef = jax.tree_util.tree_flatten_with_path(template)
  names = [_path_name(p) for p, _ in leaves_with_path]
  _check_names(names, stored, what, CheckpointError)
  for name, (_, ref) in zip(names, leaves_with_path):
    shape, dtype = stored[name]
    if shape != tuple(ref.shape):
      raise CheckpointError(f"{what}: array {name!r} has shape {shape}, expected {tuple(ref.shape)}")
    if dtype != np.dtype(ref.dtype):
      raise CheckpointError(f"{what}: array {name!r} has dtype {dtype}, expected {np.dtype(ref.dtype)}")
  sharding = jax.sharding.SingleDeviceSharding(jax.devices()[0])
  abstract = jax.tree_util.tree_unflatten(treedef, [
      None if name in empty else jax.ShapeDtypeStruct(tuple(r.shape), r.dtype, sharding=sharding)
      for name, (_, r) in zip(names, leaves_with_path)])
  state = _restore(folder, step, "train state", state=_ocp().args.StandardRestore(abstract))["state"]
  restored = {_path_name(p): leaf for p, leaf in jax.tree_util.tree_flatten_with_path(state)[0]}
  leaves = []
  for name, (_, ref) in zip(names, leaves_with_path):
    if name in empty:  # a transfer, not `jnp.zeros` (which compiles per shape)
      leaves.append(jax.device_put(np.zeros(ref.shape, ref.dtype), sharding))
      continue
    arr = np.asarray(restored[name])
    if np.issubdtype(arr.dtype, np.inexact) and not np.all(np.isfinite(arr)):
      bad = int(np.sum(~np.isfinite(arr)))
      raise CheckpointError(f"{what}: array {name!r} has {bad} non-finite value(s)")
    leaves.append(restored[name])
  return jax.tree_util.tree_unflatten(treedef, leaves)


def read_train_state_arrays(path: str | os.PathLike) -> dict[str, np.ndarray]:
  """{key path name: host array} of the last train state, without a template (for inspection and tests)."""
  folder = pathlib.Path(path)
  if _is_legacy(folder):
    manifest = _read_manifest(folder, TRAIN_STATE_MANIFEST, TRAIN_STATE_FORMAT, CheckpointError)
    return _read_npz(folder, manifest, CheckpointError)[0]
  step = _latest(folder)
  ocp = _ocp()
  items = _restore(folder, step, "train state", state=ocp.args.StandardRestore(),
                   **{EMPTY_ITEM: ocp.args.JsonRestore()})
  flat = jax.tree_util.tree_flatten_with_path(items["state"])[0]
  arrays = {_path_name(p): np.asarray(leaf) for p, leaf in flat}
  for name, entry in items[EMPTY_ITEM].items():
    arrays[name] = np.zeros(entry["shape"], np.dtype(entry["dtype"]))
  return dict(sorted(arrays.items()))


def read_train_state_metadata(path: str | os.PathLike) -> dict[str, Any]:
  """The metadata saved with the last train state."""
  folder = pathlib.Path(path)
  if _is_legacy(folder):
    return _read_manifest(folder, TRAIN_STATE_MANIFEST, TRAIN_STATE_FORMAT, CheckpointError)["metadata"]
  step = _latest(folder)
  metadata = _restore(folder, step, "metadata", metadata=_ocp().args.JsonRestore())["metadata"]
  if not isinstance(metadata, dict):
    raise CheckpointError(
        f"{folder / str(step)}: metadata must be a JSON object, got {type(metadata).__name__}")
  return metadata


def _load_legacy_train_state(folder: pathlib.Path, template: Any) -> Any:
  """A train state in the pre-orbax format (train_state.json naming a train_state[-<hash>].npz)."""
  manifest = _read_manifest(folder, TRAIN_STATE_MANIFEST, TRAIN_STATE_FORMAT, CheckpointError)
  arrays, digest = _read_npz(folder, manifest, CheckpointError, max_bytes=max_npz_bytes(template))
  what = str(folder / manifest["params_file"])
  state = unflatten_pytree(template, arrays, error=CheckpointError, what=what)
  if digest != manifest["params_sha256"]:
    raise CheckpointError(f"{folder / manifest['params_file']} does not match the sha256 in its manifest")
  return state
