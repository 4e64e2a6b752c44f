"""A progress bar where a person waits in a terminal, plain lines where nobody does (CI, logs, pipes).

Rate and ETA are over the whole job as the caller counts it: the caller gives the done and total
amounts, so a job whose phases run at different speeds can weigh them (the main job does).
"""
from __future__ import annotations

import sys
import time
from typing import IO

BAR_WIDTH = 28
LINE_PERIOD = 10.0  # s between two plain lines at most
REDRAW_PERIOD = 0.2  # s between two bar redraws at most


def duration(seconds: float) -> str:
    """'1 h 02 min', '4 min 05 s', '42 s'."""
    seconds = max(0, round(seconds))
    if seconds >= 3600:
        return f"{seconds // 3600} h {seconds % 3600 // 60:02d} min"
    if seconds >= 60:
        return f"{seconds // 60} min {seconds % 60:02d} s"
    return f"{seconds} s"


class Progress:
    """`with Progress("clip", unit="frames") as bar: bar.update(done, total, note)`; a bar on a terminal,
    else one line at most every LINE_PERIOD s and one at the end."""

    def __init__(self, label: str, unit: str = "", stream: IO[str] | None = None,
                 line_period: float = LINE_PERIOD, eta_of: str = "") -> None:
        self.label, self.unit, self.eta_of = label, unit, eta_of  # eta_of: what the ETA is for, said on the line
        self.stream = stream or sys.stdout
        self.terminal = bool(getattr(self.stream, "isatty", lambda: False)())
        self._line_period = line_period
        self._started = time.monotonic()
        self._last_output = -float("inf")
        self._last: tuple[float, float, str] | None = None

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def text(self, done: float, total: float, note: str = "", now: float | None = None) -> str:
        """The progress line: amount, percent, rate and the ETA of the whole job at that rate."""
        elapsed = (time.monotonic() if now is None else now) - self._started
        fraction = min(1.0, done / total) if total > 0 else 0.0
        rate = done / elapsed if elapsed > 0 else 0.0
        scope = f" {self.eta_of}" if self.eta_of else ""
        pace = (f"{rate:.1f} {self.unit}/s, eta {duration((total - done) / rate)}{scope}"
                if rate > 0 and done < total else f"{duration(elapsed)} elapsed")
        amount = f"{done:.0f}/{total:.0f} {self.unit}".strip()
        bar = ""
        if self.terminal:
            filled = round(fraction * BAR_WIDTH)
            bar = "[" + "#" * filled + "." * (BAR_WIDTH - filled) + "] "
        return f"[{self.label}] {bar}{fraction:4.0%} {amount} | {pace}" + (f" | {note}" if note else "")

    @property
    def line_break(self) -> str:
        """What a caller's own line starts with so that it does not run on behind a bar."""
        return "\n" if self.terminal else ""

    def show(self, line: str, fraction: float) -> None:
        """A line the caller composed (its own rate and ETA): behind a bar on a terminal, else as it is."""
        if self.terminal:
            filled = round(min(1.0, max(0.0, fraction)) * BAR_WIDTH)
            self.stream.write("\r\033[K[" + "#" * filled + "." * (BAR_WIDTH - filled) + f"] {fraction:4.0%} " + line)
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def update(self, done: float, total: float, note: str = "") -> None:
        now = time.monotonic()
        self._last = (done, total, note)
        period = REDRAW_PERIOD if self.terminal else self._line_period
        if now - self._last_output < period and done < total:
            return
        self._last_output = now
        if self.terminal:
            self.stream.write("\r\033[K" + self.text(done, total, note, now))
        else:
            self.stream.write(self.text(done, total, note, now) + "\n")
        self.stream.flush()

    def close(self) -> None:
        """The final state on its own line (a terminal's bar ends with a newline)."""
        if self._last is None:
            return
        done, total, note = self._last
        self._last_output = -float("inf")
        if self.terminal:
            self.stream.write("\r\033[K" + self.text(done, total, note) + "\n")
        elif done < total:  # a plain run's last line was already written at done == total
            self.stream.write(self.text(done, total, note) + "\n")
        self.stream.flush()
        self._last = None
