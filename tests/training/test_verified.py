"""Verified grasps (`training.verified`, `train --verified-trials`): successful trials that
are not near-copies join the primitives as training rows; reconstruction is still measured
on the primitives alone, and what was used is recorded in the checkpoint, the ONNX metadata
and the model card."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from grasp import quaternion as quat
from tests.training.factories import pulley_primitives, pulley_primitives_csv, tiny_train_config
from training.cli import main
from training.export import read_metadata
from training.outcomes import labelled_from_arrays, write_labelled_csv
from training.train import reconstruction_metrics, train
from training.verified import (
    VERIFIED_TYPE,
    VerifiedConfig,
    training_rows,
    verified_config_from,
    verified_grasps,
)


def _turned(grasps: np.ndarray, degrees: float) -> np.ndarray:
    """`grasps` turned about the pulley's axle (z of F_obj) by `degrees`."""
    turn = quat.from_axis_angle([0.0, 0.0, 1.0], math.radians(degrees))
    out = grasps.copy()
    out[:, :3] = np.array([quat.rotate(turn, p) for p in grasps[:, :3]])
    out[:, 3:7] = quat.canonical(np.array([quat.multiply(turn, q) for q in grasps[:, 3:7]]))
    return out


def _trials() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pulley trials: copies of the test primitives (succeeded), the primitives 1 mm off
    (succeeded: near-copies), the primitives turned 15 degrees about the axle twice over
    (succeeded: new grasps, each pair a near-copy of the other) and turned 7.5 degrees
    (failed)."""
    prims = pulley_primitives()
    shifted = prims.grasps.copy()
    shifted[:, 0] += 0.001
    new = _turned(prims.grasps, 15.0)
    grasps = np.vstack([prims.grasps, shifted, new, new, _turned(prims.grasps, 7.5)])
    planes = np.vstack([prims.planes] * 5)
    poses = np.concatenate([prims.stable_poses] * 5)
    n = len(prims)
    success = np.concatenate([np.ones(4 * n, bool), np.zeros(n, bool)])
    return grasps, planes, poses, success


def test_only_successes_that_are_not_near_copies_are_kept() -> None:
    prims = pulley_primitives()
    grasps, planes, poses, success = _trials()
    trials = labelled_from_arrays(grasps, planes, success, stable_poses=poses)
    verified = verified_grasps(trials, prims, VerifiedConfig(seed=3))
    n = len(prims)
    assert verified.successes == 4 * n
    assert len(verified) == n  # one of each turned pair; no copy, no shifted, no failure
    expected = _turned(prims.grasps, 15.0)
    order = np.lexsort(verified.grasps.T[::-1])
    assert np.allclose(verified.grasps[order], expected[np.lexsort(expected.T[::-1])], atol=1e-9)
    # Seeded: the same seed keeps the same rows, and a cap keeps that many.
    again = verified_grasps(trials, prims, VerifiedConfig(seed=3))
    assert again.sha256 == verified.sha256
    capped = verified_grasps(trials, prims, VerifiedConfig(seed=3, max_grasps=5))
    assert len(capped) == 5
    # With no tolerance nothing is a near-copy but exact copies are still other rows.
    loose = verified_grasps(trials, prims, VerifiedConfig(min_distance_m=0.0))
    assert len(loose) == 4 * n


def test_training_rows_repeat_the_primitives_then_add_the_verified_grasps() -> None:
    prims = pulley_primitives()
    grasps, planes, poses, success = _trials()
    trials = labelled_from_arrays(grasps, planes, success, stable_poses=poses)
    verified = verified_grasps(trials, prims, VerifiedConfig(primitive_repeat=3))
    rows = training_rows(prims, verified)
    n, m = len(prims), len(verified)
    assert len(rows) == 3 * n + m
    assert np.array_equal(rows.grasps[:n], prims.grasps)
    assert np.array_equal(rows.grasps[2 * n : 3 * n], prims.grasps)
    assert np.array_equal(rows.grasps[3 * n :], verified.grasps)
    assert rows.grasp_types[3 * n :] == (VERIFIED_TYPE,) * m
    assert training_rows(prims, None) is prims
    assert verified_config_from(verified.record()) == verified.config
    with pytest.raises(ValueError, match="primitive_repeat"):
        verified_grasps(trials, prims, VerifiedConfig(primitive_repeat=0))


def test_training_with_verified_grasps_measures_the_primitives_and_records_them() -> None:
    prims = pulley_primitives()
    grasps, planes, poses, success = _trials()
    trials = labelled_from_arrays(grasps, planes, success, stable_poses=poses)
    verified = verified_grasps(trials, prims)
    config = tiny_train_config(max_epochs=20)
    plain = train(prims, config)
    result = train(prims, config, verified=verified)
    assert result.verified is verified
    assert result.n_train == len(prims)
    assert result.primitives_sha256 == plain.primitives_sha256 == prims.sha256
    # The metrics are those of the primitives, not of the verified rows.
    again = reconstruction_metrics(result.model, result.normalizer, prims)
    assert result.metrics["pos_err_m"] == pytest.approx(again["pos_err_m"])
    assert result.checkpoint["verified"] == verified.record()
    # Other rows train another model.
    assert any(
        not torch.equal(v, plain.model.state_dict()[k])
        for k, v in result.model.state_dict().items()
    )


def test_train_with_verified_trials_records_them(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    grasps, planes, poses, success = _trials()
    trials_csv = tmp_path / "trials.csv"
    write_labelled_csv(
        trials_csv, labelled_from_arrays(grasps, planes, success, stable_poses=poses)
    )
    out = tmp_path / "pulley.onnx"
    argv = [
        "train", "--object", "pulley",
        "--primitives", str(pulley_primitives_csv(tmp_path / "p.csv")),
        "--out", str(out), "--epochs", "20", "--params", "2000", "--quiet",
        "--verified-trials", str(trials_csv), "--primitive-repeat", "2",
    ]  # fmt: skip
    assert main(argv) == 0
    line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    record = line["verified"]
    assert record["grasps"] == len(pulley_primitives())
    assert record["config"]["primitive_repeat"] == 2
    assert json.loads(out.with_suffix(".json").read_text())["verified"] == record
    assert json.loads(read_metadata(out)["verified"]) == record


def test_verified_options_without_usable_trials_are_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    csv = str(pulley_primitives_csv(tmp_path / "p.csv"))
    out = str(tmp_path / "x.onnx")
    code = main(["train", "--object", "pulley", "--primitives", csv, "--out", out,
                 "--primitive-repeat", "3"])  # fmt: skip
    assert code == 2
    assert "--primitive-repeat needs --verified-trials" in capsys.readouterr().err
    prims = pulley_primitives()  # trials that only repeat the primitives: nothing new
    copies = tmp_path / "copies.csv"
    write_labelled_csv(
        copies,
        labelled_from_arrays(prims.grasps, prims.planes, np.ones(len(prims), bool),
                             stable_poses=prims.stable_poses),
    )  # fmt: skip
    code = main(["train", "--object", "pulley", "--primitives", csv, "--out", out,
                 "--verified-trials", str(copies)])  # fmt: skip
    assert code == 2
    assert "no successful trial that is not a near-copy" in capsys.readouterr().err
    assert not Path(out).exists()
