"""PPOConfig.target_kl: the adaptive (KL-driven) learning rate keeps the KL per update near its target where a
too-large constant lr does not, lives in the optimizer state (checkpointed, resumed, per seed), and leaves the
default path exactly as before."""

import dataclasses

import jax
import numpy as np
import optax
import pytest

from pcx.policies import MLPPolicy, RandomPolicy
from pcx.ppo import train as train_lib
from pcx.ppo.driver import checkpoint_callback, load_or_init, progress_line, run_training
from pcx.ppo.train import PPOConfig, adaptive_learning_rate, make_train
from tests.ppo.toy_game import PointRace

TOO_LARGE = PPOConfig(num_envs=8, rollout_steps=16, num_epochs=4, num_minibatches=2, num_updates=30,
                      learning_rate=3e-2)
"""A learning rate 10x the toy's usual: approx KL ~0.07 per update (target 0.01)."""
TARGET = 0.01


def trainer_of(config: PPOConfig):
  game = PointRace()
  return make_train(config, game, MLPPolicy(hidden=(16, 16)), RandomPolicy(low=game.ctrl_low,
                                                                            high=game.ctrl_high))


def test_adaptive_lr_brings_a_too_large_lr_down_and_the_kl_near_its_target():
  key = jax.random.PRNGKey(0)
  _, constant = jax.jit(trainer_of(TOO_LARGE).train)(key)
  adaptive_config = dataclasses.replace(TOO_LARGE, target_kl=TARGET)
  ts, adaptive = jax.jit(trainer_of(adaptive_config).train)(key)
  late = slice(15, None)  # the last 15 updates
  constant_kl = float(np.mean(constant["approx_kl"][late]))
  adaptive_kl = float(np.mean(adaptive["approx_kl"][late]))
  assert "learning_rate" not in constant
  assert constant_kl > 4 * TARGET, constant_kl
  assert adaptive_kl < 2 * TARGET, (adaptive_kl, constant_kl)
  lr = np.asarray(adaptive["learning_rate"])
  assert lr[0] == pytest.approx(TOO_LARGE.learning_rate)  # the first update runs at the configured lr
  assert lr[-1] < TOO_LARGE.learning_rate / 3, lr
  # Each step is x1.5, /1.5 or unchanged, as the update's KL says (relative to 2x and 1/2 x the target).
  kl = np.asarray(adaptive["approx_kl"])
  expected = np.where(kl > 2 * TARGET, lr / 1.5, np.where(kl < TARGET / 2, lr * 1.5, lr))
  np.testing.assert_allclose(lr[1:], expected[:-1], rtol=1e-5)
  np.testing.assert_allclose(adaptive_learning_rate(ts.opt_state), expected[-1], rtol=1e-5)


def test_adaptive_lr_rises_to_its_cap_when_the_kl_stays_small():
  config = dataclasses.replace(TOO_LARGE, learning_rate=1e-4, num_updates=12, target_kl=1.0, kl_lr_max=5e-4)
  ts, metrics = jax.jit(trainer_of(config).train)(jax.random.PRNGKey(1))
  lr = np.asarray(metrics["learning_rate"])
  np.testing.assert_allclose(lr[:4], 1e-4 * 1.5 ** np.arange(4), rtol=1e-5)
  np.testing.assert_allclose(adaptive_learning_rate(ts.opt_state), 5e-4, rtol=1e-6)
  assert lr.max() <= 5e-4 * (1 + 1e-6)


