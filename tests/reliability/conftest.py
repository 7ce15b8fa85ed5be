"""Fixtures of the reliability tests: a compilation counter and the one-error-line check of the commands."""

import jax
import jax._src.compiler as jax_compiler
import pytest


class CompileCounter:
  """Counts XLA compilations (persistent-cache loads included) while a test runs."""

  def __init__(self, monkeypatch):
    self.count = 0
    real = jax_compiler.compile_or_get_cached

    def counted(*args, **kwargs):
      self.count += 1
      return real(*args, **kwargs)

    monkeypatch.setattr(jax_compiler, "compile_or_get_cached", counted)

  def reset(self) -> None:
    """Count from here (after a test's own setup, which may compile)."""
    self.count = 0


@pytest.fixture
def no_compile(monkeypatch):
  """A `CompileCounter`; in-process command calls keep the tests' compilation cache settings (the commands'
  `_runtime.setup` reads JAX_COMPILATION_CACHE_DIR and sets the minimum compile time to cache)."""
  monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(jax.config.jax_compilation_cache_dir))
  saved = jax.config.jax_persistent_cache_min_compile_time_secs
  yield CompileCounter(monkeypatch)
  jax.config.update("jax_persistent_cache_min_compile_time_secs", saved)


@pytest.fixture
def error_line(capsys):
  """`error_line(prog)`: the one line a refused command wrote to stderr (and nothing to stdout)."""

  def read(prog: str) -> str:
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"{prog}: error: "), captured.err
    assert captured.out == "", captured.out
    return lines[0]

  return read
