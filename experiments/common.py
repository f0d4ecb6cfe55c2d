"""Pieces every virtual test shares: resolving a configuration from a preset, fidelity and
``--set`` overrides; the command-line options of the test commands; a settling observer; a
bond tracker; terminal progress."""
from __future__ import annotations

import copy
import dataclasses
import json
import math
import sys
import time
import typing
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from soil_dem.config import apply_overrides, flatten, from_dict, load_toml, preset, to_dict
from soil_dem.materials import MaterialSet
from soil_dem.validation import check_number  # noqa: F401 - the experiments import it from here

# top-level configuration keys that are not test sections
META_KEYS = ("materials", "interactions", "preset", "fidelity", "seed")


def resolve_config(defaults: dict, preset_name: str, overrides: list[str] | dict | None = None) -> dict:
    """Experiment defaults + the preset's materials and interactions + overrides."""
    config = copy.deepcopy(defaults)
    config.update(copy.deepcopy(preset(preset_name)))
    config["preset"] = preset_name
    return apply_overrides(config, overrides or [])


def experiment_config(setup, fidelities: dict, fidelity: str, preset_name: str, overrides,
                      seed: int, config_file: str | Path | None = None) -> dict:
    """Test defaults + fidelity + preset materials + a TOML ``config_file`` (same keys as
    the resolved configuration) + ``--set`` overrides."""
    if fidelity not in fidelities:
        raise ValueError(f"fidelity = {fidelity!r}: allowed {', '.join(fidelities)}")
    base = to_dict(setup)
    for section, values in fidelities[fidelity].items():
        base[section].update(copy.deepcopy(values))
    base["fidelity"] = fidelity
    base["seed"] = seed
    config = resolve_config(base, preset_name)
    if config_file is not None:
        config = apply_overrides(config, flatten(load_toml(config_file)))
    return apply_overrides(config, overrides or [])


