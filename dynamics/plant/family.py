"""The wrong-prior families: simulated vehicles that a vehicle file gets grossly wrong.

The wrong-prior family (``FAMILY``, the ``wrong-*`` variants of Dagon)
----------------------------------------------------------------------

Each member is the calibrated Dagon set (dynamics/plant/dagon_params.toml) changed the way a rough first
vehicle file is wrong: masses guessed (M x2 .. x3), damping from a similar hull (x0.3 .. x3), a thruster
mounted reversed, the thrusters wired or mounted otherwise than drawn, or several at once. Only the truth
(``--params``) follows a member; every controller and filter but the oracles keeps the Dagon file. The
members are split like the benchmark's cases: choices are made on ``tune``, ``test`` only reports; each
kind of error appears in both splits, with another magnitude or another thruster.

Its test members have been run twice: by 458f5a4 (the two-model average, rejected) and after 05d8ed8
set the file-map weighing's settings (docs/evidence.md); they are seen, not held out.

The generalisation family (``GENERALISATION``, the ``gen-*`` variants of Dagon and the BlueROV2 Heavy)
-----------------------------------------------------------------------------------------------------
Kinds of error that the wrong-prior family has none of, and most outside the class of the data
hypothesis of ``--prior auto`` (dynamics/learned/evidence.py re-identifies the accelerations per unit
thrust, G, with the file's thrust curves, lags and hull kept). Each member is made from a vehicle file by
the same rule, for each of ``GEN_VEHICLES``: Dagon's (dynamics/plant/dagon_params.toml, shipped as
dynamics/plant/variants/gen-*.toml) and the BlueROV2 Heavy's (dynamics/plant/vehicles/bluerov2-heavy.toml,
shipped as dynamics/plant/vehicles/bluerov2-heavy/gen-*.toml); a member's name is the same on both, so
``--vehicle`` picks the files (``PlantParams.load("gen-curve", vehicle="bluerov2-heavy")``). The kinds:

- ``curve``: the thrust curve's shape. Each thruster's thrust at full command, either way, is the file's,
  all of it linear (k_quad = 0); the files' curves are mostly quadratic (Dagon's 0-47% linear at full
  command, the BlueROV2's 10%), so at half command the truth gives half its full thrust, the files 25-37%.
- ``asymmetry``: forward/reverse asymmetry. The reverse curve is the forward one's shape scaled so that
  full reverse gives ``ASYM_FRACTION`` (0.3) of the thrust of full forward (the files: Dagon 0.47-0.77,
  the BlueROV2 1).
- ``hull``: another hull, the sway and yaw of a slender, torpedo-like body: M = S M_file S with
  S = diag(1, sqrt 2, sqrt 0.5) (sway mass x2, yaw inertia x0.5, their couplings scaled alike), sway
  damping (linear and quadratic) x4, yaw damping x2; surge as in the file.
- ``rotation`` (a layout error): thruster 1 mounted 45 degrees further round, in the same place (its arm
  from its position where the file gives one, else the file's arm).
- ``dead-zone``: no thrust for |n| <= d, d = ``DEAD_ZONE_SHARE`` (0.2) of the smaller limit's magnitude,
  the curve rising from zero beyond it (ThrusterParams.dead_zone), scaled so that the thrust at full
  command either way is the file's.
- ``lag``: the thrusters' lag x4 (Dagon's and the BlueROV2's 0.1 s -> 0.4 s) and a rate limit of half the
  command range per second (full reverse to full forward in 2 s; the files: none). The lag alone is the
  magnitude of the benchmark's ``slow-lag`` variant (on the tune split's scenarios); the rate limit is new.
- ``lever`` (a layout error): thruster 2's moment arm x2.5 (its position scaled so, where the file gives
  one).

The split is by kind: no kind of a test member is a kind of a tune member.

- tune: ``curve``, ``asymmetry``, ``hull``, each alone and with ``rotation``: gen-curve, gen-asym,
  gen-hull, gen-curve-rotated, gen-asym-rotated, gen-hull-rotated;
- test: ``dead-zone``, ``lag``, each alone and with ``lever``: gen-deadzone, gen-lag4,
  gen-deadzone-lever, gen-lag4-lever.

``auv benchmark --split gen-tune|gen-test --vehicle dagon|bluerov2-heavy`` runs them (experiments/
benchmark.py: new seeds 20, 21 and 30, 31). Defaults may be chosen on gen-tune; gen-test only reports.

The shipped files (dynamics/plant/variants/wrong-*.toml and gen-*.toml, dynamics/plant/vehicles/
bluerov2-heavy/gen-*.toml) are written by ``python -m dynamics.plant.family``; a test checks that they
are what this module makes (tests/test_vehicle.py, tests/test_family.py).
"""

from __future__ import annotations

