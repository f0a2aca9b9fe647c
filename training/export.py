"""ONNX export of the HGG decoder, with its metadata and a model card.

The graph is `PhysicalDecoder`: inputs `z` float32 `[N, n]` and `plane` float32 `[N, 4]`
(F_obj), output `grasp` float32 `[N, 8]` in metres and radians, normalisation inside the
graph, dynamic batch axis `N` (design.md section 8, sim_api.md). Metadata props (all strings):
`object_id`, `model_version`, `latent_size`, `beta`, `metrics` (JSON), `primitives_sha256`,
`seed`, `param_count`, `created_at`, `kind` = `decoder`, plus `normalizer`, `model_args` and
`train_config` (JSON) so that the graph documents itself.

The graph is written node by node from `PhysicalDecoder`'s weights (`serving_graph`), not
traced: onnxruntime spends some 0.4 us on every node whatever its size, and of torch's
export it ran 25 nodes (the output maps in 15) where it runs 18 of this graph (the maps in
8): 12 % less time at batch 64, 18 % at batch 1, 6 % at 1024 (medians of 2,000 calls of
each, alternated in one process). It also leaves torch's deprecated TorchScript exporter
out of the path. `PhysicalDecoder.forward` stays the reference: the bytes are checked
against it before they are used.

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
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import torch

from training.dataset import Normalizer
from training.model import HGG, NORMAL_LENGTH_EPS, PhysicalDecoder, linear_layers
from training.train import TrainResult

ONNX_OPSET = 17
INPUT_NAMES = ("z", "plane")
OUTPUT_NAME = "grasp"
MODEL_KIND = "decoder"
PUBLISHED_FILE_MODE = 0o644
ONNX_IR_VERSION = 8
"""IR version 8 (onnx 1.10+ readers) is enough for opset 17; `make_model` would write the
installed onnx's newest, which older onnxruntime releases refuse to load."""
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


def serving_graph(decoder: PhysicalDecoder, latent_size: int) -> Any:
    """`decoder`'s function as an ONNX model (no metadata yet): the same arithmetic in fewer
    nodes. The hidden layers are Gemm + Tanh pairs (onnxruntime fuses each into one node).
    The output layer's eight columns `y` are mapped in place: `low + sigmoid(y) * span` is
    written for all of them with span and low zero on the quaternion's four, and the
    quaternion, its sign flipped to `qw >= 0` by a mask of +-1 on its columns and zeros
    elsewhere, is normalised over the row (its zeros do not count) and added in. The
    spread needs no clip: a sigmoid times float32(pi / 2) is the reference's clamped value."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    constants: list[Any] = []
    nodes: list[Any] = []

    def const(name: str, value: Any, dtype: Any = np.float32) -> str:
        constants.append(numpy_helper.from_array(np.asarray(value, dtype=dtype), name))
        return name

    def weights(name: str, tensor: torch.Tensor) -> str:
        return const(name, tensor.detach().cpu().numpy())

    def node(op: str, inputs: list[str], output: str, **attributes: Any) -> str:
        nodes.append(helper.make_node(op, inputs, [output], name=output, **attributes))
        return output

    def dense(x: str, name: str, weight: torch.Tensor, bias: torch.Tensor) -> str:
        return node(
            "Gemm",
            [x, weights(f"{name}.weight", weight), weights(f"{name}.bias", bias)],
            name,
            transB=1,
        )

    # The table: its normal rescaled to unit length, then the (folded) tabletop network.
    normal = node(
        "Slice",
        [
            "plane",
            const("normal.start", [0], np.int64),
            const("normal.end", [3], np.int64),
            const("axis1", [1], np.int64),
        ],
        "normal",
    )
    length = node("ReduceL2", [normal], "normal_length", axes=[1], keepdims=1)
    length = node("Clip", [length, const("normal_length.min", NORMAL_LENGTH_EPS)], "normal_clip")
    unit = node("Div", ["plane", length], "unit_plane")
    table = node(
        "Tanh", [dense(unit, "table_linear", decoder.plane_weight, decoder.plane_bias)], "table"
    )
    hidden = node("Concat", ["z", table], "decoder_input", axis=1)
    for i, layer in enumerate(linear_layers(decoder.dec_main)):
        hidden = node(
            "Tanh", [dense(hidden, f"main{i}_linear", layer.weight, layer.bias)], f"main{i}"
        )
    heads = node(
        "Tanh", [dense(hidden, "heads_linear", decoder.head_weight, decoder.head_bias)], "heads"
    )
    y = dense(heads, "out", decoder.out_weight, decoder.out_bias)

    span = np.zeros((1, 8))
    low = np.zeros((1, 8))
    span[0, 0:3], low[0, 0:3] = decoder.position_span.numpy(), decoder.position_low.numpy()
    span[0, 7] = decoder.spread_scale
    scaled = node("Mul", [node("Sigmoid", [y], "squashed"), const("span", span)], "scaled")
    qw = node(
        "Slice",
        [y, const("qw.start", [6], np.int64), const("qw.end", [7], np.int64), "axis1"],
        "qw",
    )
    q_mask = np.zeros((1, 8))
    q_mask[0, 3:7] = 1.0
    flip = node(
        "Where",
        [
            node("Less", [qw, const("zero", 0.0)], "qw_negative"),
            const("q_mask.flipped", -q_mask),
            const("q_mask", q_mask),
        ],
        "q_sign",
    )
    q = node("LpNormalization", [node("Mul", [y, flip], "q_signed")], "q_unit", axis=1, p=2)
    node("Sum", [scaled, const("low", low), q], OUTPUT_NAME)

    def tensor(name: str, columns: int) -> Any:
        return helper.make_tensor_value_info(name, TensorProto.FLOAT, ["N", columns])

    graph = helper.make_graph(
        nodes,
        "hgg_decoder",
        [tensor("z", latent_size), tensor("plane", 4)],
        [tensor(OUTPUT_NAME, 8)],
        constants,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", ONNX_OPSET)])
    model.ir_version = ONNX_IR_VERSION
    onnx.checker.check_model(model, full_check=True)
    return model


def decoder_onnx_bytes(model: HGG, normalizer: Normalizer, metadata: dict[str, str]) -> bytes:
    """The verified ONNX decoder, serialised, with `metadata` as its metadata props."""
    import onnxruntime as ort

    decoder = PhysicalDecoder(model, normalizer).eval()
    n = model.args.latent_size
    proto = serving_graph(decoder, n)
    for key, value in metadata.items():
        prop = proto.metadata_props.add()
        prop.key, prop.value = key, value
    proto.producer_name = "hgg-grasp-service training"
    data: bytes = proto.SerializeToString()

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
