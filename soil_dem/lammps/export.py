"""A deck folder for a packing: data file, model, type table, materials and one test script.

    folder = export_packing("deck", mats, positions_m=x, radii_m=r, material="soil",
                            walls=[Plane("steel")], settings=SimulationSpec(), steps=10000)
    # cd deck && mpirun -np 2 lmp -in in.packing   ->  final.dump

:func:`write_model` writes what every test script of the folder shares (``packing.data``,
``model.lmp``, ``types.json``, ``materials.toml``); :func:`write_script` writes a script and
``export.json`` (what was exported, with the coefficients of every type pair); a virtual
test (:mod:`soil_dem.experiments.lammps_decks`) composes its script from :mod:`.deck` pieces.
Input is checked first, errors naming the key: the particles, every (material, partner)
interaction, the walls, the time step against the Rayleigh limit soil_dem applies.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import materials_toml
from ..io_utils import atomic_write_json, atomic_write_text
from ..materials import MaterialSet, rayleigh_time_step
from ..settings import SimulationSpec
from . import deck
from .atom_types import TypeTable
from .coefficients import ExportOptions
from .data_file import write_data_file

TYPES_FILE = "types.json"
MATERIALS_FILE = "materials.toml"
EXPORT_FILE = "export.json"


@dataclass(frozen=True)
class DeckFolder:
    """An exported deck: its folder, its model and the files written."""

    folder: Path
    model: deck.DeckModel
    files: tuple = ()
    warnings: tuple = ()

    def with_files(self, *names: str) -> "DeckFolder":
        return dataclasses.replace(self, files=self.files + tuple(names))


def write_model(folder: str | Path, materials: MaterialSet, *, positions_m, radii_m, material,
                settings: SimulationSpec, box_min_m, box_max_m, title: str, walls=(),
                velocities_m_s=None, angular_velocities_rad_s=None,
                options: ExportOptions | None = None) -> DeckFolder:
    """packing.data, model.lmp, types.json and materials.toml in ``folder``."""
    x = np.asarray(positions_m, float)
    if x.ndim != 2 or x.shape[1] != 3 or len(x) == 0:
        raise ValueError(f"positions_m must have shape (N, 3) with N >= 1, got {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError("positions_m contains non-finite values")
    r = np.asarray(radii_m, float).reshape(-1)
    if r.shape != (len(x),):
        raise ValueError(f"radii_m has {r.size} entries for {len(x)} particles")
    if not np.all(np.isfinite(r) & (r > 0)):
        bad = int(np.flatnonzero(~(np.isfinite(r) & (r > 0)))[0])
        raise ValueError(f"radii_m[{bad}] = {r[bad]!r}: particle radii must be > 0")
    # the settings the deck stands for always come from ``settings``; ``options`` only picks
    # how the laws LAMMPS cannot express exactly are matched
    options = ExportOptions.of_settings(settings, **({} if options is None else {
        "reference_speed_m_s": options.reference_speed_m_s, "damping": options.damping}))
    types = TypeTable.from_particles(material, r)
    _check_materials(materials, types, walls)
    deck.check_walls(walls, float(r.max()))
    _check_time_step(materials, types, settings)
    model = deck.DeckModel(types=types, materials=materials, options=options,
                           time_step_s=settings.time_step_s, skin_m=settings.skin_fraction * float(r.min()))
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    type_ids = types.type_ids(material, r)
    densities = [materials.materials[types.get(int(t)).material].density_kg_m3 for t in type_ids]
    write_data_file(folder / deck.DATA_FILE, title=title, types=types, type_ids=type_ids,
                    positions_m=x, radii_m=r, densities_kg_m3=densities, box_min_m=box_min_m,
                    box_max_m=box_max_m, velocities_m_s=velocities_m_s,
                    angular_velocities_rad_s=angular_velocities_rad_s)
    atomic_write_text(folder / deck.MODEL_FILE, "\n".join(deck.model_lines(model, title)) + "\n")
    types.write(folder / TYPES_FILE)
    atomic_write_text(folder / MATERIALS_FILE, materials_toml(
        materials, f"Materials and interactions of this deck ({title}); read them with\n"
                   "soil_dem.material_set(soil_dem.load_toml(path)), or pass the file as --config."))
    warnings = deck.model_warnings(model)
    return DeckFolder(folder, model, (deck.DATA_FILE, deck.MODEL_FILE, TYPES_FILE, MATERIALS_FILE), warnings)


def write_script(exported: DeckFolder, name: str, lines: list[str], description: dict) -> DeckFolder:
    """``in.<name>`` (``include model.lmp`` + ``lines``) and export.json."""
    script = f"in.{name}"
    head = deck.comment(f"{description.get('title', name)}\nRun in this folder: lmp -in {script}  or  "
                        f"mpirun -np 2 lmp -in {script}; writes {deck.FINAL_DUMP}.")
    text = "\n".join(head + ["", f"include         {deck.MODEL_FILE}", ""] + lines) + "\n"
    atomic_write_text(exported.folder / script, text)
    exported = exported.with_files(script, EXPORT_FILE)
    atomic_write_json(exported.folder / EXPORT_FILE, {
        **description, "script": script, "dump": deck.FINAL_DUMP, "files": list(exported.files),
        "options": dataclasses.asdict(exported.model.options), "warnings": list(exported.warnings),
        "pair_coefficients": [{"types": [i, j], **dataclasses.asdict(c)}
                              for i, j, c in deck.pair_coefficients(exported.model)]})
    return exported


def export_packing(folder: str | Path, materials: MaterialSet, *, positions_m, radii_m, material="soil",
                   walls=(), settings: SimulationSpec | None = None, steps: int = 0,
                   velocities_m_s=None, angular_velocities_rad_s=None, box_min_m=None, box_max_m=None,
                   options: ExportOptions | None = None, title: str = "soil_dem packing",
                   thermo_every: int = 1000) -> DeckFolder:
    """The deck of a packing at rest (or with the given velocities) among static walls, run
    for ``steps`` under the settings' gravity: ``in.packing`` -> final.dump."""
    settings = settings or SimulationSpec()
    if not (isinstance(steps, int) and steps >= 0):
        raise ValueError(f"steps = {steps!r} must be an integer >= 0")
    x = np.asarray(positions_m, float).reshape(-1, 3)
    r = np.asarray(radii_m, float).reshape(-1)
    if box_min_m is None or box_max_m is None:
        from ..grid import domain
        low, high = domain(x, list(walls), float(r.max()) if r.size else 0.0)
        box_min_m = low if box_min_m is None else box_min_m
        box_max_m = high if box_max_m is None else box_max_m
    exported = write_model(folder, materials, positions_m=x, radii_m=r, material=material, settings=settings,
                           box_min_m=box_min_m, box_max_m=box_max_m, title=title, walls=walls,
                           velocities_m_s=velocities_m_s, angular_velocities_rad_s=angular_velocities_rad_s,
                           options=options)
    lines, _ = walls_lines(exported, walls, float(r.max()))
    lines += deck.motion_lines(settings.gravity_m_s2) + deck.monitor_lines(thermo_every)
    lines += deck.run_lines(steps, "run") + deck.final_dump_lines()
    return write_script(exported, "packing", lines, {"test": "packing", "title": title, "steps": steps})


