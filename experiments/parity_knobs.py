"""Knob-flip diagnosis of the parity gaps (issue 15, part 3): which of our on-purpose physics changes moves a zoo
agent's results in MuJoCo C away from the reference of the original physics.

    python -m experiments.parity_knobs --env run-to-goal-ants --agent zoo:run-to-goal-ants/original/1 \
        --opponent still --games 64 --variants ref ref+euler ref+newton ours ours+rk4

Every variant is one MuJoCo C model played with the original's rules in numpy (`envs.reference.ReferenceGame`,
`pcx.parity.play_reference`): a base model with knobs set on it, one at a time or together:

- base `ref`: the reference (`envs.reference.original_model`: the original scene XML, MuJoCo 1.31 masses, RK4,
  PGS 1000, all contacts);
- base `ours`: our game's compiled MjModel (`envs.make(env).mj_model`: our MJCF, Euler, Newton 4 / line
  search 8, explicit pairs only) stepped by MuJoCo C instead of MJX: `ours` against MJX's figures separates
  "MJX against MuJoCo C" from "our model against the original's";
- knobs (`+name`, applied left to right): `euler` / `rk4` (integrator), `newton` (Newton, 4 iterations, line
  search 8, ours), `newton100` (Newton 100 / 50: a converged Newton), `pgs` (PGS 1000, the original's),
  `pruned` (the ref's collisions cut to ours by contype/conaffinity: only the torso and shins (ants) or our
  contact geoms (humanoids) touch the ground and the other agent, no self-collision, goal lines inert),
  `noself` (ref: no self-collision), `groundpruned` (ref: only the contact geoms touch the ground),
  `crosspruned` (ref: only the contact geoms touch across the agents), `cross=A0:A1` (ref: agent 0's
  geoms A0 meet agent 1's A1 across the agents, each `all` or a comma list of `contact` and the groups of
  `HUMAN_GROUPS` / `ANT_GROUPS`; several rectangles joined by `;`), `allcontacts` (ours: every geom
  collides with the ground, the other agent and its own non-adjacent bodies, as the original, the explicit
  pairs kept), `extra=A0:A1` (ours: `SceneSpec.cross_extra` set to these rectangles across the agents, each
  side a comma list of `contact`, `thighs` and `hips`, rectangles joined by `;`), `noextra` (ours with
  `cross_extra` empty, as every game ships now; `humancross` (ours with `envs.humanoid.CROSS_GEOMS`,
  head, waists and arms, meeting the other agent beside the contact geoms: what sumo humans ship since session
  27; the rows of that session named so ran on the 80-pair scene), `humanall` (the same and the thighs: every
  humanoid geom meets the other agent); the ants' rows named `extra=thighs:thighs` in session 26 ran
  while the thigh pairs were in the scene), `implicitfast`, `noeulerdamp` (Euler without its implicit joint
  damping), `dt/2` and `dt/4` (the timestep halved or quartered, the frame skip doubled or quadrupled: the same
  env step), `dt=T:K` (timestep T, frame skip K: keep T x K the game's env step).

Each variant plays `--games` games of A against B from the same seeded starts (`default_rng([seed, i])`) and
action keys: rates differ between variants by the physics only, and by the chaos it amplifies. Writes
OUT/knobs-<env>-<opponent>.json (OUT: experiments/results/parity): per variant the win/tie/loss/fall counts and
rates with a 95% Wilson interval on the fall rate, the model's settings and seconds.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import math
import pathlib
import platform
import sys
import time

from pcx import _cli, _io

PROG = "python -m experiments.parity_knobs"
DEFAULT_OUT = pathlib.Path(__file__).resolve().parent / "results" / "parity"


def contact_geoms(game_name: str) -> set[str]:
  """Names (after `agent<i>/`) of the geoms our scene lets collide as a block: its contact class and
  `SceneSpec.cross_geoms` (not the `cross_extra` rectangles). The original's geoms of the same bodies carry other
  names for the ant (ours: torso, *_shin; the original's: torso_geom, *_ankle_geom) and the same for the
  humanoid."""
  import envs
  from envs import scene
  spec = envs.make(game_name).scene_spec
  return set(scene.contact_geom_names(spec.agent_file)) | set(spec.cross_geoms)


ANT_NAMES = {"torso": "torso_geom", "front_left_shin": "left_ankle_geom", "front_right_shin": "right_ankle_geom",
             "back_left_shin": "third_ankle_geom", "back_right_shin": "fourth_ankle_geom"}
"""Our ant geom name -> the original scene's (same body, same shape)."""


HUMAN_GROUPS = {
    "arms": {"right_uarm1", "right_larm", "left_uarm1", "left_larm"},
    "thighs": {"right_thigh1", "left_thigh1"},
    "waist": {"uwaist", "lwaist"},
    "head": {"head"},
}
"""Humanoid geoms outside our contact set, by group (`cross=` knob)."""


ANT_GROUPS = {
    "legs": {"left_leg_geom", "right_leg_geom", "back_leg_geom", "rightback_leg_geom"},
    "hips": {"aux_1_geom", "aux_2_geom", "aux_3_geom", "aux_4_geom"},
}
"""Ant geoms of the original scene outside our contact set (ours: the thighs and hips), by group (`cross=`)."""


def geom_group(spec: str, contact: set[str]) -> set[str] | None:
  """The geom names of 'all' (None), or of a comma list of 'contact' and `HUMAN_GROUPS` / `ANT_GROUPS` names."""
  if spec == "all":
    return None
  out = set()
  for part in spec.split(","):
    if part == "contact":
      out |= contact
    elif part in HUMAN_GROUPS or part in ANT_GROUPS:
      out |= HUMAN_GROUPS.get(part) or ANT_GROUPS[part]
    else:
      raise ValueError(f"cross=: unknown geom group {part!r} (contact, {', '.join([*HUMAN_GROUPS, *ANT_GROUPS])})")
  return out


def set_collisions(model, contact: set[str], *, ground: str, cross, self_: bool, goals: bool) -> None:
  """Sets contype/conaffinity of an original-scene model in place: `ground` 'all' or 'contact' (only the geoms
  named in `contact`); `cross` 'all', 'contact', or a list of (agent 0's geoms, agent 1's geoms) that meet
  across the agents (each a set of names, None for all); `self_`: non-adjacent bodies of one agent collide;
  `goals`: goal lines collide.

  Bits: 1 ground (the floor's contype, a geom's conaffinity), 8 << i self-collision of agent i (both), and one
  bit from 32 up per `cross` rectangle (agent 0's contype, agent 1's conaffinity).
  """
  if cross == "all":
    cross = [(None, None)]
  elif cross == "contact":
    cross = [(contact, contact)]
  import mujoco
  floor = None
  for g in range(model.ngeom):
    name = model.geom(g).name
    if not name.startswith("agent"):
      is_floor = name in ("floor", "arena") or model.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE
      model.geom_contype[g] = 1 if (is_floor or goals) else 0
      model.geom_conaffinity[g] = 0
      if is_floor:
        floor = g
      continue
    agent, local = int(name[5]), name.split("/", 1)[1]
    is_contact = local in contact
    ctype, caff = 0, 0
    if ground == "all" or is_contact:
      caff |= 1
    for k, sides in enumerate(cross):
      names = sides[agent]
      if names is None or local in names:
        if agent == 0:
          ctype |= 32 << k
        else:
          caff |= 32 << k
    if self_:
      ctype |= 8 << agent
      caff |= 8 << agent
    model.geom_contype[g], model.geom_conaffinity[g] = ctype, caff
  if floor is None:
    raise ValueError("no floor geom")


def all_contacts_ours(game_name: str):
  """Our MJCF with every geom colliding (contype = conaffinity = 1, the original's defaults), pairs kept."""
  import mujoco

  import envs
  spec = mujoco.MjSpec.from_string(envs.make(game_name).xml)
  for g in spec.geoms:
    if g.name.startswith("goal"):
      continue
    if g.name == "arena":  # drawn only: sumo's ground plane carries the agents
      continue
    g.contype, g.conaffinity = 1, 1
  return spec.compile()


def our_group(spec: str, game_name: str) -> tuple[str, ...]:
  """Our geom names of a comma list of 'contact' (our contact class), 'thighs' and 'hips' (`envs.ant`)."""
  from envs import ant
  groups = {"thighs": ant.THIGHS, "hips": ant.HIPS}
  out: list[str] = []
  for part in spec.split(","):
    if part == "contact":
      out += sorted(contact_geoms(game_name))
    elif part in groups:
      out += groups[part]
    else:
      raise ValueError(f"extra=: unknown geom group {part!r} (contact, {', '.join(groups)})")
  return tuple(out)


def variant_model(game_name: str, variant: str, source_dir=None):
  """(MjModel, frame skip) of `variant` ('ref' or 'ours', then '+knob's)."""
  import mujoco

  import envs
  from envs import reference
  base, *knobs = variant.split("+")
  if base == "ref":
    model = reference.original_model(game_name, source_dir)
  elif base == "ours":
    if "allcontacts" in knobs:
      if "noextra" in knobs or any(k.startswith("extra=") for k in knobs):
        raise ValueError("allcontacts: every geom collides already; it takes no extra= or noextra")
      model = all_contacts_ours(game_name)
    elif "humancross" in knobs or "humanall" in knobs:
      from envs import humanoid, scene
      if "noextra" in knobs or any(k.startswith("extra=") for k in knobs):
        raise ValueError("humancross, humanall: take no extra= or noextra")
      geoms = humanoid.CROSS_GEOMS + (("right_thigh1", "left_thigh1") if "humanall" in knobs else ())
      spec = dataclasses.replace(envs.make(game_name).scene_spec, cross_geoms=geoms)
      model = mujoco.MjModel.from_xml_string(scene.build_xml(spec))
    elif "noextra" in knobs or any(k.startswith("extra=") for k in knobs):
      from envs import scene
      extra = next((k[len("extra="):] for k in knobs if k.startswith("extra=")), None)
      spec = envs.make(game_name).scene_spec
      rects = []
      for rect in ([] if extra is None else extra.split(";")):
        if rect.count(":") != 1:
          raise ValueError(f"extra=: {rect!r} is no rectangle (agent 0's geoms:agent 1's geoms)")
        rects.append(tuple(our_group(side, game_name) for side in rect.split(":")))
      model = mujoco.MjModel.from_xml_string(scene.build_xml(dataclasses.replace(spec, cross_extra=tuple(rects))))
    else:
      model = copy.deepcopy(envs.make(game_name).mj_model)
  else:
    raise ValueError(f"unknown base {base!r} (ref or ours)")
  contacts = {"ground": "all", "cross": "all", "self_": True, "goals": True}
  touched = False
  frame_skip = envs.make(game_name).frame_skip if base == "ours" else reference.FRAME_SKIP
  for knob in knobs:
    if knob == "euler":
      model.opt.integrator = mujoco.mjtIntegrator.mjINT_EULER
    elif knob == "rk4":
      model.opt.integrator = mujoco.mjtIntegrator.mjINT_RK4
    elif knob == "implicitfast":
      model.opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    elif knob == "noeulerdamp":
      model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP)
    elif knob in ("dt/2", "dt/4"):
      scale = int(knob[-1])
      model.opt.timestep = model.opt.timestep / scale
      frame_skip *= scale
    elif knob.startswith("dt="):
      timestep, skip = knob[len("dt="):].split(":")
      model.opt.timestep, frame_skip = float(timestep), int(skip)
    elif knob == "newton":
      model.opt.solver, model.opt.iterations, model.opt.ls_iterations = mujoco.mjtSolver.mjSOL_NEWTON, 4, 8
    elif knob == "newton100":
      model.opt.solver, model.opt.iterations, model.opt.ls_iterations = mujoco.mjtSolver.mjSOL_NEWTON, 100, 50
    elif knob == "pgs":
      model.opt.solver, model.opt.iterations = mujoco.mjtSolver.mjSOL_PGS, 1000
    elif knob.startswith("cross=") and base == "ref":
      touched = True
      contacts["cross"] = [tuple(spec.split(":")) for spec in knob[len("cross="):].split(";")]
    elif knob in ("pruned", "noself", "groundpruned", "crosspruned") and base == "ref":
      touched = True
      if knob == "pruned":
        contacts = {"ground": "contact", "cross": "contact", "self_": False, "goals": False}
      elif knob == "noself":
        contacts["self_"] = False
      elif knob == "groundpruned":
        contacts["ground"] = "contact"
      else:
        contacts["cross"] = "contact"
    elif (knob in ("allcontacts", "noextra", "humancross", "humanall") or knob.startswith("extra=")) and base == "ours":
      pass
    else:
      raise ValueError(f"unknown knob {knob!r} for base {base!r}")
  if touched:
    names = {ANT_NAMES.get(n, n) for n in contact_geoms(game_name)}
    if isinstance(contacts["cross"], list):
      contacts["cross"] = [tuple(geom_group(x, names) for x in rect) for rect in contacts["cross"]]
    set_collisions(model, names, **contacts)
  return model, frame_skip


