"""`python -m sim_worker ...`: the simulator's command line.

Subcommands come from the `COMMANDS` table: each is a `Command` (name, help, a function that
adds its arguments, a function that runs it and returns the exit code). To add one (`seed`,
`primitives-report`, ...), write those two functions and append a `Command` to the table.
`DEFAULT_COMMAND` names the command that runs when no subcommand is given (its arguments
are then accepted at the top level, e.g. `python -m sim_worker --workers 4` for a pool).

Bad arguments or input give one line on stderr and exit code 2, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import logging
import re
import sys
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NoReturn

from grasp.objects import ObjectModel, UnknownObjectError, UnknownStablePoseError
from grasp.vector import Grasp, GraspError

EXIT_BAD_INPUT = 2
EXIT_FAILURE = 1


class CliError(Exception):
    """A user mistake to report in one line (exit code 2)."""


class OneLineParser(argparse.ArgumentParser):
    """argparse, but its usage errors are one line (the contract of every command)."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message} (see --help)\n")


@dataclass(frozen=True)
class Command:
    name: str
    help: str
    add_arguments: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]


@dataclass(frozen=True)
class DemoGrasp:
    """A hand-written grasp known to succeed, with what it does in words."""

    stable_pose: int
    grasp: str
    description: str


DEMO_GRASPS: dict[str, DemoGrasp] = {
    "pulley": DemoGrasp(
        0,
        "-0.012,0,-0.055,0,0,0,1,0.785398",
        "from above (approach along the axle), spread 45 deg: fingers 1 and 2 close on the rim "
        "from either side, finger 3 from behind; the hand is 12 mm off the axle so that "
        "finger 3 clears the rim",
    ),
    "cinder_block": DemoGrasp(
        0,
        "0.01,0,0.035,1,0,0,0,1.570796",
        "from above, spread 90 deg: fingers 1 and 2 squeeze the two side walls, finger 3 goes "
        "down one of the holes and hooks the middle web; the hand is 10 mm off centre so that "
        "finger 3 clears the hole's end wall",
    ),
    "bent_pipe": DemoGrasp(
        0,
        "0.026299,0.026299,0.0624204,0.380084,-0.917603,0.0445312,0.107508,0",
        "from above over the middle of the bend, spread 0 deg: finger 3 in the crook of the "
        "elbow, fingers 1 and 2 on the outside of the bend, closing across the 42 mm body",
    ),
}


OBJECT_HELP = (
    "a bundled object (assets/objects/NAME) or, when HGG_DATABASE_URL is set, an object in "
    "that database"
)
"""`--object NAME` of every command, as `load_object` resolves it."""


def load_object(name: str) -> ObjectModel:
    """`--object NAME`: the object of `HGG_DATABASE_URL` when that is set and holds it, else
    the bundled asset (`assets/objects/<name>`); design.md section 11."""
    from db.lookup import database_url_from_env, resolve_object

    return resolve_object(name, database_url_from_env())


def output_path(path: Path, suffix: str, flag: str = "--out") -> Path:
    """A file the user named for a command to write, checked before any work: its suffix,
    not a directory, and a directory that takes a new file, made if it is missing. The
    directory is tried with a file (`os.access` said yes to /proc, and `seed --out
    /proc/x.csv` ran its trials, then failed); the training commands use this too."""
    if path.is_dir():
        raise CliError(f"{flag} {path} is a directory; give the file's name")
    if path.suffix.lower() != suffix:
        raise CliError(f"{flag} {path}: the file must end in {suffix}")
    parent = path.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=parent):
            pass
    except OSError as exc:
        raise CliError(f"{flag} {path}: cannot write in {parent} ({exc.strerror})") from None
    return path


def _render_path(text: str) -> Path:
    return output_path(Path(text), ".png", "--render")


def _add_trial_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--object", required=True, metavar="NAME", help=OBJECT_HELP)
    p.add_argument(
        "--stable-pose",
        required=True,
        type=int,
        metavar="K",
        help="stable pose index (0 = most probable)",
    )
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument(
        "--grasp",
        metavar="X,Y,Z,QX,QY,QZ,QW,THETA",
        help="grasp in the object frame: position (m), quaternion (scalar last), spread (rad)",
    )
    which.add_argument(
        "--demo",
        action="store_true",
        help=f"run the built-in known good grasp ({', '.join(sorted(DEMO_GRASPS))})",
    )
    p.add_argument("--render", metavar="OUT.png", help="also write a PNG strip of the phases")
    p.add_argument("--seed", type=int, default=0, help="trial seed (shake direction), >= 0")


def _run_trial(args: argparse.Namespace) -> int:
    from sim_worker.trial import TrialRunner  # mujoco: imported only when a trial runs

    if args.seed < 0:
        raise CliError(f"--seed must be >= 0, got {args.seed}")
    render = _render_path(args.render) if args.render else None
    obj = load_object(args.object)
    if args.demo:
        demo = DEMO_GRASPS.get(obj.name)
        if demo is None:
            raise CliError(f"no demo grasp for {obj.name!r} (demos: {', '.join(DEMO_GRASPS)})")
        if demo.stable_pose != args.stable_pose:
            raise CliError(
                f"the demo grasp of {obj.name!r} is for stable pose {demo.stable_pose}, "
                f"not {args.stable_pose}"
            )
        grasp = Grasp.parse(demo.grasp)
    else:
        grasp = Grasp.parse(args.grasp)
    obj.stable_pose(args.stable_pose)  # raises UnknownStablePoseError before compiling
    runner = TrialRunner(obj)
    if render is not None:
        from sim_worker.render import render_trial

        outcome = render_trial(runner, args.stable_pose, grasp, render, seed=args.seed)
    else:
        outcome = runner.run(args.stable_pose, grasp, seed=args.seed)
    print(json.dumps(outcome.to_json()), flush=True)
    if args.demo:
        demo = DEMO_GRASPS[obj.name]
        print(
            f"demo: {obj.name} in stable pose {args.stable_pose}, grasp {grasp} - "
            f"{demo.description}; outcome {outcome.reason} (lifted "
            f"{outcome.lift_height_m * 100:.1f} cm, slip {outcome.slip_m * 1000:.1f} mm / "
            f"{outcome.slip_deg:.1f} deg, {outcome.contacts} fingers on the object, "
            f"{outcome.sim_seconds:.2f} s simulated in {outcome.wall_seconds:.2f} s)"
            + (f"; frames in {render}" if render else ""),
            file=sys.stderr,
        )
    return 0


