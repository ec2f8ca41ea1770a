"""Materials: what a poke feels. Each maps to PyBullet's soft-contact stiffness (N/m) and damping.

A contact with stiffness k pushes back about k * penetration, so the force a probe reads while it
presses into the object rises with depth at a slope set by the material. The range runs from foam
(a 10 N press sinks about 8 mm) to wood (under half a millimetre).
"""

from dataclasses import dataclass


@dataclass(frozen=True)
class Material:
    name: str
    stiffness: float  # N/m, contact stiffness
    damping: float  # N s/m, contact damping
    friction: float  # lateral friction against the jaws and the table


# ordered from soft to hard; tests and documentation rely on this order
MATERIALS: tuple[Material, ...] = (
    Material("foam", 1_200.0, 30.0, 1.0),
    Material("rubber", 4_000.0, 60.0, 1.2),
    Material("cardboard", 10_000.0, 100.0, 0.8),
    Material("plastic", 25_000.0, 150.0, 0.7),
    Material("wood", 60_000.0, 250.0, 0.8),
)

BY_NAME = {m.name: m for m in MATERIALS}
