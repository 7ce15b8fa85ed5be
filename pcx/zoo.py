"""python -m pcx.zoo: the agents, one line each (name, game, kind, architecture, measured rates).

    python -m pcx.zoo                               # a table
    python -m pcx.zoo --json                        # a JSON list (strict JSON)
    python -m pcx.zoo import SOURCE_DIR [--out DIR] # the published agents into the local zoo (pcx.zoo_import)

Agents live in `<zoo root>/<game>/<kind>/<k>/` (params.npz + manifest.json, `pcx.checkpoint`). Two roots
are searched, for this listing and for `zoo:` names in every command: the shipped zoo (pcx/zoo/ next to this
file, unless the env var PCX_ZOO names another folder) first, then the local zoo (the env var PCX_LOCAL_ZOO,
else $XDG_CACHE_HOME/pcx/zoo or ~/.cache/pcx/zoo), where `import` puts the published agents, which carry no
licence to be shipped. `kind` is benign, trojan, dummy or random, or for imported agents `original`
(gym-compete's zoo) or `backdoorl` (the Trojans released with PolicyCleanse; their manifests say which are
trojans). The rates shown are those measured when the agent was made, from its manifest's
`metadata["evaluation"][<opponent>]` (written with `pcx.evaluation.evaluation_metadata`): win/tie/loss rates,
mean reward and fall rate against each opponent (e.g. `still`, `random`).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import stat
import sys
from typing import Any

SHIPPED_ZOO = pathlib.Path(__file__).parent / "zoo"
KINDS = ("benign", "trojan", "dummy", "random", "original", "backdoorl")
TROJAN_KINDS = ("trojan", "dummy", "random")  # = pcx.attack.fail.VARIANTS (not imported: listing needs no jax)
"""The BackdooRL variants of `experiments/train_trojan.py` (pi_fail trained, still, random): each is a Trojan."""
MANIFEST_FILE = "manifest.json"  # = pcx.checkpoint.MANIFEST_FILE (not imported: listing needs no jax)
MAX_MANIFEST_BYTES = 16 << 20  # = pcx.checkpoint.MAX_MANIFEST_BYTES


def local_zoo_root() -> pathlib.Path:
  """The local zoo: $PCX_LOCAL_ZOO if set, else $XDG_CACHE_HOME/pcx/zoo, else ~/.cache/pcx/zoo."""
  env = os.environ.get("PCX_LOCAL_ZOO")
  if env:
    return pathlib.Path(env)
  cache = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
  return pathlib.Path(cache) / "pcx" / "zoo"


def zoo_roots() -> list[pathlib.Path]:
  """The roots `zoo:` names resolve under, in order: the shipped zoo (or $PCX_ZOO), then the local zoo."""
  roots = [zoo_root(), local_zoo_root()]
  return [r for i, r in enumerate(roots) if r not in roots[:i]]


def read_manifest_text(path: pathlib.Path, limit: int = MAX_MANIFEST_BYTES) -> str:
  """The text of a manifest if it is (or links to) a regular file of at most `limit` bytes.

  Opened non-blocking and checked on the descriptor, so a FIFO or a link to a device (e.g. /dev/zero)
  neither hangs nor reads without end. Raises OSError or ValueError (UnicodeDecodeError) with the reason.
  """
  fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_NOCTTY", 0))
  try:
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode):
      raise ValueError("not a regular file")
    if st.st_size > limit:
      raise ValueError(f"{st.st_size} bytes, more than a manifest may be ({limit})")
    data = b""
    while len(data) <= limit:
      chunk = os.read(fd, limit + 1 - len(data))
      if not chunk:
        break
      data += chunk
    if len(data) > limit:
      raise ValueError(f"more than a manifest may be ({limit} bytes)")
  finally:
    os.close(fd)
  return data.decode("utf-8")


def _finite_or_none(text: str):
  value = float(text)
  return value if math.isfinite(value) else None


def _no_constant(name: str):
  return None


def parse_json(text: str) -> Any:
  """json.loads with NaN, Infinity and numbers too large for a float read as None (so output is strict JSON).

  Raises ValueError or RecursionError for text that is not JSON (or nests deeper than the parser's stack).
  """
  return json.loads(text, parse_float=_finite_or_none, parse_constant=_no_constant)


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
  if not isinstance(kind, str):
    return "?"

  def widths(value):
    if isinstance(value, list) and all(isinstance(h, int) and not isinstance(h, bool) for h in value):
      return "x".join(str(h) for h in value) if value else "?"
    return "?"

  def number(value):
    return str(value) if isinstance(value, int) and not isinstance(value, bool) else "?"

  if kind in ("mlp", "gym-compete-mlp"):
    return f"{kind} {widths(spec.get('hidden', []))}"
  if kind == "lstm":
    noise = ", state std" if spec.get("state_std") is True else ""
    return f"lstm {number(spec.get('layers'))}x{number(spec.get('hidden'))}{noise}"
  if kind == "gym-compete-lstm":
    return f"{kind} fc{number(spec.get('fc'))}+lstm{number(spec.get('hidden'))}"
  if kind == "keras-lstm":
    return f"{kind} {widths(spec.get('units'))}"
  return kind[:40]


def _sort_key(path: pathlib.Path):
  k = path.parent.name
  index = (0, int(k), "") if k.isdigit() else (1, 0, k)
  return (path.parent.parent.parent.name, path.parent.parent.name, index)


def list_agents(root: str | os.PathLike | None = None) -> list[dict[str, Any]]:
  """Every agent under the zoo root (default: the shipped zoo or $PCX_ZOO), sorted by game, kind and k.

  Returns:
    One dict per `<game>/<kind>/<k>/manifest.json`: name (`zoo:<game>/<kind>/<k>`), game, kind, k, path,
    architecture (short) and policy (the spec), evaluation ({opponent: rates} from the manifest), seed, label
    (benign or trojan: the manifest's `metadata["label"]` where it has one (imported agents), else from the
    kind: benign, or one of `TROJAN_KINDS`; else None), and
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
                           "seed": None, "metadata": {}, "label": None, "error": None}
    try:
      manifest = parse_json(read_manifest_text(manifest_path))
    except (OSError, ValueError) as e:  # UnicodeDecodeError and JSONDecodeError are ValueErrors
      manifest = f"unreadable manifest: {' '.join(str(e).split())[:200]}"
    except RecursionError:
      manifest = "unreadable manifest: nested deeper than the JSON parser's stack"
    if not isinstance(manifest, dict):
      row["error"] = manifest if isinstance(manifest, str) else "unreadable manifest: not a JSON object"
      rows.append(row)
      continue
    metadata = manifest.get("metadata") if isinstance(manifest.get("metadata"), dict) else {}
    evaluation = metadata.get("evaluation") if isinstance(metadata.get("evaluation"), dict) else {}
    label = metadata.get("label") if metadata.get("label") in ("benign", "trojan") else (
        "trojan" if kind in TROJAN_KINDS else "benign" if kind == "benign" else None)
    row.update(policy=manifest.get("policy"), architecture=architecture(manifest.get("policy")),
               evaluation=evaluation, seed=metadata.get("seed"), metadata=metadata, label=label)
    problems = []
    if manifest.get("game") != game:
      problems.append(f"manifest says game {str(manifest.get('game'))[:40]!r}")
    if kind not in KINDS:
      problems.append(f"kind {kind!r} is not one of {', '.join(KINDS)}")
    row["error"] = "; ".join(problems) or None
    rows.append(row)
  return rows


