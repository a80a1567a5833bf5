"""The arm's measurable signals: their names and SI units.

What an arm can report is fixed by its kinematics, not by the mesh: the hub
shaft angle, the chord angle ``φ`` (the rigid rotation of the moving frame),
the tip's inertial position ``w(L)`` and its deflection from the chord, and
the bending moment at the root; a plant adds each one's rate and the tip's
acceleration.  The names live here, apart from the FE assembly, so that the
command line can offer and check them without importing scipy.
"""

from __future__ import annotations

from types import MappingProxyType

__all__ = ["OUTPUTS", "OUTPUT_UNITS", "PLANT_OUTPUTS", "PLANT_UNITS"]

#: Physical outputs of the FE model, as rows of ``C`` acting on ``q``.
OUTPUTS = ("hub_angle", "chord_angle", "tip_position", "tip_deflection", "root_moment")
OUTPUT_UNITS = MappingProxyType(
    {
        "hub_angle": "rad",
        "chord_angle": "rad",
        "tip_position": "m",
        "tip_deflection": "m",
        "root_moment": "N m",
    }
)

#: Outputs a plant can have: the FE outputs, their rates, and an accelerometer at the tip.
PLANT_OUTPUTS = (*OUTPUTS, *(f"{n}_rate" for n in OUTPUTS), "tip_acceleration")
PLANT_UNITS = MappingProxyType(
    {**OUTPUT_UNITS, **{f"{n}_rate": f"{u}/s" for n, u in OUTPUT_UNITS.items()}, "tip_acceleration": "m/s^2"}
)
