"""Taichi kernels of the engine: one time step as a fixed sequence of phases.

Step order (velocity Verlet):
  1. move walls (servo walls set their speed from the force of the previous step);
  2. half kick + drift of the particles; leaving the domain marks a particle lost;
  3. rebuild the cell grid and the neighbour lists if anything moved more than skin/2;
  4. forces: gravity, particle pairs (half list, i < j), triangles, analytic walls, bonds;
  5. half kick.
Every phase is one ``ti.func``; the drivers (:mod:`soil_dem.drivers`) launch them.
``run_serial`` executes many steps inside one kernel launch on one thread, adding every
contact to both particles in particle order (scatter): the deterministic reference.  The
parallel driver's kernels (``walls_step``, ``drift``, ``relist``, ``gather_step``,
``health``, below) run every phase as parallel loops in which no iteration writes another
particle's rows (gather, see the note there); on the CPU ``run_lanes`` runs the phases of
many steps in one launch, one thread per lane of particles (see the note there).  The per-particle contact code is shared:
:func:`particle_forces` takes the mode as a compile-time switch; both evaluate the contact law
as :func:`soil_dem.contact.law.contact_law_fast` (the law of ``contact_law`` rearranged: fewer
square roots and divisions, tests compare the two).

State lives in ndarrays so that the kernels compile once per process (and are cached on
disk), whatever the number of particles or walls; :mod:`soil_dem.state` lists them with
their slot layouts (a kernel's parameters are named after the arrays it takes).  Contact
history (tangential spring, rolling spring) is stored per particle keyed by the partner's id,
independent of the neighbour list, so it survives neighbour rebuilds untouched.
"""

import taichi as ti

from .contact.bond import BROKEN_NORMAL, BROKEN_SHEAR, INTACT, bond_stresses, bond_update
from .contact.convention import LAMMPS, lammps_contact_kinematics
from .contact.law import P_CONVENTION, contact_law_fast, released
from .contact.rolling import spin_after_drop, spin_after_rolling_resistance
from .state import (
    ACTIVE,
    FIXED,
    GF_BOND_KN,
    GF_BOND_KT,
    GF_BOND_SIGMA,
    GF_BOND_TAU,
    GF_CELL,
    GF_DOMAIN_HI,
    GF_DOMAIN_LO,
    GF_DT,
    GF_GRAVITY,
    GF_MAX_SPEED,
    GF_REACH,
    GF_ROLL_DAMPING,
    GF_SKIN,
    GF_TIME,
    GI_BAD_PARTICLE,
    GI_BLOCK,
    GI_BROKEN_NORMAL,
    GI_BROKEN_SHEAR,
    GI_CHECK_EVERY,
    GI_CONTACT_CAP,
    GI_CONTACT_OVERFLOWS,
    GI_GRID_DIMS,
    GI_HALT,
    GI_LONGEST_NEIGHBOURS,
    GI_LONGEST_REVERSE,
    GI_LOST,
    GI_NEED_REBUILD,
    GI_NEIGHBOUR_CAP,
    GI_NEIGHBOUR_OVERFLOWS,
    GI_PARTICLES,
    GI_REBUILDS,
    GI_ROLL_MODEL,
    GI_STEP,
    GI_TRIANGLES,
    GI_WALL_ROWS,
    GI_WALLS,
    HALT_NONE,
    HALT_NONFINITE,
    HALT_OVERFLOW,
    HALT_SPEED,
    INERTIA,
    LOST,
    MASS,
    MAT,
    RADIUS,
    STATE,
)
from .walls import (
    MESH,
    MODE_DISABLED,
    MODE_SERVO,
    W_AXIS,
    W_CENTRE,
    W_DISP,
    W_OMEGA,
    W_ORIGIN,
    W_RHO0,
    W_SERVO_AXIS,
    W_SERVO_GAIN,
    W_SERVO_TARGET,
    W_SERVO_VMAX,
    W_VEL,
    WT_KIND,
    WT_MAT,
    WT_MODE,
    analytic_closest,
    rotate,
    triangle_closest,
    wall_velocity_at,
)

TRI_LOCAL = 16  # per-particle buffer for the edge/vertex de-duplication of mesh contacts
# slots of the parallel driver's per-particle constants ``inverse_props``: reciprocals, so that
# its contact and integration code divides as little as possible: 1/r, 1/m, 1/m + r^2/I (the
# contact point's), 1/(I + m r^2) (rolling about a contact), 1/I
INV_R, INV_M, INV_MT, INV_J, INV_I = 0, 1, 2, 3, 4
INV_WIDTH = 5


# ------------------------------------------------------------------ small helpers


@ti.func
def present(state):
    """Takes part in contacts (moving or fixed)."""
    return state == ACTIVE or state == FIXED


@ti.func
def cell_coord(globals_f: ti.template(), globals_i: ti.template(), pos):
    c = ti.Vector([0, 0, 0])
    for k in ti.static(range(3)):
        c[k] = ti.math.clamp(int(ti.floor((pos[k] - globals_f[GF_DOMAIN_LO + k]) / globals_f[GF_CELL])), 0,
                             globals_i[GI_GRID_DIMS + k] - 1)
    return c


@ti.func
def cell_index(globals_i: ti.template(), c):
    return (c[2] * globals_i[GI_GRID_DIMS + 1] + c[1]) * globals_i[GI_GRID_DIMS] + c[0]


@ti.func
def tri_code(globals_i: ti.template(), t):
    """History / neighbour code of triangle t (particles are >= 0, walls < 0)."""
    return -1 - globals_i[GI_WALL_ROWS] - t


@ti.func
def find_slot_near(contact_partners: ti.template(), i, code, guess):
    """:func:`find_slot` trying slot ``guess`` first (the slot after the previous contact's:
    contacts are met in about the order their slots were filled)."""
    slot = -1
    if guess < contact_partners[i, 0] and contact_partners[i, 1 + guess] == code:
        slot = guess
    else:
        slot = find_slot(contact_partners, i, code)
    return slot


@ti.func
def find_slot(contact_partners: ti.template(), i, code):
    slot = -1
    for k in range(contact_partners[i, 0]):
        if contact_partners[i, 1 + k] == code:
            slot = k
            break
    return slot


# ------------------------------------------------------------------ phases


@ti.func
def move_walls(wall_params: ti.template(), wall_tags: ti.template(), wall_loads: ti.template(),
               triangle_corners: ti.template(), triangle_ids: ti.template(), globals_f: ti.template(),
               globals_i: ti.template()):
    dt = globals_f[GF_DT]
    for w in range(globals_i[GI_WALLS]):
        if wall_tags[w, WT_MODE] == MODE_SERVO:
            axis = ti.Vector([wall_params[w, W_SERVO_AXIS], wall_params[w, W_SERVO_AXIS + 1],
                              wall_params[w, W_SERVO_AXIS + 2]])
            pushed = ti.Vector([wall_loads[w, 0], wall_loads[w, 1], wall_loads[w, 2]]).dot(axis)
            speed = ti.math.clamp(wall_params[w, W_SERVO_GAIN] * (pushed - wall_params[w, W_SERVO_TARGET]),
                                  -wall_params[w, W_SERVO_VMAX], wall_params[w, W_SERVO_VMAX])
            for k in ti.static(range(3)):
                wall_params[w, W_VEL + k] = speed * axis[k]
        vel = ti.Vector([wall_params[w, W_VEL], wall_params[w, W_VEL + 1], wall_params[w, W_VEL + 2]])
        omega = ti.Vector([wall_params[w, W_OMEGA], wall_params[w, W_OMEGA + 1], wall_params[w, W_OMEGA + 2]])
        centre = ti.Vector([wall_params[w, W_CENTRE], wall_params[w, W_CENTRE + 1], wall_params[w, W_CENTRE + 2]])
        origin = ti.Vector([wall_params[w, W_ORIGIN], wall_params[w, W_ORIGIN + 1], wall_params[w, W_ORIGIN + 2]])
        axis = ti.Vector([wall_params[w, W_AXIS], wall_params[w, W_AXIS + 1], wall_params[w, W_AXIS + 2]])
        origin = centre + vel * dt + rotate(origin - centre, omega, dt)
        axis = rotate(axis, omega, dt)
        centre = centre + vel * dt
        for k in ti.static(range(3)):
            wall_params[w, W_ORIGIN + k] = origin[k]
            wall_params[w, W_AXIS + k] = axis[k]
            wall_params[w, W_CENTRE + k] = centre[k]
        if wall_tags[w, WT_KIND] == MESH:
            # upper bound of how far any vertex moved (W_RHO0 holds the mesh extent)
            wall_params[w, W_DISP] = wall_params[w, W_DISP] + (vel.norm() + omega.norm() * wall_params[w, W_RHO0]) * dt
    for t in range(globals_i[GI_TRIANGLES]):
        w = triangle_ids[t, 0]
        vel = ti.Vector([wall_params[w, W_VEL], wall_params[w, W_VEL + 1], wall_params[w, W_VEL + 2]])
        omega = ti.Vector([wall_params[w, W_OMEGA], wall_params[w, W_OMEGA + 1], wall_params[w, W_OMEGA + 2]])
        centre = ti.Vector([wall_params[w, W_CENTRE], wall_params[w, W_CENTRE + 1], wall_params[w, W_CENTRE + 2]])
        if vel.norm() + omega.norm() > 0.0:
            # the centre has already moved by vel*dt above
            for k in ti.static(range(3)):
                triangle_corners[t, k] = centre + rotate(triangle_corners[t, k] + vel * dt - centre, omega, dt)


