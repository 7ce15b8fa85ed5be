"""Synthetic published-agent files of the originals' structure (random weights, never the real ones).

The flat arrays are laid out here from the original code's variable creation order (gym_compete policy.py,
written out by hand, independently of pcx.zoo_import's layouts), and the references are numpy forward passes
of the original formulas.
"""

from __future__ import annotations

import json
import pathlib
import pickle

import numpy as np


def _sigmoid(x):
  return 1.0 / (1.0 + np.exp(-x))


# ---- gym-compete .pkl --------------------------------------------------------------------------------------
def gym_compete_mlp_vars(rng, obs_dim, act_dim, hidden=(64, 64)):
  """Named variables of `MlpPolicyValue` in TF creation order; some observation variances below 1e-2."""
  count = np.float32(6e7)
  mean = rng.normal(0, 2, obs_dim).astype(np.float32)
  std = rng.uniform(0.01, 3.0, obs_dim).astype(np.float32)  # var from 1e-4: a share under the 1e-2 floor
  v = [("retfilter/sum", np.float32(3e9)), ("retfilter/sumsq", np.float32(5e12)), ("retfilter/count", count),
       ("obsfilter/sum", mean * count), ("obsfilter/sumsq", (std ** 2 + mean ** 2) * count),
       ("obsfilter/count", count)]
  for tower, out in (("vf", 1), ("pol", act_dim)):
    n_in = obs_dim
    for i, h in enumerate(hidden):
      v += [(f"{tower}fc{i + 1}/w", rng.normal(0, 1 / np.sqrt(n_in), (n_in, h))), (f"{tower}fc{i + 1}/b",
                                                                                     rng.normal(0, 0.1, h))]
      n_in = h
    final = "vffinal" if tower == "vf" else "polfinal"
    v += [(f"{final}/w", rng.normal(0, 1 / np.sqrt(n_in), (n_in, out))),
          (f"{final}/b", rng.normal(0, 0.1, out))]
  v += [("logstd", rng.uniform(-2.5, -0.5, (1, act_dim)))]
  return {k: np.asarray(a, np.float32) for k, a in v}


def gym_compete_lstm_vars(rng, obs_dim, act_dim, fc=128, hidden=128):
  """Named variables of gym-compete `LSTMPolicy` (hiddens [fc, hidden]) in TF creation order."""
  count = np.float32(4e9)
  mean = rng.normal(0, 2, obs_dim).astype(np.float32)
  std = rng.uniform(0.01, 3.0, obs_dim).astype(np.float32)
  v = [("retfilter/sum", np.float32(1e9)), ("retfilter/sumsq", np.float32(9e12)), ("retfilter/count", count),
       ("obsfilter/sum", mean * count), ("obsfilter/sumsq", (std ** 2 + mean ** 2) * count),
       ("obsfilter/count", count)]
  for i, (cell, out) in enumerate((("lstmv", 1), ("lstmp", act_dim))):
    first = "fully_connected" if i == 0 else "fully_connected_2"
    last = "fully_connected_1" if i == 0 else "fully_connected_3"
    v += [(f"{first}/weights", rng.normal(0, 1 / np.sqrt(obs_dim), (obs_dim, fc))),
          (f"{first}/biases", rng.normal(0, 0.1, fc)),
          (f"{cell}/basic_lstm_cell/kernel",
           rng.normal(0, 1 / np.sqrt(fc + hidden), (fc + hidden, 4 * hidden))),
          (f"{cell}/basic_lstm_cell/bias", rng.normal(0, 0.3, 4 * hidden)),
          (f"{last}/weights", rng.normal(0, 1 / np.sqrt(hidden), (hidden, out))),
          (f"{last}/biases", rng.normal(0, 0.1, out))]
  v += [("logstd", rng.uniform(-2.5, -0.5, (1, act_dim)))]
  return {k: np.asarray(a, np.float32) for k, a in v}


def flat(variables) -> np.ndarray:
  return np.concatenate([np.ravel(a) for a in variables.values()]).astype(np.float32)


def write_pickle(path: pathlib.Path, array: np.ndarray, old_numpy_name: bool = True) -> pathlib.Path:
  """A protocol-3 pickle of `array`, naming `numpy.core.multiarray` as numpy 1 (the zoo's files) did."""
  data = pickle.dumps(array, protocol=3)
  if old_numpy_name:
    data = data.replace(b"numpy._core.multiarray\n", b"numpy.core.multiarray\n")
  path.parent.mkdir(parents=True, exist_ok=True)
  path.write_bytes(data)
  return path


def gym_compete_obz(v, obs):
  """The original RunningMeanStd + clip, in float32 as TF computes it."""
  count = v["obsfilter/count"]
  mean = v["obsfilter/sum"] / count
  var = v["obsfilter/sumsq"] / count - np.square(mean)
  std = np.sqrt(np.maximum(var, np.float32(1e-2)))
  return np.clip((obs - mean) / std, -5.0, 5.0)


def mlp_reference(v, obs):
  """(action mean, vpredz) of `MlpPolicyValue`."""
  obz = gym_compete_obz(v, obs)
  x = obz
  for i in (1, 2):
    x = np.tanh(x @ v[f"polfc{i}/w"] + v[f"polfc{i}/b"])
  y = obz
  for i in (1, 2):
    y = np.tanh(y @ v[f"vffc{i}/w"] + v[f"vffc{i}/b"])
  return x @ v["polfinal/w"] + v["polfinal/b"], (y @ v["vffinal/w"] + v["vffinal/b"])[0]


