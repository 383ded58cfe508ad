"""The model and strategy settings each uncertainty model and strategy runs with by default.

Strategy parameters: a strategy's own dataclass defaults are the ensemble's (the paper's p and t for
the ensemble); dropout and flipout ran with other p and t in the paper (``UQ_PARAMS``).

Model hyperparameters per strategy were chosen like the paper (tuned per strategy inside its search
space: lr 1e-3, batch 16, patience 3, hidden in {32x32, 16x16, 8x8, 8}) but by the cumulative MSE on
the *validation* split, never the test split (docs/replay.md has the numbers). Strategies that evict
the least uncertain point want a small net: a wide one fits its stored points so closely that their
uncertainty collapses and they get evicted. Every uq uses these (the paper kept the same basic
hyperparameters for dropout and flipout). Offline trains once, until early stopping fires.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from .buffers import STRATEGIES

# shipped presets files (``auv replay --presets NAME``): paper.toml, the paper's own training settings
PRESET_DIR = Path(__file__).with_name("preset_files")

# p (RIRO) and t (thresholds) the paper ran dropout and flipout with; the ensemble's are the classes' defaults.
# t is in m/s^2, the paper's on Dagon, kept on every vehicle (scaled by full thrust it stored nothing on the BlueROV2)
UQ_PARAMS: dict[str, dict[str, dict]] = {
    "dropout": {"riro": {"p": 0.3}, "threshold": {"t": 0.018}, "threshold-greedy": {"t": 0.018}},
    "flipout": {"riro": {"p": 0.7}, "threshold": {"t": 0.02}, "threshold-greedy": {"t": 0.02}},
}
TUNED_PARAMS = ("p", "t")  # the parameters the paper set per uq (the others keep their class defaults)

BASE_PRESET: dict = {"hidden": (32, 32), "lr": 1e-3, "batch_size": 16, "patience": 3, "max_epochs": 100}
MODEL_PRESETS: dict[str, dict] = {
    "greedy": {"hidden": (8,)},
    "threshold-greedy": {"hidden": (16, 16)},
    "offline": {"hidden": (64, 64, 64), "batch_size": 32},
}


def default_params(uq: str, strategy: str) -> dict:
    """The p / t a strategy runs with for this uq: the paper's (empty for a strategy without one)."""
    cls = STRATEGIES.get(strategy)
    own = (
        {f.name: f.default for f in dataclasses.fields(cls) if f.name in TUNED_PARAMS}
        if dataclasses.is_dataclass(cls)
        else {}
    )
    return {**own, **UQ_PARAMS.get(uq, {}).get(strategy, {})}


def model_preset(uq: str, strategy: str) -> dict:
    """ModelConfig keyword arguments of the preset for this uq and strategy."""
    return {**BASE_PRESET, **MODEL_PRESETS.get(strategy, {})}


def preset_names() -> tuple[str, ...]:
    """The shipped presets files, by the name ``--presets`` takes."""
    return tuple(sorted(p.stem for p in PRESET_DIR.glob("*.toml")))


def preset_file(spec: str) -> Path:
    """The presets file ``spec`` names: a file of that path, else a shipped one's name (``paper``).
    The path is returned as given where neither exists (reading it then fails)."""
    p = Path(spec)
    if not p.is_file() and spec.lower() in preset_names():
        return PRESET_DIR / f"{spec.lower()}.toml"
    return p
