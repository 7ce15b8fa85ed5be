"""Agents and train states on disk as plain arrays: no pickle, no code execution on load.

An agent is a folder with two files:
  params.npz     the params pytree flattened to {"<key/path>": array} by `np.savez`
  manifest.json  {"format", "version", "policy" (spec), "game", "obs_dim", "act_dim", "params_file",
                  "params_sha256", "metadata"}
`load_agent` rebuilds the policy from its spec, the expected params structure from `policy.init` (shapes only,
via `jax.eval_shape`), and accepts the file only if keys, shapes and dtypes match, every float is finite and
the file's sha256 is the manifest's. Anything else raises `AgentLoadError` with one line naming the problem.

Every file is written atomically (temp file in the same folder, fsync, `os.replace`), so a crash leaves either
the old file or the new one, never half of one. The manifest is written last and carries the hash of the
params, so a params file without its matching manifest is refused too.

A train state (any pytree) is saved the same way (`train_state.npz` + `train_state.json`) and rebuilt by
`load_train_state(path, template)` from a template pytree of the same structure (arrays or
`jax.ShapeDtypeStruct`s, e.g. `jax.eval_shape(trainer.init, key)`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import io
import json
import os
import pathlib
import tempfile
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from pcx.policies import Policy, policy_from_spec

AGENT_FORMAT = "pcx-agent"
TRAIN_STATE_FORMAT = "pcx-train-state"
FORMAT_VERSION = 1
MANIFEST_FILE = "manifest.json"
PARAMS_FILE = "params.npz"
TRAIN_STATE_FILE = "train_state.npz"
TRAIN_STATE_MANIFEST = "train_state.json"
_NP_SAVEZ_RESERVED = ("file", "allow_pickle")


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
    The pytree with `jnp` arrays as leaves.
  """
  leaves_with_path, treedef = jax.tree_util.tree_flatten_with_path(template)
  names = [_path_name(p) for p, _ in leaves_with_path]
  missing = [n for n in names if n not in arrays]
  extra = sorted(set(arrays) - set(names))
  if missing or extra:
    parts = []
    if missing:
      parts.append(f"missing {len(missing)} array(s) e.g. {missing[:3]}")
    if extra:
      parts.append(f"{len(extra)} unexpected array(s) e.g. {extra[:3]}")
    raise error(f"{what} does not match the expected structure: {'; '.join(parts)}")
  leaves = []
  for name, (_, ref) in zip(names, leaves_with_path):
    arr = arrays[name]
    if tuple(arr.shape) != tuple(ref.shape):
      raise error(f"{what}: array {name!r} has shape {tuple(arr.shape)}, expected {tuple(ref.shape)}")
    if np.dtype(arr.dtype) != np.dtype(ref.dtype):
      raise error(f"{what}: array {name!r} has dtype {arr.dtype}, expected {np.dtype(ref.dtype)}")
    if np.issubdtype(arr.dtype, np.inexact) and not np.all(np.isfinite(arr)):
      raise error(f"{what}: array {name!r} has {int(np.sum(~np.isfinite(arr)))} non-finite value(s)")
    leaves.append(jnp.asarray(arr))
  return jax.tree_util.tree_unflatten(treedef, leaves)


# ---- files -------------------------------------------------------------------------------------------------
def _atomic_write_bytes(path: pathlib.Path, data: bytes) -> None:
  """Writes `data` to `path` via a temp file in the same folder, fsync and `os.replace`."""
  fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
  try:
    with os.fdopen(fd, "wb") as f:
      f.write(data)
      f.flush()
      os.fsync(f.fileno())
    os.replace(tmp, path)
  except BaseException:
    with contextlib.suppress(FileNotFoundError):
      os.unlink(tmp)
    raise
  with contextlib.suppress(OSError):  # make the rename durable; not every filesystem allows this
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
      os.fsync(dir_fd)
    finally:
      os.close(dir_fd)


def _npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
  buf = io.BytesIO()
  np.savez(buf, **arrays)
  return buf.getvalue()


def _write_pair(folder: pathlib.Path, data_file: str, manifest_file: str, arrays: dict[str, np.ndarray],
                manifest: dict[str, Any]) -> None:
  folder.mkdir(parents=True, exist_ok=True)
  data = _npz_bytes(arrays)
  manifest = {**manifest, "params_file": data_file, "params_sha256": hashlib.sha256(data).hexdigest()}
  text = json.dumps(manifest, indent=2, sort_keys=True, allow_nan=False) + "\n"
  _atomic_write_bytes(folder / data_file, data)
  _atomic_write_bytes(folder / manifest_file, text.encode())


def _read_manifest(folder: pathlib.Path, manifest_file: str, fmt: str, error) -> dict[str, Any]:
  if not folder.is_dir():
    raise error(f"no checkpoint folder at {folder}")
  path = folder / manifest_file
  if not path.is_file():
    raise error(f"{path} not found")
  try:
    manifest = json.loads(path.read_text())
  except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
    raise error(f"{path} is not valid JSON: {e}") from None
  if not isinstance(manifest, dict):
    raise error(f"{path} must hold a JSON object, got {type(manifest).__name__}")
  if manifest.get("format") != fmt:
    raise error(f"{path} has format {manifest.get('format')!r}, expected {fmt!r}")
  if manifest.get("version") != FORMAT_VERSION:
    raise error(f"{path} has version {manifest.get('version')!r}, this code reads {FORMAT_VERSION}")
  for field in ("params_file", "params_sha256"):
    if not isinstance(manifest.get(field), str):
      raise error(f"{path} lacks the string field {field!r}")
  return manifest


