"""``lifd demo``: arguments, bad input, and the demo's own pieces that need no training."""

import argparse
import json

import pytest

from lifd.cli import demo_cmd
from lifd.cli.main import build_parser, main
from lifd.demo import SCALES, DemoSettings, _Phases
from lifd.errors import ConfigError


def _settings(*argv: str) -> DemoSettings:
    args = build_parser().parse_args(["demo", *argv])
    return demo_cmd.settings(args)


def test_defaults_are_the_measured_scale_on_ur5e(tmp_path):
    s = _settings("--out", str(tmp_path / "run"))
    assert s.scale is SCALES["default"]
    assert s.suite == "ur5e"
    assert s.tasks == ("OM",)
    assert s.config.name == "tiny"
    assert s.coding == "tcp_relative"


def test_default_out_folder_is_dated_under_runs():
    s = _settings()
    assert s.out.parent.name == "runs"
    assert s.out.name.startswith("demo-20")


def test_scale_suite_seed_and_overrides_reach_the_settings(tmp_path):
    s = _settings(
        "--scale", "smoke", "--suite", "metaworld", "--seed", "3", "--workers", "1",
        "--set", "teacher.num_queries=8", "--out", str(tmp_path),
    )  # fmt: skip
    assert s.scale is SCALES["smoke"]
    assert (s.suite, s.seed, s.workers) == ("metaworld", 3, 1)
    assert s.config.teacher.num_queries == 8
    assert s.coding == "absolute"  # MetaWorld's actions are already deltas


def test_config_file_is_read(tmp_path):
    cfg = tmp_path / "cfg.yaml"
    assert main(["config", "save", str(cfg), "--preset", "tiny", "--set", "focus.num_slots=3"]) == 0
    assert _settings("--config", str(cfg)).config.focus.num_slots == 3


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--seed", "-1"], "--seed"),
        (["--workers", "0"], "--workers"),
        (["--preset", "base"], "tiny preset only"),
        (["--set", "imagine.no_such_field=1"], "no_such_field"),
    ],
)
def test_bad_input_is_a_clear_error_before_any_work(tmp_path, capsys, argv, needle):
    out = tmp_path / "run"
    assert main(["demo", "--out", str(out), *argv]) == 2
    err = capsys.readouterr().err
    assert needle in err
    assert "Traceback" not in err
    assert not out.exists()


def test_out_that_is_a_file_is_refused(tmp_path, capsys):
    out = tmp_path / "file.txt"
    out.write_text("x")
    assert main(["demo", "--out", str(out)]) == 2
    assert "is a file" in capsys.readouterr().err


@pytest.mark.parametrize("argv", [["--scale", "huge"], ["--suite", "robosuite"]])
def test_unknown_choices_are_refused_by_the_parser(argv, capsys):
    with pytest.raises(SystemExit) as info:
        main(["demo", *argv])
    assert info.value.code == 2
    assert "invalid choice" in capsys.readouterr().err


def test_settings_check_their_fields(tmp_path):
    with pytest.raises(ConfigError, match="suite"):
        DemoSettings(out=tmp_path, scale=SCALES["smoke"], suite="robosuite")
    with pytest.raises(ConfigError, match="language"):
        DemoSettings(out=tmp_path, scale=SCALES["smoke"], language="bert")


def test_phases_skip_what_is_done_and_remember_it_on_disk(tmp_path):
    calls = []

    def phase():
        calls.append(1)
        return {"value": len(calls)}

    lines = []
    first = _Phases(tmp_path, lines.append)
    assert first.run("data", phase) == {"value": 1}
    again = _Phases(tmp_path, lines.append)
    assert again.run("data", phase) == {"value": 1}
    assert calls == [1]
    assert "skipped" in lines[-1]
    assert json.loads((tmp_path / "phases.json").read_text())["data"]["seconds"] >= 0


def test_register_adds_the_subcommand():
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers()
    demo_cmd.register(sub)
    args = parser.parse_args(["demo", "--scale", "smoke"])
    assert args.run is demo_cmd.run