import math
import textwrap
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .params import VARIANT_DIR, PlantParams, ThrusterParams, arm_from_position, dagon, load_vehicle, variant_dir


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
    kinds: tuple[str, ...] = ()  # the generalisation family's kinds of error (see the module docstring)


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


# -- the generalisation family ------------------------------------------------------------------------
GEN_VEHICLES = ("dagon", "bluerov2-heavy")
ASYM_FRACTION = 0.3  # full reverse gives this share of full forward's thrust
DEAD_ZONE_SHARE = 0.2  # the dead band's half-width, of the smaller limit's magnitude
ROTATION = math.pi / 4  # thruster 1 mounted this much further round
LEVER = 2.5  # thruster 2's moment arm times this
LAG = 4.0  # the lag times this
RATE_SECONDS = 2.0  # and a rate limit: the whole command range in this many seconds


def _fwd(t: ThrusterParams, n: float) -> float:
    """The forward curve's thrust at speed n >= 0 (no dead band)."""
    return t.k_fwd_lin * n + t.k_fwd_quad * n * n


def _rev(t: ThrusterParams, n: float) -> float:
    """The reverse curve's thrust magnitude at speed -n (n >= 0; no dead band)."""
    return t.k_rev_lin * n + t.k_rev_quad * n * n


def _each(p: PlantParams, f: Callable[[ThrusterParams], ThrusterParams]) -> PlantParams:
    return replace(p, thrusters=tuple(f(t) for t in p.thrusters))


def _linear_curve(p: PlantParams) -> PlantParams:
    """Each curve all linear, with the file's thrust at full command either way."""
    return _each(
        p,
        lambda t: replace(
            t,
            k_fwd_lin=_fwd(t, t.n_max) / t.n_max,
            k_fwd_quad=0.0,
            k_rev_lin=_rev(t, -t.n_min) / -t.n_min,
            k_rev_quad=0.0,
        ),
    )


def _asymmetric(p: PlantParams, fraction: float = ASYM_FRACTION) -> PlantParams:
    """Each reverse curve the forward one's shape, full reverse giving ``fraction`` of full forward."""

    def one(t: ThrusterParams) -> ThrusterParams:
        s = fraction * _fwd(t, t.n_max) / _fwd(t, -t.n_min)
        return replace(t, k_rev_lin=s * t.k_fwd_lin, k_rev_quad=s * t.k_fwd_quad)

    return _each(p, one)


def _torpedo_hull(p: PlantParams) -> PlantParams:
    """The sway and yaw of a slender hull: sway mass x2, yaw inertia x0.5 (M = S M S), sway damping x4,
    yaw damping x2."""
    S = np.diag([1.0, math.sqrt(2.0), math.sqrt(0.5)])
    d = np.array([1.0, 4.0, 2.0])
    return replace(p, M=S @ p.M @ S, d_lin=d * p.d_lin, d_quad=d * p.d_quad)


def _rotate_one(p: PlantParams, i: int, angle: float = ROTATION) -> PlantParams:
    """Thruster ``i`` (1-based) mounted ``angle`` rad further round in the same place: its arm follows
    from its position where the file gives one, else the file's arm is kept."""
    th = list(p.thrusters)
    t = th[i - 1]
    alpha = math.remainder(t.alpha + angle, 2 * math.pi)
    arm = t.arm if t.position is None else arm_from_position(alpha, t.position)
    th[i - 1] = replace(t, alpha=alpha, arm=arm)
    return replace(p, thrusters=tuple(th))


def _lever(p: PlantParams, i: int, k: float = LEVER) -> PlantParams:
    """Thruster ``i`` (1-based)'s moment arm times ``k`` (its position scaled so, where the file gives one)."""
    th = list(p.thrusters)
    t = th[i - 1]
    pos = None if t.position is None else (k * t.position[0], k * t.position[1])
    arm = k * t.arm if pos is None else arm_from_position(t.alpha, pos)
    th[i - 1] = replace(t, arm=arm, position=pos)
    return replace(p, thrusters=tuple(th))


def _dead_zone(p: PlantParams, share: float = DEAD_ZONE_SHARE) -> PlantParams:
    """A dead band of ``share`` of the smaller limit's magnitude on every thruster, each curve scaled so
    that the thrust at full command either way is the file's."""

    def one(t: ThrusterParams) -> ThrusterParams:
        d = share * min(t.n_max, -t.n_min)
        f = _fwd(t, t.n_max) / _fwd(t, t.n_max - d)
        r = _rev(t, -t.n_min) / _rev(t, -t.n_min - d)
        return replace(
            t, dead_zone=d, k_fwd_lin=f * t.k_fwd_lin, k_fwd_quad=f * t.k_fwd_quad,
            k_rev_lin=r * t.k_rev_lin, k_rev_quad=r * t.k_rev_quad,
        )  # fmt: skip

    return _each(p, one)


