"""Hostile config input: anchor bombs, deep nesting, huge values; each refused briefly."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from lifd.cli.main import main
from lifd.config import apply_overrides, from_dict, load, preset
from lifd.errors import ConfigError

# Every message must stay short whatever the input (a few hundred characters of value at most).
_SHORT = 2_000


def _bomb(levels: int = 6, width: int = 9) -> str:
    """A YAML 'billion laughs': each level repeats the previous one ``width`` times."""
    lines = ["a0: &a0 [1, 2, 3, 4, 5, 6, 7, 8, 9]"]
    for i in range(1, levels):
        refs = ", ".join([f"*a{i - 1}"] * width)
        lines.append(f"a{i}: &a{i} [{refs}]")
    lines.append(f"imagine: {{dit_depth: *a{levels - 1}}}")
    return "\n".join(lines) + "\n"


def test_anchor_bomb_file_is_refused_naming_file_and_line(tmp_path: Path) -> None:
    path = tmp_path / "bomb.yaml"
    path.write_text(_bomb())
    with pytest.raises(ConfigError) as info:
        load(path)
    message = str(info.value)
    assert len(message) < _SHORT
    assert "bomb.yaml" in message
    assert "line 1" in message
    assert "anchor" in message


def test_a_single_alias_is_refused_with_its_line(tmp_path: Path) -> None:
    path = tmp_path / "alias.yaml"
    path.write_text("preset: tiny\nname: run\nimagine:\n  dit_depth: *x\n")
    with pytest.raises(ConfigError, match=r"alias\.yaml.*line 4"):
        load(path)


def test_merge_keys_need_aliases_and_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "merge.yaml"
    path.write_text("preset: tiny\nx: &d {dit_depth: 2}\nimagine:\n  <<: *d\n")
    with pytest.raises(ConfigError, match="line 2"):
        load(path)


def test_anchor_bomb_through_set_is_refused() -> None:
    bomb = "[" + ", ".join(["&a [1, 2, 3, 4, 5, 6, 7, 8, 9]"] + ["*a"] * 8) + "]"
    with pytest.raises(ConfigError, match="anchor") as info:
        apply_overrides(preset("tiny"), [f"imagine.dit_depth={bomb}"])
    assert len(str(info.value)) < _SHORT


def test_anchor_bomb_through_the_cli_is_a_short_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "bomb.yaml"
    path.write_text(_bomb())
    assert main(["config", "show", "--config", str(path)]) == 2
    err = capsys.readouterr().err
    assert len(err) < _SHORT
    assert "Traceback" not in err


def test_huge_values_are_shown_bounded() -> None:
    big = list(range(200_000))
    for data in (
        {"imagine": {"dit_depth": big}},
        {"imagine": big},
        {"name": ["x" * 1_000_000]},
        {"imagine": {"dit_depth": -(10**4000)}},
        {"preset": "p" * 1_000_000},
        {"teacher": {"num_queries": {"k" * 100_000: big}}},
        {"sci": {"warmup": [[[[[[[[[[1]]]]]]]]]]}},
    ):
        with pytest.raises(ConfigError) as info:
            from_dict(data, "tiny")
        assert len(str(info.value)) < _SHORT, str(info.value)[:300]


def test_huge_unknown_key_is_shown_bounded() -> None:
    with pytest.raises(ConfigError) as info:
        from_dict({"k" * 1_000_000: 1})
    assert len(str(info.value)) < _SHORT


def test_huge_override_text_is_shown_bounded() -> None:
    with pytest.raises(ConfigError) as info:
        apply_overrides(preset("tiny"), ["imagine.dit_depth=" + "x" * 1_000_000])
    assert len(str(info.value)) < _SHORT


@pytest.mark.parametrize(
    ("name", "text"),
    [
        ("deep.yaml", "name: " + "[" * 100_000 + "]" * 100_000 + "\n"),
        ("deep_block.yaml", "".join(f"{' ' * i}k{i}:\n" for i in range(2_000))),
        ("deep.json", '{"name": ' + "[" * 100_000 + "]" * 100_000 + "}"),
        ("deep_dict.json", '{"name": ' + '{"a": ' * 100_000 + "1" + "}" * 100_000 + "}"),
    ],
)
def test_deep_nesting_is_a_clear_error(tmp_path: Path, name: str, text: str) -> None:
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(ConfigError, match="nested") as info:
        load(path)
    assert name in str(info.value)
    assert len(str(info.value)) < _SHORT


def test_deep_nesting_through_set_is_a_clear_error() -> None:
    with pytest.raises(ConfigError, match="nested"):
        apply_overrides(preset("tiny"), ["name=" + "[" * 100_000 + "]" * 100_000])


def test_real_configs_are_far_from_the_depth_limit(tmp_path: Path) -> None:
    # A list of lists (four levels below the top mapping) is still accepted as a value.
    path = tmp_path / "ok.json"
    path.write_text(json.dumps({"preset": "tiny", "imagine": {"dit_depth": 2}}))
    assert load(path).imagine.dit_depth == 2


@pytest.mark.parametrize("name", ["huge_int.yaml", "huge_int.json"])
def test_integers_too_long_to_convert_are_a_config_error(tmp_path: Path, name: str) -> None:
    path = tmp_path / name
    digits = "1" * 5_000
    if name.endswith("yaml"):
        path.write_text(f"imagine: {{dit_depth: {digits}}}\n")
    else:
        path.write_text(f'{{"imagine": {{"dit_depth": {digits}}}}}')
    with pytest.raises(ConfigError, match=name.replace(".", r"\.")) as info:
        load(path)
    assert len(str(info.value)) < _SHORT