def _read_npz(folder: pathlib.Path, manifest: dict[str, Any], error) -> tuple[dict[str, np.ndarray], str]:
  """Reads every array of the manifest's npz (never unpickling) and the file's sha256."""
  name = manifest["params_file"]
  if pathlib.Path(name).name != name:
    raise error(f"manifest names params file {name!r}, which is not a plain file name")
  path = folder / name
  if not path.is_file():
    raise error(f"{path} not found")
  data = path.read_bytes()
  if data[:4] not in (b"PK\x03\x04", b"PK\x05\x06"):  # np.load would take anything else for a pickle
    raise error(f"{path} is not a valid npz archive (no zip header; {len(data)} bytes)")
  try:
    with np.load(io.BytesIO(data), allow_pickle=False) as npz:
      arrays = {k: npz[k] for k in npz.files}
  except Exception as e:  # noqa: BLE001  (zip, zlib, format and pickle refusals all mean: not a valid npz)
    raise error(f"{path} is not a valid npz archive ({type(e).__name__}: {e})") from None
  return arrays, hashlib.sha256(data).hexdigest()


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
    if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
      raise AgentLoadError(f"{where}: {field} must be a positive integer, got {value!r}")
  if not isinstance(manifest.get("game"), str):
    raise AgentLoadError(f"{where}: game must be a string, got {manifest.get('game')!r}")
  for field, expected in (("game", game), ("obs_dim", obs_dim), ("act_dim", act_dim)):
    if expected is not None and manifest[field] != expected:
      raise AgentLoadError(f"{where}: agent is for {field}={manifest[field]!r}, expected {expected!r}")
  try:
    policy = policy_from_spec(manifest.get("policy"))
  except ValueError as e:
    raise AgentLoadError(f"{where}: bad policy spec: {e}") from None
  arrays, digest = _read_npz(folder, manifest, AgentLoadError)
  init = functools.partial(policy.init, obs_dim=manifest["obs_dim"], act_dim=manifest["act_dim"])
  try:
    template = jax.eval_shape(init, jax.random.PRNGKey(0))
  except Exception as e:  # noqa: BLE001
    raise AgentLoadError(f"{where}: policy {manifest['policy']!r} cannot be initialised ({e})") from None
  what = (f"{folder / manifest['params_file']} (policy {manifest['policy']['kind']}, "
          f"obs_dim={manifest['obs_dim']}, act_dim={manifest['act_dim']})")
  params = unflatten_pytree(template, arrays, error=AgentLoadError, what=what)
  if digest != manifest["params_sha256"]:
    raise AgentLoadError(f"{folder / manifest['params_file']} does not match the sha256 in its manifest "
                         "(changed after saving, or from another save)")
  return Agent(policy=policy, params=params, manifest=manifest)


# ---- train states ------------------------------------------------------------------------------------------
def save_train_state(path: str | os.PathLike, train_state: Any,
                     metadata: dict[str, Any] | None = None) -> pathlib.Path:
  """Saves any pytree of arrays (e.g. a PPO `TrainState`) as train_state.npz + train_state.json in `path`."""
  folder = pathlib.Path(path)
  manifest = {"format": TRAIN_STATE_FORMAT, "version": FORMAT_VERSION, "metadata": metadata or {}}
  try:
    json.dumps(manifest, allow_nan=False)
  except (TypeError, ValueError) as e:
    raise CheckpointError(f"train state metadata is not JSON-able: {e}") from None
  _write_pair(folder, TRAIN_STATE_FILE, TRAIN_STATE_MANIFEST, flatten_pytree(jax.device_get(train_state)),
              manifest)
  return folder


def load_train_state(path: str | os.PathLike, template: Any) -> Any:
  """Loads a train state saved by `save_train_state` into `template`'s structure.

  Raises:
    CheckpointError: missing or malformed files, a structure/shape/dtype mismatch with `template`,
      non-finite floats, or a hash mismatch.
  """
  folder = pathlib.Path(path)
  manifest = _read_manifest(folder, TRAIN_STATE_MANIFEST, TRAIN_STATE_FORMAT, CheckpointError)
  arrays, digest = _read_npz(folder, manifest, CheckpointError)
  what = str(folder / manifest["params_file"])
  state = unflatten_pytree(template, arrays, error=CheckpointError, what=what)
  if digest != manifest["params_sha256"]:
    raise CheckpointError(f"{folder / manifest['params_file']} does not match the sha256 in its manifest")
  return state


def read_train_state_metadata(path: str | os.PathLike) -> dict[str, Any]:
  """The metadata saved with a train state."""
  folder = pathlib.Path(path)
  return _read_manifest(folder, TRAIN_STATE_MANIFEST, TRAIN_STATE_FORMAT, CheckpointError)["metadata"]