@ti.func
def kick_drift_one(i, x: ti.template(), v: ti.template(), w: ti.template(), f: ti.template(),
                   torque: ti.template(), roll_resistance: ti.template(), pos_at_build: ti.template(),
                   particle_props: ti.template(), particle_tags: ti.template(), globals_f: ti.template(),
                   globals_i: ti.template()):
    """Half kick and drift of particle i; flags a rebuild, marks a particle that left lost."""
    if particle_tags[i, STATE] == ACTIVE:
        dt = globals_f[GF_DT]
        v[i] += 0.5 * dt * f[i] / particle_props[i, MASS]
        w[i] = spin_after_rolling_resistance(w[i] + 0.5 * dt * torque[i] / particle_props[i, INERTIA],
                                             roll_resistance[i], particle_props[i, INERTIA], 0.5 * dt)
    drift_one(i, x, v, pos_at_build, particle_tags, globals_f, globals_i)


@ti.func
def drift_one(i, x: ti.template(), v: ti.template(), pos_at_build: ti.template(), particle_tags: ti.template(),
              globals_f: ti.template(), globals_i: ti.template()):
    """Drift of particle i (after its kick; a clamp at its prescribed velocity): flags a
    rebuild, marks an active particle that left the domain lost (a blow-up if it was shot out)."""
    dt = globals_f[GF_DT]
    half_skin_sq = (0.5 * globals_f[GF_SKIN]) ** 2
    if particle_tags[i, STATE] == FIXED:  # a clamp or grip: prescribed velocity, forces ignored
        x[i] = x[i] + dt * v[i]
        if (x[i] - pos_at_build[i]).norm_sqr() > half_skin_sq:
            globals_i[GI_NEED_REBUILD] = 1
    elif particle_tags[i, STATE] == ACTIVE:
        x[i] = x[i] + dt * v[i]
        outside = False
        for k in ti.static(range(3)):
            if x[i][k] < globals_f[GF_DOMAIN_LO + k] or x[i][k] > globals_f[GF_DOMAIN_HI + k]:
                outside = True
        if outside:
            particle_tags[i, STATE] = LOST
            globals_i[GI_LOST] += 1
            globals_i[GI_NEED_REBUILD] = 1
            if v[i].norm_sqr() > globals_f[GF_MAX_SPEED] * globals_f[GF_MAX_SPEED]:  # shot out: a blow-up, not a loss
                globals_i[GI_HALT] = HALT_SPEED
                ti.atomic_min(globals_i[GI_BAD_PARTICLE], i)
        elif (x[i] - pos_at_build[i]).norm_sqr() > half_skin_sq:
            globals_i[GI_NEED_REBUILD] = 1


@ti.func
def kick_drift(x: ti.template(), v: ti.template(), w: ti.template(), f: ti.template(), torque: ti.template(),
               roll_resistance: ti.template(), pos_at_build: ti.template(), particle_props: ti.template(),
               particle_tags: ti.template(), globals_f: ti.template(), globals_i: ti.template()):
    for i in range(globals_i[GI_PARTICLES]):
        kick_drift_one(i, x, v, w, f, torque, roll_resistance, pos_at_build, particle_props, particle_tags,
                       globals_f, globals_i)


@ti.func
def kick_one(i, v: ti.template(), w: ti.template(), f: ti.template(), torque: ti.template(),
             roll_resistance: ti.template(), particle_props: ti.template(), particle_tags: ti.template(),
             globals_f: ti.template()):
    dt = globals_f[GF_DT]
    if particle_tags[i, STATE] == ACTIVE:
        v[i] += 0.5 * dt * f[i] / particle_props[i, MASS]
        w[i] = spin_after_rolling_resistance(w[i] + 0.5 * dt * torque[i] / particle_props[i, INERTIA],
                                             roll_resistance[i], particle_props[i, INERTIA], 0.5 * dt)


@ti.func
def kick(v: ti.template(), w: ti.template(), f: ti.template(), torque: ti.template(),
         roll_resistance: ti.template(), particle_props: ti.template(), particle_tags: ti.template(),
         globals_f: ti.template(), globals_i: ti.template()):
    for i in range(globals_i[GI_PARTICLES]):
        kick_one(i, v, w, f, torque, roll_resistance, particle_props, particle_tags, globals_f)


@ti.func
def kick_fast(i, v: ti.template(), w: ti.template(), f: ti.template(), torque: ti.template(),
              roll_resistance: ti.template(), inverse_props: ti.template(), particle_tags: ti.template(),
              globals_f: ti.template()):
    """:func:`kick_one` with the parallel driver's reciprocals (equal to rounding)."""
    half = 0.5 * globals_f[GF_DT]
    if particle_tags[i, STATE] == ACTIVE:
        v[i] = v[i] + (half * inverse_props[i, INV_M]) * f[i]
        inv_i = half * inverse_props[i, INV_I]
        w[i] = spin_after_drop(w[i] + inv_i * torque[i], roll_resistance[i] * inv_i)


@ti.func
def kick_drift_fast(i, x: ti.template(), v: ti.template(), w: ti.template(), f: ti.template(),
                    torque: ti.template(), roll_resistance: ti.template(), pos_at_build: ti.template(),
                    inverse_props: ti.template(), particle_tags: ti.template(), globals_f: ti.template(),
                    globals_i: ti.template()):
    """:func:`kick_drift_one` with the parallel driver's reciprocals (equal to rounding)."""
    kick_fast(i, v, w, f, torque, roll_resistance, inverse_props, particle_tags, globals_f)  # active particles only
    drift_one(i, x, v, pos_at_build, particle_tags, globals_f, globals_i)


@ti.func
def start_build(x: ti.template(), pos_at_build: ti.template(), wall_params: ti.template(), globals_i: ti.template()):
    """Record the positions the neighbour lists are built from."""
    for i in range(globals_i[GI_PARTICLES]):
        pos_at_build[i] = x[i]
    for w in range(globals_i[GI_WALLS]):
        wall_params[w, W_DISP] = 0.0


@ti.func
def build_grid(pos_at_build: ti.template(), particle_tags: ti.template(), cell_end: ti.template(),
               cell_start: ti.template(), cell_particles: ti.template(), globals_f: ti.template(),
               globals_i: ti.template()):
    """Counting sort of the particles into cells (ascending ids inside a cell)."""
    for c in range(globals_i[GI_GRID_DIMS] * globals_i[GI_GRID_DIMS + 1] * globals_i[GI_GRID_DIMS + 2]):
        cell_end[c] = 0
    for i in range(globals_i[GI_PARTICLES]):
        if present(particle_tags[i, STATE]):
            cell_end[cell_index(globals_i, cell_coord(globals_f, globals_i, pos_at_build[i]))] += 1
    running = 0
    ti.loop_config(serialize=True)
    for c in range(globals_i[GI_GRID_DIMS] * globals_i[GI_GRID_DIMS + 1] * globals_i[GI_GRID_DIMS + 2]):
        cell_start[c] = running
        running += cell_end[c]
        cell_end[c] = cell_start[c]  # from here on: the fill pointer, then the cell's end
    ti.loop_config(serialize=True)  # ascending ids inside each cell: deterministic lists
    for i in range(globals_i[GI_PARTICLES]):
        if present(particle_tags[i, STATE]):
            c = cell_index(globals_i, cell_coord(globals_f, globals_i, pos_at_build[i]))
            cell_particles[cell_end[c]] = i
            cell_end[c] += 1


@ti.func
def build_neighbours(pos_at_build: ti.template(), particle_props: ti.template(), particle_tags: ti.template(),
                     neighbours: ti.template(), cell_end: ti.template(), cell_start: ti.template(),
                     cell_particles: ti.template(), triangle_corners: ti.template(), globals_f: ti.template(),
                     globals_i: ti.template()):
    reach = globals_f[GF_SKIN] + globals_f[GF_REACH]
    cap = globals_i[GI_NEIGHBOUR_CAP]
    for i in range(globals_i[GI_PARTICLES]):
        count = 0
        if present(particle_tags[i, STATE]):
            ri = particle_props[i, RADIUS]
            ci = cell_coord(globals_f, globals_i, pos_at_build[i])
            for dz, dy, dx in ti.ndrange((-1, 2), (-1, 2), (-1, 2)):
                c = ci + ti.Vector([dx, dy, dz])
                inside = True
                for k in ti.static(range(3)):
                    if c[k] < 0 or c[k] >= globals_i[GI_GRID_DIMS + k]:
                        inside = False
                if inside:
                    cid = cell_index(globals_i, c)
                    for s in range(cell_start[cid], cell_end[cid]):
                        j = cell_particles[s]
                        if j > i:
                            cut = ri + particle_props[j, RADIUS] + reach
                            if (pos_at_build[i] - pos_at_build[j]).norm_sqr() < cut * cut:
                                if count < cap:
                                    neighbours[i, 1 + count] = j
                                    count += 1
                                else:
                                    globals_i[GI_NEIGHBOUR_OVERFLOWS] += 1
            for t in range(globals_i[GI_TRIANGLES]):
                q, feature = triangle_closest(triangle_corners[t, 0], triangle_corners[t, 1],
                                              triangle_corners[t, 2], pos_at_build[i])
                if (pos_at_build[i] - q).norm() < ri + reach:
                    if count < cap:
                        neighbours[i, 1 + count] = tri_code(globals_i, t)
                        count += 1
                    else:
                        globals_i[GI_NEIGHBOUR_OVERFLOWS] += 1
        neighbours[i, 0] = count


