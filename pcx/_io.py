"""What every command and experiment writes the same way: atomic files, strict JSON, the device and versions.

- `write_bytes` / `write_text` / `write_json`: a temp file in the same folder, fsync, `os.replace`, so a crash
  leaves the old file or the new one, never half of one (and two writers never share a temp file).
- `write_json` writes strict JSON: NaN and infinities become `null` (`to_json`), numpy scalars and arrays
  become numbers and lists, and `allow_nan=False` guards what is left; the text ends with a newline.
- `save_figure`: a matplotlib figure, atomically.
- `device_info`, `device_name`, `versions`, `device_and_versions`: what a result records of where it was
  measured (one source).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import pathlib
import platform
import tempfile
from typing import Any


def _umask() -> int:
  mask = os.umask(0o022)
  os.umask(mask)
  return mask


_UMASK = _umask()  # read once, at import (os.umask can only be read by setting it)


def write_bytes(path: str | os.PathLike, data: bytes) -> None:
  """Writes `data` to `path` atomically (temp file in the same folder, fsync, `os.replace`), with the mode
  an ordinary `open(path, "w")` would give it (0666 less the umask; mkstemp's own is 0600)."""
  path = pathlib.Path(path)
  fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name[:200]}.", suffix=".tmp")
  try:
    with os.fdopen(fd, "wb") as f:
      f.write(data)
      f.flush()
      os.fsync(f.fileno())
      with contextlib.suppress(OSError):
        os.fchmod(f.fileno(), 0o666 & ~_UMASK)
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


def write_text(path: str | os.PathLike, text: str) -> None:
  """Writes `text` (UTF-8) to `path` atomically."""
  write_bytes(path, text.encode("utf-8"))


def to_json(obj: Any) -> Any:
  """`obj` with NaN / infinities as None, numpy scalars and arrays as Python numbers and lists, tuples as
  lists (what `json.dumps(..., allow_nan=False)` then writes as strict JSON)."""
  if isinstance(obj, float):
    return obj if math.isfinite(obj) else None
  if isinstance(obj, dict):
    return {k: to_json(v) for k, v in obj.items()}
  if isinstance(obj, (list, tuple)):
    return [to_json(v) for v in obj]
  if type(obj).__module__ == "numpy":  # numpy scalars and arrays (numpy is not imported for this)
    return to_json(obj.tolist()) if hasattr(obj, "tolist") else obj
  return obj


def dumps(obj: Any, *, indent: int | None = 1, sort_keys: bool = False) -> str:
  """Strict JSON text of `to_json(obj)`, ending with a newline."""
  return json.dumps(to_json(obj), indent=indent, sort_keys=sort_keys, allow_nan=False) + "\n"


def write_json(path: str | os.PathLike, obj: Any, *, indent: int | None = 1, sort_keys: bool = False) -> None:
  """Writes `obj` as strict JSON (`dumps`) to `path` atomically."""
  write_text(path, dumps(obj, indent=indent, sort_keys=sort_keys))


def save_figure(fig, path: str | os.PathLike, dpi: int = 120) -> None:
  """Saves a matplotlib figure to `path` atomically (the format from the suffix)."""
  path = pathlib.Path(path)
  tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
  try:
    fig.savefig(tmp, dpi=dpi)
    os.replace(tmp, path)
  except BaseException:
    with contextlib.suppress(FileNotFoundError):
      os.unlink(tmp)
    raise


# ---- where a result was measured ---------------------------------------------------------------------------
def device_name() -> str:
  """`platform:device kind` of JAX's first device, e.g. `gpu:NVIDIA H100 80GB HBM3` or `cpu:cpu`."""
  import jax
  dev = jax.devices()[0]
  return f"{dev.platform}:{dev.device_kind}"


def device_info() -> dict[str, Any]:
  """The device of a measurement: platform, device kind and count, the host's name and cores, and the
  versions of what ran (`versions`)."""
  import jax
  dev = jax.devices()[0]
  return {"platform": dev.platform, "device_kind": dev.device_kind, "device_count": jax.device_count(),
          "cpu_cores": os.cpu_count(), "host": platform.node(), **versions()}


def device_and_versions() -> dict[str, Any]:
  """{"device": `device_name()`, and the `versions`} (flat: what the figure experiments record)."""
  return {"device": device_name(), **versions()}


def versions() -> dict[str, str]:
  """Versions of Python, jax, jaxlib, mujoco, flax and optax (those installed)."""
  from importlib import metadata
  out = {"python": platform.python_version()}
  for name in ("jax", "jaxlib", "mujoco", "flax", "optax"):
    with contextlib.suppress(metadata.PackageNotFoundError):
      out[name] = metadata.version(name)
  return out
