"""The virtual-test interface and its registry.

A *virtual test* turns a configuration into responses (numbers a calibration can match, such
as ``angle_of_repose_deg``) and output files::

    from soil_dem.experiments import virtual_test
    test = virtual_test.get("repose")
    config = test.default_config("quick", "saline-soil", ["soil-soil.restitution=0.3"], seed=2)
    result = test.run(config, out_dir="out", progress=False)
    test.responses_of(result)        # {"angle_of_repose_deg": 31.2} (None where it gave none)

Each test module builds one :class:`VirtualTest` from its own functions and registers it
(``register`` at import); :data:`MODULES` lists the modules, imported on first use.  The
command line (one ``soil-dem NAME`` command per test), the campaign worker, the CCD and the
Bayesian calibration all reach the tests through :func:`get` / :func:`for_response`, so
adding a test is one module plus its line in :data:`MODULES`.
"""
from __future__ import annotations

import importlib
import math
from dataclasses import dataclass, field
from typing import Callable

from .campaign import ENGINE_COLUMNS

# the modules that define the built-in tests, in command-line order
MODULES = (
    "soil_dem.experiments.repose",
    "soil_dem.experiments.density",
    "soil_dem.experiments.shear",
    "soil_dem.experiments.block",
    "soil_dem.experiments.synthetic",
)


@dataclass(frozen=True)
class VirtualTest:
    """One virtual lab test.

    ``default_config(fidelity, preset_name, overrides, seed, config_file)`` resolves the
    configuration (test defaults, fidelity, preset materials, a TOML file, ``--set``
    overrides); ``parse(config)`` validates it before anything runs (ValueError naming the
    key); ``run(config, out_dir=None, record=None, progress=True)`` runs the test and returns
    its result dict, which holds every name in ``responses`` (None when the run gave none),
    a ``status`` and a ``message``, and writes ``result.json`` and the test's other files to
    ``out_dir``.  The command-line hooks are optional: ``add_arguments(parser)`` adds the
    test's own options, ``overrides_from(args)`` turns them into ``--set`` items,
    ``run_options(args)`` gives keyword arguments of ``run`` (the shear test's ``workers``),
    ``report(result)`` is the line printed at the end; ``aliases`` are more command names,
    each with fixed ``--set`` items (``funnel`` is ``repose`` with ``repose.apparatus=funnel``).
    ``extra_columns`` are result keys a campaign writes to its run log beside the responses.
    """

    name: str
    help: str
    responses: tuple
    default_config: Callable
    parse: Callable
    run: Callable
    fidelities: tuple = ("quick", "paper")
    description: str = ""
    fidelity_help: str = ""
    set_example: str = "soil-soil.restitution=0.3"
    record_help: str = "write a rerun .rrd recording to this file"
    add_arguments: Callable | None = None
    overrides_from: Callable | None = None
    run_options: Callable | None = None
    report: Callable | None = None
    aliases: dict = field(default_factory=dict)
    extra_columns: tuple = ()
    command: bool = True  # False: no ``soil-dem NAME`` command (e.g. the synthetic tests)

    def responses_of(self, result: dict) -> dict:
        """Each response of a result as a finite float, or None."""
        return {name: finite_or_none(result.get(name)) for name in self.responses}

    def outcome(self, result: dict, keys=None) -> dict:
        """A campaign's record of one run: status ``ok`` iff every response in ``keys``
        (default: all) is a number, the responses, the extra columns, wall time and message."""
        keys = tuple(keys or self.responses)
        values = {k: finite_or_none(result.get(k)) for k in keys}
        missing = [k for k, v in values.items() if v is None]
        given = result.get("status")
        status = "ok" if not missing else (given if given not in (None, "ok") else "no_response")
        out = {"status": status, "test_status": given, "response": values[keys[0]],
               "wall_s": result.get("wall_s"),
               "error": "" if not missing else str(result.get("message") or f"no {', '.join(missing)}")}
        out.update(values)
        for column in self.extra_columns:
            out.setdefault(column, result.get(column))
        engine = result.get("engine") if isinstance(result.get("engine"), dict) else {}
        out.update({k: engine[k] for k in ENGINE_COLUMNS if engine.get(k) is not None})
        return out


def finite_or_none(value):
    try:
        v = float(value)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


_TESTS: dict[str, VirtualTest] = {}
_LOADED = False


def register(test: VirtualTest) -> VirtualTest:
    """Add (or replace) a test; a response may belong to one test only."""
    for name in test.responses:
        for other in _TESTS.values():
            if other.name != test.name and name in other.responses:
                raise ValueError(f"response {name!r} already belongs to the {other.name} test")
    _TESTS[test.name] = test
    return test


def unregister(name: str) -> None:
    _TESTS.pop(name, None)


def _load() -> None:
    global _LOADED
    if not _LOADED:
        _LOADED = True
        for module in MODULES:
            importlib.import_module(module)


def tests() -> dict[str, VirtualTest]:
    """Every registered test, by name."""
    _load()
    return dict(_TESTS)


def get(name: str) -> VirtualTest:
    _load()
    try:
        return _TESTS[name]
    except KeyError:
        raise ValueError(f"unknown virtual test {name!r}; known: {', '.join(_TESTS)}") from None


def responses() -> dict[str, str]:
    """Every known response name -> the name of the test that produces it."""
    _load()
    return {r: t.name for t in _TESTS.values() for r in t.responses}


def for_response(name: str) -> VirtualTest:
    """The test that produces response ``name`` (error listing the known responses)."""
    known = responses()
    if name not in known:
        raise ValueError(f"response {name!r} is not known; known responses: "
                         + ", ".join(f"{n} ({t} test)" for n, t in known.items()))
    return _TESTS[known[name]]

