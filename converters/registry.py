"""Find converters: the built-in ones by name, third-party ones through the ``unihumotion.converters``
entry-point group (``[project.entry-points."unihumotion.converters"] mydata = "mypkg.conv:MyConverter"``)."""

from __future__ import annotations

import importlib
from importlib.metadata import entry_points

from unihumotion.errors import UnihumotionError

from .base import Converter

BUILTIN: dict[str, str] = {
    "trajnetpp": "converters.trajnetpp:TrajnetppConverter",
    "eth_ucy": "converters.eth_ucy:EthUcyConverter",
    "jta": "converters.jta:JtaConverter",
    "jrdb_pose": "converters.jrdb_pose:JrdbPoseConverter",
    "nba": "converters.nba:NbaConverter",
    "h36m": "converters.h36m:H36mConverter",
    "amass": "converters.amass:AmassConverter",
    "3dpw": "converters.threedpw:ThreeDpwConverter",
}

ENTRY_POINT_GROUP = "unihumotion.converters"


def _targets() -> dict[str, str]:
    targets = dict(BUILTIN)
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        targets.setdefault(ep.name, ep.value)
    return targets


def available() -> list[str]:
    """Names of all converters, built-in first."""
    targets = _targets()
    return list(BUILTIN) + sorted(set(targets) - set(BUILTIN))


def get_converter(name: str) -> type[Converter]:
    targets = _targets()
    if name not in targets:
        raise UnihumotionError(f"unknown dataset {name!r}; available: {', '.join(available())}")
    module_name, _, attr = targets[name].partition(":")
    try:
        cls = getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError) as err:
        raise UnihumotionError(f"converter {name!r} cannot be loaded from {targets[name]}: {err}") from None
    if not (isinstance(cls, type) and issubclass(cls, Converter)):
        raise UnihumotionError(f"{targets[name]} is not a unihumotion Converter")
    return cls