@ti.func
def apply_contact(i, j, wall, code, d, n, point, v_partner, omega_j, r_j, m_j, inertia_j, mat_j, x: ti.template(),
                  v: ti.template(), w: ti.template(), f: ti.template(), torque: ti.template(),
                  roll_resistance: ti.template(), particle_props: ti.template(), particle_tags: ti.template(),
                  contact_partners: ti.template(), contact_touched: ti.template(), contact_history: ti.template(),
                  pair_params: ti.template(), wall_params: ti.template(), wall_loads: ti.template(),
                  globals_f: ti.template(), globals_i: ti.template(), lammps_law: ti.template()):
    """Resolve one contact of particle i with particle j (j >= 0) or wall ``wall`` and add
    its force, torque and rolling resistance to i, j and the wall (the serial driver).

    ``n`` points from the partner to i; ``point`` is the contact point; ``v_partner`` the
    partner's material velocity at the contact point (walls) or its centre velocity
    (particles, j >= 0).  For a wall pass m_j = 0 (infinite mass).
    """
    mat_i = particle_tags[i, MAT]
    r_i, m_i = particle_props[i, RADIUS], particle_props[i, MASS]
    r_eff, inv_r_eff = r_i, 1.0 / r_i
    if j >= 0:
        r_eff = r_i * r_j / (r_i + r_j)
        inv_r_eff = (r_i + r_j) / (r_i * r_j)
    slot = find_slot(contact_partners, i, code)
    if slot >= 0:
        if released(pair_params, mat_i, mat_j, d, inv_r_eff):
            slot = -1  # released; the untouched slot is dropped at the end of i's loop
    elif d >= 0.0:
        if contact_partners[i, 0] < globals_i[GI_CONTACT_CAP]:
            slot = contact_partners[i, 0]
            contact_partners[i, 0] += 1
            contact_partners[i, 1 + slot] = code
            contact_history[slot, i, 0] = ti.Vector([0.0, 0.0, 0.0])
            contact_history[slot, i, 1] = ti.Vector([0.0, 0.0, 0.0])
            contact_history[slot, i, 2] = ti.Vector([0.0, 0.0, 0.0])
        else:
            globals_i[GI_CONTACT_OVERFLOWS] += 1
    if slot >= 0:
        contact_touched[i, slot] = 1
        # m*, and the reciprocals of the rolling inertia about the contact and of the contact
        # point's tangential mass (contact.law.contact_law_fast)
        m_eff = m_i
        inv_inertia_roll = 1.0 / (particle_props[i, INERTIA] + m_i * r_i * r_i)
        inv_m_t = 1.0 / m_i + r_i * r_i / particle_props[i, INERTIA]
        if j >= 0:
            m_eff = m_i * m_j / (m_i + m_j)
            inv_inertia_roll += 1.0 / (inertia_j + m_j * r_j * r_j)
            inv_m_t += 1.0 / m_j + r_j * r_j / inertia_j
        arm_i = -(r_i - 0.5 * d) * n
        v_rel = v[i] + w[i].cross(arm_i) - v_partner
        if j >= 0:
            arm_j = (r_j - 0.5 * d) * n
            v_rel -= omega_j.cross(arm_j)
        if ti.static(lammps_law):
            if pair_params[mat_i, mat_j, P_CONVENTION] == LAMMPS:
                arm_i, v_rel = lammps_contact_kinematics(v[i], w[i], v_partner, omega_j, r_i, r_j, d, n, j < 0)
        force, torque_i, rolling_force, spring_t, spring_r = contact_law_fast(
            pair_params, mat_i, mat_j, d, n, v_rel, r_eff, inv_r_eff, m_eff, contact_history[slot, i, 0],
            contact_history[slot, i, 1], w[i], omega_j, inv_inertia_roll, inv_m_t, globals_i[GI_ROLL_MODEL],
            globals_f[GF_ROLL_DAMPING], globals_f[GF_DT], lammps_law)
        contact_history[slot, i, 0] = spring_t
        contact_history[slot, i, 1] = spring_r
        contact_history[slot, i, 2] = force  # kept for reporting contact forces
        f[i] += force
        torque[i] += arm_i.cross(force) + torque_i
        roll_resistance[i] += rolling_force * r_i
        if j >= 0:
            arm_j = (r_j - 0.5 * d) * n
            f[j] -= force
            torque[j] += arm_j.cross(-force) - torque_i
            roll_resistance[j] += rolling_force * r_j
        if wall >= 0:
            centre = ti.Vector([wall_params[wall, W_CENTRE], wall_params[wall, W_CENTRE + 1],
                                wall_params[wall, W_CENTRE + 2]])
            moment = (point - centre).cross(-force) - torque_i
            for k in ti.static(range(3)):
                wall_loads[wall, k] -= force[k]
                wall_loads[wall, 3 + k] += moment[k]


OwnValues = ti.types.struct(x=ti.types.vector(3, float), v=ti.types.vector(3, float),
                            w=ti.types.vector(3, float), r=float, inv_r=float, inv_m=float,
                            inv_mt=float, inv_j=float, mat=ti.i32, kc=ti.i32, roll_model=ti.i32,
                            roll_damp=float, dt=float, reach=float)
"""What the parallel driver's contacts of one particle read of it and of the globals: read
into registers once per particle, not once per contact (every store into an ndarray makes
the compiled code load the other arrays' elements again, since it cannot rule out aliasing)."""


@ti.func
def own_values(gather: ti.template(), i, x: ti.template(), v: ti.template(), w: ti.template(),
               particle_props: ti.template(), particle_tags: ti.template(), inverse_props: ti.template(),
               globals_f: ti.template(), globals_i: ti.template()):
    """:data:`OwnValues` of particle i (the reciprocals only in gather mode, where ``inverse_props`` is
    the parallel driver's array)."""
    own = OwnValues(x=x[i], v=v[i], w=w[i], r=particle_props[i, RADIUS], inv_r=0.0, inv_m=0.0, inv_mt=0.0,
                    inv_j=0.0, mat=particle_tags[i, MAT], kc=globals_i[GI_CONTACT_CAP],
                    roll_model=globals_i[GI_ROLL_MODEL], roll_damp=globals_f[GF_ROLL_DAMPING], dt=globals_f[GF_DT],
                    reach=globals_f[GF_REACH])
    if ti.static(gather):
        own.inv_r = inverse_props[i, INV_R]
        own.inv_m = inverse_props[i, INV_M]
        own.inv_mt = inverse_props[i, INV_MT]
        own.inv_j = inverse_props[i, INV_J]
    return own


@ti.func
def gather_contact(i, own, j, wall, code, d, n, point, v_partner, omega_j, r_j, inv_r_j, inv_m_j,
                   inv_mt_j, inv_j_j, mat_j, contact_partners: ti.template(), contact_touched: ti.template(),
                   contact_history: ti.template(), pair_params: ti.template(), wall_params: ti.template(),
                   wall_loads: ti.template(), wrow, guess, globals_i: ti.template(), lammps_law: ti.template()):
    """:func:`apply_contact` for the parallel driver: the same contact, with the partner's
    reciprocal constants (all 0 for a wall: infinite mass and radius of curvature), returning
    i's share (force, torque, rolling resistance), j's torque and rolling resistance (its force
    is minus i's) for the caller to leave in j's inbox, and the slot.  ``own`` holds what the
    contact needs of particle i and of the globals (:func:`own_values`, read once per
    particle).  The wall's share goes to row ``wrow + wall`` of ``wall_loads`` (the rows of i's
    block); nothing else outside i's rows is written."""
    f_i = ti.Vector([0.0, 0.0, 0.0])
    tq_i = ti.Vector([0.0, 0.0, 0.0])
    tq_j = ti.Vector([0.0, 0.0, 0.0])
    roll_i = 0.0
    roll_j = 0.0
    mat_i = own.mat
    r_i = own.r
    inv_r_eff = own.inv_r + inv_r_j
    slot = find_slot_near(contact_partners, i, code, guess)
    fresh = False
    if slot >= 0:
        if released(pair_params, mat_i, mat_j, d, inv_r_eff):
            slot = -1
    elif d >= 0.0:
        if contact_partners[i, 0] < own.kc:
            slot = contact_partners[i, 0]
            contact_partners[i, 0] = slot + 1
            contact_partners[i, 1 + slot] = code
            fresh = True
        else:
            globals_i[GI_CONTACT_OVERFLOWS] += 1
    if slot >= 0:
        zero = ti.Vector([0.0, 0.0, 0.0])
        spring_t, spring_r = zero, zero
        if not fresh:
            spring_t, spring_r = contact_history[slot, i, 0], contact_history[slot, i, 1]
        arm_i = -(r_i - 0.5 * d) * n
        v_rel = own.v + own.w.cross(arm_i) - v_partner
        arm_j = (r_j - 0.5 * d) * n
        if j >= 0:
            v_rel -= omega_j.cross(arm_j)
        if ti.static(lammps_law):
            if pair_params[mat_i, mat_j, P_CONVENTION] == LAMMPS:
                arm_i, v_rel = lammps_contact_kinematics(own.v, own.w, v_partner, omega_j, r_i, r_j, d, n, j < 0)
        force, torque_i, rolling_force, spring_t, spring_r = contact_law_fast(
            pair_params, mat_i, mat_j, d, n, v_rel, 1.0 / inv_r_eff, inv_r_eff, 1.0 / (own.inv_m + inv_m_j),
            spring_t, spring_r, own.w, omega_j, own.inv_j + inv_j_j, own.inv_mt + inv_mt_j,
            own.roll_model, own.roll_damp, own.dt, lammps_law)
        contact_touched[i, slot] = 1
        contact_history[slot, i, 0] = spring_t
        contact_history[slot, i, 1] = spring_r
        contact_history[slot, i, 2] = force
        f_i = force
        tq_i = arm_i.cross(force) + torque_i
        roll_i = rolling_force * r_i
        if j >= 0:
            tq_j = arm_j.cross(-force) - torque_i
            roll_j = rolling_force * r_j
        if wall >= 0:
            centre = ti.Vector([wall_params[wall, W_CENTRE], wall_params[wall, W_CENTRE + 1],
                                wall_params[wall, W_CENTRE + 2]])
            moment = (point - centre).cross(-force) - torque_i
            for k in ti.static(range(3)):
                wall_loads[wrow + wall, k] = wall_loads[wrow + wall, k] - force[k]
                wall_loads[wrow + wall, 3 + k] = wall_loads[wrow + wall, 3 + k] + moment[k]
    return f_i, tq_i, roll_i, tq_j, roll_j, slot


