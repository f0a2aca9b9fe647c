"""Refinement rounds measured by the real trial (`training.mining`, `train --critic-rounds`):
each round's prior samples go through MuJoCo, their outcomes teach the next critic, and the
kept decoder is the best measured one that passes the reconstruction gates."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from grasp.objects import load_asset
from tests.training.factories import (
    pulley_primitives,
    pulley_primitives_csv,
    pulley_trials_csv,
    tiny_train_config,
)
from training.cli import main
from training.evaluate import coverage_and_novelty
from training.export import read_metadata
from training.mining import Measured, _sliced_coverage, choose, prior_samples
from training.outcomes import SAMPLE, labelled_from_arrays, load_labelled_csv
from training.train import train


def test_the_best_gated_candidate_is_chosen_and_the_best_share_when_none_passes() -> None:
    gated = [Measured(0, 0.70, True), Measured(1, 0.80, False), Measured(2, 0.72, True)]
    assert choose(gated).round == 2
    assert choose([Measured(0, 0.6, False), Measured(1, 0.65, False)]).round == 1
    assert choose([Measured(0, 0.7, True), Measured(1, 0.7, True)]).round == 0  # the earliest
    with pytest.raises(ValueError):
        choose([])


def test_coverage_200_is_the_mean_over_slices_an_evaluation_would_see() -> None:
    primitives = pulley_primitives()
    rows = np.resize(np.arange(len(primitives)), 400)
    grasps, planes = primitives.grasps[rows], primitives.planes[rows]
    success = np.zeros(400, dtype=bool)
    success[:200] = True  # the first slice replays primitives and succeeds, the second fails
    trials = labelled_from_arrays(
        grasps, planes, success, stable_poses=primitives.stable_poses[rows]
    )
    first, _ = coverage_and_novelty(grasps[:200], primitives.stable_poses[rows[:200]], primitives)
    assert first > 0.5
    assert _sliced_coverage(trials, primitives, 200) == pytest.approx(first / 2)
    # All 400 read as one set give the first slice's coverage: twice the sliced figure.
    assert coverage_and_novelty(grasps[success], primitives.stable_poses[rows][success],
                                primitives)[0] == pytest.approx(first)  # fmt: skip
    assert _sliced_coverage(trials, primitives, 401) is None


def test_prior_samples_are_seeded_valid_and_spread_over_the_stable_poses() -> None:
    result = train(pulley_primitives(), tiny_train_config(max_epochs=20))
    obj = load_asset("pulley")
    poses, planes, grasps = prior_samples(result, obj, 9, seed=5)
    again = prior_samples(result, obj, 9, seed=5)[2]
    other = prior_samples(result, obj, 9, seed=6)[2]
    assert torch.equal(torch.tensor(grasps), torch.tensor(again))
    assert not torch.equal(torch.tensor(grasps), torch.tensor(other))
    assert sorted(set(poses.tolist())) == [p.index for p in obj.stable_poses]
    for pose, plane in zip(poses, planes, strict=True):
        assert plane.tolist() == list(obj.stable_pose(int(pose)).plane)
    norms = (grasps[:, 3:7] ** 2).sum(axis=1)
    assert abs(norms - 1.0).max() < 1e-9 and (grasps[:, 6] >= 0).all()


def test_rounds_run_through_the_trial_teach_the_next_critic_and_are_recorded(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out, mined = tmp_path / "pulley.onnx", tmp_path / "mined.csv"
    samples = 6
    argv = [
        "train", "--object", "pulley",
        "--primitives", str(pulley_primitives_csv(tmp_path / "p.csv")),
        "--out", str(out), "--epochs", "30", "--params", "2000", "--quiet",
        "--critic-trials", str(pulley_trials_csv(tmp_path / "trials.csv")),
        "--refine-steps", "10", "--critic-rounds", "1", "--round-samples", str(samples),
        "--workers", "1", "--save-mined", str(mined),
    ]  # fmt: skip
    assert main(argv) == 0
    record = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["refinement"]
    mining = record["mining"]
    rounds = mining["rounds_run"]
    assert [r["round"] for r in rounds] == [0, 1]
    assert [r["latent_seed"] for r in rounds] == [1000, 1001]
    # The second critic was fitted on the first round's trials too.
    assert rounds[0]["critic"]["trials"] == 96
    assert rounds[1]["critic"]["trials"] == 96 + samples
    assert rounds[1]["critic"]["outcomes_sha256"] != rounds[0]["critic"]["outcomes_sha256"]
    for r in rounds:
        assert r["trials"] == samples and sum(r["reasons"].values()) == samples
        assert r["success_share"] == round(r["reasons"].get("success", 0) / samples, 4)  # 4 places
        assert 0.0 <= r["coverage"] <= 1.0
    chosen = choose([Measured(r["round"], r["success_share"], r["passed_gates"]) for r in rounds])
    assert mining["chosen_round"] == chosen.round
    critic = {k: v for k, v in record["critic"].items() if k != "files"}
    assert critic == rounds[chosen.round]["critic"]
    assert record["critic"]["files"] == [str(tmp_path / "trials.csv")]

    assert sorted(p.name for p in tmp_path.iterdir() if "mined" in p.name) == ["mined.csv"]
    saved = load_labelled_csv(mined)
    assert len(saved) == 2 * samples and set(saved.origins) == {SAMPLE}
    assert int(saved.success.sum()) == sum(r["reasons"].get("success", 0) for r in rounds)
    card = json.loads(out.with_suffix(".json").read_text())
    assert card["refinement"] == record
    assert json.loads(read_metadata(out)["refinement"])["mining"]["chosen_round"] == chosen.round


def test_round_options_need_rounds_and_trials(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    csv = str(pulley_primitives_csv(tmp_path / "p.csv"))
    out = str(tmp_path / "x.onnx")
    base = ["train", "--object", "pulley", "--primitives", csv, "--out", out]
    assert main([*base, "--critic-rounds", "2"]) == 2
    assert "--critic-rounds needs --critic-trials" in capsys.readouterr().err
    trials = str(pulley_trials_csv(tmp_path / "trials.csv"))
    assert main([*base, "--critic-trials", trials, "--round-samples", "10"]) == 2
    assert "need --critic-rounds" in capsys.readouterr().err
    assert not Path(out).exists()


def test_each_round_hands_over_the_trials_run_so_far(tmp_path: Path) -> None:
    from dataclasses import replace

    from training.evaluator import default_evaluator_config
    from training.mining import MinedRound, MiningConfig, refine_with_mining
    from training.refine import default_refine_config

    primitives = pulley_primitives()
    base = train(primitives, tiny_train_config(max_epochs=20))
    trials = load_labelled_csv(pulley_trials_csv(tmp_path / "trials.csv"))
    before = {k: v.clone() for k, v in base.model.state_dict().items()}
    handed: list[MinedRound] = []
    kept, mined = refine_with_mining(
        base,
        primitives,
        load_asset("pulley"),
        trials,
        default_evaluator_config(),
        replace(default_refine_config(), steps=5),
        MiningConfig(rounds=1, samples=3, workers=1),
        on_round=handed.append,
    )
    assert [r.round for r in handed] == [0, 1] and len(mined) == 6
    assert [len(r.so_far) for r in handed] == [3, 6]
    for r in handed:  # each round's trials with their full records, in order
        assert len(r.trials) == len(r.outcomes) == 3
        assert all(o is not None for o in r.outcomes)
        assert [o.reason for o in r.outcomes if o is not None] == list(r.trials.reasons)
        assert all(o.lift_height_m >= 0.0 for o in r.outcomes if o is not None)
    assert kept.refinement is not None and len(kept.refinement["mining"]["rounds_run"]) == 2
    # `base` is left as it was: each round refines a copy.
    assert base.refinement is None
    assert all(torch.equal(v, before[k]) for k, v in base.model.state_dict().items())
    assert any(not torch.equal(v, before[k]) for k, v in kept.model.state_dict().items())
