"""Progress bars for sweeps: one overall bar (runs finished) and one bar per run in flight (tqdm)."""

from __future__ import annotations

import sys

from tqdm.auto import tqdm


class Bars:
    """Fed with (key, done, total) messages from the workers; draws to stderr."""

    def __init__(self, total_runs: int, enabled: bool = True) -> None:
        self.enabled = enabled
        self.interactive = enabled and sys.stderr.isatty()
        self.overall = tqdm(
            total=total_runs,
            desc="runs",
            unit="run",
            position=0,
            disable=not enabled,
            dynamic_ncols=True,
            mininterval=0.5 if self.interactive else 30.0,
        )
        self.runs: dict[str, tqdm] = {}

    def update(self, messages) -> None:
        if not self.interactive:
            return  # a log file gets the overall bar only
        for key, done, total in messages:
            bar = self.runs.get(key)
            if bar is None:
                bar = tqdm(
                    total=total,
                    desc=key,
                    unit="pt",
                    leave=False,
                    position=len(self.runs) + 1,
                    dynamic_ncols=True,
                    mininterval=0.5,
                )
                self.runs[key] = bar
            bar.total = total
            bar.n = done
            bar.refresh()

    def finish(self, key: str, ok: bool, runs: int = 1) -> None:
        bar = self.runs.pop(key, None)
        if bar is not None:
            bar.close()
        self.overall.update(runs)
        if not ok:
            self.overall.set_postfix_str("some runs failed")

    def close(self) -> None:
        for bar in self.runs.values():
            bar.close()
        self.runs.clear()
        self.overall.close()