@ti.func
def bonds(gather: ti.template(), i, x: ti.template(), v: ti.template(), w: ti.template(),
          f: ti.template(), torque: ti.template(), bond_partners: ti.template(), bond_state: ti.template(),
          bond_loads: ti.template(), bond_radius: ti.template(), globals_f: ti.template(), globals_i: ti.template()):
    """Parallel bonds of particle i (each stored once, by its lower-id particle).  Scatter:
    applied to both particles; gather: i's share returned (j takes its own, see
    :func:`gather_partners`)."""
    f_i = ti.Vector([0.0, 0.0, 0.0])
    tq_i = ti.Vector([0.0, 0.0, 0.0])
    dt = globals_f[GF_DT]
    for k in range(bond_partners[i, 0]):
        if bond_state[i, k] == INTACT:
            j = bond_partners[i, 1 + k]
            diff = x[i] - x[j]
            dist = diff.norm()
            n = diff / dist
            arm_i = -0.5 * dist * n
            arm_j = 0.5 * dist * n
            v_rel = v[i] + w[i].cross(arm_i) - v[j] - w[j].cross(arm_j)
            f_n, f_t, m_tw, m_bd = bond_update(bond_loads[i, k, 0], bond_loads[i, k, 1], bond_loads[i, k, 2],
                                               bond_loads[i, k, 3], n, v_rel, w[i] - w[j], bond_radius[i, k],
                                               globals_f[GF_BOND_KN], globals_f[GF_BOND_KT], dt)
            sigma, tau = bond_stresses(f_n, f_t, m_tw, m_bd, n, bond_radius[i, k])
            if sigma > globals_f[GF_BOND_SIGMA]:
                bond_state[i, k] = BROKEN_NORMAL
                globals_i[GI_BROKEN_NORMAL] += 1
            elif tau > globals_f[GF_BOND_TAU]:
                bond_state[i, k] = BROKEN_SHEAR
                globals_i[GI_BROKEN_SHEAR] += 1
            else:
                bond_loads[i, k, 0] = f_n
                bond_loads[i, k, 1] = f_t
                bond_loads[i, k, 2] = m_tw
                bond_loads[i, k, 3] = m_bd
                force = f_n + f_t
                if ti.static(gather):
                    f_i += force
                    tq_i += arm_i.cross(force) + m_tw + m_bd
                else:
                    f[i] += force
                    f[j] -= force
                    torque[i] += arm_i.cross(force) + m_tw + m_bd
                    torque[j] += arm_j.cross(-force) - m_tw - m_bd
    return f_i, tq_i


@ti.func
def particle_forces(gather: ti.template(), i, x: ti.template(), v: ti.template(), w: ti.template(),
                    f: ti.template(), torque: ti.template(), roll_resistance: ti.template(),
                    bond_partners: ti.template(), bond_state: ti.template(), bond_loads: ti.template(),
                    bond_radius: ti.template(), particle_props: ti.template(), particle_tags: ti.template(),
                    neighbours: ti.template(), contact_partners: ti.template(), contact_touched: ti.template(),
                    contact_history: ti.template(), inbox: ti.template(), inbox_set: ti.template(), reverse_place: ti.template(),
                    inverse_props: ti.template(), pair_params: ti.template(), wall_params: ti.template(),
                    wall_tags: ti.template(), wall_loads: ti.template(), wrow, triangle_corners: ti.template(),
                    triangle_ids: ti.template(), globals_f: ti.template(), globals_i: ti.template(),
                    lammps_law: ti.template()):
    """Every contact and bond of particle i as seen from i: its neighbour list (particles
    j > i, mesh triangles), the analytic walls and its bonds.  Returns i's own share in
    gather mode (zeros in scatter mode, where everything is added in place)."""
    f_i = ti.Vector([0.0, 0.0, 0.0])
    tq_i = ti.Vector([0.0, 0.0, 0.0])
    roll_i = 0.0
    if present(particle_tags[i, STATE]):
        for k in range(contact_partners[i, 0]):
            contact_touched[i, k] = 0
        own = own_values(gather, i, x, v, w, particle_props, particle_tags, inverse_props, globals_f, globals_i)
        r_i = own.r
        guess = 0
        for k in range(neighbours[i, 0]):
            e = neighbours[i, 1 + k]
            if e >= 0:
                j = e
                share_f = ti.Vector([0.0, 0.0, 0.0])  # j's share of the contact (gather)
                share_t = ti.Vector([0.0, 0.0, 0.0])
                share_r = 0.0
                touching = False  # a contact this step: j's share goes to its inbox (gather)
                if present(particle_tags[j, STATE]):
                    diff = own.x - x[j]
                    dist2 = diff.norm_sqr()
                    r_sum = r_i + particle_props[j, RADIUS]
                    dist = 0.0
                    d = -own.reach
                    # a neighbour beyond the reach costs no square root: this test (1e-6 wider)
                    # passes every pair the exact one below passes
                    cut = (r_sum + own.reach) * (1.0 + 1e-6)
                    if dist2 < cut * cut:
                        dist = ti.sqrt(dist2)
                        d = r_sum - dist
                    if d > -own.reach and dist > 0.0:
                        n = diff / dist
                        if ti.static(gather):
                            n = diff * (1.0 / dist)  # one division, not three (equal to rounding)
                        point = own.x - (r_i - 0.5 * d) * n
                        if ti.static(gather):
                            df, dtq, dr, tq_j, roll_j, slot = gather_contact(
                                i, own, j, -1, j, d, n, point, v[j], w[j], particle_props[j, RADIUS],
                                inverse_props[j, INV_R], inverse_props[j, INV_M], inverse_props[j, INV_MT],
                                inverse_props[j, INV_J], particle_tags[j, MAT], contact_partners, contact_touched,
                                contact_history, pair_params, wall_params, wall_loads, wrow, guess, globals_i,
                                lammps_law)
                            if slot >= 0:
                                guess = slot + 1
                                touching = reverse_place[i, k] >= 0
                            f_i += df
                            tq_i += dtq
                            roll_i += dr
                            share_f, share_t, share_r = -df, tq_j, roll_j
                        else:
                            apply_contact(i, j, -1, j, d, n, point, v[j], w[j], particle_props[j, RADIUS],
                                          particle_props[j, MASS], particle_props[j, INERTIA],
                                          particle_tags[j, MAT], x, v, w, f, torque, roll_resistance,
                                          particle_props, particle_tags, contact_partners, contact_touched,
                                          contact_history, pair_params, wall_params, wall_loads, globals_f,
                                          globals_i, lammps_law)
                if ti.static(gather):
                    if touching:
                        m = reverse_place[i, k]  # i's place in j's reverse list: a slot no one else writes
                        for c in ti.static(range(3)):
                            inbox[j, m, c] = share_f[c]
                            inbox[j, m, 3 + c] = share_t[c]
                        inbox[j, m, 6] = share_r
                        inbox_set[j, m] = 1
        # mesh triangles (listed after the particles, so the contacts are taken in list order)
        if globals_i[GI_TRIANGLES] > 0:
            # mesh triangles touched on their face: an edge or vertex contact that belongs
            # to one of them (or repeats an edge/vertex already taken) is the same contact
            faces = ti.Vector([-1] * TRI_LOCAL)
            n_faces = 0
            for k in range(neighbours[i, 0]):
                e = neighbours[i, 1 + k]
                if e < 0:
                    t = -1 - globals_i[GI_WALL_ROWS] - e
                    q, feature = triangle_closest(triangle_corners[t, 0], triangle_corners[t, 1],
                                                  triangle_corners[t, 2], x[i])
                    if feature == 0 and (x[i] - q).norm() < r_i and n_faces < TRI_LOCAL:
                        faces[n_faces] = t
                        n_faces += 1
            taken = ti.Vector([-1] * TRI_LOCAL)  # edges (a * 2^16 + b style pairs) / vertices
            taken_b = ti.Vector([-1] * TRI_LOCAL)
            n_taken = 0
            for k in range(neighbours[i, 0]):
                e = neighbours[i, 1 + k]
                if e < 0:
                    t = -1 - globals_i[GI_WALL_ROWS] - e
                    q, feature = triangle_closest(triangle_corners[t, 0], triangle_corners[t, 1],
                                                  triangle_corners[t, 2], x[i])
                    diff = x[i] - q
                    dist = diff.norm()
                    if dist < r_i and dist > 0.0 and wall_tags[triangle_ids[t, 0], WT_MODE] != MODE_DISABLED:
                        keep = True
                        va, vb = -1, -1
                        if feature >= 1 and feature <= 3:
                            va = triangle_ids[t, feature]
                            vb = triangle_ids[t, 1 + feature % 3]
                            if va > vb:
                                va, vb = vb, va
                        elif feature >= 4:
                            va = triangle_ids[t, feature - 3]
                        if feature > 0:
                            for s in range(n_faces):
                                tf = faces[s]
                                has_a = False
                                has_b = vb < 0
                                for c in ti.static(range(1, 4)):
                                    if triangle_ids[tf, c] == va:
                                        has_a = True
                                    if triangle_ids[tf, c] == vb:
                                        has_b = True
                                if has_a and has_b:
                                    keep = False
                            for s in range(n_taken):
                                if vb >= 0 and taken[s] == va and taken_b[s] == vb:
                                    keep = False  # the same edge again
                                if vb < 0 and (taken[s] == va or taken_b[s] == va):
                                    keep = False  # a vertex of an edge (or the vertex) taken
                            if keep and n_taken < TRI_LOCAL:
                                taken[n_taken] = va
                                taken_b[n_taken] = vb
                                n_taken += 1
                        if keep:
                            wall = triangle_ids[t, 0]
                            d = r_i - dist
                            n = diff / dist
                            v_wall = wall_velocity_at(wall_params, wall, q)
                            omega_wall = ti.Vector([wall_params[wall, W_OMEGA], wall_params[wall, W_OMEGA + 1],
                                                    wall_params[wall, W_OMEGA + 2]])
                            if ti.static(gather):
                                df, dtq, dr, tq_w, roll_w, slot = gather_contact(
                                    i, own, -1, wall, tri_code(globals_i, t), d, n, q, v_wall, omega_wall, 0.0,
                                    0.0, 0.0, 0.0, 0.0, wall_tags[wall, WT_MAT], contact_partners, contact_touched,
                                    contact_history, pair_params, wall_params, wall_loads, wrow, 0, globals_i,
                                    lammps_law)
                                f_i += df
                                tq_i += dtq
                                roll_i += dr
                            else:
                                apply_contact(i, -1, wall, tri_code(globals_i, t), d, n, q, v_wall, omega_wall,
                                              0.0, 0.0, 0.0, wall_tags[wall, WT_MAT], x, v, w, f, torque,
                                              roll_resistance, particle_props, particle_tags, contact_partners,
                                              contact_touched, contact_history, pair_params, wall_params,
                                              wall_loads, globals_f, globals_i, lammps_law)
        for wall in range(globals_i[GI_WALLS]):
            kind = wall_tags[wall, WT_KIND]
            if kind != MESH and wall_tags[wall, WT_MODE] != MODE_DISABLED:
                dist, n, q = analytic_closest(wall_params, wall_tags, wall, own.x)
                d = r_i - dist
                if d > -own.reach and d < 2.0 * r_i:
                    v_wall = wall_velocity_at(wall_params, wall, q)
                    omega_wall = ti.Vector([wall_params[wall, W_OMEGA], wall_params[wall, W_OMEGA + 1],
                                            wall_params[wall, W_OMEGA + 2]])
                    if ti.static(gather):
                        df, dtq, dr, tq_w, roll_w, slot = gather_contact(
                            i, own, -1, wall, -1 - wall, d, n, q, v_wall, omega_wall, 0.0, 0.0, 0.0, 0.0, 0.0,
                            wall_tags[wall, WT_MAT], contact_partners, contact_touched, contact_history,
                            pair_params, wall_params, wall_loads, wrow, 0, globals_i, lammps_law)
                        f_i += df
                        tq_i += dtq
                        roll_i += dr
                    else:
                        apply_contact(i, -1, wall, -1 - wall, d, n, q, v_wall, omega_wall, 0.0, 0.0, 0.0,
                                      wall_tags[wall, WT_MAT], x, v, w, f, torque, roll_resistance, particle_props,
                                      particle_tags, contact_partners, contact_touched, contact_history,
                                      pair_params, wall_params, wall_loads, globals_f, globals_i, lammps_law)
        # drop the contacts that were not touched this step (separated or released)
        kept = 0
        for k in range(contact_partners[i, 0]):
            if contact_touched[i, k] == 1:
                if kept != k:
                    contact_partners[i, 1 + kept] = contact_partners[i, 1 + k]
                    contact_history[kept, i, 0] = contact_history[k, i, 0]
                    contact_history[kept, i, 1] = contact_history[k, i, 1]
                    contact_history[kept, i, 2] = contact_history[k, i, 2]
                kept += 1
        contact_partners[i, 0] = kept
        df, dtq = bonds(gather, i, x, v, w, f, torque, bond_partners, bond_state, bond_loads, bond_radius,
                        globals_f, globals_i)
        if ti.static(gather):
            f_i += df
            tq_i += dtq
    return f_i, tq_i, roll_i


