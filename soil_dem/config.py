"""TOML configuration: loading, validation and ``--set KEY=VALUE`` overrides.

Every configuration section maps onto a dataclass; :func:`from_dict` builds it and refuses
unknown keys and missing keys with the full key path, while each dataclass checks its own
ranges in ``__post_init__``.  Nothing is simulated before a configuration has passed.

Names: a section's class ends in ``Spec`` (the engine's ``SimulationSpec`` and ``BondSpec``,
a virtual test's ``ParticleSpec``, ``SettleSpec``, ``CylinderSpec``, ...), a virtual test's
whole description (all its sections) in ``Setup`` (``ReposeSetup``, ``ShearSetup``, ...,
held in variables named ``setup``); a registered virtual test is a
:class:`~soil_dem.experiments.virtual_test.VirtualTest` (variables named ``test``).
"""
from __future__ import annotations

import copy
import dataclasses
import json
import tomllib
import typing
from importlib import resources
from pathlib import Path
from typing import Any

from .materials import Interaction, Material, MaterialSet

PRESETS = ("saline-soil",)


def load_toml(path: str | Path) -> dict:
    try:
        with open(path, "rb") as handle:
            return tomllib.load(handle)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: invalid TOML: {exc}") from None
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a TOML file (not UTF-8 text)") from None
    except IsADirectoryError:
        raise ValueError(f"{path} is a folder, not a TOML file") from None
    except OSError as exc:
        raise ValueError(f"{path}: cannot be read ({exc.strerror or exc})") from None


def preset(name: str) -> dict:
    """The raw dictionary of a built-in preset (materials and interactions)."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; available: {', '.join(PRESETS)}")
    text = (resources.files("soil_dem") / "presets" / f"{name}.toml").read_text()
    return tomllib.loads(text)


def from_dict(cls, data: dict, path: str):
    """Build dataclass ``cls`` from ``data``, naming ``path.key`` in every error."""
    if not isinstance(data, dict):
        raise ValueError(f"{path} must be a table, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ValueError(f"unknown key {path}.{unknown[0]}; allowed keys: {', '.join(sorted(fields))}")
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for name, f in fields.items():
        if name not in data:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise ValueError(f"missing key {path}.{name}")
            continue
        value = data[name]
        hint = hints.get(name)
        if dataclasses.is_dataclass(hint):
            value = from_dict(hint, value, f"{path}.{name}")
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[name] = value
    try:
        return cls(**kwargs)
    except TypeError as exc:
        raise ValueError(f"{path}: {exc}") from None
    except ValueError as exc:
        # a section type used under another name (a settling run as ``fill``): name the key
        # where it really is
        head, dot, rest = str(exc).partition(".")
        if dot and head.isidentifier() and head != path.rsplit(".", 1)[-1] \
                and rest.split(" ", 1)[0].split("[", 1)[0] in fields:
            raise ValueError(f"{path}.{rest}") from None
        raise


def to_dict(obj) -> Any:
    """The plain-data (TOML/JSON-able) form of a configuration dataclass."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj) if f.init}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_dict(v) for k, v in obj.items()}
    return obj


def material_set(data: dict) -> MaterialSet:
    """Validate the ``materials`` and ``interactions`` tables into a :class:`MaterialSet`."""
    for key in ("materials", "interactions"):
        if key not in data:
            raise ValueError(f"missing table [{key}]")
    mats = MaterialSet()
    for name, table in data["materials"].items():
        if not isinstance(table, dict):
            raise ValueError(f"materials.{name} must be a table")
        mats.add_material(from_dict(Material, {**table, "name": name}, f"materials.{name}"))
    for pair, table in data["interactions"].items():
        names = pair.split("-")
        if len(names) != 2 or not all(names):
            raise ValueError(f"interactions.{pair}: name a pair as MATERIAL-MATERIAL")
        mats.add_interaction(from_dict(Interaction, {**table, "materials": tuple(names)},
                                       f"interactions.{pair}"))
    return mats


def materials_toml(materials: MaterialSet, header: str = "") -> str:
    """The ``[materials.*]`` and ``[interactions.*]`` tables of a material TOML: the inverse
    of ``material_set(load_toml(...))``."""
    lines = [f"# {line}" for line in header.splitlines()]
    tables = [(f"materials.{m.name}", to_dict(m), "name") for m in materials.materials.values()]
    tables += [(f"interactions.{'-'.join(i.materials)}", to_dict(i), "materials") for i in materials.interactions.values()]
    for title, table, own_key in tables:
        lines += ["", f"[{title}]"]
        lines += [f"{key} = {json.dumps(value)}" for key, value in table.items() if key != own_key and value is not None]
    return "\n".join(lines).lstrip("\n") + "\n"


def parse_value(text: str) -> Any:
    """Parse the VALUE of ``--set KEY=VALUE`` as a TOML value, else keep it as a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def _resolve(data: dict, key: str, allow_new: bool) -> tuple[dict, str] | None:
    """(table, last key) that the dotted ``key`` names; its first part may name an
    interaction (``soil-soil``) or a material (``soil``) directly."""
    parts = key.split(".")
    for prefix in ((), ("interactions",), ("materials",)):
        full = [*prefix, *parts]
        node = data
        for part in full[:-1]:
            node = node.get(part) if isinstance(node, dict) else None
            if node is None:
                break
        if isinstance(node, dict) and (full[-1] in node or allow_new and prefix == ()
                                       and len(full) > 1 and _optional_key(full)):
            return node, full[-1]
    return None


def get_value(data: dict, key: str) -> Any:
    """The value at a dotted key (same short forms as ``--set``)."""
    found = _resolve(data, key, allow_new=False)
    if found is None:
        raise ValueError(f"{key}: no such configuration key")
    node, last = found
    return node[last]


def apply_overrides(data: dict, overrides: list[str] | dict) -> dict:
    """Return a copy of ``data`` with ``KEY=VALUE`` overrides applied.

    ``KEY`` is a dotted path; its first part may name an interaction (``soil-soil``) or a
    material (``soil``) directly, standing for ``interactions.soil-soil`` / ``materials.soil``.
    Only keys that already exist can be set (a typo is an error, not a silent new key), except
    optional keys of a table, which must be named in full.
    """
    data = copy.deepcopy(data)
    items = overrides.items() if isinstance(overrides, dict) else (_split(o) for o in overrides)
    for key, value in items:
        found = _resolve(data, key, allow_new=True)
        if found is None:
            raise ValueError(f"--set {key}: no such configuration key")
        node, last = found
        value = parse_value(value) if isinstance(value, str) else value
        if isinstance(node.get(last), dict) and not isinstance(value, dict):
            raise ValueError(f"--set {key}={value!r}: {key} is a table; set its keys ({key}.KEY=VALUE)")
        node[last] = value
    return data


def flatten(data: dict, prefix: str = "") -> dict:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}``: a TOML file as a list of overrides."""
    out = {}
    for key, value in data.items():
        path = f"{prefix}{key}"
        if isinstance(value, dict) and value:
            out.update(flatten(value, path + "."))
        else:
            out[path] = value
    return out


def _optional_key(path: list[str]) -> bool:
    return path[0] in ("materials", "interactions") or path[-1] in _OPTIONAL


_OPTIONAL = {"youngs_modulus_pa", "shear_modulus_pa", "measured_shear_modulus_pa", "description"}


def _split(item: str) -> tuple[str, str]:
    if "=" not in item:
        raise ValueError(f"--set {item!r}: expected KEY=VALUE")
    key, value = item.split("=", 1)
    return key.strip(), value.strip()
