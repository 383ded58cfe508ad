"""The paper's figures and its strategy parameters (Tešnar et al. 2025, Table "consolidated results")."""

from __future__ import annotations

STRATEGY_ORDER = (
    "offline",
    "fifo",
    "firo",
    "riro",
    "greedy",
    "threshold",
    "threshold-greedy",
    "reservoir",
    "adaptive-threshold",
)
PAPER_STRATEGIES = ("offline", "fifo", "firo", "riro", "greedy", "threshold", "threshold-greedy")

METRICS = ("min_mse", "mean_r2", "cumulative_mse", "dataset_use")
METRIC_LABELS = {
    "min_mse": "minimum MSE",
    "mean_r2": "mean R²",
    "cumulative_mse": "cumulative MSE",
    "dataset_use": "% dataset use",
}

_S = ("fifo", "firo", "riro", "greedy", "threshold", "threshold-greedy")
_TABLE = {
    "ensemble": {
        "min_mse": (0.0036, 0.0029, 0.0012, 0.0016, 0.0013, 0.0023),
        "mean_r2": (0.06, 0.37, 0.52, 0.63, 0.55, 0.52),
        "cumulative_mse": (45.87, 32.44, 28.61, 23.01, 21.50, 24.93),
        "dataset_use": (None, None, 20.5, 97.4, 28.5, 9.3),
    },
    "dropout": {
        "min_mse": (0.0053, 0.0042, 0.0033, 0.0035, 0.0030, 0.0036),
        "mean_r2": (-0.29, 0.10, -0.10, -0.17, -0.52, -0.05),
        "cumulative_mse": (70.28, 50.99, 40.63, 54.78, 46.04, 42.82),
        "dataset_use": (None, None, 30.4, 81.0, 10.8, 7.4),
    },
    "flipout": {
        "min_mse": (0.0350, 0.0251, 0.0524, 0.0356, 0.0544, 0.0556),
        "mean_r2": (-0.12, 0.13, -0.21, 0.00, -0.37, -0.66),
        "cumulative_mse": (387.81, 291.74, 406.27, 347.49, 446.12, 520.70),
        "dataset_use": (None, None, 69.2, 98.9, 100.0, 99.9),
    },
}
OFFLINE_TEST_MSE = 0.000237
# the paper's log: the real Dagon log (dagon_dataset.csv), by its SHA-256; its figures are shown beside a
# replay's only on this log and on the Dagon vehicle (another log or vehicle is another experiment)
PAPER_LOG_SHA256 = "e613d84e8e5db3c0213faeb1ee7cda6a944dcdbbe63e554560acbffd840e43b3"


def is_paper_case(data_sha256: str, vehicle: str | None) -> bool:
    """Whether a replay is the paper's case: the Dagon log (by its contents: a copy anywhere counts) and
    the Dagon vehicle (``dagon``, or a vehicle file of the shipped Dagon file's values, comments aside)."""
    from dynamics.plant.params import load_vehicle

    return data_sha256 == PAPER_LOG_SHA256 and load_vehicle(vehicle).to_toml() == load_vehicle("dagon").to_toml()


def paper_value(uq: str, strategy: str, metric: str) -> float | None:
    """The paper's figure (dataset use in percent), or None where it reports none."""
    if strategy == "offline":
        return OFFLINE_TEST_MSE if (uq == "ensemble" and metric == "min_mse") else None
    table = _TABLE.get(uq, {}).get(metric)
    if table is None or strategy not in _S:
        return None
    return table[_S.index(strategy)]
