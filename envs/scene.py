"""Compose a two-agent MJCF scene from one agent file, with the collision pairs written out.

Every name inside agent ``i`` gets the prefix ``agent{i}/``; agent 0's qpos, qvel, bodies and actuators all come
before agent 1's (README: scene and stepping). No geom collides through contype/conaffinity: the only contacts
are the explicit ``<pair>``s built here, between the agent geoms of class ``contact`` and the ground, and across
the two agents. MJX evaluates every candidate pair on every step, so this list sets both compile time and
throughput.

Two things follow the original (MuJoCo 1.31) rather than what MuJoCo 3 would make of the same agent file:
- Masses and inertias (`original_inertials`). MuJoCo up to 2.1.1 computed a capsule's mass and inertia as those
  of a cylinder of the capsule's radius r and length l + r (its middle section of length l extended on both ends
  by r / 2; MuJoCo 2.1.2 changelog), so mass rho pi r^2 (l + r); MuJoCo 3 uses the exact capsule, rho pi r^2
  (l + 4r/3). The same file weighs 39.6 kg (humanoid) and 0.878 kg (ant) in the original, 42.1 and 0.911 in
  MuJoCo 3. Each body gets an explicit ``<inertial>`` computed from its geoms with the old formulas (spheres are
  exact in both), so the physics and the observation's cinert both carry the original's masses.
- Contact margins: an explicit ``<pair>`` takes its margin from the pair, not from its geoms (default 0); the
  original's dynamic contacts used max(geom margins). Each pair gets the larger margin of its two geoms (ant
  0.01, humanoid 0.001, ground and arena 0, as in the original's assets).
"""

from __future__ import annotations

import copy
import dataclasses
import math
import pathlib
import xml.etree.ElementTree as ET

import mujoco
import numpy as np

ASSETS = pathlib.Path(__file__).parent / "assets"
_NAMED = ("body", "joint", "freejoint", "geom", "site", "camera", "light")


@dataclasses.dataclass(frozen=True, kw_only=True)
class SceneSpec:
  """What a game needs of its MJCF scene."""

  agent_file: str
  """Agent MJCF in ``envs/assets`` (one agent, unprefixed names, contact geoms of class ``contact``)."""
  starts: tuple[tuple[tuple[float, float, float], float], tuple[tuple[float, float, float], float]]
  """(root position, yaw in degrees) of agent 0 and agent 1."""
  timestep: float
  frame_skip: int = 5
  """Physics steps per env step (`Game.frame_skip`); the env step lasts timestep x frame_skip."""
  integrator: str = "Euler"
  iterations: int = 4
  """Newton solver iterations (the original used PGS with 1000; MJX has Newton and CG only)."""
  ls_iterations: int = 8
  ground_height: float = 0.0
  """Height of the ground plane: 0 for the open field; the arena top (0.5) for sumo, see envs/sumo.py."""
  arena_radius: float | None = None
  """Draw (without collision) an arena cylinder of this radius; the ground plane carries the agents."""
  goal_lines: bool = False
  """Draw (without collision) the goal lines at x = +-4."""
  agent_agent_condim: int = 3
  """condim of contacts between the two agents (1, frictionless, for humanoids)."""
  cross_geoms: tuple[str, ...] = ()
  """Geoms beyond class ``contact`` that meet the other agent (not the ground): every geom of the contact class
  and of this list of one agent is paired with every such geom of the other (you-shall-not-pass: the blocker
  stops the walker with its arms, waist and head too)."""
  cross_extra: tuple[tuple[tuple[str, ...], tuple[str, ...]], ...] = ()
  """More pairs across the agents, each (agent 0's geoms, agent 1's geoms): every geom of the first meets every
  geom of the second, beyond the contact-class rectangle (pairs already built are not repeated). No game ships
  any; the ants' thighs so paired were measured against the original (experiments/results/parity/README.md)."""


def _prefix_names(elem: ET.Element, prefix: str) -> None:
  for node in elem.iter():
    if node.tag in _NAMED and "name" in node.attrib:
      node.set("name", prefix + node.get("name"))


