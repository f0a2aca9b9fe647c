"""Critic refinement (`training.refine`, `train --critic-trials`): the decoder's prior
samples move towards what the critic scores well, the primitives are still reproduced,
and the refinement is recorded in the checkpoint, the ONNX metadata and the model card."""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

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
from training.dataset import load_primitives
from training.evaluate import EvaluationError, OnnxDecoder, recomputed_training_metrics
from training.evaluator import CalibratedEvaluator, Calibration, EvaluatorArgs, EvaluatorNet
from training.export import read_metadata
from training.refine import (
    CoverageTargets,
    EnsembleCritic,
    coverage_loss,
    critic_loss,
    critic_score,
    default_refine_config,
    refine,
)
from training.train import train


class SideCritic(torch.nn.Module):
    """Scores a grasp high only on one side of the pulley (x above 5 mm). The test
    primitives lie on a 12 mm ring about the axle, a third of them on that side: the critic's
    mean score rises only if the prior samples move there."""

    def forward(self, grasp: torch.Tensor, plane: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid((grasp[:, 0] - 0.005) / 0.002)


def _planes() -> np.ndarray:
    return np.array([pose.plane for pose in load_asset("pulley").stable_poses])


def test_critic_loss_is_zero_at_the_target_and_grows_below_it() -> None:
    scores = torch.tensor([0.95, 0.91, 0.5, 0.1])
    assert float(critic_loss(scores[:2], 0.9)) == 0.0
    assert float(critic_loss(scores[2:3], 0.9)) == pytest.approx(np.log(0.9 / 0.5), rel=1e-5)
    assert float(critic_loss(scores[3:], 0.9)) > float(critic_loss(scores[2:3], 0.9))


def _unit(rows: list[list[float]]) -> torch.Tensor:
    return torch.nn.functional.normalize(torch.tensor(rows, dtype=torch.float32), dim=1)


def test_coverage_loss_pulls_only_each_primitives_nearest_sample_of_its_own_pose() -> None:
    upright = [0.0, 0.0, 0.0, 1.0]
    targets = torch.tensor([[0.0, 0.0, 0.1], [0.05, 0.0, 0.1]])
    target_q, target_poses = _unit([upright, upright]), torch.tensor([0, 1])
    # Sample 0 sits on primitive 0 (pose 0); sample 1 sits on primitive 1 but is of pose 0;
    # sample 2 (pose 1) is 3 cm from primitive 1; sample 3 (pose 1) 6 cm.
    positions = torch.tensor(
        [[0.0, 0.0, 0.1], [0.05, 0.0, 0.1], [0.08, 0.0, 0.1], [0.11, 0.0, 0.1]],
        requires_grad=True,
    )
    quaternions = _unit([upright] * 4)
    poses = torch.tensor([0, 0, 1, 1])
    loss = coverage_loss(positions, quaternions, poses, targets, target_q, target_poses, 0.5)
    # Primitive 0 is covered; primitive 1's nearest of its pose is 3 cm off: (3/2)^2 - 0.5.
    assert float(loss.detach()) == pytest.approx((2.25 - 0.5) / 2, rel=1e-5)
    loss.backward()
    assert positions.grad is not None
    moved = positions.grad.abs().sum(dim=1)
    assert float(moved[2]) > 0 and float(moved[0]) == float(moved[1]) == float(moved[3]) == 0
    # A turn of 20 degrees costs as much as 2 cm (both reach the tolerance, d = 1).
    half = np.radians(10.0)
    turned = _unit([[0.0, 0.0, float(np.sin(half)), float(np.cos(half))]])
    one = (targets[:1], target_q[:1], target_poses[:1], 0.0)
    at_angle = coverage_loss(targets[:1], turned, poses[:1], *one)
    at_distance = coverage_loss(targets[:1] + torch.tensor([0.02, 0.0, 0.0]), target_q[:1],
                                poses[:1], *one)  # fmt: skip
    assert float(at_angle) == pytest.approx(1.0, rel=1e-4)
    assert float(at_distance) == pytest.approx(1.0, rel=1e-4)


def test_the_ensemble_critic_scores_by_its_most_doubtful_member_or_their_mean() -> None:
    torch.manual_seed(0)
    args = EvaluatorArgs()
    net = EvaluatorNet(
        args, torch.zeros(3), torch.zeros(args.n_features), torch.ones(args.n_features)
    )
    evaluator = CalibratedEvaluator(net, Calibration(slope=1.5, intercept=-0.3))
    primitives = pulley_primitives()
    grasp = torch.tensor(primitives.grasps, dtype=torch.float32)
    plane = torch.tensor(primitives.planes, dtype=torch.float32)
    with torch.no_grad():
        served = evaluator(grasp, plane)
        mean = EnsembleCritic(evaluator, "mean")(grasp, plane)
        low = EnsembleCritic(evaluator, "min")(grasp, plane)
        features = net.features(grasp, plane)
        each = torch.stack([torch.sigmoid(1.5 * m(features)[:, 0] - 0.3) for m in net.members])
    torch.testing.assert_close(mean, served)
    torch.testing.assert_close(low, each.amin(dim=0))
    assert bool((low <= mean + 1e-6).all()) and bool((low < mean - 1e-3).any())
    with pytest.raises(ValueError, match="reduction"):
        EnsembleCritic(evaluator, "max")


def test_refinement_moves_the_prior_towards_the_critic_and_records_it() -> None:
    primitives = pulley_primitives()
    result = train(primitives, tiny_train_config(max_epochs=60))
    stage_one = {k: v.clone() for k, v in result.checkpoint["model"].items()}
    critic, planes = SideCritic(), _planes()
    before = critic_score(result, critic, planes, samples=1024, seed=0)
    config = default_refine_config()
    steps: list[tuple[int, int]] = []
    refined = refine(
        result,
        primitives,
        critic,
        planes,
        type(config)(steps=150, critic_weight=0.05, learning_rate=3e-3),
        critic_info={"name": "side"},
        on_step=lambda done, total: steps.append((done, total)),
    )
    assert steps == [(i, 150) for i in range(1, 151)]  # what a job's progress is made of
    after = critic_score(refined, critic, planes, samples=1024, seed=0)
    assert after > before + 0.1, (before, after)
    record = refined.refinement
    assert record is not None and record["critic"] == {"name": "side"}
    assert record["critic_score_before"] == pytest.approx(before, abs=1e-3)
    assert record["critic_score_after"] == pytest.approx(after, abs=1e-3)
    # The checkpoint holds the refined weights; the metrics are measured again.
    changed = [
        k for k, v in refined.checkpoint["model"].items() if not torch.equal(v, stage_one[k])
    ]
    assert changed
    # The paper's terms stay: the primitives are still decoded near where they were.
    assert refined.metrics["pos_err_m"] < max(3 * result.metrics["pos_err_m"], 0.01)


def _refined_side(critic_weight: float) -> dict[str, Any]:
    """The refinement record of a tiny pulley model refined with `SideCritic`."""
    primitives = pulley_primitives()
    result = refine(
        train(primitives, tiny_train_config(max_epochs=60)),
        primitives,
        SideCritic(),
        _planes(),
        type(default_refine_config())(steps=150, critic_weight=critic_weight, learning_rate=3e-3),
    )
    assert result.refinement is not None
    return result.refinement


def test_without_the_critic_term_refinement_does_not_chase_it() -> None:
    chased, ignored = _refined_side(0.05), _refined_side(0.0)
    assert chased["critic_score_after"] > ignored["critic_score_after"] + 0.1


@torch.no_grad()
def _uncovered(result: Any, primitives: Any) -> float:
    """Mean over the primitives of `coverage_loss`'s distance (margin 0) to the nearest of
    256 prior samples decoded on their own stable pose (seeded)."""
    targets = CoverageTargets.of(primitives, result.normalizer, 256)
    z = torch.randn(targets.sample_planes.shape[0], result.model_args.latent_size,
                    generator=torch.Generator().manual_seed(5))  # fmt: skip
    result.model.eval()
    return float(targets.loss(result.model, result.normalizer, z, 0.0))


def test_the_coverage_term_brings_prior_samples_near_every_primitive() -> None:
    primitives = pulley_primitives()
    base = train(primitives, tiny_train_config(max_epochs=60))
    uncovered = {}
    for weight in (0.0, 0.05):
        config = type(default_refine_config())(
            steps=150, critic_weight=0.0, coverage_weight=weight, learning_rate=3e-3
        )
        refined = refine(copy.deepcopy(base), primitives, SideCritic(), _planes(), config)
        assert refined.refinement is not None
        assert refined.refinement["coverage_weight"] == weight
        uncovered[weight] = _uncovered(refined, primitives)
    assert uncovered[0.05] < 0.7 * uncovered[0.0], uncovered


def test_train_with_critic_trials_refines_and_records_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "pulley.onnx"
    argv = [
        "train", "--object", "pulley",
        "--primitives", str(pulley_primitives_csv(tmp_path / "p.csv")),
        "--out", str(out), "--epochs", "30", "--params", "2000", "--quiet",
        "--critic-trials", str(pulley_trials_csv(tmp_path / "trials.csv")), "--refine-steps", "20",
        "--coverage-weight", "0.01", "--checkpoint", str(tmp_path / "pulley.pt"),
    ]  # fmt: skip
    assert main(argv) == 0
    line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    record = line["refinement"]
    assert record["steps"] == 20 and record["critic"]["trials"] == 96
    assert record["coverage_weight"] == 0.01
    assert record["critic"]["ensemble"] == "min"
    assert record["critic"]["files"] == [str(tmp_path / "trials.csv")]
    card = json.loads(out.with_suffix(".json").read_text())
    assert card["refinement"] == record
    assert json.loads(read_metadata(out)["refinement"]) == record
    checkpoint = torch.load(tmp_path / "pulley.pt", weights_only=True)
    assert checkpoint["refinement"] == record
    # `evaluate --checkpoint` recomputes the training metrics from it, for its own decoder
    # only: beside another one's trials they were reported as that decoder's.
    primitives = load_primitives(tmp_path / "p.csv")
    metrics = recomputed_training_metrics(tmp_path / "pulley.pt", primitives, OnnxDecoder.load(out))
    assert metrics["pos_err_m"] > 0
    shipped = OnnxDecoder.load(Path(__file__).resolve().parents[2] / "models_onnx" / "pulley.onnx")
    with pytest.raises(EvaluationError, match="pulley.pt is not the checkpoint of"):
        recomputed_training_metrics(tmp_path / "pulley.pt", primitives, shipped)


def test_refinement_options_without_trials_or_geometry_are_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    csv = str(pulley_primitives_csv(tmp_path / "p.csv"))
    out = str(tmp_path / "x.onnx")
    code = main(["train", "--object", "pulley", "--primitives", csv, "--out", out,
                 "--critic-weight", "0.01"])  # fmt: skip
    assert code == 2
    assert "--critic-weight needs --critic-trials" in capsys.readouterr().err
    for option, value in (("--critic-ensemble", "mean"), ("--coverage-weight", "0.001")):
        code = main(["train", "--object", "pulley", "--primitives", csv, "--out", out,
                     option, value])  # fmt: skip
        assert code == 2
        assert f"{option} needs --critic-trials" in capsys.readouterr().err
    trials = str(pulley_trials_csv(tmp_path / "trials.csv"))
    code = main(["train", "--object", "widget", "--primitives", csv, "--out", out,
                 "--critic-trials", trials])  # fmt: skip
    assert code == 2
    assert "bundled asset" in capsys.readouterr().err
    one_class = tmp_path / "successes.csv"
    rows = Path(trials).read_text().splitlines()
    successes = [r for r in rows[1:] if r.endswith(",1,success")]
    one_class.write_text("\n".join([rows[0], *successes]) + "\n")
    code = main(["train", "--object", "pulley", "--primitives", csv, "--out", out,
                 "--critic-trials", str(one_class)])  # fmt: skip
    assert code == 2
    assert "no critic can be fitted" in capsys.readouterr().err
    assert not Path(out).exists()
