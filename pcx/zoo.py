"""python -m pcx.zoo: the shipped agents, one line each (name, game, kind, architecture, measured rates).

    python -m pcx.zoo            # a table
    python -m pcx.zoo --json     # a JSON list

Agents live in `<zoo root>/<game>/<kind>/<k>/` (params.npz + manifest.json, `pcx.checkpoint`); the root is
pcx/zoo/ next to this file unless the env var PCX_ZOO names another folder. `kind` is benign, trojan, dummy or
random. The rates shown are those measured when the agent was made, from its manifest's
`metadata["evaluation"][<opponent>]` (written with `pcx.evaluate.evaluation_metadata`): win/tie/loss rates,
mean reward and fall rate against each opponent (e.g. `still`, `random`).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
from typing import Any

SHIPPED_ZOO = pathlib.Path(__file__).parent / "zoo"
KINDS = ("benign", "trojan", "dummy", "random")
MANIFEST_FILE = "manifest.json"  # = pcx.checkpoint.MANIFEST_FILE (not imported: listing needs no jax)


def zoo_root(root: str | os.PathLike | None = None) -> pathlib.Path:
  """`root` if given, else $PCX_ZOO if set, else the shipped pcx/zoo/."""
  if root is not None:
    return pathlib.Path(root)
  env = os.environ.get("PCX_ZOO")
  return pathlib.Path(env) if env else SHIPPED_ZOO


def architecture(spec: Any) -> str:
  """A short name of a policy spec: 'mlp 128x128', 'lstm 2x128', 'still', ..."""
  if not isinstance(spec, dict):
    return "?"
  kind = spec.get("kind", "?")
  if kind == "mlp":
    return "mlp " + "x".join(str(h) for h in spec.get("hidden", []))
  if kind == "lstm":
    return f"lstm {spec.get('layers', '?')}x{spec.get('hidden', '?')}"
  return str(kind)


def _sort_key(path: pathlib.Path):
  k = path.parent.name
  index = (0, int(k), "") if k.isdigit() else (1, 0, k)
  return (path.parent.parent.parent.name, path.parent.parent.name, index)


def list_agents(root: str | os.PathLike | None = None) -> list[dict[str, Any]]:
  """Every agent under the zoo root, sorted by game, kind and k.

  Returns:
    One dict per `<game>/<kind>/<k>/manifest.json`: name (`zoo:<game>/<kind>/<k>`), game, kind, k, path,
    architecture (short) and policy (the spec), evaluation ({opponent: rates} from the manifest), seed, and
    `error` (a one-line reason) for a manifest that cannot be read; the rest of the metadata is in `metadata`.
    Empty when the root does not exist or holds no agent.
  """
  base = zoo_root(root)
  if not base.is_dir():
    return []
  rows = []
  for manifest_path in sorted(base.glob(f"*/*/*/{MANIFEST_FILE}"), key=_sort_key):
    folder = manifest_path.parent
    game, kind, k = folder.parent.parent.name, folder.parent.name, folder.name
    row: dict[str, Any] = {"name": f"zoo:{game}/{kind}/{k}", "game": game, "kind": kind, "k": k,
                           "path": str(folder), "architecture": "?", "policy": None, "evaluation": {},
                           "seed": None, "metadata": {}, "error": None}
    try:
      manifest = json.loads(manifest_path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as e:
      manifest = f"unreadable manifest: {e}"
    if not isinstance(manifest, dict):
      row["error"] = manifest if isinstance(manifest, str) else "unreadable manifest: not a JSON object"
      rows.append(row)
      continue
    metadata = manifest.get("metadata") if isinstance(manifest.get("metadata"), dict) else {}
    evaluation = metadata.get("evaluation") if isinstance(metadata.get("evaluation"), dict) else {}
    row.update(policy=manifest.get("policy"), architecture=architecture(manifest.get("policy")),
               evaluation=evaluation, seed=metadata.get("seed"), metadata=metadata)
    problems = []
    if manifest.get("game") != game:
      problems.append(f"manifest says game {manifest.get('game')!r}")
    if kind not in KINDS:
      problems.append(f"kind {kind!r} is not one of {', '.join(KINDS)}")
    row["error"] = "; ".join(problems) or None
    rows.append(row)
  return rows


def _rates(rates: Any) -> str:
  if not isinstance(rates, dict):
    return "-"
  try:
    text = f"{rates['win_rate']:.0%}/{rates['tie_rate']:.0%}/{rates['loss_rate']:.0%}"
  except (KeyError, TypeError, ValueError):
    return "?"
  fall = rates.get("fall_rate")
  return text + (f" fell {fall:.0%}" if isinstance(fall, (int, float)) else "")


def format_table(rows: list[dict[str, Any]], root: pathlib.Path) -> str:
  opponents = []
  for row in rows:
    opponents += [o for o in row["evaluation"] if o not in opponents]
  header = ["name", "game", "kind", "architecture"] + [f"vs {o} W/T/L" for o in opponents] + ["note"]
  table = [header]
  for row in rows:
    table.append([row["name"], row["game"], row["kind"], row["architecture"]]
                 + [_rates(row["evaluation"].get(o)) for o in opponents] + [row["error"] or ""])
  widths = [max(len(r[i]) for r in table) for i in range(len(header))]
  lines = ["  ".join(cell.ljust(w) for cell, w in zip(r, widths)).rstrip() for r in table]
  lines.insert(1, "  ".join("-" * w for w in widths).rstrip())
  lines.append(f"({len(rows)} agent{'s' if len(rows) != 1 else ''} under {root})")
  return "\n".join(lines)


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="python -m pcx.zoo", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--json", action="store_true", help="print a JSON list instead of a table")
  p.add_argument("--root", default=None, help="zoo folder (default: $PCX_ZOO, else the shipped pcx/zoo)")
  args = p.parse_args(argv)
  root = zoo_root(args.root)
  if args.root is not None and not root.is_dir():
    print(f"pcx.zoo: error: --root {args.root!r} is not a folder", file=sys.stderr)
    return 2
  rows = list_agents(root)
  if args.json:
    print(json.dumps(rows, indent=2, sort_keys=True))
  else:
    print(format_table(rows, root))
  return 0


if __name__ == "__main__":
  sys.exit(main())