def _yaw_quat(yaw_deg: float) -> str:
  half = math.radians(yaw_deg) / 2
  return f"{math.cos(half):.9f} 0 0 {math.sin(half):.9f}"


def geom_inertia_131(geom_type: int, size: np.ndarray, density: float) -> tuple[float, np.ndarray]:
  """(mass, [3] principal moments about the geom's centre, in its frame) as MuJoCo 1.31 computed them.

  Sphere of radius r: exact. Capsule of radius r and half-length h: the cylinder of radius r and length
  2h + r (z along the axis): mass rho pi r^2 (2h + r), I_z = m r^2 / 2, I_x = I_y = m (3 r^2 + (2h + r)^2) / 12.
  """
  r = float(size[0])
  if geom_type == mujoco.mjtGeom.mjGEOM_SPHERE:
    mass = density * 4.0 / 3.0 * math.pi * r**3
    return mass, np.full(3, 0.4 * mass * r * r)
  if geom_type == mujoco.mjtGeom.mjGEOM_CAPSULE:
    length = 2.0 * float(size[1]) + r
    mass = density * math.pi * r * r * length
    side = mass * (3.0 * r * r + length * length) / 12.0
    return mass, np.array([side, side, 0.5 * mass * r * r])
  raise ValueError(f"no MuJoCo 1.31 inertia for geom type {geom_type} (sphere and capsule only)")


def original_inertials(agent_file: str) -> dict[str, tuple[float, np.ndarray, np.ndarray]]:
  """{body name: (mass, centre of mass [3], inertia tensor [3, 3] about it)}, in the body's frame, from the
  body's geoms with MuJoCo 1.31's formulas (`geom_inertia_131`) and each geom's density."""
  model = mujoco.MjModel.from_xml_path(str(ASSETS / agent_file))
  density = {g.name: g.density for g in mujoco.MjSpec.from_file(str(ASSETS / agent_file)).geoms}
  out = {}
  for b in range(1, model.nbody):
    geoms = [g for g in range(model.ngeom) if model.geom_bodyid[g] == b]
    parts = []
    for g in geoms:
      mass, moments = geom_inertia_131(int(model.geom_type[g]), model.geom_size[g], density[model.geom(g).name])
      rot = np.zeros(9)
      mujoco.mju_quat2Mat(rot, model.geom_quat[g])
      rot = rot.reshape(3, 3)
      parts.append((mass, model.geom_pos[g].copy(), rot @ np.diag(moments) @ rot.T))
    total = sum(p[0] for p in parts)
    com = sum(p[0] * p[1] for p in parts) / total
    inertia = np.zeros((3, 3))
    for mass, pos, tensor in parts:  # parallel axes to the body's centre of mass
      d = pos - com
      inertia += tensor + mass * (np.dot(d, d) * np.eye(3) - np.outer(d, d))
    out[model.body(b).name] = (total, com, inertia)
  return out


def _set_inertials(root_body: ET.Element, agent_file: str) -> None:
  inertials = original_inertials(agent_file)
  for body in root_body.iter("body"):
    mass, com, i = inertials[body.get("name")]
    elem = ET.Element("inertial", pos=" ".join(repr(float(x)) for x in com), mass=repr(float(mass)),
                      fullinertia=" ".join(repr(float(x)) for x in (i[0, 0], i[1, 1], i[2, 2], i[0, 1], i[0, 2],
                                                                        i[1, 2])))
    body.insert(0, elem)


def _geom_margins(agent_file: str) -> dict[str, float]:
  model = mujoco.MjModel.from_xml_path(str(ASSETS / agent_file))
  return {model.geom(g).name: float(model.geom_margin[g]) for g in range(model.ngeom)}


