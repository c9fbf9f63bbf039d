"""Builds the JSBSim aircraft and planet XML for the AR.Drone 2.0 from :mod:`flightsim.constants`.

The XML is generated, not hand-kept, so that the vehicle constants have one home.
Design notes:
- Rotors are BODY-frame external forces along body -z plus BODY moments about z; Python
  sets their magnitudes (lbf, lbf*ft) every control step.
- All mass sits in six point masses placed in +-x, +-y, +-z pairs about the CG, so mass and
  inertia can be scaled per reset through writable pointmass properties (JSBSim has no
  writable empty-weight inertia).
- A non-rotating spherical planet without J2, so a hover at m*g/4 is exact.
- A LOCAL-frame (NED) external force per axis carries wind/gusts and linear drag.
- Contacts are STRUCTURE points (a BOGEY measures compression along its strut, which
  explodes when the drone lands on its side); four legs under the CG let the drone rest on and take off from the ground.
"""

from __future__ import annotations

import hashlib
import math
import os
import shutil
import tempfile
from functools import lru_cache
from pathlib import Path

from flightsim import constants as C

AIRCRAFT_NAME = "ardrone2"
PLANET_RADIUS_M = 6_371_000.0
GM_FT3_S2 = C.GRAVITY_MPS2 * (PLANET_RADIUS_M**2) * C.M_TO_FT**3
"""Gives exactly standard gravity at the ground."""

# Ground contact: static compression ~7 mm, damping ratio ~0.5; stiffer or more damped
# contacts go unstable at a 5 ms step on hard impacts (seen: 4.5 m/s impact -> 120 m/s bounce).
CONTACT_SPRING_LBF_PER_FT = 10.0
CONTACT_DAMPING_LBF_PER_FPS = 0.3


def pointmass_layout(mass_kg: float, inertia_kgm2: tuple[float, float, float]):
    """Six point masses (+-x, +-y, +-z pairs) with the given total mass and principal inertia.

    Pair k at distance d_k with mass m/3 gives A = m/3 d_x^2 etc.; then
    Ixx = B + C, Iyy = A + C, Izz = A + B.
    """
    ixx, iyy, izz = inertia_kgm2
    a = (iyy + izz - ixx) / 2.0
    b = (ixx + izz - iyy) / 2.0
    c = (ixx + iyy - izz) / 2.0
    if min(a, b, c) <= 0.0:
        raise ValueError(f"inertia {inertia_kgm2} violates the triangle inequality")
    pair_mass = mass_kg / 3.0
    distances = [math.sqrt(v / pair_mass) for v in (a, b, c)]
    masses = []
    for axis, d in enumerate(distances):
        for sign in (1.0, -1.0):
            loc = [0.0, 0.0, 0.0]
            loc[axis] = sign * d
            masses.append((pair_mass / 2.0, tuple(loc)))
    return masses


def _xyz(v, unit="M") -> str:
    return f'<location unit="{unit}"><x>{v[0]:.9g}</x><y>{v[1]:.9g}</y><z>{v[2]:.9g}</z></location>'


def _named(name: str) -> str:
    return f'<location name="{name}" unit="M"><x>0</x><y>0</y><z>0</z></location>'