def mjx_step_cost(game_name: str, configs: list[str], *, batch: int, steps: int, seed: int = 0) -> list[dict]:
  """MJX cost of our game's env step under other physics settings, on this machine.

  `configs`: 'integrator:timestep:frame_skip[:nocross]' (e.g. 'Euler:0.005:10', 'RK4:0.01:5';
  'nocross': no `SceneSpec.cross_geoms`), set on a copy of the game's SceneSpec. Times a jitted `lax.scan` of `steps` env steps of `batch` games under uniform random
  actions in the ctrl range (after one compile-and-run call; best of 3), and the compile-and-first-run seconds.
  """
  import dataclasses as dc

  import jax
  import jax.numpy as jnp

  import envs
  base = envs.make(game_name)
  rows = []
  for config in configs:
    integrator, timestep, frame_skip, *extra = config.split(":")
    spec = dc.replace(base.scene_spec, integrator=integrator, timestep=float(timestep), frame_skip=int(frame_skip))
    if extra == ["nocross"]:  # only the contact geoms meet across the agents (no SceneSpec.cross_geoms)
      spec = dc.replace(spec, cross_geoms=())
    game = type(base).__new__(type(base))
    envs.base.Game.__init__(game, spec)
    reset, step = jax.vmap(game.reset), jax.vmap(game.step)

    def run(key, game=game, reset=reset, step=step):
      k0, k1 = jax.random.split(key)
      state = reset(jax.random.split(k0, batch))
      acts = jax.random.uniform(k1, (steps, batch, 2, game.act_dim), minval=game.ctrl_low, maxval=game.ctrl_high)
      state, _ = jax.lax.scan(lambda s, a: (step(s, a), None), state, acts)
      return jnp.sum(state.data.qpos), jnp.mean(state.info["nonfinite"])

    fn = jax.jit(run)
    t = time.time()
    jax.block_until_ready(fn(jax.random.PRNGKey(seed)))
    first = time.time() - t
    best = float("inf")
    for k in range(3):
      t = time.time()
      jax.block_until_ready(fn(jax.random.PRNGKey(seed + 1 + k)))
      best = min(best, time.time() - t)
    rows.append({"config": config, "npair": int(game.mj_model.npair), "batch": batch, "steps": steps, "compile_and_first_s": round(first, 1),
                 "us_per_env_step_and_game": round(1e6 * best / (batch * steps), 1)})
    print(rows[-1], file=sys.stderr, flush=True)
  return rows


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
  """95% Wilson score interval of a rate k / n."""
  if n == 0:
    return (0.0, 1.0)
  p = k / n
  centre = (p + z * z / (2 * n)) / (1 + z * z / n)
  half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
  return (round(max(0.0, centre - half), 4), round(min(1.0, centre + half), 4))


