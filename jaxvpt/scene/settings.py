"""The static render settings, defined once: the scene file's top-level keys, the
``load_scene`` overrides, the command line's flags and the fit's render settings all
derive from :data:`SETTINGS`.

Each setting is static structure: changing one compiles a different program.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Optional

from .validate import fail, integer

ESTIMATORS = ("seed", "freeflight", "transmittance-branch", "equiangular", "freeflight+equiangular")
EQUIANGULAR = ("equiangular", "freeflight+equiangular")  # estimators that add the equiangular estimate
MIS_HEURISTICS = ("balance", "power", "nee")
SAMPLERS = ("independent", "stratified")
PATH_COUNTER_LIMIT = 2**32  # width * height * spp must stay below it (paths are numbered by uint32)


@dataclasses.dataclass(frozen=True)
class Setting:
    """One render setting: its name (the scene key; ``--name-with-dashes`` on the command
    line), default, what values it takes and what it means."""

    name: str
    default: Any
    help: str
    lo: Optional[int] = None  # an integer >= lo
    choices: tuple = ()  # one of these strings
    boolean: bool = False

    @property
    def flag(self) -> str:
        return "--" + self.name.replace("_", "-")

    def check(self, where: str, value):
        """The value, validated (a :class:`SceneError` naming ``where`` and the setting otherwise)."""
        if self.boolean:
            if not isinstance(value, bool):
                fail(where, f"{self.name} = {value!r} must be true or false")
            return value
        if self.choices:
            if value not in self.choices:
                fail(where, f"{self.name} = {value!r} must be one of {', '.join(self.choices)}")
            return value
        return integer(where, self.name, value, self.lo)


SETTINGS = (
    Setting("width", 256, "image width in pixels", lo=1),
    Setting("height", 256, "image height in pixels", lo=1),
    Setting("spp", 64, "samples (paths) per pixel", lo=1),
    Setting("max_depth", 8, "most scattering events per path (0: only emitters seen directly)", lo=0),
    Setting("estimator", "freeflight", "medium distance sampling (docs/rendering.md)", choices=ESTIMATORS),
    Setting("chunk", 1 << 16, "paths traced at once (bounds memory, not spp)", lo=1),
    Setting("checkpoint", False, "reverse mode recomputes each bounce and chunk instead of storing them",
            boolean=True),
    Setting("mis", "balance", "MIS heuristic of light samples against emitter hits, and of free flight against "
            "equiangular sampling ('nee': light samples alone, a reference)", choices=MIS_HEURISTICS),
    Setting("rr_depth", 0, "Russian roulette after this many scattering events (0: off)", lo=0),
    Setting("thin_depth", 0, "path thinning: every this many bounces a random quarter of the paths goes on (0: off)",
            lo=0),
    Setting("thin_levels", 0, "thin at most this many times (0: every thin_depth bounces down to max_depth)", lo=0),
    Setting("sampler", "independent", "stratified: each pixel's camera jitter and first bounce are a Latin "
            "hypercube over its samples", choices=SAMPLERS),
)
BY_NAME = {s.name: s for s in SETTINGS}
NAMES = tuple(BY_NAME)
DEFAULTS = {s.name: s.default for s in SETTINGS}


def check_settings(where: str, values: dict) -> dict:
    """Every setting of ``values`` (all of :data:`NAMES`) validated, and their combination."""
    out = {name: BY_NAME[name].check(where, values[name]) for name in NAMES}
    if out["width"] * out["height"] * out["spp"] >= PATH_COUNTER_LIMIT:
        fail(where, "width * height * spp must be below 2**32 (paths are numbered by a 32-bit counter)")
    return out


def check_names(where: str, names) -> None:
    """Raise, naming the first unknown name and listing the settings, if any name is not one."""
    bad = sorted(set(names) - set(NAMES))
    if bad:
        fail(where, f"unknown setting {bad[0]} (the settings: {', '.join(NAMES)})")


def add_flags(parser, names=NAMES, help: Optional[dict] = None) -> None:
    """Add a ``--flag`` for each setting of ``names`` to an argparse parser (default None:
    the scene's value); ``help`` replaces some settings' help texts."""
    for name in names:
        s = BY_NAME[name]
        text = (help or {}).get(name, s.help)
        if s.boolean:
            parser.add_argument(s.flag, action="store_true", default=None, help=text)
        elif s.choices:
            parser.add_argument(s.flag, choices=s.choices, help=text)
        else:
            parser.add_argument(s.flag, type=int, help=text)


def from_flags(args, names=NAMES) -> dict:
    """The settings of ``names`` given on the command line (None where not given)."""
    return {name: getattr(args, name) for name in names}
