"""The host-side driver: chunks with progress lines, per-chunk checkpoints, and an exact resume."""

import jax
import numpy as np

from pcx.checkpoint import read_train_state_metadata
from pcx.ppo.driver import checkpoint_callback, load_or_init, run_training
from tests.ppo.test_ppo_seeds import tiny_trainer


def test_chunked_run_with_checkpoint_resumes_exactly(tmp_path):
  trainer = tiny_trainer()  # num_updates=3
  key = jax.random.PRNGKey(7)
  lines = []
  straight, straight_metrics = run_training(trainer, key=key, chunk_updates=1, log=lines.append)
  assert len(lines) == 3 and lines[-1].startswith("[ppo] update 3/3") and "left" in lines[-1]
  assert straight_metrics["episode_return"].shape == (3,)

  # Stop after 2 updates (a checkpoint per chunk), then resume from the saved state in a new driver call.
  ckpt = tmp_path / "train_state"
  run_training(trainer, key=key, num_updates=2, chunk_updates=1, on_chunk=checkpoint_callback(ckpt),
               log=lines.append)
  assert read_train_state_metadata(ckpt) == {"updates_done": 2, "learner_only": False}
  state = load_or_init(trainer, key, ckpt)
  assert int(state.update_step) == 2
  resumed, resumed_metrics = run_training(trainer, train_state=state, chunk_updates=1, log=lines.append)
  assert int(resumed.update_step) == 3 and resumed_metrics["episode_return"].shape == (1,)
  jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7), resumed, straight)
  np.testing.assert_allclose(resumed_metrics["loss/total"], straight_metrics["loss/total"][2:], rtol=1e-6)
  # Without a checkpoint there, load_or_init starts afresh.
  assert int(load_or_init(trainer, key, tmp_path / "none").update_step) == 0


def test_driver_trains_several_seeds(tmp_path):
  trainer = tiny_trainer()
  state, metrics = run_training(trainer, key=jax.random.PRNGKey(0), chunk_updates=3, num_seeds=2,
                                log=lambda line: None)
  assert metrics["episodes"].shape == (2, 3)
  np.testing.assert_array_equal(state.update_step, [3, 3])
  assert not np.allclose(state.params["obs_norm"]["mean"][0], state.params["obs_norm"]["mean"][1])


def test_learner_only_checkpoint_resumes_learning_in_fresh_envs(tmp_path):
  """A learner-only checkpoint keeps params, optimizer, key and count; the envs restart from fresh resets."""
  trainer = tiny_trainer()
  key = jax.random.PRNGKey(3)
  ckpt = tmp_path / "train_state"
  stopped, _ = run_training(trainer, key=key, num_updates=2, chunk_updates=1,
                            on_chunk=checkpoint_callback(ckpt, learner_only=True), log=lambda line: None)
  assert read_train_state_metadata(ckpt)["learner_only"] is True
  state = load_or_init(trainer, key, ckpt)
  assert int(state.update_step) == 2
  for field in ("params", "opt_state", "key"):
    jax.tree.map(np.testing.assert_array_equal, getattr(state, field), getattr(stopped, field))
  fresh = jax.jit(trainer.init)(key)
  jax.tree.map(np.testing.assert_array_equal, state.env_state, fresh.env_state)
  # Learning goes on from the saved params (not from a fresh init) and the count reaches the total.
  resumed, metrics = run_training(trainer, train_state=state, chunk_updates=1, log=lambda line: None)
  assert int(resumed.update_step) == 3 and metrics["loss/total"].shape == (1,)
  assert not np.allclose(resumed.params["obs_norm"]["mean"], fresh.params["obs_norm"]["mean"])


def test_deadline_stops_between_chunks():
  trainer = tiny_trainer()
  lines = []
  state, metrics = run_training(trainer, key=jax.random.PRNGKey(0), chunk_updates=1, deadline=0.0,
                                log=lines.append)
  assert int(state.update_step) == 0 and metrics == {}
  assert "time limit" in lines[-1] and "0/3" in lines[-1]