def add_test_arguments(p, *, fidelity_help: str, set_example: str, record_help: str) -> None:
    """The options every virtual-test command shares (``--preset``, ``--fidelity``,
    ``--config``, ``--set``, ``--seed``, ``--out``, ``--record``, ``--quiet``,
    ``--print-config``)."""
    p.add_argument("--preset", default="saline-soil", help="material preset (default saline-soil)")
    p.add_argument("--fidelity", choices=("quick", "paper", "converged"), default="quick", help=fidelity_help)
    p.add_argument("--config", dest="config_file", metavar="FILE.toml",
                   help="a TOML file of configuration values, same keys as --print-config "
                        "(applied before --set)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help=f"override any configuration value, e.g. {set_example} (repeatable)")
    p.add_argument("--seed", type=seed_number, default=1, help="seed of every random choice (>= 0)")
    p.add_argument("--out", default=None, help="output folder (required unless --print-config)")
    p.add_argument("--record", help=record_help)
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.add_argument("--print-config", action="store_true", help="print the resolved config and exit")


def engine_info() -> dict:
    """For a result file: what the engine ran on (:func:`soil_dem.runtime.describe`)."""
    from soil_dem import runtime
    return runtime.describe()


def help_formatter():
    """An argparse formatter that keeps the description's layout and shows every default."""
    import argparse

    class Formatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
        def _get_help_string(self, action):
            # an option whose help already names its default, or that has none, is left as it is
            text = action.help or ""
            if action.default is None or action.default is False or "default" in text:
                return text
            return super()._get_help_string(action)
    return Formatter


def seed_number(text: str) -> int:
    """An argparse type: a seed is an integer >= 0."""
    import argparse
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 0 or value >= 2**32:
        raise argparse.ArgumentTypeError(f"{value} must be an integer in [0, 2^32)")
    return value


def command_config(args, module, extra: list[str] | None = None) -> dict | None:
    """Resolve and validate ``module``'s configuration from the shared options (plus
    ``extra`` overrides), refusing bad input before anything runs; with ``--print-config``
    print it and return None."""
    import json
    overrides = list(args.overrides) + list(extra or [])
    config = module.default_config(args.fidelity, args.preset, overrides, args.seed, args.config_file)
    module.parse(config)
    if args.print_config:
        print(json.dumps(config, indent=2))
        return None
    if args.out is None:
        raise ValueError("--out is required (the output folder)")
    return config


def parse_sections(test_cls, config: dict):
    """Build ``test_cls`` from the sections of ``config``; errors name ``section.key``."""
    hints = typing.get_type_hints(test_cls)
    sections = {f.name: hints[f.name] for f in dataclasses.fields(test_cls)}
    known = set(sections) | set(META_KEYS)
    unknown = sorted(set(config) - known)
    if unknown:
        raise ValueError(f"unknown key {unknown[0]}; allowed: {', '.join(sorted(known))}")
    parts = {name: from_dict(cls, config[name], name) for name, cls in sections.items()
             if name in config}
    if not isinstance(config.get("seed", 1), int):
        raise ValueError("seed must be an integer")
    return test_cls(**parts)


def check_materials(mats: MaterialSet, **uses: str) -> None:
    """Refuse a material name that [materials] does not define (``uses``: key -> name)."""
    for key, name in uses.items():
        if name not in mats.materials:
            raise ValueError(f"{key} = {name!r}: material not defined in [materials] "
                             f"(known: {', '.join(sorted(mats.materials))})")


@dataclass
class SettleMonitor:
    """Observer of the kinetic-energy criterion: the packing has settled when the RMS speed
    sqrt(2 KE / M) of the active particles (rotation included in KE) stays below
    ``speed_m_s`` for ``hold_s`` of simulated time.  An RMS criterion, unlike "no particle
    faster than", is not held up by a lone grain swinging on a cohesive contact.
    ``moving`` (particles faster than ``speed_m_s``) is reported for progress."""

    speed_m_s: float = 0.02
    hold_s: float = 0.2
    since_s: float | None = None
    moving: int = 0
    kinetic_energy_j: float = 0.0
    rms_speed_m_s: float = math.inf

    def update(self, sim) -> bool:
        act = sim.active() & ~sim.fixed()  # free particles (clamps move as prescribed)
        speed = np.linalg.norm(sim.velocities()[act], axis=1)
        self.moving = int(np.sum(speed > self.speed_m_s))
        self.kinetic_energy_j = sim.kinetic_energy()
        mass = float(sim.masses()[act].sum())
        self.rms_speed_m_s = math.sqrt(2.0 * self.kinetic_energy_j / mass) if mass > 0 else 0.0
        if self.rms_speed_m_s >= self.speed_m_s:
            self.since_s = None
            return False
        if self.since_s is None:
            self.since_s = sim.time_s
        return self.settled(sim)

    def settled(self, sim) -> bool:
        """The criterion held for ``hold_s`` up to now."""
        return self.since_s is not None and sim.time_s - self.since_s >= self.hold_s


class BondTracker:
    """Bond counts along a run and, for each bond (in ``Simulation.bonds()`` order), the
    monitored value (strain, displacement) at which it broke: NaN while intact and for the
    bonds already broken when tracking began (``broken_before``)."""

    def __init__(self, sim):
        state = sim.bonds()["state"]
        self.broken_before = state != 0
        self.broken_at = np.full(len(state), np.nan)
        self.last = sim.bond_counts()

    def update(self, sim, value: float) -> dict:
        counts = sim.bond_counts()
        if counts != self.last:
            state = sim.bonds()["state"]
            fresh = (state != 0) & np.isnan(self.broken_at) & ~self.broken_before
            self.broken_at[fresh] = value
            self.last = counts
        return counts


_PROGRESS_SINK: dict = {}


class report_progress_to:
    """While active (a ``with`` block), every :class:`Progress` in this process also writes its
    phase and fraction done to the JSON file ``path`` (at most every 2 s of wall time), even
    when it shows nothing: a campaign worker reports its run's progress this way."""

    def __init__(self, path):
        self.path = Path(path)

    def __enter__(self):
        _PROGRESS_SINK.update(path=self.path, last=-math.inf, base=json.loads(self.path.read_text())
                              if self.path.exists() else {})
        return self

    def __exit__(self, *exc):
        _PROGRESS_SINK.clear()


def _report(label: str, sim_time_s: float, total_s: float, now: float) -> None:
    if not _PROGRESS_SINK or now - _PROGRESS_SINK["last"] < 2.0:
        return
    _PROGRESS_SINK["last"] = now
    fraction = min(sim_time_s / total_s, 1.0) if math.isfinite(total_s) and total_s > 0 else None
    from soil_dem.io_utils import atomic_write_json
    try:
        atomic_write_json(_PROGRESS_SINK["path"], {**_PROGRESS_SINK["base"], "phase": label.split()[-1],
                                                   "label": label, "sim_time_s": sim_time_s,
                                                   "fraction": fraction})
    except OSError:  # the campaign removed its status folder: nothing to report to
        _PROGRESS_SINK.clear()


class Progress:
    """A status line on stderr: simulated time of the phase (and its percent of ``total_s``
    when that is finite), ``extra``, wall time and an ETA from the simulation's own pace since
    the first update (start-up and compilation left out).  On a terminal the line is redrawn in
    place every ``every_wall_s``; otherwise (a log file) a plain line is written every
    ``log_every_wall_s``."""

    def __init__(self, total_s: float, label: str, enabled: bool = True, every_wall_s: float = 2.0,
                 log_every_wall_s: float = 30.0, stream=None):
        self.total_s, self.label, self.enabled = total_s, label, enabled
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.every = every_wall_s if self.tty else log_every_wall_s
        self.start = time.perf_counter()
        self.origin: tuple[float, float] | None = None  # (wall, simulated) at the first update
        self.last = -math.inf
        self.shown = False

    def show(self, sim_time_s: float, extra: str = "", force: bool = False) -> None:
        now = time.perf_counter()
        if self.origin is None:
            self.origin = (now, sim_time_s)
        _report(self.label, sim_time_s, self.total_s, now)
        if not self.enabled or (now - self.last < self.every and not force):
            return
        self.last = now
        self.shown = True
        elapsed = now - self.start
        text = f"{self.label}: t = {sim_time_s:6.3f}"
        if math.isfinite(self.total_s) and self.total_s > 0:
            text += f"/{self.total_s:.2f} s ({100.0 * min(sim_time_s / self.total_s, 1.0):3.0f} %)"
            wall0, sim0 = self.origin
            pace = (now - wall0) / (sim_time_s - sim0) if sim_time_s > sim0 else math.nan
            eta = pace * (self.total_s - sim_time_s)
            eta_text = f"ETA <= {eta:5.0f} s" if math.isfinite(eta) else "ETA ?"
        else:
            text += " s"
            eta_text = ""
        line = f"{text}  {extra}  wall {elapsed:6.1f} s  {eta_text}"
        if self.tty:
            print(f"\r{line} ", end="", file=self.stream, flush=True)
        else:
            print(line, file=self.stream, flush=True)

    def done(self) -> None:
        if self.enabled and self.tty and self.shown:
            print(file=self.stream)
