"""The progress display: a bar on a terminal, plain lines (at most one per period, and the last) elsewhere."""
from __future__ import annotations

import io

from winflow_common.progress import Progress, duration


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_plain_lines_when_nobody_watches_a_terminal():
    stream = io.StringIO()
    with Progress("clip", unit="frames", stream=stream, line_period=3600.0) as bar:
        for done in range(1, 101):
            bar.update(done, 100)
    lines = stream.getvalue().splitlines()
    assert len(lines) == 2 and lines[0].startswith("[clip]   1% 1/100 frames") and "eta" in lines[0]
    assert lines[1].startswith("[clip] 100% 100/100 frames") and "\r" not in stream.getvalue()


def test_a_bar_with_rate_and_eta_on_a_terminal():
    stream = Terminal()
    bar = Progress("clip", unit="frames", stream=stream, eta_of="for the clip")
    text = bar.text(25, 100, now=bar._started + 5.0)
    assert "[#######" in text and "25/100 frames" in text and "5.0 frames/s, eta 15 s for the clip" in text
    bar.show("[main_job] 500/1000 env steps", 0.5)
    assert stream.getvalue().startswith("\r\033[K[##############..............]  50% [main_job] 500/1000")


def test_durations_read_as_a_person_says_them():
    assert [duration(s) for s in (42, 245, 3720)] == ["42 s", "4 min 05 s", "1 h 02 min"]