def aircraft_xml() -> str:
    """The aircraft file; structural frame is x aft, y right, z up (FRD x, z flipped)."""
    pm = "\n".join(
        f'    <pointmass name="m{i}"><weight unit="LBS">{w * C.KG_TO_LB:.9g}</weight>'
        f"{_xyz(loc)}</pointmass>"
        for i, (w, loc) in enumerate(pointmass_layout(C.MASS_KG, C.INERTIA_KGM2))
    )
    rotors = []
    for i, (x, y, _z) in enumerate(C.MOTOR_POSITIONS_FRD_M):
        rotors.append(
            f'    <force name="rotor{i}" frame="BODY" unit="LBS">{_xyz((-x, y, 0.0))}'
            "<direction><x>0</x><y>0</y><z>-1</z></direction></force>"
        )
    rotors.append(
        '    <moment name="rotor_yaw" frame="BODY" unit="LBSFT">'
        "<direction><x>0</x><y>0</y><z>1</z></direction></moment>"
    )
    wind = []
    for axis, name in enumerate(("north", "east", "down")):
        d = ["0", "0", "0"]
        d[axis] = "1"
        prop = f"velocities/v-{name}-fps"
        wind.append(
            f'    <force name="world_{name}" frame="LOCAL" unit="LBS">'
            "<function><difference>"
            f"<property>model/ext-force-{name}-lbf</property>"
            f"<product><property>model/drag-lbf-per-fps</property><property>{prop}</property></product>"
            "</difference></function>"
            f"{_xyz((0.0, 0.0, 0.0))}"
            f"<direction><x>{d[0]}</x><y>{d[1]}</y><z>{d[2]}</z></direction></force>"
        )
    contacts = []
    s = C.LEG_OFFSET_M
    for i, (x, y) in enumerate(((s, s), (s, -s), (-s, -s), (-s, s))):
        contacts.append(
            f'    <contact type="STRUCTURE" name="leg{i}">{_xyz((x, y, -C.LANDING_LEG_DROP_M))}'
            "<static_friction>0.8</static_friction><dynamic_friction>0.5</dynamic_friction>"
            f'<spring_coeff unit="LBS/FT">{CONTACT_SPRING_LBF_PER_FT}</spring_coeff>'
            f'<damping_coeff unit="LBS/FT/SEC">{CONTACT_DAMPING_LBF_PER_FPS}</damping_coeff></contact>'
        )
    guard_scale = (C.ARM_LENGTH_M + C.ROTOR_GUARD_MARGIN_M) / C.ARM_LENGTH_M
    for i, (x, y, _z) in enumerate(C.MOTOR_POSITIONS_FRD_M * guard_scale):
        contacts.append(
            f'    <contact type="STRUCTURE" name="rotor_guard{i}">{_xyz((-x, y, 0.0))}'
            "<static_friction>0.8</static_friction><dynamic_friction>0.5</dynamic_friction>"
            f'<spring_coeff unit="LBS/FT">{CONTACT_SPRING_LBF_PER_FT}</spring_coeff>'
            f'<damping_coeff unit="LBS/FT/SEC">{CONTACT_DAMPING_LBF_PER_FPS}</damping_coeff></contact>'
        )
    nl = "\n"
    return f"""<?xml version="1.0"?>
<fdm_config name="{AIRCRAFT_NAME}" version="2.0" release="ALPHA">
  <fileheader><author>uav-sac</author><description>Parrot AR.Drone 2.0, paper's constants</description></fileheader>
  <metrics>
    <wingarea unit="FT2">1</wingarea><wingspan unit="FT">1</wingspan><chord unit="FT">1</chord>
    <htailarea unit="FT2">0</htailarea><htailarm unit="FT">0</htailarm>
    <vtailarea unit="FT2">0</vtailarea><vtailarm unit="FT">0</vtailarm>
    {_named("AERORP")}
    {_named("EYEPOINT")}
    {_named("VRP")}
  </metrics>
  <mass_balance>
    <ixx unit="SLUG*FT2">0</ixx><iyy unit="SLUG*FT2">0</iyy><izz unit="SLUG*FT2">0</izz>
    <emptywt unit="LBS">0</emptywt>
    {_named("CG")}
{pm}
  </mass_balance>
  <ground_reactions>
{nl.join(contacts)}
  </ground_reactions>
  <propulsion/>
  <external_reactions>
    <property value="0">model/ext-force-north-lbf</property>
    <property value="0">model/ext-force-east-lbf</property>
    <property value="0">model/ext-force-down-lbf</property>
    <property value="0">model/drag-lbf-per-fps</property>
{nl.join(rotors)}
{nl.join(wind)}
  </external_reactions>
  <flight_control name="none"/>
  <aerodynamics>
    <axis name="DRAG"/><axis name="SIDE"/><axis name="LIFT"/>
    <axis name="ROLL"/><axis name="PITCH"/><axis name="YAW"/>
  </aerodynamics>
</fdm_config>
"""


def planet_xml() -> str:
    return (
        '<?xml version="1.0"?><planet name="nonrotating-sphere">'
        f'<semimajor_axis unit="M">{PLANET_RADIUS_M}</semimajor_axis>'
        f'<semiminor_axis unit="M">{PLANET_RADIUS_M}</semiminor_axis>'
        '<rotation_rate unit="RAD/SEC">0</rotation_rate><J2>0</J2>'
        f'<GM unit="FT3/SEC2">{GM_FT3_S2!r}</GM></planet>'
    )


@lru_cache(maxsize=1)
def model_root() -> Path:
    """The folder holding aircraft/<name>/<name>.xml and planet.xml for JSBSim.

    One folder per model content (named by its hash) in the temp folder, shared by every process
    and written once, atomically: processes that are killed leave nothing behind to pile up.
    """
    files = {Path("aircraft") / AIRCRAFT_NAME / f"{AIRCRAFT_NAME}.xml": aircraft_xml(),
             Path("planet.xml"): planet_xml()}
    digest = hashlib.sha256("\0".join(f"{k}\0{v}" for k, v in sorted((str(k), v) for k, v in files.items()))
                            .encode()).hexdigest()[:16]
    root = Path(tempfile.gettempdir()) / f"ardrone-jsbsim-{digest}"
    if root.is_dir():
        return root
    staging = Path(tempfile.mkdtemp(prefix="ardrone-jsbsim-staging-"))
    for rel, text in files.items():
        (staging / rel).parent.mkdir(parents=True, exist_ok=True)
        (staging / rel).write_text(text)
    for sub in ("engine", "systems"):
        (staging / sub).mkdir()
    try:
        os.rename(staging, root)  # atomic; another process may have won the race
    except OSError:
        shutil.rmtree(staging, ignore_errors=True)
    return root