def export_simulation(folder: str | Path, sim, *, title: str, options: ExportOptions | None = None) -> DeckFolder:
    """The model of a soil_dem :class:`~soil_dem.simulation.Simulation`'s state: its active
    grains (positions, velocities, spins, materials), materials, settings and domain (the
    LAMMPS box); its walls are checked (enabled, where they were built) for the script's
    :func:`walls_lines`."""
    from ..walls import MESH, W_VEL
    rows = sim.wall_state()
    for k, wall in enumerate(sim.walls):
        if not sim.wall_enabled(k):
            raise ValueError(f"walls[{k}] ({wall.name or type(wall).__name__}) is switched off: export before "
                             "switching walls off, or leave them out")
        if wall.kind != MESH and not np.allclose(rows[k, :W_VEL], wall.geometry_row()):
            raise ValueError(f"walls[{k}] ({wall.name or type(wall).__name__}) has moved since it was built; "
                             "export the simulation before moving its walls")
    act = sim.active()
    names = list(sim.materials.materials)
    lo, hi = sim.domain_m
    return write_model(folder, sim.materials, positions_m=sim.positions()[act], radii_m=sim.radii()[act],
                       material=[names[k] for k in sim.material_ids()[act]], settings=sim.settings,
                       box_min_m=lo, box_max_m=hi, title=title, walls=sim.walls,
                       velocities_m_s=sim.velocities()[act], angular_velocities_rad_s=sim.angular_velocities()[act],
                       options=options)


def walls_lines(exported: DeckFolder, walls, largest_radius_m: float,
                moved: dict | None = None) -> tuple[list[str], list[list[str]]]:
    """(the fixes of every wall, each wall's fix ids); ``moved``: wall index -> the equal-style
    variable that lifts it."""
    lines, fix_ids = [], []
    for k, wall in enumerate(walls):
        fixes = deck.wall_lines(wall, k, exported.model, largest_radius_m, (moved or {}).get(k))
        lines += fixes.lines + [""]
        fix_ids.append(fixes.fix_ids)
    return lines, fix_ids


def _check_materials(materials: MaterialSet, types: TypeTable, walls) -> None:
    partners = {t.material for t in types.types} | {w.material for w in walls}
    for name in sorted(partners):
        if name not in materials.materials:
            raise ValueError(f"material {name!r} is not defined in [materials] (known: "
                             f"{', '.join(sorted(materials.materials))})")
    for a in types.materials:
        for b in sorted(partners):
            try:
                materials.interaction(a, b)
            except ValueError:
                raise ValueError(f"interactions.{a}-{b}: not defined; the deck needs every particle "
                                 "material's interaction with every particle and wall material") from None


def _check_time_step(materials: MaterialSet, types: TypeTable, settings: SimulationSpec) -> None:
    """The limit soil_dem's Simulation applies: max_rayleigh_fraction x Rayleigh of the
    smallest grain of each material, unless force_time_step."""
    limit = min(rayleigh_time_step(min(t.radius_m for t in types.types if t.material == name),
                                   materials.materials[name]) for name in types.materials)
    if settings.time_step_s > settings.max_rayleigh_fraction * limit and not settings.force_time_step:
        raise ValueError(f"simulation.time_step_s = {settings.time_step_s:g} s exceeds "
                         f"{settings.max_rayleigh_fraction:g} x the Rayleigh time step {limit:.4g} s "
                         "(simulation.force_time_step = true to write it anyway)")
