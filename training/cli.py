"""`python -m training <command>`: the training package's command line.

Subcommands come from the `COMMANDS` table: each row names a command, builds its arguments
and runs it. Another command (`worker`, `evaluate`, `sweep`, `latent-grid`) is one more row.
Errors the user can fix (bad arguments, a bad primitives file, an unknown object) print one
line on stderr and exit 2; a run that fails for another reason prints one line and exits 1.
Results go to stdout; progress and logs go to stderr.
"""

from __future__ import annotations

import argparse
import json
import logging
import re
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import NoReturn

from grasp.objects import PRIMITIVES_DIR

OBJECT_ID_PATTERN = re.compile(r"^[a-z0-9][a-z0-9_-]{0,63}$")
"""Object ids (design.md section 9)."""

MODELS_DIR = Path(__file__).resolve().parent.parent / "models_onnx"
ANALYSES_DIR = Path("data") / "kpca"

EXIT_USAGE = 2
EXIT_FAILURE = 1


class CommandError(Exception):
    """A problem the user can fix; printed as one line, exit code 2."""


class RunError(Exception):
    """The command was well formed but could not complete; one line, exit code 1."""


class OneLineParser(argparse.ArgumentParser):
    """argparse, but a usage error is one line on stderr (and exit 2), as every command does."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see --help)\n")


@dataclass(frozen=True)
class Command:
    name: str
    help: str
    configure: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]
    description: str = ""


def _int_at_least(low: int) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be >= {low}, got {value}")
        return value

    return parse


def _non_negative_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value >= 0.0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text}")
    return value


def _object_id(text: str) -> str:
    if not OBJECT_ID_PATTERN.match(text):
        raise argparse.ArgumentTypeError(
            f"{text!r} is not an object id (lower-case letters, digits, '_' and '-', "
            "starting with a letter or digit, at most 64 characters)"
        )
    return text


def add_object_arguments(parser: argparse.ArgumentParser) -> None:
    """`--object NAME [--primitives CSV]`, shared by the commands that read primitives."""
    parser.add_argument(
        "--object",
        required=True,
        type=_object_id,
        metavar="NAME",
        help="object id; its primitives default to assets/primitives/NAME.csv",
    )
    parser.add_argument(
        "--primitives",
        type=Path,
        metavar="CSV",
        help="primitives CSV (header x,y,z,qx,qy,qz,qw,theta,a,b,c,d,stable_pose,grasp_type)",
    )


def primitives_path(args: argparse.Namespace) -> Path:
    if args.primitives is not None:
        if not args.primitives.is_file():
            raise CommandError(f"primitives file {args.primitives} does not exist")
        return Path(args.primitives)
    default = PRIMITIVES_DIR / f"{args.object}.csv"
    if not default.is_file():
        raise CommandError(
            f"no primitives for object {args.object!r}: {default} does not exist "
            "(give --primitives CSV)"
        )
    return default


# ---- train -------------------------------------------------------------------------------


def _configure_train(parser: argparse.ArgumentParser) -> None:
    add_object_arguments(parser)
    parser.add_argument(
        "--out",
        type=Path,
        metavar="FILE.onnx",
        help="decoder file (default models_onnx/NAME.onnx); the model card goes beside it "
        "as FILE.json",
    )
    parser.add_argument(
        "--latent", type=_int_at_least(1), metavar="N", help="latent variables n (default 3)"
    )
    parser.add_argument(
        "--beta",
        type=_non_negative_float,
        metavar="B",
        help="KL divergence coefficient (default 5e-4)",
    )
    parser.add_argument(
        "--params",
        type=_int_at_least(500),
        metavar="P",
        help="target parameter count of the whole VAE (default 30000)",
    )
    parser.add_argument("--seed", type=_int_at_least(0), metavar="S", help="seed (default 0)")
    parser.add_argument(
        "--epochs",
        type=_int_at_least(1),
        metavar="E",
        help="maximum epochs (default 3000; early stopping usually ends sooner)",
    )
    parser.add_argument(
        "--checkpoint",
        type=Path,
        metavar="FILE.pt",
        help="also write the torch checkpoint (model, optimizer, args, config)",
    )
    parser.add_argument(
        "--model-version",
        metavar="V",
        help="model version (default: UTC time and the data hash prefix)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress output")


def _run_train(args: argparse.Namespace) -> int:
    from training.dataset import load_primitives
    from training.export import ExportError, export_decoder
    from training.train import TrainingError, default_train_config, train

    source = primitives_path(args)
    out = args.out if args.out is not None else MODELS_DIR / f"{args.object}.onnx"
    if out.suffix != ".onnx":
        raise CommandError(f"--out {out}: the decoder file must end in .onnx")
    primitives = load_primitives(source)
    overrides = {
        "latent_size": args.latent,
        "beta": args.beta,
        "target_params": args.params,
        "seed": args.seed,
        "max_epochs": args.epochs,
    }
    config = replace(
        default_train_config(), **{k: v for k, v in overrides.items() if v is not None}
    )
    progress = not args.quiet and sys.stderr.isatty()
    try:
        result = train(primitives, config, progress=progress, checkpoint_path=args.checkpoint)
        exported = export_decoder(result, out, args.object, model_version=args.model_version)
    except (TrainingError, ExportError) as exc:
        raise RunError(str(exc)) from exc
    line = {
        "object": args.object,
        "onnx": str(exported.path),
        "card": str(exported.card_path),
        "model_version": exported.metadata["model_version"],
        "primitives": str(source),
        "primitives_sha256": result.primitives_sha256,
        "seed": config.seed,
        "latent_size": result.model_args.latent_size,
        "beta": config.beta,
        "param_count": result.param_count,
        "epochs": result.epochs,
        "best_epoch": result.checkpoint["epoch"],
        "train_seconds": round(result.train_seconds, 2),
        **result.metrics,
    }
    print(json.dumps(line))
    return 0


# ---- kpca --------------------------------------------------------------------------------


def _configure_kpca(parser: argparse.ArgumentParser) -> None:
    add_object_arguments(parser)
    parser.add_argument("--json", action="store_true", help="print one JSON line")
    parser.add_argument(
        "--out", type=Path, metavar="FILE.json", help="result file (default data/kpca/NAME.json)"
    )
    parser.add_argument(
        "--gamma",
        type=_non_negative_float,
        help="RBF kernel gamma (default 1/8, scikit-learn's 1/n_features)",
    )
    parser.add_argument(
        "--variance",
        type=float,
        default=0.9,
        metavar="SHARE",
        help="share of the eigenvalue sum to explain (default 0.9)",
    )


def _run_kpca(args: argparse.Namespace) -> int:
    from training.dataset import load_primitives
    from training.kpca import PAPER_GRASP_SPACE_DIMENSION, primitives_dimension

    if not 0.0 < args.variance <= 1.0:
        raise CommandError(f"--variance must be in (0, 1], got {args.variance}")
    if args.gamma is not None and args.gamma <= 0.0:
        raise CommandError("--gamma must be > 0")
    source = primitives_path(args)
    primitives = load_primitives(source)
    result = primitives_dimension(primitives, args.variance, args.gamma)
    paper = PAPER_GRASP_SPACE_DIMENSION.get(args.object)
    out = args.out if args.out is not None else ANALYSES_DIR / f"{args.object}.json"
    record = {
        "object": args.object,
        **result.to_json(),
        "paper_dimension": paper,
        "primitives": str(source),
        "primitives_sha256": primitives.sha256,
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(record, indent=2) + "\n")
    if args.json:
        print(json.dumps({**record, "result_file": str(out)}))
    else:
        paper_text = f"paper: {paper}" if paper is not None else "paper: no figure for this object"
        print(
            f"{args.object}: grasp-space dimension {result.dimension} "
            f"(kernel-PCA, RBF gamma {result.gamma:.4g}, {result.variance_share:.0%} of the "
            f"variance, {result.n_samples} primitives); {paper_text}; written to {out}"
        )
    return 0


COMMANDS: list[Command] = [
    Command(
        "train",
        "train an object's HGG on its primitives and export the ONNX decoder",
        _configure_train,
        _run_train,
        "Train the HGG (conditional VAE) on an object's primitives, export its decoder to "
        "ONNX with a model card, and print one JSON line of metrics.",
    ),
    Command(
        "kpca",
        "estimate the grasp-space dimension by kernel-PCA (the paper's analysis)",
        _configure_kpca,
        _run_kpca,
        "Kernel-PCA (RBF) on the normalised primitives: the number of eigenvalues of the "
        "centred kernel matrix that explain 90%% of the variance, beside the paper's figure.",
    ),
]


def build_parser(commands: Sequence[Command] = COMMANDS) -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog="python -m training",
        description="HGG training, export and the paper's analyses.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for command in commands:
        child = sub.add_parser(
            command.name, help=command.help, description=command.description or command.help
        )
        command.configure(child)
        child.set_defaults(run=command.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from grasp.objects import UnknownObjectError
    from training.dataset import DatasetError

    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.WARNING if getattr(args, "quiet", False) else logging.INFO,
        format="%(message)s",
        stream=sys.stderr,
    )
    prog = f"python -m training {args.command}"
    try:
        code: int = args.run(args)
        return code
    except (CommandError, DatasetError, UnknownObjectError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except (RunError, OSError) as exc:
        print(f"{prog}: failed: {exc}", file=sys.stderr)
        return EXIT_FAILURE