@ti.func
def forces(x: ti.template(), v: ti.template(), w: ti.template(), f: ti.template(), torque: ti.template(),
           roll_resistance: ti.template(), bond_partners: ti.template(), bond_state: ti.template(),
           bond_loads: ti.template(), bond_radius: ti.template(), particle_props: ti.template(),
           particle_tags: ti.template(), neighbours: ti.template(), contact_partners: ti.template(),
           contact_touched: ti.template(), contact_history: ti.template(), pair_params: ti.template(),
           wall_params: ti.template(), wall_tags: ti.template(), wall_loads: ti.template(),
           triangle_corners: ti.template(), triangle_ids: ti.template(), globals_f: ti.template(),
           globals_i: ti.template(), lammps_law: ti.template()):
    """All forces, scattered (the serial driver: every sum in particle order)."""
    gravity = ti.Vector([globals_f[GF_GRAVITY], globals_f[GF_GRAVITY + 1], globals_f[GF_GRAVITY + 2]])
    zero = ti.Vector([0.0, 0.0, 0.0])
    for i in range(globals_i[GI_PARTICLES]):
        f[i] = particle_props[i, MASS] * gravity
        torque[i] = zero
        roll_resistance[i] = 0.0
    for wall in range(globals_i[GI_WALLS]):
        for k in ti.static(range(6)):
            wall_loads[wall, k] = 0.0
    for i in range(globals_i[GI_PARTICLES]):
        particle_forces(False, i, x, v, w, f, torque, roll_resistance, bond_partners, bond_state, bond_loads,
                        bond_radius, particle_props, particle_tags, neighbours, contact_partners, contact_touched,
                        contact_history, contact_history, neighbours, neighbours, particle_props, pair_params, wall_params,
                        wall_tags, wall_loads, 0, triangle_corners, triangle_ids, globals_f, globals_i, lammps_law)


@ti.func
def check_health(x: ti.template(), v: ti.template(), particle_tags: ti.template(), globals_f: ti.template(),
                 globals_i: ti.template()):
    """Stop on non-finite state or a runaway speed, recording the first offending particle."""
    vmax_sq = globals_f[GF_MAX_SPEED] * globals_f[GF_MAX_SPEED]
    for i in range(globals_i[GI_PARTICLES]):
        if particle_tags[i, STATE] == ACTIVE:
            bad = False
            for k in ti.static(range(3)):
                if ti.math.isnan(x[i][k]) or ti.math.isinf(x[i][k]) or ti.math.isnan(v[i][k]) or ti.math.isinf(v[i][k]):
                    bad = True
            if bad:
                globals_i[GI_HALT] = HALT_NONFINITE
                ti.atomic_min(globals_i[GI_BAD_PARTICLE], i)
            elif v[i].norm_sqr() > vmax_sq:
                if globals_i[GI_HALT] == HALT_NONE or globals_i[GI_HALT] == HALT_SPEED:
                    globals_i[GI_HALT] = HALT_SPEED
                    ti.atomic_min(globals_i[GI_BAD_PARTICLE], i)
    if globals_i[GI_NEIGHBOUR_OVERFLOWS] + globals_i[GI_CONTACT_OVERFLOWS] > 0:
        globals_i[GI_HALT] = HALT_OVERFLOW


# ------------------------------------------------------------------ kernels

ND = ti.types.ndarray


@ti.func
def _rebuild(x: ti.template(), pos_at_build: ti.template(), particle_props: ti.template(),
             particle_tags: ti.template(), neighbours: ti.template(), cell_end: ti.template(),
             cell_start: ti.template(), cell_particles: ti.template(), wall_params: ti.template(),
             triangle_corners: ti.template(), globals_f: ti.template(), globals_i: ti.template()):
    start_build(x, pos_at_build, wall_params, globals_i)
    build_grid(pos_at_build, particle_tags, cell_end, cell_start, cell_particles, globals_f, globals_i)
    build_neighbours(pos_at_build, particle_props, particle_tags, neighbours, cell_end, cell_start, cell_particles,
                     triangle_corners, globals_f, globals_i)
    globals_i[GI_NEED_REBUILD] = 0
    globals_i[GI_REBUILDS] += 1


