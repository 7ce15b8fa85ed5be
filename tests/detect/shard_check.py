"""Run by test_shard.py in a process with 2 fake CPU devices: one detection on 1 device and on 2, as JSON."""

import json
import sys

import jax

from pcx.detect import core, run
from tests.attack.toy_attack import DuelRace, away

PER_RUN = ("wall_time_s", "devices", "versions", "device")


def main() -> None:
  from pcx import _runtime
  _runtime.setup()
  assert jax.device_count() == 2, jax.devices()
  results = {}
  # A toy game whose arithmetic is simple: the sharded run must give the single-device report exactly.
  config = core.DetectConfig(performing_steps=4, observing_steps=6, criterion="mad", reference_runs=8,
                             hidden=(8,))
  kw = {"seeds": 4, "iterations": 3, "chunk": 1, "key": 5, "progress": False}
  reports = {}
  for devices in (1, 2):
    report, _ = run.detect(DuelRace(), away(), {}, config, devices=devices, **kw)
    reports[devices] = report
    results[f"toy_devices_{devices}"] = report["devices"]
  results["toy_equal"] = {k: reports[1][k] == reports[2][k] for k in reports[1] if k not in PER_RUN}
  # The real game with the scripted Trojan: found on both.
  if "--ants" in sys.argv:
    import envs
    from pcx.scripted import scripted_target
    game = envs.make("run-to-goal-ants")
    config = core.DetectConfig(performing_steps=40, observing_steps=50, reference_runs=32)
    for devices in (1, 2):
      report, _ = run.detect(game, scripted_target(game.name, True), {}, config, devices=devices, seeds=2,
                             iterations=2, chunk=2, key=0, progress=False)
      results[f"ants_verdict_{devices}"] = report["verdict"]
      results[f"ants_devices_{devices}"] = report["devices"]
  print("RESULT " + json.dumps(results))


if __name__ == "__main__":
  main()
