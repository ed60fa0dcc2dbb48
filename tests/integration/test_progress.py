"""Progress bars and warnings: tqdm on a terminal, one plain line per tenth in a log file."""

from __future__ import annotations

import io
import os
import subprocess
import sys
import warnings
from pathlib import Path

from tqdm.std import tqdm as std_tqdm

from doi_torchrl.progress import LineProgress, one_line_warning, progress_bar, setup_console

SRC = str(Path(__file__).resolve().parents[2] / "src")


class _Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def _lines(buf: io.StringIO) -> list[str]:
    return buf.getvalue().splitlines()


# ------------------------------------------------------------------------------ the lines
def test_line_format_with_postfix():
    clock, buf = _Clock(), io.StringIO()
    bar = LineProgress(total=150, desc="DOI", file=buf, clock=clock)
    bar.set_postfix({"phi": "1.04", "lam": 0.71}, refresh=False)
    clock.now += 19.2
    bar.update(45)
    assert _lines(buf) == ["DOI: 45/150 (30%) 19.2 s elapsed, 2.34 it/s, phi=1.04 lam=0.71"]
    clock.now += 60.0
    bar.set_postfix(phase=" done ")
    bar.update(105)
    assert _lines(buf)[-1] == "DOI: 150/150 (100%) 79.2 s elapsed, 1.89 it/s, phase=done"


def test_a_line_at_every_tenth_and_none_twice():
    clock, buf = _Clock(), io.StringIO()
    with LineProgress(total=95, desc="c", unit="tr", file=buf, clock=clock) as bar:
        for _ in range(95):
            clock.now += 0.25
            bar.update(1)
    lines = _lines(buf)
    counts = [line.split()[1] for line in lines]
    assert counts == [f"{n}/95" for n in (10, 19, 29, 38, 48, 57, 67, 76, 86, 95)]
    assert lines[-1] == "c: 95/95 (100%) 23.8 s elapsed, 4 tr/s"  # close adds no second end
    bar.close()
    assert len(_lines(buf)) == 10


def test_closing_early_prints_the_count_reached_and_resume_counts_from_initial():
    clock, buf = _Clock(), io.StringIO()
    bar = LineProgress(total=100, initial=60, desc="train", file=buf, clock=clock)
    clock.now += 2.0
    bar.update(5)  # 65: the 70% line is not due yet
    assert _lines(buf) == []
    bar.update(5)
    assert _lines(buf) == ["train: 70/100 (70%) 2.0 s elapsed, 5 it/s"]  # 10 steps in 2 s
    bar.update(3)
    bar.close()
    assert _lines(buf)[-1] == "train: 73/100 (73%) 2.0 s elapsed, 6.5 it/s"
    bar.close()
    assert len(_lines(buf)) == 2


def test_iterating_without_a_length_prints_a_heartbeat_and_the_end():
    clock, buf = _Clock(), io.StringIO()

    def items():
        for i in range(5):
            clock.now += 25.0
            yield i

    assert list(LineProgress(items(), file=buf, clock=clock)) == list(range(5))
    # an item is counted when the next is asked for; 75 s after the start the heartbeat is due
    assert _lines(buf) == ["3 it, 75.0 s elapsed, 0.04 it/s", "5 it, 125.0 s elapsed, 0.04 it/s"]


# ---------------------------------------------------------------------- which bar, warnings
def test_progress_bar_is_tqdm_on_a_terminal_and_lines_elsewhere(monkeypatch):
    monkeypatch.setattr(sys, "stderr", _Terminal())
    bar = progress_bar(total=3, desc="t")
    assert isinstance(bar, std_tqdm) and not bar.disable
    bar.close()
    monkeypatch.setattr(sys, "stderr", io.StringIO())
    bar = progress_bar(range(3), desc="p")
    assert isinstance(bar, LineProgress) and len(bar) == 3
    assert list(bar) == [0, 1, 2]
    assert sys.stderr.getvalue().splitlines()[-1].startswith("p: 3/3 (100%) ")
    off = progress_bar(total=3, disable=True)
    assert isinstance(off, std_tqdm) and off.disable  # progress=False: silent, as before


def test_one_line_warnings_off_a_terminal(monkeypatch):
    def before(*args, **kwargs):  # whatever formatter the process had (a recipe loaded in
        return "before"  # this process may already have set the one-line one)

    monkeypatch.setattr(warnings, "formatwarning", before)
    line = one_line_warning(UserWarning("two\n  lines"), UserWarning, "/a/b.py", 7, "src()")
    assert line == "/a/b.py:7: UserWarning: two lines\n"
    assert setup_console(_Terminal()) is False
    assert warnings.formatwarning is before
    assert setup_console(io.StringIO()) is True
    assert warnings.formatwarning is one_line_warning


# ------------------------------------------------------------------------ a real log file
PIPED = """
import warnings
import torch
from doi_torchrl.progress import progress_bar, setup_console
from doi_torchrl.trainers.loop import train_loop

setup_console()
warnings.warn("the first line\\nand the second", UserWarning)
train_loop(lambda step: {"loss_x": torch.tensor(float(step))}, 2000, desc="DOI",
           postfix=lambda m: {"x": f"{float(m['loss_x']):.0f}"}, log_every=50)
for _ in progress_bar(range(100), desc="chunks", total=100):
    pass
"""


def test_piped_output_has_a_few_lines_per_bar_and_no_carriage_return(tmp_path):
    log = tmp_path / "log"
    env = dict(os.environ, PYTHONPATH=SRC)
    with open(log, "w") as f:
        out = subprocess.run(
            [sys.executable, "-c", PIPED], stdout=f, stderr=subprocess.STDOUT, env=env, timeout=120
        )
    text = log.read_text()
    assert out.returncode == 0, text
    assert "\r" not in text
    lines = text.splitlines()
    doi = [line for line in lines if line.startswith("DOI: ")]
    chunk = [line for line in lines if line.startswith("chunks: ")]
    assert 1 <= len(doi) <= 12 and 1 <= len(chunk) <= 12
    assert doi[-1].startswith("DOI: 2000/2000 (100%) ") and doi[-1].endswith("x=1999")
    assert chunk[-1].startswith("chunks: 100/100 (100%) ")
    warned = [line for line in lines if "UserWarning" in line]
    assert len(warned) == 1 and warned[0].endswith(": UserWarning: the first line and the second")
    assert len(lines) == len(doi) + len(chunk) + 1  # nothing else: no source line of the warning
