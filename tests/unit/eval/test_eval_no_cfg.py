"""The two readings of "without CFG": the full model's weights at w = 0, and a retrained model."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from lifd.config import preset
from lifd.errors import ConfigError
from lifd.eval.diagnostics import ablation_variants
from lifd.eval.policies import NO_CFG_RETRAINED, NO_CFG_W0, PolicySpec
from lifd.model import LifdModel


@pytest.fixture(scope="module")
def model_folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.manual_seed(0)
    folder = tmp_path_factory.mktemp("no-cfg") / "full"
    LifdModel(preset("tiny")).save(folder)
    return folder


def test_w0_is_the_same_weights_acting_without_guidance(model_folder: Path) -> None:
    full = PolicySpec(str(model_folder))
    methods = ablation_variants({"full": full}, "full", no_cfg_w0=True)
    assert list(methods) == ["full", NO_CFG_W0]
    w0 = methods[NO_CFG_W0]
    assert isinstance(w0, PolicySpec)
    assert w0.name == full.name  # the same folder: the same weights
    assert w0.cfg_weight == 0.0
    acting = w0(None)  # type: ignore[arg-type]  # a checkpoint ignores its environment
    assert acting.cfg_weight == 0.0
    assert full(None).cfg_weight != 0.0  # type: ignore[arg-type]


def test_the_retrained_reading_is_a_second_named_variant(model_folder: Path) -> None:
    full = PolicySpec(str(model_folder))
    methods = ablation_variants(
        {"full": full}, "full", no_cfg_w0=True, no_cfg_retrained=str(model_folder)
    )
    assert list(methods) == ["full", NO_CFG_W0, NO_CFG_RETRAINED]
    assert methods[NO_CFG_RETRAINED].cfg_weight is None  # acts as it was trained


def test_no_cfg_variants_refuse_what_has_no_guidance_or_is_missing(
    model_folder: Path, tmp_path: Path
) -> None:
    with pytest.raises(ConfigError, match="checkpoint control"):
        ablation_variants({"hold": PolicySpec("hold")}, "hold", no_cfg_w0=True)
    with pytest.raises(ConfigError, match="baseline"):
        PolicySpec("random").without_cfg()
    with pytest.raises(ConfigError, match="taken"):
        ablation_variants(
            {"full": PolicySpec(str(model_folder)), NO_CFG_W0: PolicySpec("hold")},
            "full",
            no_cfg_w0=True,
        )
    with pytest.raises(ConfigError, match="neither a baseline"):
        ablation_variants(
            {"full": PolicySpec(str(model_folder))}, "full", no_cfg_retrained=str(tmp_path / "x")
        )
