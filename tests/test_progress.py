"""The one progress implementation: a tqdm bar on a terminal, plain lines on a pipe, nothing when quiet."""

import io

from pyengine import progress
from pyengine.progress import Progress, say


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_quiet_writes_nothing():
    s = io.StringIO()
    with Progress(10, False, label="x", stream=s) as p:
        for i in range(1, 11):
            p.update(i, tracked=i)
    assert s.getvalue() == ""


def test_plain_mode_writes_whole_lines_not_carriage_returns(monkeypatch):
    s = io.StringIO()
    clock = iter(float(t) for t in range(0, 1000))
    monkeypatch.setattr(progress.time, "perf_counter", lambda: next(clock))
    monkeypatch.setattr(progress, "PLAIN_EVERY_S", 5.0)
    p = Progress(30, True, label="transfer", stream=s)
    for i in range(1, 31):
        p.update(i, tracked=i // 2)
    p.close()
    out = s.getvalue()
    assert "\r" not in out
    lines = out.splitlines()
    # one clock tick per update: a line every 5 ticks, then the final one
    assert 4 <= len(lines) <= 8
    assert lines[-1].startswith("transfer: 30/30 frames") and "tracked  50.0%" in lines[-1]
    assert "ETA" in lines[0] and "ETA" not in lines[-1]


def test_terminal_mode_draws_a_tqdm_bar():
    s = _Tty()
    with Progress(50, True, label="training", unit="steps", stream=s) as p:
        for _ in range(50):
            p.step("component mouth")
    out = s.getvalue()
    assert "\r" in out and "training" in out and "50/50" in out and "component mouth" in out


def test_unknown_total_and_messages(capsys):
    s = io.StringIO()
    with Progress(None, True, label="scan", stream=s) as p:
        p.update(7, status="face in 3")
    assert s.getvalue().strip().startswith("scan: 7 frames") and "face in 3" in s.getvalue()
    say(True, "annotate: wrote 16 frames")
    say(False, "hidden")
    err = capsys.readouterr().err
    assert "annotate: wrote 16 frames" in err and "hidden" not in err


def test_a_forced_update_then_close_prints_the_last_line_once():
    s = io.StringIO()
    p = Progress(5, True, label="demo", stream=s)
    p.update(5, tracked=5, force=True)  # what the pipeline does at the end
    p.close()
    assert s.getvalue().count("demo: 5/5 frames") == 1
