"""FMI unit definitions (docs/method.md section 7): unit name -> SI base-unit exponents, for
<UnitDefinitions>.

Standalone (no imports): fmu/build.py packs this file into the CyberShip II FMU, whose model
imports it. The unit of each of usvx's signals is usvx.model.vessel.UNITS.
"""

BASE_UNITS = {
    "m": {"m": 1},
    "rad": {"rad": 1},
    "s": {"s": 1},
    "m/s": {"m": 1, "s": -1},
    "rad/s": {"rad": 1, "s": -1},
    "kg": {"kg": 1},
    "kg.m": {"kg": 1, "m": 1},
    "kg.m2": {"kg": 1, "m": 2},
    "N": {"kg": 1, "m": 1, "s": -2},
    "N.m": {"kg": 1, "m": 2, "s": -2},
    "kg/s": {"kg": 1, "s": -1},
    "kg.m/s": {"kg": 1, "m": 1, "s": -1},
    "kg.m2/s": {"kg": 1, "m": 2, "s": -1},
    "1/s": {"s": -1},
    "1/s2": {"s": -2},
}
