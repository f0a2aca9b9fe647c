"""Decoding latency: the exported ONNX decoder in onnxruntime vs the same decoder in torch.

Both run on one thread, on the same default-size HGG decoder (about 30 000 parameters for
the whole VAE, n = 3; latency does not depend on the weights, so the model is freshly
initialised, seeded). The torch baseline is the same serving graph (`PhysicalDecoder`, fused
output layers) run eagerly; the training-form network (`HGG.decode`, unfused) is timed too
and reported beside it, so the gain of the runtime and of the graph rearrangement show
separately. For each batch size the two are timed in alternating blocks of calls,
so that both see the same machine load; the medians and their ratio are reported as one JSON
line. Targets (training brief): 1024 grasps in under 1 ms with onnxruntime, and onnxruntime
at least 3x faster than torch at batch 64.

    .venv/bin/python bench/decode.py [--repeats 300] [--params 30000] [--latent 3]
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from functools import partial
from pathlib import Path
from typing import Any

BATCH_SIZES = (1, 64, 1024)
BLOCK = 50
"""Calls timed back to back: each engine runs in blocks (a warm cache, as in a server), and
the blocks alternate so that both engines see the same machine load over the run."""
WARMUP = 5
TARGET_ONNX_1024_US = 1000.0
TARGET_SPEEDUP_AT_64 = 3.0


def run(repeats: int, target_params: int, latent_size: int) -> dict[str, Any]:
    import numpy as np
    import onnxruntime as ort
    import torch

    from training.dataset import Normalizer
    from training.export import decoder_onnx_bytes
    from training.model import HGG, PhysicalDecoder, args_for_param_count, param_count

    torch.set_num_threads(1)
    torch.manual_seed(0)
    model = HGG(args_for_param_count(target_params, latent_size)).eval()
    normalizer = Normalizer(
        position_low=(-0.15, -0.15, -0.05),
        position_high=(0.15, 0.15, 0.2),
        plane_mean=(0.0, 0.0, 0.5, 0.05),
        plane_std=(0.5, 0.5, 0.5, 0.05),
    )
    decoder = PhysicalDecoder(model, normalizer).eval()
    mean, std = torch.tensor(normalizer.plane_mean), torch.tensor(normalizer.plane_std)
    low = torch.tensor(normalizer.position_low)
    span = torch.tensor(normalizer.position_span, dtype=torch.float32)

    def unfused(z: torch.Tensor, plane: torch.Tensor) -> torch.Tensor:
        """The training-form network (`HGG.decode`, six output layers) between the same maps."""
        unit = plane / torch.linalg.vector_norm(plane[:, 0:3], dim=1, keepdim=True)
        y = model.decode(z, (unit - mean) / std)
        q = torch.where(y[:, 6:7] < 0.0, -y[:, 3:7], y[:, 3:7])
        return torch.cat([low + y[:, 0:3] * span, q, y[:, 7:8] * normalizer.spread_scale], 1)

    data = decoder_onnx_bytes(model, normalizer, {"kind": "decoder", "object_id": "bench"})
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    session = ort.InferenceSession(data, options, providers=["CPUExecutionProvider"])

    rng = np.random.default_rng(0)
    onnx_us: dict[str, float] = {}
    torch_us: dict[str, float] = {}
    model_us: dict[str, float] = {}
    for n in BATCH_SIZES:
        z = rng.standard_normal((n, latent_size)).astype(np.float32)
        plane = np.tile(np.array([[0.0, 0.0, 1.0, 0.05]], dtype=np.float32), (n, 1))
        feeds = {"z": z, "plane": plane}
        z_t, plane_t = torch.from_numpy(z), torch.from_numpy(plane)
        ort_times: list[int] = []
        torch_times: list[int] = []
        model_times: list[int] = []
        with torch.inference_mode():
            for _ in range(max(1, repeats // BLOCK)):
                for times, call in (
                    (ort_times, partial(session.run, None, feeds)),
                    (torch_times, partial(decoder, z_t, plane_t)),
                    (model_times, partial(unfused, z_t, plane_t)),
                ):
                    for i in range(BLOCK + WARMUP):
                        t0 = time.perf_counter_ns()
                        call()
                        if i >= WARMUP:
                            times.append(time.perf_counter_ns() - t0)
        onnx_us[str(n)] = statistics.median(ort_times) / 1e3
        torch_us[str(n)] = statistics.median(torch_times) / 1e3
        model_us[str(n)] = statistics.median(model_times) / 1e3

    speedup = {k: torch_us[k] / onnx_us[k] for k in onnx_us}
    return {
        "bench": "decode",
        "param_count": param_count(model),
        "latent_size": latent_size,
        "threads": 1,
        "repeats": repeats,
        "onnx_median_us": {k: round(v, 1) for k, v in onnx_us.items()},
        "torch_median_us": {k: round(v, 1) for k, v in torch_us.items()},
        "torch_over_onnx": {k: round(v, 2) for k, v in speedup.items()},
        "torch_training_form_median_us": {k: round(v, 1) for k, v in model_us.items()},
        "torch_training_form_over_onnx": {k: round(model_us[k] / onnx_us[k], 2) for k in onnx_us},
        "onnx_1024_under_1ms": onnx_us["1024"] < TARGET_ONNX_1024_US,
        "onnx_at_least_3x_torch_at_64": speedup["64"] >= TARGET_SPEEDUP_AT_64,
        "onnx_us_per_grasp_at_1024": round(onnx_us["1024"] / 1024, 4),
        "versions": {"onnxruntime": ort.__version__, "torch": torch.__version__},
    }


def main(argv: list[str] | None = None) -> int:
    from training.cli import OneLineParser  # one-line usage errors, exit 2

    parser = OneLineParser(prog="bench/decode.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=300, help="timed calls per batch size")
    parser.add_argument("--params", type=int, default=30_000, help="target VAE parameter count")
    parser.add_argument("--latent", type=int, default=3, help="latent size n")
    args = parser.parse_args(argv)
    if args.repeats < 1 or args.params < 500 or args.latent < 1:
        parser.error("need --repeats >= 1, --params >= 500 and --latent >= 1")
    print(json.dumps(run(args.repeats, args.params, args.latent)))
    return 0


if __name__ == "__main__":
    # Run as a script from the repository: make the project's packages importable.
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    raise SystemExit(main())
