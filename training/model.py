"""The HGG: the paper's conditional VAE of grasp configurations (Fig. "HGG architecture").

Encoder: per-group input networks (position 3, orientation 4, spread 1, tabletop 4) feed a
main encoding network that gives the means and log-variances of `n` latents. Decoder: the
latents and the tabletop (through its own input network) feed a main decoding network, then
per-group output networks (position 3, orientation 4, spread 1). Hidden layers are tanh;
position and spread outputs go through a sigmoid, the orientation through a quaternion
normaliser. The main encoding and decoding networks have the same hidden widths.

The model works in normalised units (`training.dataset.Normalizer`); `PhysicalDecoder`
wraps the decoder with the normalisation so that it maps `z, plane` to grasps in metres and
radians, which is what is exported to ONNX.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from training.dataset import Normalizer

DEFAULT_LATENT_SIZE = 3
DEFAULT_BETA = 5e-4
DEFAULT_PARAM_COUNT = 30_000
"""The paper's selected hyper-parameters ("HGG Tuning", Table "performances of the HGG")."""

GROUP_WIDTH_RATIO = 0.5
"""Width of each per-group input/output network relative to the main networks' width."""

QUATERNION_NORM_EPS = 1e-8
NORMAL_LENGTH_EPS = 1e-9
"""A table normal shorter than this is taken as this long (a zero normal is no plane)."""


@dataclass(frozen=True)
class HGGArgs:
    """Everything needed to rebuild the network (stored in checkpoints and model cards)."""

    latent_size: int = DEFAULT_LATENT_SIZE
    hidden_width: int = 70
    """Width of every hidden layer of the main encoding and decoding networks."""
    group_width: int = 35
    """Width of the per-group input and output networks."""
    main_layers: int = 2
    """Hidden layers in each main network."""


def _count(args: HGGArgs) -> int:
    """Trainable parameters of `HGG(args)`, without building it."""
    n, h, g, k = args.latent_size, args.hidden_width, args.group_width, args.main_layers

    def linear(i: int, o: int) -> int:
        return (i + 1) * o

    inputs = linear(3, g) + linear(4, g) + linear(1, g) + linear(4, g)
    enc_main = linear(4 * g, h) + (k - 1) * linear(h, h) + 2 * linear(h, n)
    dec_main = linear(4, g) + linear(n + g, h) + (k - 1) * linear(h, h)
    outputs = 3 * linear(h, g) + linear(g, 3) + linear(g, 4) + linear(g, 1)
    return inputs + enc_main + dec_main + outputs


def args_for_param_count(
    target: int = DEFAULT_PARAM_COUNT, latent_size: int = DEFAULT_LATENT_SIZE, main_layers: int = 2
) -> HGGArgs:
    """The network whose whole-VAE parameter count is closest to `target`."""
    if target < 500:
        raise ValueError(f"a parameter budget of {target} is too small for the HGG (>= 500)")
    if latent_size < 1:
        raise ValueError("latent_size must be >= 1")
    best: HGGArgs | None = None
    for width in range(4, 2049):
        args = HGGArgs(
            latent_size=latent_size,
            hidden_width=width,
            group_width=max(4, round(width * GROUP_WIDTH_RATIO)),
            main_layers=main_layers,
        )
        if best is None or abs(_count(args) - target) < abs(_count(best) - target):
            best = args
        if _count(args) > target:
            break
    assert best is not None
    return best


def _dense(sizes: list[int]) -> nn.Sequential:
    """Fully connected tanh layers `sizes[0] -> sizes[1] -> ...`."""
    layers: list[nn.Module] = []
    for i, o in zip(sizes[:-1], sizes[1:], strict=True):
        layers += [nn.Linear(i, o), nn.Tanh()]
    return nn.Sequential(*layers)


