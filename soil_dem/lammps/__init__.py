"""soil_dem and LAMMPS (GRANULAR package): decks out, dumps back in.

A soil_dem packing (positions, radii, the material of each grain) with its materials and
their pair interactions becomes a LAMMPS data file and input deck (``pair_style granular``:
``hertz/material`` or ``jkr``, ``mindlin`` tangential, ``rolling sds``, the damping that gives
the interaction's restitution), with every conversion written into the deck as a comment; a
LAMMPS dump (``dump custom ... id type x y z radius``) comes back as a packing or a
:class:`~soil_dem.simulation.Simulation`.  The pieces, one job each:

* :mod:`.atom_types`: one LAMMPS atom type per (material, grain radius), so per-type-pair
  coefficients can carry R* and m*;
* :mod:`.restitution`: the viscoelastic dashpot that gives a restitution (JKR pairs, where
  LAMMPS refuses ``coeff_restitution``) and the reference contact of an impact;
* :mod:`.coefficients`: soil_dem's contact parameters -> ``pair_coeff`` / ``fix wall/gran``
  arguments, with the comments that explain them;
* :mod:`.data_file`, :mod:`.dump`: the files;
* :mod:`.deck`: the input-script pieces (model, walls, settle and lift loops, final dump);
* :mod:`.export`: a whole deck folder for a packing;
* :mod:`.runner`: ``lmp`` / ``mpirun -np N lmp`` on a deck folder.

The virtual tests (column collapse, lifting cylinder) are exported by
:mod:`soil_dem.experiments.lammps_decks`; ``soil-dem export lammps`` is the command.
"""
from .atom_types import AtomType, TypeTable
from .coefficients import ContactCoefficients, ExportOptions, contact_coefficients
from .dump import DumpFrame, packing_from_dump, read_dump, simulation_from_dump
from .export import DeckFolder, export_packing

__all__ = ["AtomType", "TypeTable", "ContactCoefficients", "ExportOptions", "contact_coefficients",
           "DumpFrame", "read_dump", "packing_from_dump", "simulation_from_dump", "DeckFolder",
           "export_packing"]
