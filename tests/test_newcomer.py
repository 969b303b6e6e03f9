"""What a new user meets first: every command and option explains itself, and the printed time is the run's."""
import argparse
import re
import subprocess
import sys
import time

import pytest

from npsr.cli import build_parser
from npsr.io import write_cloud_ply

from conftest import sphere_cloud


def _commands():
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    helps = {c.dest: c.help for c in sub._choices_actions}
    return [(name, parser, helps.get(name)) for name, parser in sub.choices.items()]


@pytest.mark.parametrize("name, parser, summary", _commands(), ids=[name for name, _, _ in _commands()])
def test_every_command_and_option_has_a_help_string(name, parser, summary):
    assert summary, f"npsr --help lists {name} without a line"
    assert parser.description, f"npsr {name} --help has no description"
    bare = [a.option_strings[-1] if a.option_strings else a.dest for a in parser._actions if not a.help]
    assert bare == [], f"npsr {name} --help leaves these without a description: {bare}"


def test_demo_help_describes_its_options():
    """``npsr demo --help`` as a user runs it prints a description and each option's words."""
    r = subprocess.run([sys.executable, "-m", "npsr", "demo", "--help"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0
    shown = " ".join(r.stdout.split())
    demo = dict((name, parser) for name, parser, _ in _commands())["demo"]
    assert " ".join(demo.description.split()) in shown
    for action in demo._actions:
        assert " ".join(action.help.split()) in shown, action.help


def test_the_printed_time_is_the_whole_run(tmp_path):
    """The summary's seconds count the whole command (start-up, reading, the model, writing): close to
    the process's wall time, not only the reconstruction's share of it."""
    p, n = sphere_cloud(2000)
    write_cloud_ply(p, n, tmp_path / "s.ply")
    t = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "npsr", "reconstruct", str(tmp_path / "s.ply"), "-o", str(tmp_path / "o.ply"),
                        "--resolution", "16"], capture_output=True, text=True, timeout=300)
    wall = time.perf_counter() - t
    assert r.returncode == 0, r.stderr
    printed = float(re.search(r", ([0-9.]+) s -> ", r.stdout).group(1))
    # the interpreter's own start before main() is all that is left out (tens of milliseconds)
    assert 0.6 * wall < printed <= wall, (printed, wall)
