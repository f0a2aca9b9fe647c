"""ONNX export of the HGG decoder, with its metadata and a model card.

The graph is `PhysicalDecoder`: inputs `z` float32 `[N, n]` and `plane` float32 `[N, 4]`
(F_obj), output `grasp` float32 `[N, 8]` in metres and radians, normalisation inside the
graph, dynamic batch axis `N` (design.md section 8, sim_api.md). Metadata props (all strings):
`object_id`, `model_version`, `latent_size`, `beta`, `metrics` (JSON), `primitives_sha256`,
`seed`, `param_count`, `created_at`, `kind` = `decoder`, plus `normalizer`, `model_args` and
`train_config` (JSON) so that the graph documents itself.

The export uses torch's TorchScript-based exporter (`dynamo=False`): with torch pinned at
2.13 it needs no onnxscript dependency, takes about a second, and gives a small plain graph
(Gemm/Tanh/Sigmoid); its DeprecationWarning is silenced here on purpose.

Before anything is written the bytes are loaded in onnxruntime and checked on probe inputs
against torch; the file then goes to a temporary name in the target directory and is renamed,
so a reader never sees a half-written or broken model.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
import warnings
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import torch

from training.dataset import Normalizer
from training.model import HGG, PhysicalDecoder
from training.train import TrainResult

ONNX_OPSET = 17
INPUT_NAMES = ("z", "plane")
OUTPUT_NAME = "grasp"
MODEL_KIND = "decoder"
PUBLISHED_FILE_MODE = 0o644
AGREEMENT_TOLERANCE = 1e-4
"""Largest torch/onnxruntime difference accepted on the probe inputs at export time."""


class ExportError(RuntimeError):
    """The decoder could not be exported, or the exported graph does not behave."""


@dataclass(frozen=True)
class ExportedModel:
    path: Path
    card_path: Path
    sha256: str
    metadata: dict[str, str]


def default_model_version(created_at: datetime, primitives_sha256: str) -> str:
    """`YYYYmmddTHHMMSSZ-<data hash prefix>`: sortable and tied to the data it was fit on."""
    return f"{created_at.strftime('%Y%m%dT%H%M%SZ')}-{primitives_sha256[:8]}"


def decoder_metadata(
    result: TrainResult,
    object_id: str,
    model_version: str,
    created_at: datetime,
) -> dict[str, str]:
    """The metadata props of the exported decoder (every value a string)."""
    try:
        metrics = json.dumps(result.metrics, sort_keys=True, allow_nan=False)
    except ValueError:
        raise ExportError(f"metrics are not finite: {result.metrics}") from None
    return {
        "object_id": object_id,
        "model_version": model_version,
        "latent_size": str(result.model_args.latent_size),
        "beta": repr(result.config.beta),
        "metrics": metrics,
        "primitives_sha256": result.primitives_sha256,
        "seed": str(result.config.seed),
        "param_count": str(result.param_count),
        "created_at": created_at.isoformat().replace("+00:00", "Z"),
        "kind": MODEL_KIND,
        "normalizer": json.dumps(result.normalizer.to_json()),
        "model_args": json.dumps(asdict(result.model_args)),
        "train_config": json.dumps(asdict(result.config)),
        **(
            {"refinement": json.dumps(result.refinement, sort_keys=True)}
            if result.refinement is not None
            else {}
        ),
        **(
            {"verified": json.dumps(result.verified.record(), sort_keys=True)}
            if result.verified is not None
            else {}
        ),
    }


def _probe_inputs(latent_size: int) -> tuple[np.ndarray, np.ndarray]:
    """Latents at and around the origin, tables on each axis of F_obj."""
    rng = np.random.default_rng(0)
    z = np.concatenate([np.zeros((1, latent_size)), 2.0 * rng.standard_normal((11, latent_size))])
    axes = np.concatenate([np.eye(3), -np.eye(3)])
    planes = np.column_stack([axes, np.full(6, 0.05)])
    return z.astype(np.float32), np.tile(planes, (2, 1)).astype(np.float32)


def check_decoder_output(grasps: np.ndarray) -> None:
    """Raise `ExportError` unless every row is a valid grasp (finite, unit quaternion with
    `qw >= 0`, spread in [0, pi/2])."""
    if not np.all(np.isfinite(grasps)):
        raise ExportError("decoder output has NaN or infinite values")
    norms = np.linalg.norm(grasps[:, 3:7], axis=1)
    if np.any(np.abs(norms - 1.0) > 1e-5):
        raise ExportError(f"decoder quaternions are not unit (norms {norms.min()}..{norms.max()})")
    if np.any(grasps[:, 6] < 0.0):
        raise ExportError("decoder quaternions are not canonical (qw < 0)")
    if np.any(grasps[:, 7] < 0.0) or np.any(grasps[:, 7] > math.pi / 2 + 1e-6):
        raise ExportError("decoder spread outside [0, pi/2] rad (0 to 90 deg)")


def decoder_onnx_bytes(model: HGG, normalizer: Normalizer, metadata: dict[str, str]) -> bytes:
    """The verified ONNX decoder, serialised, with `metadata` as its metadata props."""
    import onnx
    import onnxruntime as ort

    decoder = PhysicalDecoder(model, normalizer).eval()
    n = model.args.latent_size
    with tempfile.TemporaryDirectory(prefix="hgg-export-") as scratch:
        raw = Path(scratch) / "decoder.onnx"
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", category=DeprecationWarning)
            torch.onnx.export(
                decoder,
                (torch.zeros(2, n), torch.tensor([[0.0, 0.0, 1.0, 0.0]] * 2)),
                raw,
                dynamo=False,
                input_names=list(INPUT_NAMES),
                output_names=[OUTPUT_NAME],
                dynamic_axes={"z": {0: "N"}, "plane": {0: "N"}, "grasp": {0: "N"}},
                opset_version=ONNX_OPSET,
            )
        proto = onnx.load(raw)
    del proto.metadata_props[:]
    for key, value in metadata.items():
        prop = proto.metadata_props.add()
        prop.key, prop.value = key, value
    proto.producer_name = "hgg-grasp-service training"
    onnx.checker.check_model(proto)
    data = proto.SerializeToString()

    z, planes = _probe_inputs(n)
    session = ort.InferenceSession(data, providers=["CPUExecutionProvider"])
    (got,) = session.run([OUTPUT_NAME], {"z": z, "plane": planes})
    check_decoder_output(np.asarray(got))
    with torch.no_grad():
        expected = decoder(torch.from_numpy(z), torch.from_numpy(planes)).numpy()
    worst = float(np.max(np.abs(np.asarray(got) - expected)))
    if not worst <= AGREEMENT_TOLERANCE:
        raise ExportError(f"onnxruntime and torch disagree by {worst:.3g} on the probe inputs")
    return data


def _write_atomic(path: Path, data: bytes) -> None:
    """Write to a temporary file in `path`'s directory, fsync, then rename over `path`."""
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    tmp = Path(tmp_name)
    try:
        os.fchmod(fd, PUBLISHED_FILE_MODE)  # mkstemp creates 0600; readers run as other users
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)