class HGG(nn.Module):
    """Conditional VAE on normalised grasps `(N, 8)` given normalised table planes `(N, 4)`."""

    def __init__(self, args: HGGArgs) -> None:
        super().__init__()
        self.args = args
        n, h, g, k = args.latent_size, args.hidden_width, args.group_width, args.main_layers
        self.enc_position = _dense([3, g])
        self.enc_orientation = _dense([4, g])
        self.enc_spread = _dense([1, g])
        self.enc_plane = _dense([4, g])
        self.enc_main = _dense([4 * g] + [h] * k)
        self.enc_mean = nn.Linear(h, n)
        self.enc_logvar = nn.Linear(h, n)

        self.dec_plane = _dense([4, g])
        self.dec_main = _dense([n + g] + [h] * k)
        self.dec_position = nn.Sequential(_dense([h, g]), nn.Linear(g, 3))
        self.dec_orientation = nn.Sequential(_dense([h, g]), nn.Linear(g, 4))
        self.dec_spread = nn.Sequential(_dense([h, g]), nn.Linear(g, 1))

    def encode(self, grasps: Tensor, planes: Tensor) -> tuple[Tensor, Tensor]:
        """Means and log-variances `(N, n)` of the latent posterior."""
        hidden = torch.cat(
            [
                self.enc_position(grasps[:, 0:3]),
                self.enc_orientation(grasps[:, 3:7]),
                self.enc_spread(grasps[:, 7:8]),
                self.enc_plane(planes),
            ],
            dim=1,
        )
        hidden = self.enc_main(hidden)
        return self.enc_mean(hidden), self.enc_logvar(hidden)

    def decode(self, z: Tensor, planes: Tensor) -> Tensor:
        """Normalised grasps `(N, 8)`: position and spread in (0, 1), a unit quaternion."""
        hidden = self.dec_main(torch.cat([z, self.dec_plane(planes)], dim=1))
        position = torch.sigmoid(self.dec_position(hidden))
        q = self.dec_orientation(hidden)
        q = q / torch.linalg.vector_norm(q, dim=1, keepdim=True).clamp_min(QUATERNION_NORM_EPS)
        spread = torch.sigmoid(self.dec_spread(hidden))
        return torch.cat([position, q, spread], dim=1)

    def forward(
        self, grasps: Tensor, planes: Tensor, noise: Tensor | None = None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Reconstruction, mean and log-variance. `noise` (N, n) samples the posterior by
        reparameterisation; without it the mean is decoded."""
        mean, logvar = self.encode(grasps, planes)
        z = mean if noise is None else mean + torch.exp(0.5 * logvar) * noise
        return self.decode(z, planes), mean, logvar


def param_count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def kl_per_latent(mean: Tensor, logvar: Tensor) -> Tensor:
    """KL(q(z|x) || N(0, I)) of each latent and sample, nats, `(N, n)`."""
    return 0.5 * (mean.square() + logvar.exp() - 1.0 - logvar)


def align_quaternion_sign(pred: Tensor, target: Tensor) -> Tensor:
    """`pred` with each sample's quaternion sign flipped where `-q` is closer to the target:
    q and -q are the same rotation, so neither sign may be penalised."""
    q_pred, q_target = pred[:, 3:7], target[:, 3:7]
    plus = (q_pred - q_target).square().sum(dim=1, keepdim=True)
    minus = (q_pred + q_target).square().sum(dim=1, keepdim=True)
    sign = torch.where(minus < plus, -torch.ones_like(plus), torch.ones_like(plus))
    return torch.cat([pred[:, 0:3], q_pred * sign, pred[:, 7:8]], dim=1)


def hgg_loss(
    pred: Tensor, target: Tensor, mean: Tensor, logvar: Tensor, beta: float
) -> tuple[Tensor, Tensor, Tensor]:
    """The paper's loss: the sum over the 8 parameters of each one's MSE (averaged over the
    batch), plus `beta` x the KL divergence (summed over latents, averaged over the batch).

    Returns the total, the reconstruction part and the KL part.
    """
    aligned = align_quaternion_sign(pred, target)
    reconstruction = (aligned - target).square().mean(dim=0).sum()
    kl = kl_per_latent(mean, logvar).sum(dim=1).mean()
    return reconstruction + beta * kl, reconstruction, kl


def linear_layers(module: nn.Module) -> list[nn.Linear]:
    """The `nn.Linear` layers of `module`, in order."""
    return [m for m in module.modules() if isinstance(m, nn.Linear)]


class PhysicalDecoder(nn.Module):
    """The decoder in physical units: `z (N, n)`, `plane (N, 4)` in F_obj -> `grasp (N, 8)`
    `x y z qx qy qz qw theta` (m, unit quaternion with `qw >= 0`, theta in [0, pi/2]).

    This is the serving form that is exported to ONNX: the same function as
    `HGG.decode` between the normaliser's maps, rearranged to run in fewer graph nodes.
    The plane is rescaled to a unit normal; its standardisation `(p - mean) / std` is folded
    into the first layer of the tabletop network (`W / std`, `b - W mean / std`). The three
    output networks share their input, so their hidden layers are fused into one (h -> 3g)
    layer and their output layers into one block-diagonal (3g -> 8) layer: two matrix
    products instead of six, about 15 % faster in onnxruntime at 1024 grasps. All constants
    are buffers, so they travel inside the graph. They are a snapshot of `model` taken here;
    wrap the model again after training it further.
    """

    head_weight: Tensor
    head_bias: Tensor
    out_weight: Tensor
    out_bias: Tensor
    plane_weight: Tensor
    plane_bias: Tensor
    position_low: Tensor
    position_span: Tensor

    def __init__(self, model: HGG, normalizer: Normalizer) -> None:
        super().__init__()
        self.dec_main = copy.deepcopy(model.dec_main)
        first = linear_layers(model.dec_plane)[0]
        std = torch.tensor(normalizer.plane_std)
        mean = torch.tensor(normalizer.plane_mean)
        heads = [model.dec_position, model.dec_orientation, model.dec_spread]
        hidden = [linear_layers(head)[0] for head in heads]
        out = [linear_layers(head)[-1] for head in heads]
        with torch.no_grad():
            self.register_buffer("head_weight", torch.cat([lin.weight for lin in hidden]))
            self.register_buffer("head_bias", torch.cat([lin.bias for lin in hidden]))
            self.register_buffer("out_weight", torch.block_diag(*[lin.weight for lin in out]))
            self.register_buffer("out_bias", torch.cat([lin.bias for lin in out]))
            self.register_buffer("plane_weight", first.weight / std)
            self.register_buffer("plane_bias", first.bias - (first.weight / std) @ mean)
        self.register_buffer("position_low", torch.tensor(normalizer.position_low))
        self.register_buffer(
            "position_span", torch.tensor(normalizer.position_span, dtype=torch.float32)
        )
        self.spread_scale = float(normalizer.spread_scale)

    def forward(self, z: Tensor, plane: Tensor) -> Tensor:
        normal = torch.linalg.vector_norm(plane[:, 0:3], dim=1, keepdim=True).clamp_min(
            NORMAL_LENGTH_EPS
        )
        table = torch.tanh(nn.functional.linear(plane / normal, self.plane_weight, self.plane_bias))
        hidden = self.dec_main(torch.cat([z, table], dim=1))
        heads = torch.tanh(nn.functional.linear(hidden, self.head_weight, self.head_bias))
        y = nn.functional.linear(heads, self.out_weight, self.out_bias)
        position = self.position_low + torch.sigmoid(y[:, 0:3]) * self.position_span
        q = y[:, 3:7]
        q = q / torch.linalg.vector_norm(q, dim=1, keepdim=True).clamp_min(QUATERNION_NORM_EPS)
        q = torch.where(q[:, 3:4] < 0.0, -q, q)
        spread = torch.sigmoid(y[:, 7:8]) * self.spread_scale
        spread = torch.clamp(spread, 0.0, math.pi / 2)
        return torch.cat([position, q, spread], dim=1)