def _parser() -> argparse.ArgumentParser:
  p = _cli.Parser(prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--env", required=True)
  p.add_argument("--agent", required=True)
  p.add_argument("--opponent", default="still")
  p.add_argument("--games", type=int, default=64)
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--variants", nargs="+", default=["ref", "ours"])
  p.add_argument("--source", default=None, help="gym-compete checkout (default $PCX_GYM_COMPETE)")
  p.add_argument("--out", default=str(DEFAULT_OUT))
  p.add_argument("--mjx-cost", nargs="+", default=None, metavar="INTEGRATOR:TIMESTEP:FRAME_SKIP",
                 help="instead: time our MJX env step under these physics settings (mjx_step_cost)")
  p.add_argument("--batch", type=int, default=64, help="--mjx-cost: games per step (default 64)")
  p.add_argument("--steps", type=int, default=20, help="--mjx-cost: env steps per timed call (default 20)")
  return p


def main(argv=None) -> int:
  try:
    args = _parser().parse_args(argv)
  except _cli.BadArguments as e:
    return _cli.fail(PROG, str(e))
  import envs
  from envs import reference
  if args.env not in envs.ALL_ENVS:
    return _cli.fail(PROG, f"--env: unknown game {args.env!r}")
  if args.mjx_cost:
    from pcx import _runtime
    _runtime.pin_cpu_if_needed()
    import jax
    rows = mjx_step_cost(args.env, args.mjx_cost, batch=args.batch, steps=args.steps, seed=args.seed)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"mjx-cost-{args.env}.json"
    _io.write_json(path, {"env": args.env, "rows": rows, "device": {
        "jax": jax.devices()[0].device_kind, "platform": platform.platform(), "cpus": __import__("os").cpu_count(),
        "load_average": __import__("os").getloadavg()}})
    return 0
  try:
    source = reference.checkout_dir(args.source)
    models = {v: variant_model(args.env, v, source) for v in args.variants}
  except (FileNotFoundError, ValueError) as e:
    return _cli.fail(PROG, str(e))
  from pcx import _runtime
  _runtime.pin_cpu_if_needed()
  _runtime.enable_compilation_cache()
  from pcx import evaluate as ev
  from pcx import parity
  game = envs.make(args.env)
  policy_a, params_a, manifest = ev.resolve(args.agent, game)
  policy_b, params_b, _ = ev.resolve(args.opponent, game)
  seat = int((manifest.get("metadata") or {}).get("seat", 0))
  fall_height = float(game.fall_height) if ev._fallen_fn(game) is not None else None
  out = pathlib.Path(args.out)
  out.mkdir(parents=True, exist_ok=True)
  opp = args.opponent.replace("zoo:", "").replace("/", "_")
  path = out / f"knobs-{args.env}-{opp}.json"
  old = json.loads(path.read_text())["variants"] if path.exists() else {}
  result = {"env": args.env, "agent": args.agent, "opponent": args.opponent, "seat": seat, "seed": args.seed,
            "fall_height": fall_height, "variants": old,
            "device": {"platform": platform.platform(), "mujoco": __import__("mujoco").__version__}}
  for variant, (model, frame_skip) in models.items():
    t = time.time()
    per = parity.play_reference(args.env, policy_a, params_a, policy_b, params_b, games=args.games, seed=args.seed,
                                seat=seat, steps=game.episode_length, fall_height=fall_height, model=model,
                                frame_skip=frame_skip)
    row = ev.summarize(per, seat, fall_height is not None)
    falls = int(per["fell"].sum()) if fall_height is not None else 0
    row.update({"falls": falls, "fall_ci95": wilson(falls, args.games),
                "mean_length": float(per["length"].mean()), "seconds": round(time.time() - t, 1),
                "model": {"integrator": int(model.opt.integrator), "solver": int(model.opt.solver),
                          "iterations": int(model.opt.iterations), "ls_iterations": int(model.opt.ls_iterations),
                          "timestep": float(model.opt.timestep), "frame_skip": frame_skip,
                          "npair": int(model.npair)}})
    result["variants"][f"{variant}@{args.games}"] = row
    print(f"{variant:28s} games {args.games} W/T/L {row['wins']}/{row['ties']}/{row['losses']} falls {falls} "
          f"({100 * falls / args.games:.0f}%, CI {row['fall_ci95']}) len {row['mean_length']:.0f} "
          f"{row['seconds']} s", file=sys.stderr, flush=True)
    _io.write_json(path, result)
  return 0


if __name__ == "__main__":
  sys.exit(main())
