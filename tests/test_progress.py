"""Progress of long commands: a bar with ETA on a terminal, short plain lines in a log."""

import io

from hil import progress as progress_module
from hil.progress import Progress


class Terminal(io.StringIO):
    def isatty(self):
        return True


def test_a_terminal_gets_a_bar_with_percentage_and_eta():
    stream = Terminal()
    with Progress(4.0, "hil run", stream=stream) as bar:
        for done in (1.0, 2.0, 4.0):
            bar.update_to(done)
        bar.note("plant-sim run: waiting for ECU_FL")
    text = stream.getvalue()
    assert "hil run: 100%" in text and "4.0/4 s" in text and "<" in text  # elapsed<remaining
    assert "plant-sim run: waiting for ECU_FL" in text


def test_a_log_gets_few_plain_lines_with_eta(monkeypatch):
    stream = io.StringIO()
    monkeypatch.setattr(progress_module, "LINE_INTERVAL_S", 0.0)
    with Progress(10.0, "hil paper", stream=stream) as bar:
        bar.update_to(5.0)
        bar.update_to(10.0)
    lines = stream.getvalue().splitlines()
    assert lines[0].startswith("hil paper: started")
    assert any(line.startswith("hil paper: 5.0 / 10 s") and "ETA" in line for line in lines)
    assert lines[-1].startswith("hil paper: done, 10 s")
    assert "\r" not in stream.getvalue()


def test_a_log_line_at_most_every_interval():
    stream = io.StringIO()
    with Progress(1000.0, "x", stream=stream) as bar:
        for done in range(1, 1001):
            bar.update_to(float(done))
    assert len(stream.getvalue().splitlines()) == 2  # started, done (all within one interval)