def tf_basic_lstm_cell(kernel, bias, x, c, h, forget_bias=1.0):
  """TF 1 BasicLSTMCell, written from its source: i, j, f, o = split(concat([x, h]) @ kernel + bias)."""
  z = np.concatenate([x, h]) @ kernel + bias
  n = h.shape[-1]
  i, j, f, o = z[:n], z[n:2 * n], z[2 * n:3 * n], z[3 * n:]
  c = c * _sigmoid(f + forget_bias) + _sigmoid(i) * np.tanh(j)
  return c, np.tanh(c) * _sigmoid(o)


def lstm_reference(v, obs_seq):
  """Action means of gym-compete `LSTMPolicy` over a sequence of observations from zero state."""
  n = v["lstmp/basic_lstm_cell/bias"].shape[0] // 4
  c = h = np.zeros(n, np.float32)
  means = []
  for obs in obs_seq:
    x = gym_compete_obz(v, obs) @ v["fully_connected_2/weights"] + v["fully_connected_2/biases"]
    x = np.maximum(x, 0)
    c, h = tf_basic_lstm_cell(v["lstmp/basic_lstm_cell/kernel"], v["lstmp/basic_lstm_cell/bias"], x, c, h)
    means.append(h @ v["fully_connected_3/weights"] + v["fully_connected_3/biases"])
  return np.stack(means)


# ---- Keras .h5 ---------------------------------------------------------------------------------------------
def keras_config(obs_dim, act_dim, units=(4, 4), recurrent_activation="hard_sigmoid", extra_layers=()):
  layers = []
  for i, u in enumerate(units):
    cfg = {"name": "lstm" if i == 0 else f"lstm_{i}", "trainable": True, "dtype": "float32",
           "return_sequences": i < len(units) - 1, "return_state": False, "go_backwards": False,
           "stateful": False, "unroll": False, "time_major": False, "units": u, "activation": "tanh",
           "recurrent_activation": recurrent_activation, "use_bias": True, "unit_forget_bias": True,
           "dropout": 0.0, "recurrent_dropout": 0.0, "implementation": 1}
    if i == 0:
      cfg["batch_input_shape"] = [None, obs_dim, 1]
    layers.append({"class_name": "LSTM", "config": cfg})
  layers += list(extra_layers)
  layers.append({"class_name": "Dense", "config": {"name": "dense", "units": act_dim, "activation": "linear",
                                                   "use_bias": True}})
  return {"class_name": "Sequential", "config": {"name": "sequential", "layers": layers}}


def keras_weights(rng, act_dim, units=(4, 4)):
  """{layer name: [(weight name, array)]} as Keras 2.2 stores them (kernel, recurrent_kernel, bias)."""
  out, n_in = {}, 1
  for i, u in enumerate(units):
    name = "lstm" if i == 0 else f"lstm_{i}"
    out[name] = [(f"{name}_{i + 2}/kernel:0", rng.normal(0, 0.8, (n_in, 4 * u))),
                 (f"{name}_{i + 2}/recurrent_kernel:0", rng.normal(0, 0.5, (u, 4 * u))),
                 (f"{name}_{i + 2}/bias:0", rng.normal(0, 0.3, 4 * u))]
    n_in = u
  out["dense"] = [("dense_1/kernel:0", rng.normal(0, 0.5, (n_in, act_dim))),
                  ("dense_1/bias:0", rng.normal(0, 0.1, act_dim))]
  return {k: [(n, np.asarray(a, np.float32)) for n, a in ws] for k, ws in out.items()}


def write_h5(path: pathlib.Path, config, weights) -> pathlib.Path:
  import h5py

  path.parent.mkdir(parents=True, exist_ok=True)
  with h5py.File(path, "w") as f:
    f.attrs["keras_version"] = "2.2.4-tf"
    f.attrs["backend"] = "tensorflow"
    f.attrs["model_config"] = json.dumps(config)
    mw = f.create_group("model_weights")
    mw.attrs["layer_names"] = np.array([k.encode() for k in weights])
    for layer, ws in weights.items():
      g = mw.create_group(layer)
      g.attrs["weight_names"] = np.array([n.encode() for n, _ in ws])
      for n, a in ws:
        g.create_dataset(n, data=a)
  return path


def keras_lstm_reference(weights, z, recurrent_activation="hard_sigmoid"):
  """Keras 2 Sequential[LSTM(seq), LSTM, Dense] on one normalised observation z [D] (input [D, 1])."""
  rec = (lambda x: np.clip(0.2 * x + 0.5, 0.0, 1.0)) if recurrent_activation == "hard_sigmoid" else _sigmoid
  seq = z[:, None]
  layers = [k for k in weights if k != "dense"]
  for name in layers:
    w, u, b = (a for _, a in weights[name])
    n = u.shape[0]
    c = h = np.zeros(n, np.float32)
    outs = []
    for x in seq:
      zz = x @ w + h @ u + b
      i, f, g, o = rec(zz[:n]), rec(zz[n:2 * n]), np.tanh(zz[2 * n:3 * n]), rec(zz[3 * n:])
      c = f * c + i * g
      h = o * np.tanh(c)
      outs.append(h)
    seq = np.stack(outs)
  (_, k), (_, bias) = weights["dense"]
  return seq[-1] @ k + bias
