import argparse
import json

import numpy as np
import pytest
import yaml

from lifd.cli.main import build_parser, main
from lifd.sci import scene_contradiction

# The subcommands the README and CONTRIBUTING.md document.
DOCUMENTED = {"demo", "config", "sci", "train", "sim-robot", "data", "eval", "diagnose", "deploy"}


def _subcommands() -> dict[str, str]:
    """Name -> help line of every subcommand the parser registers."""
    parser = build_parser()
    (action,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    helps = {choice.dest: choice.help or "" for choice in action._choices_actions}
    return {name: helps.get(name, "") for name in action.choices}


def test_help_lists_every_subcommand(capsys):
    commands = _subcommands()
    assert set(commands) == DOCUMENTED
    with pytest.raises(SystemExit) as exit_info:
        main(["--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    listed = {
        line.split()[0] for line in out.splitlines() if line.startswith("    ") and line.split()
    }
    assert listed >= DOCUMENTED, DOCUMENTED - listed
    for name, text in commands.items():
        assert text, f"lifd {name} has no help line"


def test_config_show_applies_overrides(capsys):
    assert main(["config", "show", "--preset", "base", "--set", "imagine.dit_depth=3"]) == 0
    shown = yaml.safe_load(capsys.readouterr().out)
    assert shown["imagine"]["dit_depth"] == 3
    assert shown["teacher"]["num_queries"] == 64


def test_bad_override_is_a_clear_error_not_a_traceback(capsys):
    assert main(["config", "show", "--set", "imagine.no_such_field=1"]) == 2
    err = capsys.readouterr().err
    assert "no_such_field" in err
    assert "Traceback" not in err


def test_sci_command_matches_the_library(tmp_path, capsys):
    rng = np.random.default_rng(3)
    g = rng.standard_normal((2, 14, 6, 8)).astype(np.float32)
    t = rng.standard_normal((2, 14, 6, 8)).astype(np.float32)
    np.save(tmp_path / "g.npy", g)
    np.save(tmp_path / "t.npy", t)
    json_path = tmp_path / "sci.json"
    argv = ["sci", str(tmp_path / "g.npy"), str(tmp_path / "t.npy"), "--json", str(json_path)]
    assert main(argv) == 0
    rows = json.loads(json_path.read_text())
    for b in range(2):
        expected = scene_contradiction(g[b], t[b]).sci
        assert rows[b]["sci"] == pytest.approx(expected, abs=1e-12)


def test_sci_command_reports_missing_and_mismatched_files(tmp_path, capsys):
    assert main(["sci", str(tmp_path / "nope.npy"), str(tmp_path / "nope.npy")]) == 2
    assert "no such file" in capsys.readouterr().err
    np.save(tmp_path / "a.npy", np.ones((12, 3, 4), dtype=np.float32))
    np.save(tmp_path / "b.npy", np.ones((12, 3, 5), dtype=np.float32))
    assert main(["sci", str(tmp_path / "a.npy"), str(tmp_path / "b.npy")]) == 2
    assert "token width" in capsys.readouterr().err
