"""What a run prints while it runs: bars on a terminal, plain lines elsewhere.

Without a terminal (CI, SLURM, ``nohup``) tqdm bars print nothing until the end,
so a user of a long cluster run saw no sign of life.  `RunProgress` prints, per
stage, at most one line every ``every_s`` seconds (and always when the stage's
last task ends) with done/total, failures and an ETA.  While no task ends (one
long training task), a heartbeat repeats the line of the first unfinished stage
every ``every_s`` seconds.  On a terminal it drives tqdm bars instead.
`summary` is the per-stage table printed at the end, both ways.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Mapping, TextIO

from pipeline.executor import DONE, FAILED, REUSED, SKIPPED

STATUSES = (DONE, REUSED, FAILED, SKIPPED)


def format_seconds(seconds: float) -> str:
    seconds = max(0, int(round(seconds)))
    hours, rest = divmod(seconds, 3600)
    minutes, secs = divmod(rest, 60)
    if hours:
        return f"{hours}h{minutes:02d}m"
    if minutes:
        return f"{minutes}m{secs:02d}s"
    return f"{secs}s"


@dataclass
class StageProgress:
    total: int
    counts: dict[str, int] = field(default_factory=lambda: dict.fromkeys(STATUSES, 0))
    task_seconds: float = 0.0  # summed over the tasks this run built (their manifests' timings)
    first_end: float | None = None
    last_end: float | None = None
    last_line: float | None = None

    @property
    def finished(self) -> int:
        return sum(self.counts.values())

    def eta_s(self) -> float | None:
        """Remaining tasks at the pace between the first and the latest task end of this stage
        (tasks of a stage end one after another on a cluster; one end gives no pace)."""
        if self.finished < 2 or self.first_end is None or self.last_end is None:
            return None
        pace = (self.last_end - self.first_end) / (self.finished - 1)
        return pace * (self.total - self.finished)


class RunProgress:
    """Fed every task result of a run (`update`); `close` ends the bars."""

    def __init__(self, totals: Mapping[str, int], stream: TextIO, *, every_s: float = 30.0,
                 terminal: bool | None = None, clock: Callable[[], float] = time.monotonic):
        self.stages = {stage: StageProgress(total=n) for stage, n in totals.items() if n}
        self.stream = stream
        self.every_s = every_s
        self.clock = clock
        self.started = clock()
        self.terminal = stream.isatty() if terminal is None else terminal
        self.bars: dict = {}
        self._lock = threading.Lock()  # the heartbeat thread writes too
        self._last_write = self.started
        self._stop = threading.Event()
        self._heartbeat: threading.Thread | None = None
        if not self.terminal and every_s > 0 and self.stages:
            self._heartbeat = threading.Thread(target=self._beat, name="pipeline-progress", daemon=True)
            self._heartbeat.start()
        if self.terminal:
            from tqdm import tqdm
            for i, (stage, progress) in enumerate(self.stages.items()):
                self.bars[stage] = tqdm(total=progress.total, desc=f"{stage:<13}", position=i, leave=True,
                                        file=stream, dynamic_ncols=True)

    def update(self, result: Mapping) -> None:
        stage = result["stage"]
        progress = self.stages.get(stage)
        if progress is None:
            return
        now = self.clock()
        status = result["status"]
        progress.counts[status] = progress.counts.get(status, 0) + 1
        if status == DONE:
            timings = (result.get("manifest") or {}).get("timings") or {}
            progress.task_seconds += float(timings.get("seconds") or 0.0)
        progress.first_end = now if progress.first_end is None else progress.first_end
        progress.last_end = now
        bar = self.bars.get(stage)
        if bar is not None:
            bar.update(1)
            if status in (FAILED, SKIPPED):
                bar.set_postfix_str("failures", refresh=True)
            return
        complete = progress.finished >= progress.total
        if complete or progress.last_line is None or now - progress.last_line >= self.every_s:
            self._write(stage, now)

    def _write(self, stage: str, now: float) -> None:
        with self._lock:
            self.stages[stage].last_line = now
            self._last_write = now
            self.stream.write(self.line(stage, now) + "\n")
            self.stream.flush()

    def _beat(self) -> None:
        while not self._stop.wait(self.every_s):
            now = self.clock()
            if now - self._last_write < self.every_s:
                continue
            waiting = next((s for s, p in self.stages.items() if p.finished < p.total), None)
            if waiting is None:
                return
            self._write(waiting, now)

    def line(self, stage: str, now: float | None = None) -> str:
        progress = self.stages[stage]
        now = self.clock() if now is None else now
        counts = progress.counts
        parts = [f"{stage}: {progress.finished}/{progress.total}",
                 f"built {counts[DONE]}", f"reused {counts[REUSED]}",
                 f"failed {counts[FAILED]}", f"skipped {counts[SKIPPED]}",
                 f"elapsed {format_seconds(now - self.started)}"]
        if progress.finished >= progress.total:
            parts.append("complete")
        else:
            eta = progress.eta_s()
            parts.append(f"ETA {format_seconds(eta)}" if eta is not None else "ETA unknown")
        return "[progress] " + ", ".join(parts)

    def close(self) -> None:
        self._stop.set()
        if self._heartbeat is not None:
            self._heartbeat.join()
        for bar in self.bars.values():
            bar.close()

    def summary(self) -> list[list]:
        """Rows of the end-of-run table: stage, planned, built, reused, failed, skipped, task seconds."""
        return [[stage, p.total, p.counts[DONE], p.counts[REUSED], p.counts[FAILED], p.counts[SKIPPED],
                 f"{p.task_seconds:.1f}"] for stage, p in self.stages.items()]


SUMMARY_HEADER = ["stage", "planned", "built", "reused", "failed", "skipped", "task seconds"]
