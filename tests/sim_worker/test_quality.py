"""Grasp quality: the share of perturbed trials that succeed."""

from __future__ import annotations

import pytest

from grasp.vector import Grasp
from sim_worker.quality import perturbations, robustness, robustness_with
from sim_worker.trial import TrialRunner
from tests.sim_worker.conftest import GOOD_BOX_GRASP, box_object


def test_a_good_grasp_is_robust_and_a_missed_one_is_not() -> None:
    runner = TrialRunner(box_object())
    assert robustness_with(runner, 0, Grasp.parse(GOOD_BOX_GRASP), k=4) == 1.0
    assert robustness_with(runner, 0, Grasp.parse("0.2,0,0.045,1,0,0,0,0"), k=4) == 0.0


def test_an_off_centre_grasp_is_less_robust() -> None:
    # Top-down, 16 mm off the box's centre along x: the grip is lopsided and the box edge
    # close to the approaching fingers, so small shifts of the box decide (8 perturbed
    # trials: 1.0 at 11 mm off, 0.875 at 14, 0.5 at 16, 0.25 at 18, none at 19).
    obj = box_object()
    scores = {
        x: robustness(obj, 0, Grasp.from_vector([x, 0, 0.045, 1, 0, 0, 0, 0]), k=8)
        for x in (0.0, 0.016)
    }
    assert scores[0.0] == 1.0
    assert 0.0 < scores[0.016] < 1.0


def test_robustness_is_seeded() -> None:
    assert perturbations(4, seed=1) == perturbations(4, seed=1)
    assert perturbations(4, seed=1) != perturbations(4, seed=2)
    with pytest.raises(ValueError):
        robustness(box_object(), 0, Grasp.parse(GOOD_BOX_GRASP), k=0)
