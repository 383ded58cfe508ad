"""The wrong-prior family: simulated vehicles that Dagon's vehicle file gets grossly wrong.

Each member is the calibrated Dagon set (dynamics/plant/dagon_params.toml) changed the way a rough first
vehicle file is wrong: masses guessed (M x2 .. x3), damping from a similar hull (x0.3 .. x3), a thruster
mounted reversed, the thrusters wired or mounted otherwise than drawn, or several at once. Only the truth
(``--params``) follows a member; every controller and filter but the oracles keeps the Dagon file. The
members are split like the benchmark's cases: choices are made on ``tune``, ``test`` only reports; each
kind of error appears in both splits, with another magnitude or another thruster.

The shipped files (dynamics/plant/variants/wrong-*.toml) are written by ``python -m dynamics.plant.family``;
a test checks that they are what this module makes.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

from .params import VARIANT_DIR, PlantParams, dagon


def _scale_mass(p: PlantParams, k: float) -> PlantParams:
    return replace(p, M=k * p.M)


def _scale_damping(p: PlantParams, k: float) -> PlantParams:
    return replace(p, d_lin=k * p.d_lin, d_quad=k * p.d_quad)


def _reverse(p: PlantParams, i: int) -> PlantParams:
    """Thruster ``i`` (1-based) mounted the other way round: its force and its yaw moment flip."""
    th = list(p.thrusters)
    t = th[i - 1]
    th[i - 1] = replace(t, alpha=math.remainder(t.alpha + math.pi, 2 * math.pi), arm=-t.arm, position=None)
    return replace(p, thrusters=tuple(th))


def _swap(p: PlantParams, i: int, j: int) -> PlantParams:
    """The commands of thrusters ``i`` and ``j`` (1-based) drive each other's thruster (wired crosswise)."""
    th = list(p.thrusters)
    th[i - 1], th[j - 1] = th[j - 1], th[i - 1]
    return replace(p, thrusters=tuple(th))


def _rotate(p: PlantParams, angle: float) -> PlantParams:
    """Every thruster mounted ``angle`` rad further round (its moment arm kept)."""
    return replace(
        p,
        thrusters=tuple(
            replace(t, alpha=math.remainder(t.alpha + angle, 2 * math.pi), position=None) for t in p.thrusters
        ),
    )


@dataclass(frozen=True)
class Member:
    name: str
    split: str  # tune | test
    description: str
    make: Callable[[PlantParams], PlantParams]


FAMILY: tuple[Member, ...] = (
    Member(
        "wrong-mass-x2", "tune", "M (rigid body and added mass, inertia included) x2", lambda p: _scale_mass(p, 2.0)
    ),
    Member("wrong-mass-x3", "test", "M x3", lambda p: _scale_mass(p, 3.0)),
    Member("wrong-damping-x0.3", "tune", "linear and quadratic damping x0.3", lambda p: _scale_damping(p, 0.3)),
    Member("wrong-damping-x3", "test", "linear and quadratic damping x3", lambda p: _scale_damping(p, 3.0)),
    Member("wrong-reversed-1", "tune", "thruster 1 mounted reversed", lambda p: _reverse(p, 1)),
    Member("wrong-reversed-2", "test", "thruster 2 mounted reversed", lambda p: _reverse(p, 2)),
    Member("wrong-swapped-1-2", "tune", "thrusters 1 and 2 wired crosswise", lambda p: _swap(p, 1, 2)),
    Member(
        "wrong-rotated-45", "test", "every thruster mounted 45 degrees further round", lambda p: _rotate(p, math.pi / 4)
    ),
    Member(
        "wrong-mix-a",
        "tune",
        "M x2, damping x0.5, thrusters 1 and 3 wired crosswise",
        lambda p: _swap(_scale_damping(_scale_mass(p, 2.0), 0.5), 1, 3),
    ),
    Member(
        "wrong-mix-b",
        "test",
        "M x2.5, damping x2, thruster 3 reversed, every thruster 30 degrees further round",
        lambda p: _rotate(_reverse(_scale_damping(_scale_mass(p, 2.5), 2.0), 3), math.pi / 6),
    ),
)


def members(split: str | None = None) -> tuple[Member, ...]:
    return tuple(m for m in FAMILY if split is None or m.split == split)


def make(member: Member) -> PlantParams:
    return replace(member.make(dagon()), source="", name="", reference="")


def header(member: Member) -> str:
    return (
        f"Plant variant '{member.name}' ({member.split} split of the wrong-prior family, dynamics/plant/family.py):\n"
        f"the calibrated Dagon set with {member.description}. A vehicle file grossly wrong for it; only oracles\n"
        "see it. Written by python -m dynamics.plant.family."
    )


def write(folder: Path = VARIANT_DIR) -> list[Path]:
    out = []
    for m in FAMILY:
        path = folder / f"{m.name}.toml"
        make(m).save(path, header(m))
        out.append(path)
    return out


if __name__ == "__main__":
    for path in write():
        print(path)