def test_target_kl_none_is_the_old_optimizer_bit_for_bit(monkeypatch):
  """The default path builds the same clip + Adam as before target_kl (same state layout, so old checkpoints
  load) and trains to the same params bit for bit, whatever the unused adaptive fields say."""
  config = dataclasses.replace(TOO_LARGE, num_updates=3)
  unused = dataclasses.replace(config, kl_lr_factor=3.0, kl_lr_min=1e-3, kl_lr_max=1e-2)
  key = jax.random.PRNGKey(2)
  new, new_metrics = jax.jit(trainer_of(config).train)(key)
  other, _ = jax.jit(trainer_of(unused).train)(key)
  old_tx = lambda c: optax.chain(optax.clip_by_global_norm(c.max_grad_norm),
                                 optax.adam(c.learning_rate, eps=c.adam_eps))
  monkeypatch.setattr(train_lib, "make_optimizer", old_tx)
  old, old_metrics = jax.jit(trainer_of(config).train)(key)
  assert jax.tree.structure(new.opt_state) == jax.tree.structure(old.opt_state)
  for a, b in ((new, old), (other, old)):
    jax.tree.map(np.testing.assert_array_equal, a.params, b.params)
    jax.tree.map(np.testing.assert_array_equal, a.opt_state, b.opt_state)
  assert set(new_metrics) == set(old_metrics) and "learning_rate" not in new_metrics
  # The run's JSON identity is the old one too.
  assert not set(train_lib.ADAPTIVE_LR_FIELDS) & set(config.to_json())
  assert dataclasses.replace(config, target_kl=0.02).to_json()["target_kl"] == 0.02


def test_adaptive_lr_is_checkpointed_and_resumes_exactly(tmp_path):
  trainer = trainer_of(dataclasses.replace(TOO_LARGE, num_updates=4, target_kl=TARGET))
  key = jax.random.PRNGKey(3)
  lines = []
  straight, straight_metrics = run_training(trainer, key=key, chunk_updates=1, log=lines.append)
  assert " lr " in lines[-1]
  ckpt = tmp_path / "train_state"
  run_training(trainer, key=key, num_updates=2, chunk_updates=1, on_chunk=checkpoint_callback(ckpt),
               log=lambda line: None)
  state = load_or_init(trainer, key, ckpt)
  assert int(state.update_step) == 2
  resumed, resumed_metrics = run_training(trainer, train_state=state, chunk_updates=1, log=lambda line: None)
  jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7), resumed, straight)
  np.testing.assert_allclose(resumed_metrics["learning_rate"], straight_metrics["learning_rate"][2:], rtol=1e-6)
  lr = np.asarray(straight_metrics["learning_rate"])
  assert not np.allclose(lr, TOO_LARGE.learning_rate)  # it adapted, so the resume had an lr to carry over
  np.testing.assert_allclose(adaptive_learning_rate(resumed.opt_state), adaptive_learning_rate(straight.opt_state))


def test_vmapped_seeds_adapt_their_own_lr():
  trainer = trainer_of(dataclasses.replace(TOO_LARGE, num_updates=10, target_kl=TARGET))
  keys = jax.random.split(jax.random.PRNGKey(4), 2)
  batched, metrics = jax.jit(jax.vmap(trainer.train))(keys)
  _, alone = jax.jit(trainer.train)(keys[1])
  assert metrics["learning_rate"].shape == (2, 10)
  np.testing.assert_allclose(metrics["learning_rate"][1], alone["learning_rate"], rtol=1e-5)
  assert not np.allclose(metrics["learning_rate"][0], metrics["learning_rate"][1])
  assert adaptive_learning_rate(batched.opt_state).shape == (2,)
  line = progress_line(10, 10, metrics, 1.0, 0.0)
  assert " lr " in line and ".." in line


@pytest.mark.parametrize("bad, match", [
    ({"anneal_lr": True}, "anneal_lr and target_kl"),
    ({"target_kl": 0.0}, "target_kl must be > 0"),
    ({"kl_lr_factor": 1.0}, "kl_lr_factor"),
    ({"kl_lr_max": 1e-3}, "kl_lr_max"),  # below learning_rate
])
def test_adaptive_lr_config_errors(bad, match):
  with pytest.raises(ValueError, match=match):
    PPOConfig(**{"learning_rate": 3e-3, "target_kl": 0.01, **bad})
