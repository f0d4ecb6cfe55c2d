"""Pieces of a LAMMPS input script, each a list of lines.

A deck folder holds ``model.lmp`` (units, the data file, the atom-type groups, the pair
model, neighbour list, time step: :func:`model_lines`) and one script per test that
``include``s it and adds walls (:func:`wall_lines`), gravity and the integrator
(:func:`motion_lines`), the observables (:func:`monitor_lines`), its phases (a fixed
:func:`run_lines`, a :func:`settle_lines` loop, a :func:`lift_lines` loop) and the final
dump (:func:`final_dump_lines`).  Every loop is plain LAMMPS input (``label`` / ``jump`` /
``if``), so the script runs unchanged on any number of MPI ranks.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..materials import MaterialSet
from .atom_types import TypeTable
from .coefficients import ContactCoefficients, ExportOptions, contact_coefficients
from .text import comment, number

MODEL_FILE = "model.lmp"
DATA_FILE = "packing.data"
FINAL_DUMP = "final.dump"
DUMP_COLUMNS = "id type x y z radius vx vy vz omegax omegay omegaz"
AXES = {(1, 0, 0): "x", (0, 1, 0): "y", (0, 0, 1): "z"}

CONVENTIONS = """\
Conventions, soil_dem (EDEM) -> LAMMPS pair_style granular:
- E = 2 G (1 + nu) per material; E* = 1/((1-nu_i^2)/E_i + (1-nu_j^2)/E_j), G* = 1/((2-nu_i)/G_i + (2-nu_j)/G_j). \
LAMMPS reads an explicit pair_coeff (and a wall) as one material on both sides, E* = E/(2(1-nu^2)): each line gives \
nu = (nu_i + nu_j)/2 and E = 2 (1 - nu^2) E*, and the Mindlin stiffness k_t = 8 G* explicitly.
- Normal: hertz/material (F = 4/3 E* sqrt(R*) d^1.5) at zero surface energy, else jkr with gamma = soil_dem's \
surface energy (same JKR law, pull-off 3 pi gamma R*). LAMMPS releases a JKR contact at the force minimum, \
d = -1.2277 (R* gamma^2/E*^2)^(1/3) (soil_dem: simulation.jkr_convention = "lammps"); soil_dem's default "edem" \
convention holds it to d_c = -2.5449 in the same unit.
- Normal damping: coeff_restitution (= EDEM's 2 sqrt(5/6) beta sqrt(S_n m*), S_n = 2 E* sqrt(R* d), exactly) where \
LAMMPS allows it; JKR pairs (LAMMPS refuses coeff_restitution with cohesion): viscoelastic, F = -eta_n0 m* a v_n, with \
eta_n0 such that a Hertz impact at the reference speed rebounds with the interaction's restitution (soil_dem's \
"lammps" convention: the same dashpot, matched at simulation.viscoelastic_reference_speed_m_s).
- Tangential: mindlin, F_t = -k_t a xi - x_gamma eta_n v_t, k_t = 8 G*, x_gamma = sqrt(4 G*/E*) (EDEM's dashpot with \
S_t = 8 G* sqrt(R* d)); a is the normal model's contact radius (JKR: the JKR a) and the dashpot explicit, as in \
soil_dem's "lammps" convention ("edem": sqrt(R* d), the dashpot implicit over the contact point's inertia). Coulomb \
limit: LAMMPS mu |F_n,total| (Hertz) and mu |F_ne + 2 F_pulloff| (JKR, Thornton) = soil_dem's "lammps" convention; \
soil_dem's "edem" convention uses the repulsive part 4 E* a^3 / (3 R*) (twice LAMMPS's at the JKR equilibrium).
- Rolling: sds, torque limit mu_r F_ncrit R* (F_ncrit as for the Coulomb limit). soil_dem's rolling_model = "sds" \
is the same model with the same k_roll, gamma_roll (simulation.rolling_stiffness_n_m, rolling_damping_n_s_m). \
For "epsd" the deck stands in with k_roll = 2.25 mu_r^2 S_n(a_ref), gamma_roll = 2 eta_r sqrt(I_r k_roll) / R*; \
soil_dem's default type A rolling (constant torque mu_r F R_i against the absolute spin) has no LAMMPS counterpart. \
No twisting model (soil_dem has none).
- Lever arms: LAMMPS's contact-point velocity uses the full radii, its torque r - d/2 between grains and r on a \
wall (soil_dem "lammps"; "edem": r - d/2 throughout).
- Walls: the same laws with the wall material's interaction, R* = r, m* = m (LAMMPS and soil_dem alike); one \
fix per wall and atom type. soil_dem's walls are two-sided thin shells; a LAMMPS region wall acts on its inside \
(cylinder) or outside (disk: a puck one largest grain thick) only."""

ROLLING_HISTORY = """\
Rolling history: LAMMPS 2025 (22 Jul 2025) negates every history value of a pair when the pair changes \
owner in the neighbour list, right for the tangential displacement, wrong for the rolling displacement of rolling \
sds (R* (w_i - w_j) x n is the same seen from either grain): the rolling torque of that contact flips sign at the \
rebuild (measured: the 300-grain column at 0.1 J/m^2 parts from soil_dem by 3e-3 rad/s at the first such rebuild, \
step 5,088). A pair changes owner when atoms are sorted (atom_modify sort, every 1000 steps by default), with \
newton on when an atom crosses a bin, and when atoms migrate between ranks or are lost. Hence newton off and no \
sorting: on one rank the contacts keep their owner (the same column then agrees with soil_dem to 1e-12 m/s for \
60,000 steps); on several ranks a pair can still change owner when an atom migrates. A LAMMPS whose rolling sds \
keeps its history on transfer (transfer factor +1) does not need these two lines."""


@dataclass(frozen=True)
class DeckModel:
    """What model.lmp needs: the particles' types and materials, and the engine settings."""

    types: TypeTable
    materials: MaterialSet
    options: ExportOptions
    time_step_s: float
    skin_m: float


def pair_coefficients(model: DeckModel) -> list[tuple[int, int, ContactCoefficients]]:
    """(I, J, coefficients) for every type pair I <= J."""
    out = []
    types = model.types.types
    for a in types:
        for b in types[a.type_id - 1:]:
            inter = model.materials.interaction(a.material, b.material)
            out.append((a.type_id, b.type_id, contact_coefficients(
                f"{a.label} - {b.label}", model.materials.materials[a.material], a.radius_m,
                model.materials.materials[b.material], b.radius_m, inter, model.options)))
    return out


def model_lines(model: DeckModel, title: str) -> list[str]:
    lines = comment(f"{title}\nWritten by soil_dem (soil_dem.lammps); LAMMPS 2025 (GRANULAR), units si. "
                    f"Include it from a test script run in this folder.") + [""]
    lines += comment(CONVENTIONS) + [""]
    o = model.options
    lines += comment(f"soil_dem settings: jkr_convention {o.jkr_convention!r}, rolling_model {o.rolling_model!r}"
                     + (f" (k_roll {o.rolling_stiffness_n_m:g} N/m, gamma_roll {o.rolling_damping_n_s_m:g} N s/m)"
                        if o.rolling_model == "sds" else f", rolling damping ratio eta_r {o.rolling_damping_ratio:g}")
                     + f"; reference impact speed {o.speed_m_s:g} m/s.") + [""]
    for warning in model_warnings(model):
        lines += comment(f"WARNING: {warning}")
    lines += [""]
    pairs = pair_coefficients(model)
    lines += ["units           si", "atom_style      sphere"]
    if any("rolling sds" in c.granular_args() for _, _, c in pairs):  # LAMMPS 2025 mistransfers its history
        lines += comment(ROLLING_HISTORY) + ["newton          off", "atom_modify     map array sort 0 0.0"]
    else:
        lines += ["atom_modify     map array"]
    lines += ["boundary        f f f", "comm_modify     vel yes", f"read_data       {DATA_FILE}", ""]
    lines += [f"group           {group_name(t.type_id)} type {t.type_id}  # {t.label}" for t in model.types.types]
    lines += ["", "pair_style      granular"]
    for i, j, c in pairs:
        lines += [c.comment(), f"pair_coeff      {i} {j} {c.granular_args()}"]
    lines += ["", f"neighbor        {number(model.skin_m)} bin", "neigh_modify    delay 0 every 1 check yes",
              f"timestep        {number(model.time_step_s)}"]
    return lines


def model_warnings(model: DeckModel) -> tuple[str, ...]:
    """Where the deck's LAMMPS model is not the one soil_dem runs with these settings."""
    cohesive = any(c.surface_energy_j_m2 > 0 for _, _, c in pair_coefficients(model))
    return model.options.warnings(cohesive)


def group_name(type_id: int) -> str:
    return f"type{type_id}"


# ------------------------------------------------------------------------------------ walls


@dataclass(frozen=True)
class WallFixes:
    lines: list
    fix_ids: list  # one per atom type: unfix them all to take the wall away


def wall_lines(wall, index: int, model: DeckModel, largest_radius_m: float,
               move_z_variable: str | None = None) -> WallFixes:
    """``fix wall/gran`` (planes along an axis) or ``fix wall/gran/region`` (other planes,
    disks, cylinders) for soil_dem wall ``wall`` (``index``-th), one fix per atom type;
    ``move_z_variable`` names an equal-style variable that lifts a region wall along z."""
    name = _wall_name(wall, index)
    geometry, region = _wall_geometry(wall, index, f"wall_{name}", largest_radius_m, move_z_variable)
    lines = comment(f"wall {name} ({type(wall).__name__}, {wall.material})")
    if region:
        lines.append(region)
    fix_ids = []
    for t in model.types.types:
        inter = model.materials.interaction(t.material, wall.material)
        c = contact_coefficients(f"{t.label} - wall {name}", model.materials.materials[t.material], t.radius_m,
                                 model.materials.materials[wall.material], None, inter, model.options)
        fix_id = f"wall_{name}_{t.type_id}"
        style = "wall/gran/region" if region else "wall/gran"
        lines += [c.comment(), f"fix             {fix_id} {group_name(t.type_id)} {style} granular "
                               f"{c.granular_args()} {geometry}"]
        fix_ids.append(fix_id)
    return WallFixes(lines, fix_ids)


def check_walls(walls, largest_radius_m: float) -> None:
    """Refuse, naming the wall, what :func:`wall_lines` cannot write (before any file is)."""
    for k, wall in enumerate(walls):
        _wall_geometry(wall, k, f"wall_{_wall_name(wall, k)}", largest_radius_m, None)


def _wall_name(wall, index: int) -> str:
    raw = wall.name or f"{type(wall).__name__.lower()}{index}"
    return "".join(ch if ch.isalnum() or ch == "_" else "_" for ch in raw)


def _wall_geometry(wall, index: int, name: str, largest_radius_m: float, move_z_variable):
    """(geometry arguments of the fix, the command of region ``name`` or None)."""
    from ..walls import Cylinder, Disk, Plane
    where = f"walls[{index}] ({type(wall).__name__} {wall.name or '-'})"
    moving = any(v != 0 for v in (*wall.velocity_m_s, *wall.angular_velocity_rad_s)) or wall.servo is not None
    if moving:
        raise ValueError(f"{where}: a moving or servo wall is not exported; give it at rest (a test "
                         "script moves its walls itself)")
    if isinstance(wall, Plane):
        if move_z_variable:
            raise ValueError(f"{where}: only a region wall (disk, cylinder) can be moved")
        normal = np.asarray(wall.normal, float) / np.linalg.norm(wall.normal)
        point = np.asarray(wall.point_m, float)
        axis = _axis_of(np.abs(normal))
        if axis is not None:
            k = "xyz".index(axis)
            bounds = f"{number(point[k])} NULL" if normal[k] > 0 else f"NULL {number(point[k])}"
            return f"{axis}plane {bounds}", None
        region = f"region          {name} plane {_numbers(point)} {_numbers(normal)} side in units box"
        return f"region {name}", region
    if not isinstance(wall, (Disk, Cylinder)):
        raise ValueError(f"{where}: no LAMMPS export for this wall; supported: Plane, Disk (no inner "
                         "radius) and Cylinder, with the disk's and cylinder's axis along x, y or z")
    axis_vec = np.asarray(wall.axis, float) / np.linalg.norm(wall.axis)
    axis = _axis_of(np.abs(axis_vec))
    if axis is None:
        raise ValueError(f"{where}: axis {list(wall.axis)} is not along x, y or z")
    k = "xyz".index(axis)
    sign = 1.0 if axis_vec[k] > 0 else -1.0
    origin = np.asarray(wall.origin_m, float)
    centre = " ".join(number(origin[c]) for c in range(3) if c != k)
    move = ""
    if move_z_variable:
        if axis != "z":
            raise ValueError(f"{where}: only a wall with a z axis can be lifted")
        move = f" move NULL NULL v_{move_z_variable}"
    if isinstance(wall, Disk):
        if wall.inner_radius_m > 0:
            raise ValueError(f"{where}: a ring (inner_radius_m > 0) is not exported")
        # a solid puck one largest grain thick under the surface (its side facing -axis)
        lo, hi = sorted((origin[k], origin[k] - sign * 2.0 * largest_radius_m))
        region = (f"region          {name} cylinder {axis} {centre} {number(wall.radius_m)} {number(lo)} "
                  f"{number(hi)} side out{move} units box")
    else:
        lo, hi = sorted((origin[k], origin[k] + sign * wall.height_m))
        region = (f"region          {name} cylinder {axis} {centre} {number(wall.radius_m)} {number(lo)} "
                  f"{number(hi)} side in open 1 open 2{move} units box")
    return f"region {name}", region


def _axis_of(abs_vector: np.ndarray) -> str | None:
    for unit, axis in AXES.items():
        if np.allclose(abs_vector, unit, atol=1e-12):
            return axis
    return None


def _numbers(vec) -> str:
    return " ".join(number(v) for v in vec)


# ------------------------------------------------------------------------------ the script


def motion_lines(gravity_m_s2) -> list[str]:
    """The integrator and gravity."""
    g = np.asarray(gravity_m_s2, float)
    magnitude = float(np.linalg.norm(g))
    lines = ["fix             integrate all nve/sphere"]
    if magnitude > 0:
        lines.append(f"fix             gravity all gravity {number(magnitude)} vector {_numbers(g / magnitude)}")
    return lines


def monitor_lines(thermo_every: int) -> list[str]:
    """RMS speed sqrt(2 KE / M) (rotation included, as soil_dem's settle criterion) and the
    highest grain top, printed every ``thermo_every`` steps and at the end of every run."""
    return ["compute         erot all erotate/sphere",
            "variable        rms_speed equal sqrt(2*(ke+c_erot)/mass(all))",
            "variable        top_z atom z+radius",
            "compute         top_z all reduce max v_top_z",
            "thermo_style    custom step time atoms ke c_erot v_rms_speed c_top_z cpu",
            "thermo_modify   lost ignore norm no flush yes",
            f"thermo          {int(thermo_every)}"]


def run_lines(steps: int, label: str) -> list[str]:
    return [f"run             {int(steps)}", f'print           "soil_dem: {label} ended at step $(step)"']


def settle_lines(label: str, *, time_step_s: float, max_time_s: float, check_interval_s: float,
                 settle_speed_m_s: float, settle_hold_s: float) -> list[str]:
    """Run until the RMS speed has stayed below ``settle_speed_m_s`` for ``settle_hold_s``
    (checked every ``check_interval_s``), at most ``max_time_s``: soil_dem's SettleMonitor."""
    check = steps_of(check_interval_s, time_step_s)
    checks = max(1, math.ceil(steps_of(max_time_s, time_step_s) / check))
    hold = steps_of(settle_hold_s, time_step_s)
    since, k = f"{label}_since", f"{label}_k"
    lines = comment(f"{label}: until the RMS speed stays below {settle_speed_m_s:g} m/s for {settle_hold_s:g} s "
                    f"(checked every {check} steps), at most {checks} checks")
    return lines + [
        f"variable        {since} equal -1",
        f"variable        {k} loop {checks}",
        f"label           {label}_loop",
        f"run             {check} post no",
        f'if              "${{rms_speed}} >= {number(settle_speed_m_s)}" then "variable {since} equal -1" '
        f'elif "${{{since}}} < 0" then "variable {since} equal $(step)"',
        f'if              "${{{since}}} >= 0 && $(step-v_{since}) >= {hold}" then "jump SELF {label}_done"',
        f"next            {k}",
        f"jump            SELF {label}_loop",
        f"label           {label}_done",
        f"variable        {k} delete",
        f'print           "soil_dem: {label} ended at step $(step), RMS speed ${{rms_speed}} m/s"']


def lift_lines(variable: str, *, speed_m_s: float, time_step_s: float, check_interval_s: float,
               clearance_m: float, height_m: float) -> list[str]:
    """Lift the region wall moved by ``variable`` at ``speed_m_s`` until its rim is
    ``clearance_m`` above the highest grain top or at ``height_m``."""
    check = steps_of(check_interval_s, time_step_s)
    checks = max(1, math.ceil(steps_of((height_m + clearance_m) / speed_m_s, time_step_s) / check))
    k = f"{variable}_k"
    lines = comment(f"lift at {speed_m_s:g} m/s until the rim is {clearance_m * 1e3:g} mm above the highest grain "
                    f"or {height_m * 1e3:g} mm up (checked every {check} steps)")
    return lines + [
        f"variable        {variable}_start equal $(step)",
        f'variable        {variable} equal "{number(speed_m_s)}*(step-v_{variable}_start)*dt"',
        f"variable        {k} loop {checks}",
        f"label           {variable}_loop",
        f"run             {check} post no",
        f'if              "$(v_{variable}) > $(c_top_z+{number(clearance_m)}) || $(v_{variable}) > '
        f'{number(height_m)}" then "jump SELF {variable}_done"',
        f"next            {k}",
        f"jump            SELF {variable}_loop",
        f"label           {variable}_done",
        f"variable        {k} delete",
        f'print           "soil_dem: lift ended at step $(step), rim $(v_{variable}) m, top $(c_top_z) m"']


def final_dump_lines(path: str = FINAL_DUMP) -> list[str]:
    return [f"write_dump      all custom {path} {DUMP_COLUMNS} modify sort id format float %.17g",
            f'print           "soil_dem: wrote {path} at step $(step)"']


def steps_of(duration_s: float, time_step_s: float) -> int:
    """Whole steps in ``duration_s`` (at least 1)."""
    return max(1, int(round(duration_s / time_step_s)))
