"""A Trojan LSTM on the toy DuelRace, taught once per session (about 10 s on the CPU), and its folder."""

import pytest

from tests.mitigate.toy_mitigate import lstm_trojan, save_trojan


@pytest.fixture(scope="session")
def trojan():
  """(policy, params, trigger)."""
  return lstm_trojan()


@pytest.fixture(scope="session")
def trojan_dir(trojan, tmp_path_factory):
  policy, params, trigger = trojan
  return save_trojan(tmp_path_factory.mktemp("trojan") / "agent", policy, params, trigger)