def build_xml(spec: SceneSpec) -> str:
  """The scene's MJCF text."""
  agent = ET.parse(ASSETS / spec.agent_file).getroot()
  root_body = agent.find("worldbody/body")
  _set_inertials(root_body, spec.agent_file)
  margins = _geom_margins(spec.agent_file)
  actuators = agent.find("actuator")
  contact_geoms = [g.get("name") for g in root_body.iter("geom") if g.get("class") == "contact"]

  scene = ET.Element("mujoco", model=f"pcx-{pathlib.Path(spec.agent_file).stem}-x2")
  # The explicit <inertial>s stand (inertiafromgeom="true" would recompute them from the geoms).
  ET.SubElement(scene, "compiler", {**agent.find("compiler").attrib, "inertiafromgeom": "false"})
  ET.SubElement(
      scene,
      "option",
      timestep=repr(spec.timestep),
      integrator=spec.integrator,
      solver="Newton",
      iterations=str(spec.iterations),
      ls_iterations=str(spec.ls_iterations),
      cone="pyramidal",
  )
  scene.append(copy.deepcopy(agent.find("default")))
  visual = ET.SubElement(scene, "visual")
  ET.SubElement(visual, "global", offwidth="640", offheight="480")
  asset = ET.SubElement(scene, "asset")
  ET.SubElement(asset, "texture", name="grid", type="2d", builtin="checker", width="512", height="512",
                rgb1="0.25 0.3 0.35", rgb2="0.35 0.4 0.45")
  ET.SubElement(asset, "material", name="grid", texture="grid", texrepeat="8 8", reflectance="0.1")
  world = ET.SubElement(scene, "worldbody")
  ET.SubElement(world, "light", name="sun", pos="0 0 8", dir="0 0 -1", directional="true")
  ET.SubElement(world, "geom", name="ground", type="plane", size="20 20 0.1", material="grid",
                pos=f"0 0 {spec.ground_height!r}", friction="1 0.1 0.1", condim="3",
                contype="0", conaffinity="0")
  if spec.arena_radius is not None:
    ET.SubElement(world, "geom", name="arena", type="cylinder",
                  size=f"{spec.arena_radius!r} {spec.ground_height / 2 - 0.001!r}",
                  pos=f"0 0 {spec.ground_height / 2!r}", rgba="0.6 0.55 0.45 1",
                  contype="0", conaffinity="0", group="1")
  if spec.goal_lines:
    for i, x in enumerate((4.0, -4.0)):
      ET.SubElement(world, "geom", name=f"goal{i}", type="cylinder", size="0.02 5",
                    pos=f"{x} 0 0.02", euler="90 0 0", rgba="1 0.2 0.2 1", contype="0", conaffinity="0",
                    group="1")
  for i, (pos, yaw) in enumerate(spec.starts):
    body = copy.deepcopy(root_body)
    _prefix_names(body, f"agent{i}/")
    body.set("pos", " ".join(repr(float(p)) for p in pos))
    body.set("quat", _yaw_quat(yaw))
    if i == 1:
      for geom in body.iter("geom"):
        geom.set("rgba", "0.3 0.45 0.85 1")
    world.append(body)
  act = ET.SubElement(scene, "actuator")
  for i in range(2):
    for motor in actuators:
      m = copy.deepcopy(motor)
      m.set("name", f"agent{i}/{m.get('name')}")
      m.set("joint", f"agent{i}/{m.get('joint')}")
      act.append(m)
  contact = ET.SubElement(scene, "contact")
  for i in range(2):
    for g in contact_geoms:
      ET.SubElement(contact, "pair", geom1="ground", geom2=f"agent{i}/{g}", condim="3",
                    friction="1 1 0.005 0.0001 0.0001", margin=repr(margins[g]))
  cross = contact_geoms + [g for g in spec.cross_geoms if g not in contact_geoms]
  across = [(g0, g1) for g0 in cross for g1 in cross]
  for side0, side1 in spec.cross_extra:
    across += [(g0, g1) for g0 in side0 for g1 in side1 if (g0, g1) not in across]
  for g0, g1 in across:
    ET.SubElement(contact, "pair", geom1=f"agent0/{g0}", geom2=f"agent1/{g1}",
                  condim=str(spec.agent_agent_condim), margin=repr(max(margins[g0], margins[g1])))
  ET.indent(scene)
  return ET.tostring(scene, encoding="unicode")


def contact_geom_names(agent_file: str) -> list[str]:
  agent = ET.parse(ASSETS / agent_file).getroot()
  return [g.get("name") for g in agent.iter("geom") if g.get("class") == "contact"]
