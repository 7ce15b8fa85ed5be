"""What the commands share about bad input: one line on stderr, exit code 2, nothing compiled or written.

argparse's own errors print the usage and exit from inside `parse_args`; `Parser` raises `BadArguments`
instead, so that `main(argv)` can return the code (and tests can call it in-process).
"""

from __future__ import annotations

import argparse
import sys

EXIT_BAD_INPUT = 2
MAX_SEED = (1 << 32) - 1
"""Largest --seed: `jax.random.PRNGKey` keeps the low 32 bits, so larger seeds would repeat smaller ones."""


class BadArguments(Exception):
  """A command line argparse could not parse (unknown option, missing value, not an integer, ...)."""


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


def make_out_dir(out) -> str | None:
  """Creates the output folder `out` and checks it can be written; why not, or None."""
  import pathlib

  out = pathlib.Path(out)
  try:
    out.mkdir(parents=True, exist_ok=True)
    probe = out / ".write-probe"
    probe.write_text("")
    probe.unlink()
  except OSError as e:
    return f"cannot write the output folder {str(out)!r}: {e.strerror or e}"
  return None
