"""The `stp3` command: help for every subcommand, one-line errors without tracebacks."""

import subprocess
import sys

import pytest

from stp3cli.main import COMMANDS


def run(*args):
    return subprocess.run(
        [sys.executable, "-m", "stp3cli", *args], capture_output=True, text=True, timeout=120
    )


def test_top_level_help_lists_every_subcommand():
    r = run("--help")
    assert r.returncode == 0, r.stderr
    for name in COMMANDS:
        assert name in r.stdout, f"subcommand {name} missing from --help"


@pytest.mark.parametrize("name", list(COMMANDS))
def test_subcommand_help(name):
    r = run(name, "--help")
    assert r.returncode == 0, r.stderr
    assert "Usage: stp3 " + name in r.stdout


def test_unknown_subcommand_is_one_line():
    r = run("frobnicate")
    assert r.returncode != 0
    assert "Traceback" not in r.stderr
    assert "frobnicate" in r.stderr


def test_bad_config_key_is_one_line(tmp_path):
    # any subcommand that takes --config: preprocess fails on the config before touching the dataroot
    r = run(
        "preprocess",
        "--dataroot",
        str(tmp_path),
        "--version",
        "v1.0-mini",
        "--out",
        str(tmp_path / "c"),
        "--config",
        "tiny",
        "--set",
        "optim.nosuchkey=1",
    )
    assert r.returncode != 0
    assert "Traceback" not in r.stderr
    assert "optim.nosuchkey" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