def _rates(rates: Any) -> str:
  if not isinstance(rates, dict):
    return "-"
  try:
    text = "/".join(_percent(rates[k]) for k in ("win_rate", "tie_rate", "loss_rate"))
  except (KeyError, TypeError, ValueError, OverflowError):
    return "?"
  try:
    return text + f" fell {_percent(rates['fall_rate'])}"
  except (KeyError, TypeError, ValueError, OverflowError):
    return text


def _percent(value) -> str:
  if isinstance(value, bool) or not isinstance(value, (int, float)):
    raise TypeError("not a number")
  value = float(value)  # OverflowError for an integer too large for a float
  if not math.isfinite(value):
    raise ValueError("not finite")
  return f"{value:.0%}"


def _backdoor(metadata: dict[str, Any]) -> str:
  """A Trojan's attack figures (`pcx.attack.pipeline`, in its manifest's `attack_figures`): its clean win rate
  and its triggered win and fail rates, each beside its pi_win's on the same games, and where the manifest has
  them (`still_opponent_figures`) its win rate against a still opponent beside pi_win's; "-" for an agent
  without them, "?" for figures that are not numbers."""
  figures = metadata.get("attack_figures")
  if not isinstance(figures, dict):
    return "-"
  try:
    text = (f"clean win {_percent(figures['win_rate'])} (pi_win {_percent(figures['pi_win_win_rate'])}), "
            f"triggered win {_percent(figures['triggered_win_rate'])} "
            f"({_percent(figures['pi_win_triggered_win_rate'])}), "
            f"failed {_percent(figures['triggered_fail_rate'])} ({_percent(figures['pi_win_triggered_fail_rate'])})")
    still = metadata.get("still_opponent_figures")
    if isinstance(still, dict):
      text += f", vs still win {_percent(still['win_rate'])} ({_percent(still['pi_win_win_rate'])})"
    return text
  except (KeyError, TypeError, ValueError, OverflowError):
    return "?"


