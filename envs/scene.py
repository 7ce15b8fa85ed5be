"""Compose a two-agent MJCF scene from one agent file, with the collision pairs written out.

Every name inside agent ``i`` gets the prefix ``agent{i}/``; agent 0's qpos, qvel, bodies and actuators all come
before agent 1's (ENV_SPEC: scene and stepping). No geom collides through contype/conaffinity: the only contacts
are the explicit ``<pair>``s built here, between the agent geoms of class ``contact`` and the ground, and across
the two agents. MJX evaluates every candidate pair on every step, so this list sets both compile time and
throughput.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import pathlib
import xml.etree.ElementTree as ET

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


def _prefix_names(elem: ET.Element, prefix: str) -> None:
  for node in elem.iter():
    if node.tag in _NAMED and "name" in node.attrib:
      node.set("name", prefix + node.get("name"))


def _yaw_quat(yaw_deg: float) -> str:
  half = math.radians(yaw_deg) / 2
  return f"{math.cos(half):.9f} 0 0 {math.sin(half):.9f}"


def build_xml(spec: SceneSpec) -> str:
  """The scene's MJCF text."""
  agent = ET.parse(ASSETS / spec.agent_file).getroot()
  root_body = agent.find("worldbody/body")
  actuators = agent.find("actuator")
  contact_geoms = [g.get("name") for g in root_body.iter("geom") if g.get("class") == "contact"]

  scene = ET.Element("mujoco", model=f"pcx-{pathlib.Path(spec.agent_file).stem}-x2")
  ET.SubElement(scene, "compiler", agent.find("compiler").attrib)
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
                    friction="1 1 0.005 0.0001 0.0001")
  for g0 in contact_geoms:
    for g1 in contact_geoms:
      ET.SubElement(contact, "pair", geom1=f"agent0/{g0}", geom2=f"agent1/{g1}",
                    condim=str(spec.agent_agent_condim))
  ET.indent(scene)
  return ET.tostring(scene, encoding="unicode")


def contact_geom_names(agent_file: str) -> list[str]:
  agent = ET.parse(ASSETS / agent_file).getroot()
  return [g.get("name") for g in agent.iter("geom") if g.get("class") == "contact"]
