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
  assert read_train_state_metadata(ckpt) == {"updates_done": 2}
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