TRIAL = Command(
    name="trial",
    help="run one grasp trial and print its outcome as one JSON line",
    add_arguments=_add_trial_arguments,
    run=_run_trial,
)


def _add_pool_arguments(p: argparse.ArgumentParser) -> None:
    from sim_worker.pool import add_pool_arguments

    add_pool_arguments(p)


def _run_pool(args: argparse.Namespace) -> int:
    from sim_worker.pool import run_pool_command

    return run_pool_command(args)


POOL = Command(
    name="pool",
    help="run the validation worker pool on the database's candidate queue (the default)",
    add_arguments=_add_pool_arguments,
    run=_run_pool,
)

def _add_seed_arguments(p: argparse.ArgumentParser) -> None:
    from sim_worker.seed import add_seed_arguments

    add_seed_arguments(p, object_help=OBJECT_HELP)


def _run_seed(args: argparse.Namespace) -> int:
    from sim_worker.seed import run_seed_command

    return run_seed_command(args)


SEED = Command(
    name="seed",
    help="find successful, diverse primitives for an object without a human; write them as CSV",
    add_arguments=_add_seed_arguments,
    run=_run_seed,
)


def _add_report_arguments(p: argparse.ArgumentParser) -> None:
    from sim_worker.report import add_report_arguments

    add_report_arguments(p)


def _run_report(args: argparse.Namespace) -> int:
    from sim_worker.report import run_report_command

    return run_report_command(args)


PRIMITIVES_REPORT = Command(
    name="primitives-report",
    help="counts and trial success share of a primitive set per stable pose and grasp type, "
    "and a PNG contact sheet",
    add_arguments=_add_report_arguments,
    run=_run_report,
)

def _add_health_arguments(p: argparse.ArgumentParser) -> None:
    from sim_worker.health import add_health_arguments

    add_health_arguments(p)


def _run_health(args: argparse.Namespace) -> int:
    from sim_worker.health import run_health_command

    return run_health_command(args)


HEALTH = Command(
    name="health",
    help="exit 0 when the pool on this machine runs its workers, 1 when it is gone, hangs or "
    "a worker crash-loops (reads HGG_SIM_STATUS_FILE)",
    add_arguments=_add_health_arguments,
    run=_run_health,
)

COMMANDS: list[Command] = [TRIAL, POOL, SEED, PRIMITIVES_REPORT, HEALTH]
DEFAULT_COMMAND: str | None = "pool"
"""`python -m sim_worker --workers 4` runs the pool (design.md section 11)."""


def build_parser(commands: Sequence[Command] = ()) -> OneLineParser:
    commands = commands or COMMANDS
    parser = OneLineParser(
        prog="python -m sim_worker",
        description="MuJoCo grasp trials for the three-fingered gripper.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for command in commands:
        child = sub.add_parser(command.name, help=command.help, description=command.help)
        command.add_arguments(child)
        child.set_defaults(handler=command.run)
    default = next((c for c in commands if c.name == DEFAULT_COMMAND), None)
    if default is not None:
        default.add_arguments(parser)
        parser.set_defaults(handler=default.run)
    return parser


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    message = text[0] if text else type(exc).__name__
    # str(KeyError(...)) quotes its message; unquote it.
    return message.strip("'\"") if isinstance(exc, KeyError) else message


NUMERIC_LIST_OPTIONS = ("--grasp",)
"""Options whose value is a comma-separated list of numbers, which may start with a minus."""

_NEGATIVE_NUMBER = re.compile(r"^-(\d|\.\d|inf|nan)", re.IGNORECASE)


def join_negative_values(argv: Sequence[str]) -> list[str]:
    """`--grasp -0.01,0,...` -> `--grasp=-0.01,0,...`: argparse would read the value as an
    option because it starts with a minus."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        arg = argv[i]
        value = argv[i + 1] if i + 1 < len(argv) else ""
        if arg in NUMERIC_LIST_OPTIONS and _NEGATIVE_NUMBER.match(value):
            out.append(f"{arg}={value}")
            i += 2
            continue
        out.append(arg)
        i += 1
    return out


def main(argv: Sequence[str] | None = None) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    parser = build_parser()
    args = parser.parse_args(join_negative_values(sys.argv[1:] if argv is None else argv))
    handler = getattr(args, "handler", None)
    if handler is None:
        parser.error(f"choose a command: {', '.join(c.name for c in COMMANDS)}")
    try:
        return int(handler(args))
    except (CliError, GraspError, UnknownObjectError, UnknownStablePoseError) as exc:
        print(f"{parser.prog}: error: {_one_line(exc)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print(f"{parser.prog}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # the one-line contract holds for failures too
        logging.getLogger(__name__).debug("command failed", exc_info=True)
        print(f"{parser.prog}: failed: {type(exc).__name__}: {_one_line(exc)}", file=sys.stderr)
        return EXIT_FAILURE