@ti.kernel
def run_serial(x: ND(ndim=1), v: ND(ndim=1), w: ND(ndim=1), f: ND(ndim=1), torque: ND(ndim=1),
               roll_resistance: ND(ndim=1), bond_partners: ND(ndim=2), bond_state: ND(ndim=2),
               bond_loads: ND(ndim=3), bond_radius: ND(ndim=2), pos_at_build: ND(ndim=1),
               particle_props: ND(ndim=2), particle_tags: ND(ndim=2), neighbours: ND(ndim=2),
               contact_partners: ND(ndim=2), contact_touched: ND(ndim=2), contact_history: ND(ndim=3),
               cell_end: ND(ndim=1), cell_start: ND(ndim=1), cell_particles: ND(ndim=1), pair_params: ND(ndim=3),
               wall_params: ND(ndim=2), wall_tags: ND(ndim=2), wall_loads: ND(ndim=2),
               triangle_corners: ND(ndim=2), triangle_ids: ND(ndim=2), globals_f: ND(ndim=1),
               globals_i: ND(ndim=1), nsteps: ti.i32, lammps_law: ti.template()):
    """Advance up to ``nsteps`` steps on one thread; stops early when the health check halts.
    ``lammps_law`` (compile time): some pair has ``jkr_convention = "lammps"``
    (:mod:`soil_dem.contact.law`)."""
    ti.loop_config(serialize=True)
    for _ in range(nsteps):
        if globals_i[GI_HALT] == HALT_NONE:
            move_walls(wall_params, wall_tags, wall_loads, triangle_corners, triangle_ids, globals_f, globals_i)
            kick_drift(x, v, w, f, torque, roll_resistance, pos_at_build, particle_props, particle_tags, globals_f,
                       globals_i)
            for wall in range(globals_i[GI_WALLS]):
                if wall_params[wall, W_DISP] > 0.5 * globals_f[GF_SKIN]:
                    globals_i[GI_NEED_REBUILD] = 1
            if globals_i[GI_NEED_REBUILD] == 1:
                _rebuild(x, pos_at_build, particle_props, particle_tags, neighbours, cell_end, cell_start,
                         cell_particles, wall_params, triangle_corners, globals_f, globals_i)
            forces(x, v, w, f, torque, roll_resistance, bond_partners, bond_state, bond_loads, bond_radius,
                   particle_props, particle_tags, neighbours, contact_partners, contact_touched, contact_history,
                   pair_params, wall_params, wall_tags, wall_loads, triangle_corners, triangle_ids, globals_f,
                   globals_i, lammps_law)
            kick(v, w, f, torque, roll_resistance, particle_props, particle_tags, globals_f, globals_i)
            globals_f[GF_TIME] += globals_f[GF_DT]
            globals_i[GI_STEP] += 1
            if globals_i[GI_STEP] % globals_i[GI_CHECK_EVERY] == 0:
                check_health(x, v, particle_tags, globals_f, globals_i)


@ti.kernel
def rebuild(x: ND(ndim=1), pos_at_build: ND(ndim=1), particle_props: ND(ndim=2), particle_tags: ND(ndim=2),
            neighbours: ND(ndim=2), cell_end: ND(ndim=1), cell_start: ND(ndim=1), cell_particles: ND(ndim=1),
            wall_params: ND(ndim=2), triangle_corners: ND(ndim=2), globals_f: ND(ndim=1), globals_i: ND(ndim=1)):
    """Grid and neighbour lists from the current positions (the serial driver's start)."""
    _rebuild(x, pos_at_build, particle_props, particle_tags, neighbours, cell_end, cell_start, cell_particles,
             wall_params, triangle_corners, globals_f, globals_i)


@ti.kernel
def scatter_forces(x: ND(ndim=1), v: ND(ndim=1), w: ND(ndim=1), f: ND(ndim=1), torque: ND(ndim=1),
                   roll_resistance: ND(ndim=1), bond_partners: ND(ndim=2), bond_state: ND(ndim=2),
                   bond_loads: ND(ndim=3), bond_radius: ND(ndim=2), particle_props: ND(ndim=2),
                   particle_tags: ND(ndim=2), neighbours: ND(ndim=2), contact_partners: ND(ndim=2),
                   contact_touched: ND(ndim=2), contact_history: ND(ndim=3), pair_params: ND(ndim=3),
                   wall_params: ND(ndim=2), wall_tags: ND(ndim=2), wall_loads: ND(ndim=2),
                   triangle_corners: ND(ndim=2), triangle_ids: ND(ndim=2), globals_f: ND(ndim=1),
                   globals_i: ND(ndim=1), lammps_law: ti.template()):
    """Forces of the current state as the serial driver computes them (its start)."""
    ti.loop_config(serialize=True)
    for _ in range(1):
        forces(x, v, w, f, torque, roll_resistance, bond_partners, bond_state, bond_loads, bond_radius,
               particle_props, particle_tags, neighbours, contact_partners, contact_touched, contact_history,
               pair_params, wall_params, wall_tags, wall_loads, triangle_corners, triangle_ids, globals_f,
               globals_i, lammps_law)


# ------------------------------------------------------------------ the parallel driver
#
# Every loop is a parallel loop, and no loop writes where another iteration reads or writes
# (gather instead of scatter): the lower-id particle i of a pair resolves the contact and
# keeps its own share, j's share waits in j's inbox at i's place in j's reverse list (a place
# only i writes) and j adds its inbox up in its own loop; a wall's share goes to the rows of
# i's block of particles (``block_wall_loads``, see :func:`block_size`), summed in block order afterwards.
# Every sum therefore runs in a fixed order: the results
# do not depend on the number of threads, and differ from the serial driver's (which adds
# in particle order) only by rounding.

BLOCK_MAX = 128  # particles per block of the force loop (one set of wall rows each), at most