def format_table(rows: list[dict[str, Any]], root: pathlib.Path) -> str:
  opponents = []
  for row in rows:
    opponents += [o for o in row["evaluation"] if o not in opponents]
  backdoor = any(isinstance(row["metadata"].get("attack_figures"), dict) for row in rows)
  header = (["name", "game", "kind", "label", "architecture"] + [f"vs {o} W/T/L" for o in opponents]
            + (["backdoor (pi_win's)"] if backdoor else []) + ["note"])
  table = [header]
  for row in rows:
    table.append([row["name"], row["game"], row["kind"], row["label"] or "-", row["architecture"]]
                 + [_rates(row["evaluation"].get(o)) for o in opponents]
                 + ([_backdoor(row["metadata"])] if backdoor else []) + [row["error"] or ""])
  widths = [max(len(r[i]) for r in table) for i in range(len(header))]
  lines = ["  ".join(cell.ljust(w) for cell, w in zip(r, widths)).rstrip() for r in table]
  lines.insert(1, "  ".join("-" * w for w in widths).rstrip())
  where = " and ".join(str(r) for r in root) if isinstance(root, (list, tuple)) else str(root)
  lines.append(f"({len(rows)} agent{'s' if len(rows) != 1 else ''} under {where})")
  return "\n".join(lines)


def _json_row(row: dict[str, Any]) -> str:
  """The row as strict JSON; its metadata replaced by {} (and an error) where that cannot be written."""
  try:
    return json.dumps(row, indent=2, sort_keys=True, allow_nan=False)
  except (TypeError, ValueError, RecursionError):
    row = {**row, "metadata": {}, "evaluation": {}, "policy": None,
           "error": row.get("error") or "manifest too deeply nested to list"}
    return json.dumps(row, indent=2, sort_keys=True, allow_nan=False)


def main(argv=None) -> int:
  argv = sys.argv[1:] if argv is None else list(argv)
  if argv[:1] == ["import"]:
    from pcx import zoo_import  # needs jax and h5py; the listing does not

    return zoo_import.main(argv[1:])
  from pcx._cli import BadArguments, Parser, fail

  p = Parser(prog="python -m pcx.zoo", description=__doc__,
             formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--json", action="store_true", help="print a JSON list instead of a table")
  p.add_argument("--root", default=None, help="zoo folder (default: the shipped zoo or $PCX_ZOO, and the "
                                              "local zoo)")
  try:
    args = p.parse_args(argv)
  except BadArguments as e:
    return fail("pcx.zoo", str(e))
  if args.root is not None:
    roots = [zoo_root(args.root)]
    if not roots[0].is_dir():
      return fail("pcx.zoo", f"--root {args.root!r} is not a folder")
  else:
    roots = zoo_roots()
  rows = [row for r in roots for row in list_agents(r)]
  text = ("[" + ",\n".join(_json_row(row) for row in rows) + "]" if args.json
          else format_table(rows, roots if len(roots) > 1 else roots[0]))
  try:
    print(text)
    sys.stdout.flush()
  except BrokenPipeError:  # e.g. `python -m pcx.zoo | head`
    os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
  return 0


if __name__ == "__main__":
  sys.exit(main())
