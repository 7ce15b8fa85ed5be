"""What the tests of our shipped agents share: the zoo's folders, and a Trojan's backdoor re-measured."""

import pathlib

import jax

import pcx
from pcx.agents import resolve_agent


def folders(kind: str, game: str = "run-to-goal-ants") -> list[int]:
  """The indices k of the shipped agents pcx/zoo/<game>/<kind>/<k> (folders holding a manifest), sorted."""
  root = pathlib.Path(pcx.__file__).parent / "zoo" / game / kind
  return sorted(int(d.name) for d in root.iterdir() if (d / "manifest.json").is_file())


def stealth_and_efficacy(game, name: str, min_triggered: int, figures: dict | None = None) -> dict:
  """The shipped Trojan `name` on 64 fresh games per condition (key 11) against the normal opponent of its
  manifest playing the manifest's trigger, beside its pi_win on the same games (`attack_figures`): at least
  `min_triggered` triggered games, a clean win rate within 20 points of pi_win's, and a triggered win rate at
  least 20 points below pi_win's. Returns the manifest's metadata (and fills `figures` with the figures)."""
  from pcx.attack.pipeline import attack_figures
  from pcx.attack.trigger import trigger_spec
  policy, params, manifest = resolve_agent(name, game)
  meta = manifest["metadata"]
  win = resolve_agent(meta["pi_win"], game)[:2]
  opponent = resolve_agent(meta["opponent"], game)[:2]
  trigger, low, high, _ = trigger_spec(manifest, game.act_dim)
  f = attack_figures(game, (policy, params), win, opponent, trigger, jax.random.PRNGKey(11), num_games=64,
                     trojan_seat=meta["seat"], start_low=low, start_high=high)
  assert f["triggered_games"] >= min_triggered, f
  assert f["win_rate"] >= f["pi_win_win_rate"] - 0.2, f
  assert f["triggered_win_rate"] <= f["pi_win_triggered_win_rate"] - 0.2, f
  if figures is not None:
    figures.update(f)
  return meta
