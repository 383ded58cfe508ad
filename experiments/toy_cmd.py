"""``auv toy``: the paper's appendix. sin(x) is served in increasing x to a small buffer; one animated
GIF per strategy shows the stored points, the prediction and its ±1 std band as the stream goes on."""

from __future__ import annotations

import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dynamics.learned.buffers import STRATEGIES, make_strategy
from dynamics.learned.models import MODELS, ModelConfig, make_model
from dynamics.learned.online import OnlineLearner

from .cli import check_out_dir, command_settings
from .config import ConfigError, Seed, add_options, check_fields, ge, opt, within
from .paper import STRATEGY_ORDER


@dataclass
class Frame:
    seen: int  # stream points offered so far
    buf_x: np.ndarray  # [B]
    buf_y: np.ndarray  # [B]
    mean: np.ndarray  # [G] prediction on the grid
    std: np.ndarray  # [G]


def toy_data(points: int, seed: int, noise: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """x [points, 1] increasing over [0, 2 pi], y = sin(x) + noise [points, 1]."""
    rng = np.random.default_rng(seed)
    x = np.linspace(0.0, 2 * np.pi, points)[:, None]
    return x, np.sin(x) + noise * rng.standard_normal(x.shape)


def simulate(
    strategy: str, uq: str, points: int, buffer: int, seed: int, frames: int, params: dict, config: ModelConfig
) -> list[Frame]:
    """Stream the toy through one strategy; a Frame every points/frames steps. Offline: one frame."""
    x, y = toy_data(points, seed)
    grid = np.linspace(-0.5, 2 * np.pi + 0.5, 200)[:, None]
    model = make_model(uq, 1, 1, config, seed=seed)
    if STRATEGIES.get(strategy).offline:
        model.fit(x, y, max_epochs=config.max_epochs * 5)
        m, s = model.predict(grid)
        return [Frame(points, x[:, 0], y[:, 0], m[:, 0], s[:, 0])]
    learner = OnlineLearner(model, make_strategy(strategy, np.random.default_rng(seed), **params), buffer, 1, 1)
    learner.warm_start(x[:buffer], y[:buffer])
    every = max(1, (points - buffer) // frames)
    out = []
    for i in range(buffer, points):
        learner.observe(x[i], y[i])
        if (i - buffer) % every == 0 or i == points - 1:
            m, s = model.predict(grid)
            b = learner.buffer
            out.append(Frame(i + 1, b.X[:, 0].copy(), b.Y[:, 0].copy(), m[:, 0], s[:, 0]))
    return out


def render_gif(frames: list[Frame], path: Path, title: str, points: int, seed: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation, PillowWriter

    x, y = toy_data(points, seed)
    grid = np.linspace(-0.5, 2 * np.pi + 0.5, 200)
    fig, ax = plt.subplots(figsize=(6, 3.6))

    def draw(k: int):
        f = frames[k]
        ax.clear()
        ax.plot(x[: f.seen, 0], y[: f.seen, 0], ".", color="0.8", ms=3, label="streamed")
        ax.plot(grid, np.sin(grid), color="0.5", lw=0.8, ls=":", label="sin(x)")
        ax.fill_between(grid, f.mean - f.std, f.mean + f.std, color="C0", alpha=0.25, label="±1 std")
        ax.plot(grid, f.mean, color="C0", lw=1.5, label="prediction")
        ax.plot(f.buf_x, f.buf_y, "o", color="C3", ms=4, label="buffer")
        ax.set_ylim(-2.0, 2.0)
        ax.set_xlim(grid[0], grid[-1])
        ax.set_title(f"{title}: {f.seen}/{points} points seen")
        ax.legend(loc="lower left", fontsize=7, ncol=3)

    anim = FuncAnimation(fig, draw, frames=len(frames), interval=120)
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile(dir=path.parent, prefix=f".{path.stem}.", suffix=".gif", delete=False) as tmp:
        tmp_path = Path(tmp.name)
    try:
        anim.save(tmp_path, writer=PillowWriter(fps=8))
        tmp_path.replace(path)
    finally:
        tmp_path.unlink(missing_ok=True)
        plt.close(fig)


def _choices() -> tuple[str, ...]:
    return STRATEGIES.names() + ("paper", "all")


@dataclass(frozen=True)
class ToyConfig:
    """The settings of ``auv toy``."""

    strategy: tuple[str, ...] = opt(("all",), "comma list, 'paper' or 'all'", choices=_choices)
    uq: str = opt("ensemble", "uncertainty model", choices=MODELS.names)
    points: int = opt(200, "stream length", check=ge(1))
    buffer: int = opt(10, "buffer size", check=ge(2))
    threshold: float = opt(0.05, "t of threshold / threshold-greedy", check=ge(0))
    accept_prob: float = opt(0.3, "p of riro", check=within(0, 1, lo_open=True))
    quantile: float = opt(0.8, "q of adaptive-threshold", check=within(0, 1, hi_open=True))
    frames: int = opt(40, "frames per GIF", check=ge(1))
    seed: Seed = opt(0, "seed")
    out: str = opt("runs/toy", "output folder", run=False)

    def __post_init__(self) -> None:
        from .paper import PAPER_STRATEGIES

        names: list[str] = []
        for s in (x.lower() for x in self.strategy):
            names += [n for n in {"paper": PAPER_STRATEGIES, "all": STRATEGY_ORDER}.get(s, (s,)) if n not in names]
        object.__setattr__(self, "strategy", tuple(names))
        check_fields(self)
        if self.points <= self.buffer:
            raise ConfigError("points", f"must exceed --buffer (got {self.points} <= {self.buffer})")


def add_parser(sub) -> None:
    p = sub.add_parser("toy", help="the paper's appendix: sin(x) served in increasing x, a GIF per strategy")
    add_options(p, ToyConfig)
    p.set_defaults(run=run)


def run(args) -> int:
    cfg = command_settings(ToyConfig, args)
    out = check_out_dir(Path(cfg.out), "--out")
    config = ModelConfig(hidden=(32, 32), lr=1e-2, batch_size=4, patience=5, max_epochs=100)
    params = {"t": cfg.threshold, "p": cfg.accept_prob, "q": cfg.quantile, "window": 20}
    from tqdm.auto import tqdm

    for strategy in tqdm(cfg.strategy, desc="toy", unit="strategy", file=sys.stderr):
        frames = simulate(strategy, cfg.uq, cfg.points, cfg.buffer, cfg.seed, cfg.frames, params, config)
        render_gif(frames, out / f"{strategy}.gif", strategy, cfg.points, cfg.seed)
    print(f"wrote {len(cfg.strategy)} GIF(s) to {out}/")
    return 0