def model_card(
    result: TrainResult, metadata: dict[str, str], onnx_path: Path, onnx_sha256: str
) -> dict[str, Any]:
    """What a reviewer needs to judge the model, beside the ONNX file."""
    import onnxruntime as ort

    return {
        "object_id": metadata["object_id"],
        "model_version": metadata["model_version"],
        "kind": MODEL_KIND,
        "created_at": metadata["created_at"],
        "onnx_file": onnx_path.name,
        "onnx_sha256": onnx_sha256,
        "metrics": result.metrics,
        "primitives_sha256": result.primitives_sha256,
        "primitives": {"train": result.n_train, "held_out": result.n_val},
        "seed": result.config.seed,
        "train_seconds": round(result.train_seconds, 2),
        "epochs": result.epochs,
        "best_epoch": result.checkpoint["epoch"],
        "param_count": result.param_count,
        "model_args": asdict(result.model_args),
        "hyperparameters": asdict(result.config),
        "refinement": result.refinement,
        "verified": None if result.verified is None else result.verified.record(),
        "normalizer": result.normalizer.to_json(),
        "software": {"torch": torch.__version__, "onnxruntime": ort.__version__},
        "reference": "Rolinat, Grossard, Aloui, Godin, IFAC 2021 (HGG): selected n = 3, "
        "beta = 5e-4, ~30 000 parameters; 4-9 mm and 1.1-1.9 deg mean training error",
    }


def export_decoder(
    result: TrainResult,
    path: str | Path,
    object_id: str,
    *,
    model_version: str | None = None,
    created_at: datetime | None = None,
) -> ExportedModel:
    """Export `result`'s decoder to `path` (ONNX) and its model card to `path` with `.json`."""
    path = Path(path)
    if path.suffix != ".onnx":
        raise ExportError(f"{path}: the decoder file must end in .onnx")
    created_at = (created_at or datetime.now(UTC)).replace(microsecond=0)
    version = model_version or default_model_version(created_at, result.primitives_sha256)
    metadata = decoder_metadata(result, object_id, version, created_at)
    data = decoder_onnx_bytes(result.model, result.normalizer, metadata)
    digest = hashlib.sha256(data).hexdigest()
    path.parent.mkdir(parents=True, exist_ok=True)
    _write_atomic(path, data)
    card_path = path.with_suffix(".json")
    card = model_card(result, metadata, path, digest)
    _write_atomic(card_path, (json.dumps(card, indent=2, sort_keys=False) + "\n").encode())
    return ExportedModel(path=path, card_path=card_path, sha256=digest, metadata=metadata)


def read_metadata(model: str | Path | bytes) -> dict[str, str]:
    """The metadata props of an ONNX decoder file (or its bytes), via onnxruntime."""
    import onnxruntime as ort

    source = model if isinstance(model, bytes) else str(model)
    session = ort.InferenceSession(source, providers=["CPUExecutionProvider"])
    return dict(session.get_modelmeta().custom_metadata_map)
