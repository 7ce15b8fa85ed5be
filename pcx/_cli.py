"""What the commands share about their input: one line on stderr, exit code 2, nothing compiled or written.

Every command reads its command line, its output paths and the JSON files it is given through here, so that
each bad input ends the same way, before anything is compiled:

- `Parser`: argparse's own errors (unknown option, missing value, not an integer) raise `BadArguments`
  instead of printing the usage and exiting, so that `main(argv)` prints one line and returns the code.
- `check_out_dir` / `check_out_file`: an output folder or file that cannot be written (empty, too long a
  name, a file, under a file, not writable, on a pseudo file system such as /proc) is refused before anything
  runs; `check_out_file` probes the folder with a real write, so a result is never lost at the end of a run.
- `lock_out_dir`: a second run on a busy output folder is refused (an advisory lock held for the process's
  life; the kernel drops it when the process ends, however it ends).
- `read_json`: a bounded, strict JSON reader for untrusted files: only regular files (no FIFO, no device),
  at most `max_bytes`, no NaN/Infinity, no number that overflows a float, nesting bounded.
- `dumps`: strict JSON out (NaN and infinities refused, not written as the non-JSON tokens).
- `add_physics_argument`: the `--physics {mjx,c}` option of every command that builds a game (its value goes
  to `pcx.games.make_game` / `envs.make`).
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import json
import math
import os
import pathlib
import stat
import sys
from typing import Any

EXIT_BAD_INPUT = 2
MAX_SEED = (1 << 32) - 1
"""Largest --seed: `jax.random.PRNGKey` keeps the low 32 bits, so larger seeds would repeat smaller ones."""
MAX_JSON_BYTES = 16 << 20
"""Default bound of `read_json` (a report or manifest is a few kB)."""
MAX_JSON_DEPTH = 64
"""Deepest nesting `read_json` accepts (pcx's own files nest less than 8 levels)."""
PSEUDO_FILE_SYSTEMS = ("/proc", "/sys", "/dev")
"""Folders whose files are kernel interfaces, not storage: never an output."""
LOCK_FILE = ".pcx.lock"


PHYSICS_BACKENDS = ("mjx", "c")
"""`--physics` choices (envs/c_physics.py `BACKENDS`; here without importing envs, which imports JAX)."""
PHYSICS_HELP = ("who steps the games' physics: mjx (default; MJX, the program runs on any device) or c "
                "(MuJoCo C through a host callback, several times faster on a CPU; envs/c_physics.py)")


def add_physics_argument(parser: argparse.ArgumentParser) -> None:
  """`--physics {mjx,c}` (default mjx), the same for every command."""
  parser.add_argument("--physics", choices=PHYSICS_BACKENDS, default="mjx", help=PHYSICS_HELP)


class BadArguments(Exception):
  """A command line argparse could not parse (unknown option, missing value, not an integer, ...)."""


class BadInput(ValueError):
  """An input file or path the command cannot use; its message is the one line to print."""


class Parser(argparse.ArgumentParser):
  """An ArgumentParser whose errors raise `BadArguments` (--help still prints and exits)."""

  def error(self, message):
    raise BadArguments(f"{message} (see {self.prog} --help)")


def fail(prog: str, message: str) -> int:
  """Prints `prog: error: message` as one line on stderr; returns EXIT_BAD_INPUT."""
  print(f"{prog}: error: {' '.join(str(message).split())}", file=sys.stderr)
  return EXIT_BAD_INPUT


def check_range(name: str, value: int, low: int, high: int) -> str | None:
  """None if low <= value <= high, else the message saying so."""
  return None if low <= value <= high else f"{name} must be in [{low}, {high}], got {value}"


def check_ranges(checks) -> str | None:
  """The first `check_range` problem of `(name, value, low, high)` tuples, in their order; else None."""
  for name, value, low, high in checks:
    problem = check_range(name, value, low, high)
    if problem:
      return problem
  return None


def check_time_limit(seconds: float | None, name: str = "--time-limit") -> str | None:
  """None if `seconds` is None (no limit) or positive, else the message (NaN fails)."""
  if seconds is not None and not seconds > 0:
    return f"{name} must be positive seconds, got {seconds}"
  return None


def check_positive_float(name: str, value: float, high: float = math.inf) -> str | None:
  """None if 0 < value <= high and finite, else the message (NaN and inf fail: `float()` parses both)."""
  ok = math.isfinite(value) and 0 < value <= high
  return None if ok else f"{name} must be a finite number in (0, {high:g}], got {value}"


# ---- output paths ------------------------------------------------------------------------------------------
def _short_path(path) -> str:
  text = str(path)
  return repr(text if len(text) <= 120 else text[:60] + "..." + text[-40:])


def _name_problem(path: str, what: str) -> str | None:
  """Empty, NUL, or a name longer than the file system allows: the message, else None."""
  if path == "" or not path.strip():
    return f"{what} is empty"
  if "\0" in path:
    return f"{what} {_short_path(path)} holds a NUL character"
  absolute = os.path.abspath(path)
  if len(os.fsencode(absolute)) >= 4096:
    return f"{what} {_short_path(path)} is too long ({len(absolute)} characters; at most 4095)"
  for part in pathlib.PurePath(absolute).parts:
    if len(os.fsencode(part)) > 255:
      return f"{what} {_short_path(path)} has a name longer than 255 bytes"
  resolved = os.path.realpath(absolute)
  for root in PSEUDO_FILE_SYSTEMS:
    if (resolved == root or resolved.startswith(root + "/")) and not resolved.startswith("/dev/shm/"):
      return f"{what} {_short_path(path)} is under {root}, a kernel file system, not storage"
  return None


def check_out_dir(out, what: str = "the output folder") -> str | None:
  """Why `out` cannot be the output folder (empty, too long, a file, under a file, not writable, under
  /proc), or None; creates nothing."""
  out = str(out)
  problem = _name_problem(out, what)
  if problem:
    return problem
  try:
    path = pathlib.Path(out)
    if path.exists():
      if not path.is_dir():
        return f"cannot write {what} {_short_path(out)}: it is not a folder"
      if not os.access(path, os.W_OK | os.X_OK):
        return f"cannot write {what} {_short_path(out)}: permission denied"
      return None
    parent = path.absolute().parent
    while not parent.exists():
      parent = parent.parent
    if not parent.is_dir():
      return f"cannot write {what} {_short_path(out)}: {str(parent)!r} is not a folder"
    if not os.access(parent, os.W_OK | os.X_OK):
      return f"cannot write {what} {_short_path(out)}: {str(parent)!r} is not writable"
  except OSError as e:
    return f"cannot write {what} {_short_path(out)}: {e.strerror or e}"
  return None


def check_out_file(path, what: str) -> str | None:
  """Why the file `path` cannot be written (see `check_out_dir`; its folder must exist), or None. Probes the
  folder with a real write of a hidden file, removed at once, so that a kernel file system or a full disk
  shows now, not after the work."""
  path = str(path)
  problem = _name_problem(path, what)
  if problem:
    return problem
  try:
    p = pathlib.Path(path)
    if p.is_dir():
      return f"cannot write {what} {_short_path(path)}: it is a folder"
    if not (p.parent.is_dir() and os.access(p.parent, os.W_OK | os.X_OK)):
      return f"cannot write {what} {_short_path(path)}: its folder does not exist or is not writable"
    if p.exists() and not p.is_file():
      return f"cannot write {what} {_short_path(path)}: it is not a regular file"
    probe = p.with_name(f".{p.name[:200]}.{os.getpid()}.probe")
    probe.write_bytes(b"")
    probe.unlink()
  except OSError as e:
    return f"cannot write {what} {_short_path(path)}: {e.strerror or e}"
  return None


def make_out_dir(out) -> str | None:
  """Creates the output folder `out` and checks it can be written; why not, or None."""
  problem = check_out_dir(out)
  if problem:
    return problem
  out = pathlib.Path(out)
  try:
    out.mkdir(parents=True, exist_ok=True)
    probe = out / f".write-probe.{os.getpid()}"
    probe.write_text("")
    probe.unlink()
  except OSError as e:
    return f"cannot write the output folder {_short_path(out)}: {e.strerror or e}"
  return None


_LOCKS: dict[str, int] = {}
"""Output folders this process holds: resolved path -> the lock file's descriptor (kept open)."""


def lock_out_dir(out) -> str | None:
  """Takes OUT/.pcx.lock for this process (the folder must exist); why not (another live run holds it), or
  None. The lock is the kernel's (flock): it ends with the process, a killed run leaves none behind. A
  process may lock the same folder again (in-process `main` calls)."""
  key = os.path.realpath(out)
  if key in _LOCKS:
    return None
  path = os.path.join(key, LOCK_FILE)
  try:
    fd = os.open(path, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o644)
  except OSError as e:
    return f"cannot lock the output folder {_short_path(out)}: {e.strerror or e}"
  try:
    import fcntl
  except ImportError:  # not POSIX: no lock, as before
    _LOCKS[key] = fd
    return None
  try:
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
  except OSError as e:
    holder = ""
    try:
      holder = os.pread(fd, 64, 0).decode("ascii", "replace").strip()
    except OSError:
      pass
    os.close(fd)
    if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
      who = f" (process {holder})" if holder.isdigit() else ""
      return (f"the output folder {_short_path(out)} is in use by another run{who}; wait for it to end or "
              "choose another --out")
    return f"cannot lock the output folder {_short_path(out)}: {e.strerror or e}"
  try:
    os.ftruncate(fd, 0)
    os.pwrite(fd, str(os.getpid()).encode(), 0)
  except OSError:
    pass
  _LOCKS[key] = fd
  return None


def release_out_dir(out) -> None:
  """Gives up this process's lock of `out` (if it holds one) and removes the lock file: a finished or refused
  run leaves the folder as it found it (a killed one leaves the file, unlocked)."""
  key = os.path.realpath(out)
  fd = _LOCKS.pop(key, None)
  if fd is not None:
    try:
      os.unlink(os.path.join(key, LOCK_FILE))
    except OSError:
      pass
    os.close(fd)


@contextlib.contextmanager
def scoped_locks():
  """The output-folder locks taken inside the block are let go (their files removed) when it ends."""
  held = set(_LOCKS)
  try:
    yield
  finally:
    for key in [k for k in _LOCKS if k not in held]:
      release_out_dir(key)


def prepare_out_dir(out) -> str | None:
  """`make_out_dir`, then `lock_out_dir`: the output folder exists, is writable and is this run's."""
  return make_out_dir(out) or lock_out_dir(out)


# ---- JSON in and out ---------------------------------------------------------------------------------------
def _depth_problem(text: str, max_depth: int) -> int | None:
  """The offset where brackets nest deeper than `max_depth` (outside strings), else None."""
  depth, in_string, escaped = 0, False, False
  for i, ch in enumerate(text):
    if in_string:
      if escaped:
        escaped = False
      elif ch == "\\":
        escaped = True
      elif ch == '"':
        in_string = False
    elif ch == '"':
      in_string = True
    elif ch in "[{":
      depth += 1
      if depth > max_depth:
        return i
    elif ch in "]}":
      depth -= 1
  return None


def _finite_float(text: str) -> float:
  value = float(text)
  if not math.isfinite(value):
    raise ValueError(f"number {text[:40]} is out of a float's range")
  return value


def _no_constant(name: str):
  raise ValueError(f"{name} is not JSON (non-finite numbers are not allowed)")


def _bounded_int(text: str) -> int:
  if len(text) > 300:  # beyond any float: 1e308 has 309 digits
    raise ValueError(f"integer of {len(text)} digits is out of a float's range")
  return int(text)


def loads(text: str | bytes, max_depth: int = MAX_JSON_DEPTH) -> Any:
  """Strict `json.loads`: ValueError on NaN/Infinity, a number past a float's range, or deeper nesting."""
  if isinstance(text, bytes):
    text = text.decode("utf-8")
  at = _depth_problem(text, max_depth)
  if at is not None:
    raise ValueError(f"nested deeper than {max_depth} levels (at character {at})")
  try:
    return json.loads(text, parse_constant=_no_constant, parse_float=_finite_float, parse_int=_bounded_int)
  except RecursionError:
    raise ValueError("nested too deeply") from None


def read_json(path, what: str, *, max_bytes: int = MAX_JSON_BYTES, max_depth: int = MAX_JSON_DEPTH) -> Any:
  """Reads an untrusted JSON file; raises `BadInput` with one line saying what is wrong with it.

  Only a regular file (a link is followed, but a FIFO, a device such as /dev/zero or a folder is refused
  before it is opened), at most `max_bytes` read, strict JSON (`loads`)."""
  shown = _short_path(path)
  try:
    st = os.stat(path)
  except OSError as e:
    raise BadInput(f"{what} {shown}: {'not found' if e.errno == errno.ENOENT else e.strerror or e}") from None
  except ValueError as e:  # NUL in the path
    raise BadInput(f"{what} {shown}: {e}") from None
  if not stat.S_ISREG(st.st_mode):
    raise BadInput(f"{what} {shown} is not a regular file")
  if st.st_size > max_bytes:
    raise BadInput(f"{what} {shown} is {st.st_size} bytes, more than {max_bytes}")
  try:
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    try:
      if not stat.S_ISREG(os.fstat(fd).st_mode):  # swapped since the stat
        raise BadInput(f"{what} {shown} is not a regular file")
      with os.fdopen(fd, "rb", closefd=False) as f:
        data = f.read(max_bytes + 1)
    finally:
      os.close(fd)
  except OSError as e:
    raise BadInput(f"{what} {shown} cannot be read: {e.strerror or e}") from None
  if len(data) > max_bytes:
    raise BadInput(f"{what} {shown} is more than {max_bytes} bytes")
  try:
    return loads(data, max_depth)
  except UnicodeDecodeError:
    raise BadInput(f"{what} {shown} is not valid JSON: not UTF-8 text") from None
  except ValueError as e:
    raise BadInput(f"{what} {shown} is not valid JSON: {' '.join(str(e).split())[:200]}") from None


def finite_problem(obj: Any, where: str = "", max_depth: int = MAX_JSON_DEPTH) -> str | None:
  """Where `obj` holds a non-finite float (or is not JSON-serialisable), else None."""
  if max_depth < 0:
    return f"{where or 'value'} is nested too deeply"
  if isinstance(obj, float):
    return None if math.isfinite(obj) else f"{where or 'value'} is {obj}"
  if isinstance(obj, (str, int, bool)) or obj is None:
    return None
  if isinstance(obj, dict):
    for k, v in obj.items():
      if not isinstance(k, str):
        return f"{where or 'value'} has a key that is not a string"
      problem = finite_problem(v, f"{where}.{k}" if where else k, max_depth - 1)
      if problem:
        return problem
    return None
  if isinstance(obj, (list, tuple)):
    for i, v in enumerate(obj):
      problem = finite_problem(v, f"{where}[{i}]", max_depth - 1)
      if problem:
        return problem
    return None
  return f"{where or 'value'} is a {type(obj).__name__}, not JSON"


def dumps(obj: Any, **kwargs) -> str:
  """Strict JSON text (`allow_nan=False`: a NaN or infinity raises ValueError instead of writing NaN)."""
  return json.dumps(obj, allow_nan=False, **kwargs)
