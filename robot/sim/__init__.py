"""The simulated tabletop robot (PyBullet, DIRECT mode, CPU renderer): grasps,
pushes, pokes and views.

Conventions (the records' meaning depends on them):
- robot frame: origin at the workspace centre on the table top, x and y on the table, z up, metres;
- grasp theta_deg: the direction the jaws close along, counterclockwise from robot +x, in [0, 180);
  top-down images have +u along +x and +v along -y, so theta reads counterclockwise on screen from
  +u; the grasp point is the centre of the grasp image;
- poke series: [depth below first contact in mm, probe force in N], depth increasing;
- push: fingertips' path from (x_start, y_start) to (x_final, y_final) at z_height above the table.
See curiosity.robot.sim.objects for the catalogue and the fixed train/eval split.
"""

import ctypes
import os
import sys


def _import_pybullet_quietly() -> None:
    """PyBullet's C code writes its build time to stderr when it is first imported, in every
    process that imports it (the robot's and each of its simulation workers'): said here to
    /dev/null, before any module of this package imports it."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved, null = os.dup(2), os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 2)
        import pybullet  # noqa: F401

        ctypes.CDLL(None).fflush(None)  # what C buffered goes to /dev/null too
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(null)


_import_pybullet_quietly()

from curiosity.robot.sim.collector import Collector, SimConfig, Task, collect  # noqa: E402

__all__ = ["Collector", "SimConfig", "Task", "collect"]
