"""The exported ONNX decoder, as the service will load it."""

from __future__ import annotations

import copy
import json
import math
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import torch

from training.dataset import canonical_quaternions
from training.export import ExportError, export_decoder, read_metadata
from training.model import PhysicalDecoder
from training.train import TrainResult

REQUIRED_METADATA = (
    "object_id",
    "model_version",
    "latent_size",
    "beta",
    "metrics",
    "primitives_sha256",
    "seed",
    "param_count",
    "created_at",
    "kind",
)


def _inputs(n: int, latent: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    z = (2.0 * rng.standard_normal((n, latent))).astype(np.float32)
    normals = rng.standard_normal((n, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    planes = np.column_stack([normals, rng.uniform(-0.05, 0.1, n)]).astype(np.float32)
    return z, planes


def _reference(result: TrainResult, z: np.ndarray, planes: np.ndarray) -> np.ndarray:
    """The trained model decoded in torch, de-normalised in numpy: the function the graph
    must compute."""
    unit = planes / np.linalg.norm(planes[:, :3], axis=1, keepdims=True)
    with torch.no_grad():
        y = result.model.decode(
            torch.from_numpy(z),
            torch.tensor(result.normalizer.planes_to_model(unit), dtype=torch.float32),
        )
    out = result.normalizer.grasps_from_model(y.double().numpy())
    out[:, 3:7] = canonical_quaternions(out[:, 3:7])
    return out


@pytest.fixture(scope="module")
def exported(tiny_result: TrainResult, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("models") / "synthetic.onnx"
    export_decoder(
        tiny_result, path, "synthetic", created_at=datetime(2025, 1, 2, 3, 4, 5, tzinfo=UTC)
    )
    return path


@pytest.mark.parametrize("batch", [1, 64])
def test_onnxruntime_agrees_with_torch(
    exported: Path, tiny_result: TrainResult, batch: int
) -> None:
    session = ort.InferenceSession(str(exported), providers=["CPUExecutionProvider"])
    z, planes = _inputs(batch, tiny_result.model_args.latent_size, seed=batch)
    (got,) = session.run(["grasp"], {"z": z, "plane": planes})
    assert got.shape == (batch, 8) and got.dtype == np.float32
    assert np.abs(got - _reference(tiny_result, z, planes)).max() < 1e-5
    with torch.no_grad():
        serving = PhysicalDecoder(tiny_result.model, tiny_result.normalizer).eval()
        in_torch = serving(torch.from_numpy(z), torch.from_numpy(planes)).numpy()
    assert np.abs(got - in_torch).max() < 1e-5


def test_outputs_are_valid_grasps_in_physical_units(
    exported: Path, tiny_result: TrainResult
) -> None:
    session = ort.InferenceSession(str(exported), providers=["CPUExecutionProvider"])
    z, planes = _inputs(1000, tiny_result.model_args.latent_size, seed=7)
    z *= 3.0  # far into the tails as well
    (got,) = session.run(["grasp"], {"z": z, "plane": planes})
    assert np.all(np.isfinite(got))
    assert np.allclose(np.linalg.norm(got[:, 3:7], axis=1), 1.0, atol=1e-5)
    assert np.all(got[:, 6] >= 0.0)
    assert np.all((got[:, 7] >= 0.0) & (got[:, 7] <= math.pi / 2))
    norm = tiny_result.normalizer
    assert np.all(got[:, :3] >= np.asarray(norm.position_low) - 1e-6)
    assert np.all(got[:, :3] <= np.asarray(norm.position_high) + 1e-6)
    # A table plane given with a non-unit normal is the same table.
    (scaled,) = session.run(["grasp"], {"z": z, "plane": 2.5 * planes})
    assert np.abs(scaled - got).max() < 1e-5


def test_metadata_and_model_card(exported: Path, tiny_result: TrainResult) -> None:
    meta = read_metadata(exported)
    session = ort.InferenceSession(str(exported), providers=["CPUExecutionProvider"])
    assert dict(session.get_modelmeta().custom_metadata_map) == meta
    assert set(REQUIRED_METADATA) <= set(meta)
    assert meta["kind"] == "decoder" and meta["object_id"] == "synthetic"
    assert meta["latent_size"] == str(tiny_result.model_args.latent_size)
    assert float(meta["beta"]) == tiny_result.config.beta
    assert int(meta["param_count"]) == tiny_result.param_count
    assert meta["primitives_sha256"] == tiny_result.primitives_sha256
    assert meta["created_at"] == "2025-01-02T03:04:05Z"
    assert meta["model_version"] == f"20250102T030405Z-{tiny_result.primitives_sha256[:8]}"
    assert json.loads(meta["metrics"])["pos_err_m"] == tiny_result.metrics["pos_err_m"]
    inputs = {i.name: i.shape for i in session.get_inputs()}
    assert inputs == {"z": ["N", tiny_result.model_args.latent_size], "plane": ["N", 4]}

    card = json.loads(exported.with_suffix(".json").read_text())
    assert card["metrics"] == tiny_result.metrics
    assert card["primitives_sha256"] == tiny_result.primitives_sha256
    assert card["seed"] == 0 and card["param_count"] == tiny_result.param_count
    assert card["train_seconds"] > 0 and card["hyperparameters"]["beta"] == 5e-4
    assert card["onnx_file"] == "synthetic.onnx"
    for published in (exported, exported.with_suffix(".json")):
        assert published.stat().st_mode & 0o777 == 0o644  # readable by the service's user


def test_a_broken_model_leaves_nothing_half_written(
    tmp_path: Path, exported: Path, tiny_result: TrainResult
) -> None:
    target = tmp_path / "synthetic.onnx"
    target.write_bytes(exported.read_bytes())
    before = target.read_bytes()
    broken = copy.copy(tiny_result)
    broken.model = copy.deepcopy(tiny_result.model)
    with torch.no_grad():
        for parameter in broken.model.dec_main.parameters():
            parameter.fill_(float("nan"))
    with pytest.raises(ExportError, match="NaN"):
        export_decoder(broken, target, "synthetic")
    assert target.read_bytes() == before  # the previous model still serves
    with pytest.raises(ExportError):
        export_decoder(broken, tmp_path / "fresh.onnx", "synthetic")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["synthetic.onnx"]


def test_a_failed_write_removes_its_temporary_file(tmp_path: Path) -> None:
    from training.export import _write_atomic

    occupied = tmp_path / "model.onnx"
    occupied.mkdir()  # a directory where the file should go: the rename fails
    (occupied / "keep").write_text("x")
    with pytest.raises(OSError):
        _write_atomic(occupied, b"onnx bytes")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.onnx"]
    assert (occupied / "keep").read_text() == "x"
