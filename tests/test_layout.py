"""The house: data flows one way, so lower packages never import higher ones; every swappable part
is named by its registry and declares what it is on its class."""

import ast
import dataclasses
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# package -> the top-level packages it must never import
FORBIDDEN = {
    "dynamics": ("mpc", "estimation", "experiments"),
    "mpc": ("estimation", "experiments"),
    "estimation": ("mpc", "experiments"),
}


def imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module.split(".")[0])
    return out


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_lower_packages_never_import_higher_ones(package):
    bad = {
        str(p.relative_to(ROOT)): sorted(imports(p) & set(FORBIDDEN[package])) for p in (ROOT / package).rglob("*.py")
    }
    assert not {k: v for k, v in bad.items() if v}


def test_generated_artefacts_do_not_live_in_import_packages():
    for package in ("dynamics", "mpc", "estimation", "experiments"):
        stray = [p for p in (ROOT / package).rglob("*") if p.suffix in (".png", ".json", ".csv", ".gif")]
        assert not stray, stray
    assert (ROOT / "dynamics/plant/dagon_params.toml").is_file()  # the shipped parameter file stays


def test_parts_declare_what_they_are_and_are_named_by_the_registry():
    from dynamics.learned.buffers import STRATEGIES
    from estimation.estimators import ESTIMATORS
    from mpc.base import CONTROLLERS, learned_controllers

    assert set(learned_controllers()) >= {"mppi", "cem", "linear"}
    for name in CONTROLLERS.names():
        cls = CONTROLLERS.get(name)
        assert cls.registry_name == name and cls.model in ("learned", "truth", "nominal", None)
        if cls.Settings is not None:  # its settings, with the defaults it runs with, in its own table
            assert dataclasses.is_dataclass(cls.Settings) and isinstance(cls.table, str)
            s = cls.Settings()
            assert len(getattr(s, "error_scale", (1, 1, 1))) == 3 and getattr(s, "rate_weight", 0) >= 0
        if cls.model == "truth":  # an oracle is the bound of a learned planner
            assert cls.planner in {CONTROLLERS.get(n).planner for n in learned_controllers()}
    assert CONTROLLERS.get("oracle").planner == "mppi" and CONTROLLERS.get("oracle-linear").planner == "linear"
    assert ESTIMATORS.get("ukf-learned-q").needs_model and not ESTIMATORS.get("ukf-physics").needs_model
    assert not ESTIMATORS.get("raw").tuned and ESTIMATORS.get("random-walk").tuned
    for name in STRATEGIES.names():
        assert STRATEGIES.get(name).registry_name == name
        assert not hasattr(STRATEGIES.get(name), "name")  # one name: the registry's