def _slow(p: PlantParams, k: float = LAG, seconds: float = RATE_SECONDS) -> PlantParams:
    """Every thruster's lag times ``k`` and its speed changing at most its command range per ``seconds``."""

    def one(t: ThrusterParams) -> ThrusterParams:
        rate = (t.n_max - t.n_min) / seconds
        return replace(t, tau=k * t.tau, rate_limit=rate if t.rate_limit is None else min(rate, t.rate_limit))

    return _each(p, one)


_ROT = "thruster 1 mounted 45 degrees further round in the same place"
_LEV = "thruster 2's moment arm x2.5"
_CURVE = "every thrust curve all linear, with the file's thrust at full command either way"
_ASYM = "every reverse curve the forward one's shape, full reverse giving 0.3 of full forward's thrust"
_HULL = "a slender hull's sway and yaw: sway mass x2, yaw inertia x0.5, sway damping x4, yaw damping x2"
_DEAD = "a dead band (no thrust) below 0.2 of each thruster's smaller limit, the file's thrust at full command"
_LAG = "every thruster's lag x4 and a rate limit of half its command range per second"

GENERALISATION: tuple[Member, ...] = (
    Member("gen-curve", "tune", _CURVE, _linear_curve, ("curve",)),
    Member("gen-asym", "tune", _ASYM, _asymmetric, ("asymmetry",)),
    Member("gen-hull", "tune", _HULL, _torpedo_hull, ("hull",)),
    Member(
        "gen-curve-rotated",
        "tune",
        f"{_CURVE}; {_ROT}",
        lambda p: _rotate_one(_linear_curve(p), 1),
        ("curve", "rotation"),
    ),
    Member(
        "gen-asym-rotated",
        "tune",
        f"{_ASYM}; {_ROT}",
        lambda p: _rotate_one(_asymmetric(p), 1),
        ("asymmetry", "rotation"),
    ),
    Member(
        "gen-hull-rotated", "tune", f"{_HULL}; {_ROT}", lambda p: _rotate_one(_torpedo_hull(p), 1), ("hull", "rotation")
    ),
    Member("gen-deadzone", "test", _DEAD, _dead_zone, ("dead-zone",)),
    Member("gen-lag4", "test", _LAG, _slow, ("lag",)),
    Member(
        "gen-deadzone-lever", "test", f"{_DEAD}; {_LEV}", lambda p: _lever(_dead_zone(p), 2), ("dead-zone", "lever")
    ),
    Member("gen-lag4-lever", "test", f"{_LAG}; {_LEV}", lambda p: _lever(_slow(p), 2), ("lag", "lever")),
)


def gen_members(split: str | None = None) -> tuple[Member, ...]:
    """The generalisation family's members (of a split: tune | test)."""
    return tuple(m for m in GENERALISATION if split is None or m.split == split)


def make_gen(member: Member, vehicle: str) -> PlantParams:
    """A generalisation member made from a shipped vehicle's file (one of ``GEN_VEHICLES``)."""
    return replace(member.make(load_vehicle(vehicle)), source="", name="", reference="")


def gen_path(member: Member, vehicle: str) -> Path:
    """Where a generalisation member of ``vehicle`` is shipped: among that vehicle's variants."""
    return variant_dir(vehicle) / f"{member.name}.toml"


def gen_header(member: Member, vehicle: str) -> str:
    file = "dynamics/plant/dagon_params.toml" if vehicle == "dagon" else f"dynamics/plant/vehicles/{vehicle}.toml"
    text = (
        f"Plant variant '{member.name}' of {vehicle} ({member.split} split of the generalisation family, "
        f"dynamics/plant/family.py; kinds: {', '.join(member.kinds)}): the vehicle file ({file}) with "
        f"{member.description}. A vehicle file grossly wrong for it; only oracles see it."
    )
    return textwrap.fill(text, 110) + "\nWritten by python -m dynamics.plant.family."


def make(member: Member) -> PlantParams:
    return replace(member.make(dagon()), source="", name="", reference="")


def header(member: Member) -> str:
    return (
        f"Plant variant '{member.name}' ({member.split} split of the wrong-prior family, dynamics/plant/family.py):\n"
        f"the calibrated Dagon set with {member.description}. A vehicle file grossly wrong for it; only oracles\n"
        "see it. Written by python -m dynamics.plant.family."
    )


def write(folder: Path = VARIANT_DIR) -> list[Path]:
    """Write the wrong-prior family into ``folder`` and the generalisation family among each of its
    vehicles' variants."""
    out = []
    for m in FAMILY:
        path = folder / f"{m.name}.toml"
        make(m).save(path, header(m))
        out.append(path)
    for vehicle in GEN_VEHICLES:
        for m in GENERALISATION:
            path = gen_path(m, vehicle)
            make_gen(m, vehicle).save(path, gen_header(m, vehicle))
            out.append(path)
    return out


if __name__ == "__main__":
    for path in write():
        print(path)