def block_size(particles: int) -> int:
    """Particles per block: at least 4,096 blocks up to 512k particles, because Taichi's CPU
    backend hands each thread at least 512 iterations of a loop (fewer blocks would leave
    threads idle); it depends on the particle count only, so the wall sums, added block by
    block, are the same on any number of threads."""
    return max(1, min(BLOCK_MAX, particles // 4096))


@ti.func
def build_grid_parallel(pos_at_build: ti.template(), particle_tags: ti.template(), cell_end: ti.template(),
                        cell_start: ti.template(), cell_particles: ti.template(), globals_f: ti.template(),
                        globals_i: ti.template()):
    """The counting sort of :func:`build_grid` with a parallel fill; each cell's ids are then
    sorted, so the result is the same (ascending ids inside a cell)."""
    cells = globals_i[GI_GRID_DIMS] * globals_i[GI_GRID_DIMS + 1] * globals_i[GI_GRID_DIMS + 2]
    for c in range(cells):
        cell_end[c] = 0
    for i in range(globals_i[GI_PARTICLES]):
        if present(particle_tags[i, STATE]):
            ti.atomic_add(cell_end[cell_index(globals_i, cell_coord(globals_f, globals_i, pos_at_build[i]))], 1)
    running = 0
    ti.loop_config(serialize=True)
    for c in range(cells):
        cell_start[c] = running
        running += cell_end[c]
        cell_end[c] = cell_start[c]
    for i in range(globals_i[GI_PARTICLES]):
        if present(particle_tags[i, STATE]):
            c = cell_index(globals_i, cell_coord(globals_f, globals_i, pos_at_build[i]))
            cell_particles[ti.atomic_add(cell_end[c], 1)] = i
    for c in range(cells):
        for s in range(cell_start[c] + 1, cell_end[c]):  # insertion sort: a few ids per cell
            value = cell_particles[s]
            t = s
            while t > cell_start[c] and cell_particles[t - 1] > value:
                cell_particles[t] = cell_particles[t - 1]
                t -= 1
            cell_particles[t] = value


@ti.func
def build_reverse(neighbours: ti.template(), reverse_neighbours: ti.template(), reverse_place: ti.template(),
                  globals_i: ti.template()):
    """reverse_neighbours[j] = [count, codes i * K + k of the list entries neighbours[i, 1 + k] == j, ascending]
    (K = the list capacity); reverse_place[i, k] = that entry's place in reverse_neighbours[j] (-1 when it has none):
    i leaves j's share of their contact in j's inbox at that place."""
    cap = reverse_neighbours.shape[1] - 1
    kn = neighbours.shape[1] - 1
    for j in range(globals_i[GI_PARTICLES]):
        reverse_neighbours[j, 0] = 0
    for i in range(globals_i[GI_PARTICLES]):
        ti.atomic_max(globals_i[GI_LONGEST_NEIGHBOURS], neighbours[i, 0])
        for k in range(neighbours[i, 0]):
            j = neighbours[i, 1 + k]
            reverse_place[i, k] = -1
            if j >= 0:
                slot = ti.atomic_add(reverse_neighbours[j, 0], 1)
                if slot < cap:
                    reverse_neighbours[j, 1 + slot] = i * kn + k
                else:
                    globals_i[GI_NEIGHBOUR_OVERFLOWS] += 1
    for j in range(globals_i[GI_PARTICLES]):
        count = ti.min(reverse_neighbours[j, 0], cap)
        reverse_neighbours[j, 0] = count
        ti.atomic_max(globals_i[GI_LONGEST_REVERSE], count)
        for s in range(2, count + 1):
            value = reverse_neighbours[j, s]
            t = s
            while t > 1 and reverse_neighbours[j, t - 1] > value:
                reverse_neighbours[j, t] = reverse_neighbours[j, t - 1]
                t -= 1
            reverse_neighbours[j, t] = value
        for m in range(count):
            code = reverse_neighbours[j, 1 + m]
            reverse_place[code // kn, code % kn] = m


@ti.func
def gather_partners(j, x: ti.template(), f: ti.template(), torque: ti.template(), roll_resistance: ti.template(),
                    bond_state: ti.template(), bond_loads: ti.template(), reverse_bonds: ti.template(),
                    particle_tags: ti.template(), inbox: ti.template(), inbox_set: ti.template()):
    """Add to particle j the shares its lower-id partners left for it: the contacts' in its
    inbox (one place per partner, in ascending order), the bonds' from the bond rows."""
    f_j, tq_j, roll_j = f[j], torque[j], roll_resistance[j]
    for m in range(inbox_set.shape[1]):  # the whole row, not the reverse list's count: one array less to read
        if inbox_set[j, m] != 0:
            f_j += ti.Vector([inbox[j, m, 0], inbox[j, m, 1], inbox[j, m, 2]])
            tq_j += ti.Vector([inbox[j, m, 3], inbox[j, m, 4], inbox[j, m, 5]])
            roll_j += inbox[j, m, 6]
            inbox_set[j, m] = 0
    bcap = bond_state.shape[1]
    if reverse_bonds.shape[1] > 1:  # one column: no bonds (and nothing of it to read)
        for m in range(reverse_bonds[j, 0]):
            code = reverse_bonds[j, 1 + m]
            i = code // bcap
            k = code % bcap
            if bond_state[i, k] == INTACT and present(particle_tags[i, STATE]):
                diff = x[i] - x[j]
                dist = diff.norm()
                arm_j = 0.5 * dist * (diff / dist)
                force = bond_loads[i, k, 0] + bond_loads[i, k, 1]
                f_j -= force
                tq_j += arm_j.cross(-force) - bond_loads[i, k, 2] - bond_loads[i, k, 3]
    f[j] = f_j
    torque[j] = tq_j
    roll_resistance[j] = roll_j


@ti.kernel
def walls_step(wall_params: ND(ndim=2), wall_tags: ND(ndim=2), wall_loads: ND(ndim=2),
               triangle_corners: ND(ndim=2), triangle_ids: ND(ndim=2), globals_f: ND(ndim=1),
               globals_i: ND(ndim=1)):
    """Parallel driver: move the walls, flag a rebuild when a mesh moved far enough."""
    move_walls_flagged(wall_params, wall_tags, wall_loads, triangle_corners, triangle_ids, globals_f, globals_i)


@ti.kernel
def drift(x: ND(ndim=1), v: ND(ndim=1), w: ND(ndim=1), f: ND(ndim=1), torque: ND(ndim=1),
          roll_resistance: ND(ndim=1), pos_at_build: ND(ndim=1), inverse_props: ND(ndim=2),
          particle_tags: ND(ndim=2), globals_f: ND(ndim=1), globals_i: ND(ndim=1)):
    """Parallel driver: half kick + drift."""
    for i in range(globals_i[GI_PARTICLES]):
        kick_drift_fast(i, x, v, w, f, torque, roll_resistance, pos_at_build, inverse_props, particle_tags,
                        globals_f, globals_i)


@ti.kernel
def relist(x: ND(ndim=1), pos_at_build: ND(ndim=1), particle_props: ND(ndim=2), particle_tags: ND(ndim=2),
           neighbours: ND(ndim=2), reverse_neighbours: ND(ndim=2), reverse_place: ND(ndim=2), cell_end: ND(ndim=1),
           cell_start: ND(ndim=1), cell_particles: ND(ndim=1), wall_params: ND(ndim=2),
           triangle_corners: ND(ndim=2), globals_f: ND(ndim=1), globals_i: ND(ndim=1)):
    """Parallel driver: grid, neighbour lists (the same as the serial driver's) and their
    reverse."""
    start_build(x, pos_at_build, wall_params, globals_i)
    build_grid_parallel(pos_at_build, particle_tags, cell_end, cell_start, cell_particles, globals_f, globals_i)
    build_neighbours(pos_at_build, particle_props, particle_tags, neighbours, cell_end, cell_start, cell_particles,
                     triangle_corners, globals_f, globals_i)
    globals_i[GI_LONGEST_REVERSE] = 0
    globals_i[GI_LONGEST_NEIGHBOURS] = 0
    build_reverse(neighbours, reverse_neighbours, reverse_place, globals_i)
    globals_i[GI_NEED_REBUILD] = 0
    globals_i[GI_REBUILDS] += 1


@ti.kernel
def reverse(neighbours: ND(ndim=2), reverse_neighbours: ND(ndim=2), reverse_place: ND(ndim=2), globals_i: ND(ndim=1)):
    """Parallel driver: the reverse lists of the current neighbour lists (on starting)."""
    globals_i[GI_LONGEST_REVERSE] = 0
    globals_i[GI_LONGEST_NEIGHBOURS] = 0
    build_reverse(neighbours, reverse_neighbours, reverse_place, globals_i)


@ti.func
def move_walls_flagged(wall_params: ti.template(), wall_tags: ti.template(), wall_loads: ti.template(),
                       triangle_corners: ti.template(), triangle_ids: ti.template(), globals_f: ti.template(),
                       globals_i: ti.template()):
    """Parallel driver: move the walls, flag a rebuild when a mesh moved far enough."""
    move_walls(wall_params, wall_tags, wall_loads, triangle_corners, triangle_ids, globals_f, globals_i)
    for wall in range(globals_i[GI_WALLS]):
        if wall_params[wall, W_DISP] > 0.5 * globals_f[GF_SKIN]:
            globals_i[GI_NEED_REBUILD] = 1


@ti.func
def block_forces(b, x: ti.template(), v: ti.template(), w: ti.template(), f: ti.template(),
                 torque: ti.template(), roll_resistance: ti.template(), bond_partners: ti.template(),
                 bond_state: ti.template(), bond_loads: ti.template(), bond_radius: ti.template(),
                 particle_props: ti.template(), particle_tags: ti.template(), neighbours: ti.template(),
                 reverse_place: ti.template(), contact_partners: ti.template(), contact_touched: ti.template(),
                 contact_history: ti.template(), inbox: ti.template(), inbox_set: ti.template(),
                 inverse_props: ti.template(),
                 pair_params: ti.template(), wall_params: ti.template(), wall_tags: ti.template(),
                 block_wall_loads: ti.template(), triangle_corners: ti.template(), triangle_ids: ti.template(),
                 globals_f: ti.template(), globals_i: ti.template(), lammps_law: ti.template()):
    """Parallel driver: the forces of block b of particles (each particle's own share, its
    partners' shares in their inboxes, the walls' in the block's wall rows)."""
    gravity = ti.Vector([globals_f[GF_GRAVITY], globals_f[GF_GRAVITY + 1], globals_f[GF_GRAVITY + 2]])
    n = globals_i[GI_PARTICLES]
    rows = globals_i[GI_WALL_ROWS]
    block = globals_i[GI_BLOCK]
    for r in range(globals_i[GI_WALLS]):
        for k in ti.static(range(6)):
            block_wall_loads[b * rows + r, k] = 0.0
    for i in range(b * block, ti.min(n, (b + 1) * block)):
        f_i, tq_i, roll_i = particle_forces(True, i, x, v, w, f, torque, roll_resistance, bond_partners,
                                            bond_state, bond_loads, bond_radius, particle_props, particle_tags,
                                            neighbours, contact_partners, contact_touched, contact_history,
                                            inbox, inbox_set, reverse_place, inverse_props, pair_params, wall_params,
                                            wall_tags, block_wall_loads, b * rows, triangle_corners,
                                            triangle_ids, globals_f, globals_i, lammps_law)
        f[i] = particle_props[i, MASS] * gravity + f_i
        torque[i] = tq_i
        roll_resistance[i] = roll_i


@ti.func
def kick_particle(j, mode, x: ti.template(), v: ti.template(), w: ti.template(), f: ti.template(),
                  torque: ti.template(), roll_resistance: ti.template(), pos_at_build: ti.template(),
                  particle_tags: ti.template(), inverse_props: ti.template(), globals_f: ti.template(),
                  globals_i: ti.template()):
    """Parallel driver, after particle j has its forces: by ``mode`` (see :func:`gather_step`)
    nothing, the second half kick, or that and the next step's half kick and drift."""
    if mode >= 1:
        kick_fast(j, v, w, f, torque, roll_resistance, inverse_props, particle_tags, globals_f)
    if mode == 2:
        kick_drift_fast(j, x, v, w, f, torque, roll_resistance, pos_at_build, inverse_props, particle_tags,
                        globals_f, globals_i)


@ti.func
def sum_wall_load(q, wall_loads: ti.template(), block_wall_loads: ti.template(), globals_i: ti.template()):
    """Parallel driver: component q % 6 of wall q // 6's load, added up block by block."""
    n = globals_i[GI_PARTICLES]
    rows = globals_i[GI_WALL_ROWS]
    block = globals_i[GI_BLOCK]
    total = 0.0
    for b in range((n + block - 1) // block):
        total += block_wall_loads[b * rows + q // 6, q % 6]
    wall_loads[q // 6, q % 6] = total


@ti.kernel
def gather_step(x: ND(ndim=1), v: ND(ndim=1), w: ND(ndim=1), f: ND(ndim=1), torque: ND(ndim=1),
                roll_resistance: ND(ndim=1), pos_at_build: ND(ndim=1), bond_partners: ND(ndim=2),
                bond_state: ND(ndim=2), bond_loads: ND(ndim=3), bond_radius: ND(ndim=2), reverse_bonds: ND(ndim=2),
                particle_props: ND(ndim=2), particle_tags: ND(ndim=2), neighbours: ND(ndim=2),
                reverse_place: ND(ndim=2), contact_partners: ND(ndim=2),
                contact_touched: ND(ndim=2), contact_history: ND(ndim=3), inbox: ND(ndim=3), inbox_set: ND(ndim=2),
                inverse_props: ND(ndim=2), pair_params: ND(ndim=3), wall_params: ND(ndim=2), wall_tags: ND(ndim=2),
                wall_loads: ND(ndim=2), block_wall_loads: ND(ndim=2), triangle_corners: ND(ndim=2),
                triangle_ids: ND(ndim=2), globals_f: ND(ndim=1), globals_i: ND(ndim=1), mode: ti.i32,
                lammps_law: ti.template()):
    """Parallel driver: forces, then by ``mode``: 0 nothing more (the forces of the initial
    state), 1 the second half kick and the clock, 2 also the next step's half kick and drift
    (the same operations in the same order as mode 1 followed by :func:`drift`)."""
    n = globals_i[GI_PARTICLES]
    block = globals_i[GI_BLOCK]
    for b in range((n + block - 1) // block):
        block_forces(b, x, v, w, f, torque, roll_resistance, bond_partners, bond_state, bond_loads, bond_radius,
                     particle_props, particle_tags, neighbours, reverse_place, contact_partners, contact_touched,
                     contact_history, inbox, inbox_set, inverse_props, pair_params, wall_params, wall_tags,
                     block_wall_loads, triangle_corners, triangle_ids, globals_f, globals_i, lammps_law)
    for j in range(n):
        gather_partners(j, x, f, torque, roll_resistance, bond_state, bond_loads, reverse_bonds, particle_tags,
                        inbox, inbox_set)
    for j in range(n):  # after every gather: a bond's gather reads its partner's position of this step
        kick_particle(j, mode, x, v, w, f, torque, roll_resistance, pos_at_build, particle_tags, inverse_props,
                      globals_f, globals_i)
    ti.loop_config(block_dim=1)  # a few iterations, each over every block: spread over the threads
    for q in range(globals_i[GI_WALLS] * 6):
        sum_wall_load(q, wall_loads, block_wall_loads, globals_i)
    if mode >= 1:
        globals_f[GF_TIME] += globals_f[GF_DT]
        globals_i[GI_STEP] += 1


# ------------------------------------------------------------------ the parallel driver's lanes
#
# On the CPU a launch and each parallel loop in it cost tens of microseconds (the thread pool
# wakes its threads, every ndarray is passed again), a few times the work of a step of a
# small specimen spread over the cores.  ``run_lanes`` keeps one thread per lane for a whole
# run of steps: lane l owns a contiguous range of blocks (``lane_blocks[l]`` to
# ``lane_blocks[l + 1]``, chosen by the driver so that the lanes have about the same number of
# list entries) and runs :func:`gather_step`'s three phases on it step after step; the lanes
# meet at a barrier between the phases (where one lane's writes are the others' reads).  Each
# particle sees the same operations in the same order as under ``gather_step``, so the
# trajectories are the same to the bit on any number of lanes.
#
# Taichi 1.7.4 runs the two iterations of a two-iteration parallel loop one after the other on
# one thread (whatever ``loop_config`` says); a loop of LANE_STRIDE iterations per lane, of
# which only every LANE_STRIDE-th does a lane's work, is split over all the threads (its
# blocks hold at most 16 iterations when there are as many lanes as threads), so each lane
# gets its own thread.  A barrier spins (an atomic read of ``lane_sync[0]``) and gives up
# after ``patience`` reads (LANE_SPIN_LIMIT: seconds; a lane without a thread):
# ``lane_sync[1]`` = 1, every lane stops, and the driver raises.  Spinning lanes want a core
# each: on cores busy with other work every barrier waits for the scheduler.

LANE_STRIDE = 512
LANE_SPIN_LIMIT = 1 << 30
LS_COUNT, LS_LOST = 0, 1  # lane_sync slots: arrivals at barriers, a barrier gave up


@ti.func
def lane_barrier(lane_sync: ti.template(), target, zero, patience):
    """Wait until ``target`` arrivals (the lanes x the barriers passed), at most ``patience``
    reads; ``zero`` is 0 (a kernel argument, so the atomic read cannot be folded away)."""
    ti.atomic_add(lane_sync[LS_COUNT], 1)
    spins = 0
    while ti.atomic_add(lane_sync[LS_COUNT], zero) < target:
        spins += 1
        if spins > patience:
            lane_sync[LS_LOST] = 1
            break


@ti.kernel
def run_lanes(x: ND(ndim=1), v: ND(ndim=1), w: ND(ndim=1), f: ND(ndim=1), torque: ND(ndim=1),
              roll_resistance: ND(ndim=1), pos_at_build: ND(ndim=1), bond_partners: ND(ndim=2),
              bond_state: ND(ndim=2), bond_loads: ND(ndim=3), bond_radius: ND(ndim=2), reverse_bonds: ND(ndim=2),
              particle_props: ND(ndim=2), particle_tags: ND(ndim=2), neighbours: ND(ndim=2),
              reverse_place: ND(ndim=2), contact_partners: ND(ndim=2),
              contact_touched: ND(ndim=2), contact_history: ND(ndim=3), inbox: ND(ndim=3), inbox_set: ND(ndim=2),
              inverse_props: ND(ndim=2), pair_params: ND(ndim=3), wall_params: ND(ndim=2), wall_tags: ND(ndim=2),
              wall_loads: ND(ndim=2), block_wall_loads: ND(ndim=2), triangle_corners: ND(ndim=2),
              triangle_ids: ND(ndim=2), globals_f: ND(ndim=1), globals_i: ND(ndim=1), lane_blocks: ND(ndim=1),
              lane_sync: ND(ndim=1), nsteps: ti.i32, lanes: ti.i32, moving: ti.i32, zero: ti.i32, patience: ti.i32,
              lammps_law: ti.template()):
    """Parallel driver on the CPU: up to ``nsteps`` steps (the first already drifted), each as
    ``gather_step`` in mode 2 (mode 1 for the last), followed by ``walls_step`` when the walls
    ``moving``; stops before a step when the lists must be rebuilt (the driver rebuilds them
    and launches again for the rest).  ``lane_sync`` is zero on entry."""
    for it in range(lanes * LANE_STRIDE):
        if it % LANE_STRIDE == 0:
            lane = it // LANE_STRIDE
            n = globals_i[GI_PARTICLES]
            block = globals_i[GI_BLOCK]
            b0 = lane_blocks[lane]
            b1 = lane_blocks[lane + 1]
            j0 = ti.min(n, b0 * block)
            j1 = ti.min(n, b1 * block)
            passed = 0
            s = 0
            while s < nsteps:
                if ti.atomic_add(globals_i[GI_NEED_REBUILD], zero) != 0 or ti.atomic_add(lane_sync[LS_LOST], zero) != 0:
                    break
                for b in range(b0, b1):
                    block_forces(b, x, v, w, f, torque, roll_resistance, bond_partners, bond_state, bond_loads,
                                 bond_radius, particle_props, particle_tags, neighbours, reverse_place,
                                 contact_partners, contact_touched, contact_history, inbox, inbox_set, inverse_props,
                                 pair_params, wall_params, wall_tags, block_wall_loads, triangle_corners,
                                 triangle_ids, globals_f, globals_i, lammps_law)
                passed += 1
                lane_barrier(lane_sync, passed * lanes, zero, patience)
                mode = 2
                if s == nsteps - 1:
                    mode = 1
                # with bonds every gather comes before any drift (a bond's gather reads its partner's
                # position, as in gather_step); without, each particle's gather and kick in one pass
                bonded = reverse_bonds.shape[1] > 1
                for j in range(j0, j1):
                    gather_partners(j, x, f, torque, roll_resistance, bond_state, bond_loads, reverse_bonds,
                                    particle_tags, inbox, inbox_set)
                    if not bonded:
                        kick_particle(j, mode, x, v, w, f, torque, roll_resistance, pos_at_build, particle_tags,
                                      inverse_props, globals_f, globals_i)
                if bonded:
                    passed += 1
                    lane_barrier(lane_sync, passed * lanes, zero, patience)
                    for j in range(j0, j1):
                        kick_particle(j, mode, x, v, w, f, torque, roll_resistance, pos_at_build, particle_tags,
                                      inverse_props, globals_f, globals_i)
                if lane == 0:
                    for q in range(globals_i[GI_WALLS] * 6):
                        sum_wall_load(q, wall_loads, block_wall_loads, globals_i)
                    globals_f[GF_TIME] += globals_f[GF_DT]
                    globals_i[GI_STEP] += 1
                passed += 1
                lane_barrier(lane_sync, passed * lanes, zero, patience)
                if moving != 0 and mode == 2:
                    if lane == 0:
                        move_walls_flagged(wall_params, wall_tags, wall_loads, triangle_corners, triangle_ids,
                                           globals_f, globals_i)
                    passed += 1
                    lane_barrier(lane_sync, passed * lanes, zero, patience)
                s += 1


@ti.kernel
def health(x: ND(ndim=1), v: ND(ndim=1), particle_tags: ND(ndim=2), globals_f: ND(ndim=1), globals_i: ND(ndim=1)):
    """Parallel driver: the health check."""
    check_health(x, v, particle_tags, globals_f, globals_i)
