"""soil_dem: discrete element simulation and calibration of agricultural soils."""
import os as _os

# the Taichi environment, set once for every process that imports soil_dem (before Taichi is)
_os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "False")
_os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")
from .config import apply_overrides, load_toml, material_set, preset
from .materials import Interaction, Material, MaterialSet
from .particles import BoxRegion, ConeFrustumRegion, CylinderRegion, SizeDistribution, fill_region
from .settings import BondSpec, SimulationSpec
from .walls import ConeFrustum, Cylinder, Disk, Plane, Servo, TriangleMesh, box

__all__ = [
    "Simulation", "SimulationBlowUp", "SimulationSpec", "BondSpec", "Material", "Interaction",
    "MaterialSet", "SizeDistribution", "BoxRegion", "CylinderRegion", "ConeFrustumRegion",
    "fill_region", "Plane", "Disk", "Cylinder", "ConeFrustum", "TriangleMesh", "Servo", "box",
    "preset", "material_set", "load_toml", "apply_overrides",
]


def __getattr__(name):  # the engine pulls in Taichi: import it only when asked for
    if name in ("Simulation", "SimulationBlowUp"):
        from . import simulation
        return getattr(simulation, name)
    raise AttributeError(name)
