"""Whether and how a retrain refines (`training.recipe`): it follows the active version's
recorded refinement unless the settings or the job say otherwise, and every setting it takes
is checked with the field named."""

from __future__ import annotations

from typing import Any

import pytest
from pydantic import ValidationError

from training.cli import MODELS_DIR
from training.recipe import (
    config_overrides,
    refine_plan,
    refinement_record,
    verified_plan,
    verified_record,
)
from training.refine import default_refine_config
from training.train import TrainConfig
from training.verified import VerifiedConfig
from training.worker import TrainerSettings

RECORDED: dict[str, Any] = {  # what `training.refine` writes into a refined decoder's metadata
    **default_refine_config().__dict__,
    "steps": 900,
    "critic_weight": 0.0025,
    "seed": 7,
    "threads": 4,
    "critic_score_before": 0.5,
    "critic": {"ensemble": "mean", "finger_clearance": False, "trials": 3000},
}


def test_auto_refines_only_as_the_active_version_was() -> None:
    assert refine_plan("auto", None, {}, None, seed=3) is None
    plan = refine_plan("auto", RECORDED, {}, None, seed=3)
    assert plan is not None and plan.source == "active version"
    assert plan.config.steps == 900 and plan.config.critic_weight == 0.0025
    assert plan.ensemble == "mean" and plan.finger_clearance is False
    # The job's own seed and this machine's threads, not the recorded ones.
    assert plan.config.seed == 3 and plan.config.threads == default_refine_config().threads
    assert plan.to_json()["config"]["steps"] == 900


def test_settings_and_the_job_turn_it_on_and_off_in_that_order() -> None:
    assert refine_plan("never", RECORDED, {}, None, seed=0) is None
    always = refine_plan("always", None, {}, None, seed=0)
    assert always is not None and always.source == "defaults"
    assert always.config == default_refine_config() and always.ensemble == "min"
    assert always.finger_clearance is True
    assert refine_plan("always", RECORDED, {}, False, seed=0) is None  # the job says no
    on = refine_plan("never", None, {}, True, seed=0)
    assert on is not None and on.config.steps == default_refine_config().steps
    both = refine_plan("auto", RECORDED, {"steps": 100, "ensemble": "min"}, {"steps": 50}, seed=0)
    assert both is not None and both.source == "active version + settings + job"
    assert both.config.steps == 50 and both.config.critic_weight == 0.0025
    assert both.ensemble == "min"


@pytest.mark.parametrize(
    ("settings", "job", "message"),
    [
        ({"stepz": 5}, None, "unknown refine_overrides field 'stepz'"),
        ({}, {"steps": 1.5}, "payload refine steps must be an integer"),
        ({}, {"critic_weight": "high"}, "payload refine critic_weight must be a number"),
        ({}, {"ensemble": "max"}, "payload refine ensemble must be one of min, mean"),
        ({}, {"finger_clearance": 1}, "finger_clearance must be true or false"),
        ({}, {"steps": 0}, "refinement needs steps >= 1"),
        ({}, "yes", "payload refine must be true, false or an object"),
    ],
)
def test_bad_refine_settings_name_the_field(
    settings: dict[str, Any], job: object, message: str
) -> None:
    with pytest.raises(ValueError, match=message):
        refine_plan("always", None, settings, job, seed=0)


def test_a_recorded_refinement_that_no_longer_fits_is_refused() -> None:
    with pytest.raises(ValueError, match="the active version's refinement steps"):
        refine_plan("auto", {**RECORDED, "steps": "many"}, {}, None, seed=0)


def test_trainer_settings_check_the_refine_fields_at_start() -> None:
    with pytest.raises(ValidationError, match="unknown refine_overrides field"):
        TrainerSettings(refine_overrides={"bogus": 1})
    with pytest.raises(ValidationError, match="refine"):
        TrainerSettings(refine="sometimes")
    assert TrainerSettings().refine == "auto"


def test_config_overrides_check_types_of_any_config() -> None:
    assert config_overrides(TrainConfig, {"max_epochs": 5, "beta": 1}, "x") == {
        "max_epochs": 5,
        "beta": 1.0,
    }
    with pytest.raises(ValueError, match="x beta must be a number"):
        config_overrides(TrainConfig, {"beta": float("nan")}, "x")


def test_the_shipped_decoders_are_retrained_the_way_they_were_made() -> None:
    # The three shipped decoders (session 26) are refined.
    for name in ("pulley", "bent_pipe", "cinder_block"):
        shipped = refinement_record((MODELS_DIR / f"{name}.onnx").read_bytes())
        assert shipped is not None, name
        plan = refine_plan("auto", shipped, {}, None, seed=0)
        assert plan is not None and plan.source == "active version"
        assert plan.config.critic_weight == shipped["critic_weight"] == 0.004
        assert (plan.ensemble, plan.finger_clearance) == ("min", True)
    assert refine_plan("auto", None, {}, None, seed=0) is None  # unrefined: retrained so
    # They also trained on verified grasps, and a retrain does too (with its own seed).
    for name in ("pulley", "bent_pipe", "cinder_block"):
        found = verified_record((MODELS_DIR / f"{name}.onnx").read_bytes())
        assert found is not None and found["grasps"] > 0, name
    record = verified_record((MODELS_DIR / "bent_pipe.onnx").read_bytes())
    assert record is not None
    config = verified_plan(record, None, seed=4)
    assert config is not None and config.primitive_repeat == 6 and config.seed == 4
    assert verified_plan(record, False, seed=4) is None
    assert verified_plan(None, None, seed=4) is None
    assert verified_plan(None, {"max_grasps": 10}, seed=4) == VerifiedConfig(max_grasps=10, seed=4)
    # A model whose metadata records none (an evaluator here), or none at all: None.
    assert verified_record((MODELS_DIR / "pulley.evaluator.onnx").read_bytes()) is None
    assert verified_record(None) is None
    with pytest.raises(ValueError, match="unknown verified field 'repeat'"):
        verified_plan(record, {"repeat": 2}, seed=0)
    with pytest.raises(ValueError, match="true, false or an object"):
        verified_plan(record, "yes", seed=0)


def test_a_mined_refinement_is_retrained_with_its_rounds() -> None:
    mined = {**RECORDED, "mining": {"rounds": 3, "samples": 400, "chosen_round": 2}}
    plan = refine_plan("auto", mined, {}, None, seed=0)
    assert plan is not None and plan.source == "active version"
    assert (plan.rounds, plan.round_samples) == (3, 400)
    assert plan.to_json()["rounds"] == 3
    fewer = refine_plan("auto", mined, {"rounds": 1}, {"round_samples": 50}, seed=0)
    assert fewer is not None and (fewer.rounds, fewer.round_samples) == (1, 50)
    single = refine_plan("auto", RECORDED, {}, None, seed=0)
    assert single is not None and (single.rounds, single.round_samples) == (0, 600)
    with pytest.raises(ValueError, match="payload refine rounds must be an integer >= 0"):
        refine_plan("auto", mined, {}, {"rounds": -1}, seed=0)
    with pytest.raises(ValueError, match="round_samples must be an integer >= 1"):
        refine_plan("auto", mined, {"round_samples": True}, None, seed=0)
