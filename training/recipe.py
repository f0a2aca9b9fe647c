"""Whether and how the trainer refines a retrained decoder (`training.worker`, `training.refine`).

A decoder refined with a critic (`train --critic-trials ...`) decodes many more successful
grasps from the prior than one trained on the primitives alone (README: the pulley's raw
share 0.45 -> 0.86). The trainer's activation gate compares the new version's quick-sim share
with the active one's, so a retrain that did not refine would be refused whenever the active
version is refined, and the primitives just posted would never serve. So a retrain follows
the recipe of the version it replaces, as it keeps its latent size:

- `HGG_TRAINER_REFINE=auto` (the default): refine when the active decoder's ONNX metadata
  records a refinement, with the same settings (steps, weights, target score, the critic's
  ensemble pooling and finger clearances, and the mining rounds of `train --critic-rounds`
  with their sample count); `always`: refine every retrain (the active's settings when it
  has them, else `training.refine.default_refine_config()`, one refinement); `never`.
- `HGG_TRAINER_REFINE_OVERRIDES` (JSON), then a job payload's `refine`, change fields of
  `RefineConfig`, plus `ensemble` (`min` or `mean`), `finger_clearance`, `rounds` and
  `round_samples`. A payload's `refine: false` turns refinement off for that job, `true` or
  an object turns it on.
- The critic is fitted on the object's stored full-profile outcomes
  (`training.outcomes.labelled_from_database`: seeding trials, validated samples), after
  the trial files bundled with a demo object that is that asset unchanged
  (`training.outcomes.bundled_trials`), with the evaluator's default config, the recipe's
  finger clearances and the job's seed. With fewer than `HGG_TRAINER_REFINE_MIN_OUTCOMES`
  labelled trials, or trials no critic can be fitted on, the retrain is not refined and its
  metrics say why (`refine_skipped`); the gate then judges it as it is. A refinement whose
  reconstruction fails the gates runs once more at half the critic weight (`training.worker`).

Pure: no torch at import (the `RefineConfig` fields are read when a plan is made).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields, replace
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from training.refine import RefineConfig
    from training.verified import VerifiedConfig

REFINE_MODES = ("auto", "always", "never")
DEFAULT_REFINE_MIN_OUTCOMES = 200
"""Stored outcomes an object needs before a retrain is refined: a critic of fewer learns
little (the evaluator itself is refit every 200 new outcomes)."""

CRITIC_KEYS = ("ensemble", "finger_clearance")
"""Recipe keys that are not `RefineConfig` fields but say how the critic is made."""
MINING_KEYS = ("rounds", "round_samples")
"""Recipe keys for `training.mining` (`train --critic-rounds R --round-samples N`): rounds
after the first refinement, each measured by N prior samples through the trial."""
DEFAULT_ROUND_SAMPLES = 600
RECORD_ONLY = ("seed", "threads", "log_interval")
"""`RefineConfig` fields a recorded refinement does not pass on: the job's seed, this
machine's threads and its logging are the retrain's own."""


def config_overrides(
    cls: type, values: Mapping[str, Any], what: str, also_known: tuple[str, ...] = ()
) -> dict[str, Any]:
    """Check that `values` names fields of the dataclass `cls` with values of their type
    (int, float, bool, str); `ValueError` naming `what` and the field otherwise (listing
    the fields, and `also_known`, names the caller checks itself)."""
    known = {f.name: f.type for f in fields(cls)}
    out: dict[str, Any] = {}
    for name, value in values.items():
        if name not in known:
            names = ", ".join([*known, *also_known])
            raise ValueError(f"unknown {what} field {name!r} (known: {names})")
        kind = known[name]
        if kind == "int" and not (isinstance(value, int) and not isinstance(value, bool)):
            raise ValueError(f"{what} {name} must be an integer, got {value!r}")
        if kind == "float" and not (
            isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
        ):
            raise ValueError(f"{what} {name} must be a number, got {value!r}")
        if kind == "bool" and not isinstance(value, bool):
            raise ValueError(f"{what} {name} must be true or false, got {value!r}")
        if kind == "str" and not isinstance(value, str):
            raise ValueError(f"{what} {name} must be a string, got {value!r}")
        out[name] = float(value) if kind == "float" else value
    return out


@dataclass(frozen=True)
class RefinePlan:
    """A retrain's refinement: the `RefineConfig` and how its critic is made."""

    config: RefineConfig
    ensemble: str
    finger_clearance: bool
    source: str
    """Where the settings came from: `active version`, `defaults`, with `+ settings` and
    `+ job` when those changed them."""
    rounds: int = 0
    """Mining rounds after the first refinement (0: one refinement)."""
    round_samples: int = DEFAULT_ROUND_SAMPLES

    def to_json(self) -> dict[str, Any]:
        return {
            "config": asdict(self.config),
            "ensemble": self.ensemble,
            "finger_clearance": self.finger_clearance,
            "source": self.source,
            "rounds": self.rounds,
            "round_samples": self.round_samples,
        }


def refinement_record(onnx: bytes | None) -> dict[str, Any] | None:
    """The refinement a decoder's ONNX metadata records (`training.export`), None when it
    was not refined or its metadata cannot be read."""
    return _metadata_record(onnx, "refinement")


def _metadata_record(onnx: bytes | None, key: str) -> dict[str, Any] | None:
    """The JSON object under `key` in a decoder's ONNX metadata, None when there is none or
    the metadata cannot be read."""
    if onnx is None:
        return None
    from training.export import read_metadata

    try:
        text = read_metadata(onnx).get(key)
        record = json.loads(text) if text else None
    except (ValueError, RuntimeError, OSError):
        return None
    return record if isinstance(record, dict) else None


def recipe_overrides(values: Mapping[str, Any], what: str) -> dict[str, Any]:
    """`values` checked as `RefineConfig` fields plus `CRITIC_KEYS` and `MINING_KEYS`;
    `ValueError`."""
    from training.refine import ENSEMBLE_REDUCTIONS, RefineConfig

    extra = (*CRITIC_KEYS, *MINING_KEYS)
    for key, least in (("rounds", 0), ("round_samples", 1)):
        if key in values:
            value = values[key]
            if isinstance(value, bool) or not isinstance(value, int) or value < least:
                raise ValueError(f"{what} {key} must be an integer >= {least}, got {value!r}")
    critic = {k: values[k] for k in extra if k in values}
    if "ensemble" in critic and critic["ensemble"] not in ENSEMBLE_REDUCTIONS:
        raise ValueError(
            f"{what} ensemble must be one of {', '.join(ENSEMBLE_REDUCTIONS)}, "
            f"got {critic['ensemble']!r}"
        )
    if "finger_clearance" in critic and not isinstance(critic["finger_clearance"], bool):
        raise ValueError(
            f"{what} finger_clearance must be true or false, got {critic['finger_clearance']!r}"
        )
    rest = {k: v for k, v in values.items() if k not in extra}
    return {**config_overrides(RefineConfig, rest, what, extra), **critic}


def refine_plan(
    mode: str,
    active_record: Mapping[str, Any] | None,
    settings_overrides: Mapping[str, Any],
    job_refine: object,
    seed: int,
) -> RefinePlan | None:
    """The refinement of a retrain (module doc), None for none. `job_refine` is the job
    payload's `refine` (None when absent); `ValueError` for a bad one."""
    from training.refine import RefineConfig, check_refine_config, default_refine_config

    if mode not in REFINE_MODES:
        raise ValueError(f"refine mode must be one of {', '.join(REFINE_MODES)}, got {mode!r}")
    if job_refine is not None and not isinstance(job_refine, bool | Mapping):
        raise ValueError(f"payload refine must be true, false or an object, got {job_refine!r}")
    if job_refine is False:
        return None
    wanted = (
        job_refine is not None or mode == "always" or (mode == "auto" and active_record is not None)
    )
    if not wanted:
        return None

    values: dict[str, Any] = {}
    source = "defaults"
    if active_record is not None:
        known = {f.name for f in fields(RefineConfig)} - set(RECORD_ONLY)
        values.update({k: v for k, v in active_record.items() if k in known})
        critic = active_record.get("critic")
        if isinstance(critic, Mapping):
            values.update({k: critic[k] for k in CRITIC_KEYS if critic.get(k) is not None})
        mining = active_record.get("mining")
        if isinstance(mining, Mapping):  # `train --critic-rounds`: its rounds again
            values.update({"rounds": mining.get("rounds"), "round_samples": mining.get("samples")})
        # What an older card recorded must still be valid here.
        values = recipe_overrides(values, "the active version's refinement")
        source = "active version"
    if settings_overrides:
        values.update(recipe_overrides(settings_overrides, "refine_overrides"))
        source += " + settings"
    if isinstance(job_refine, Mapping):
        if job_refine:
            values.update(recipe_overrides(job_refine, "payload refine"))
            source += " + job"
    rounds = int(values.pop("rounds", 0))
    round_samples = int(values.pop("round_samples", DEFAULT_ROUND_SAMPLES))
    ensemble = str(values.pop("ensemble", "min"))
    finger_clearance = bool(values.pop("finger_clearance", True))
    config = check_refine_config(replace(default_refine_config(), **values, seed=seed))
    return RefinePlan(config, ensemble, finger_clearance, source, rounds, round_samples)


def verified_record(onnx: bytes | None) -> dict[str, Any] | None:
    """The verified grasps a decoder's ONNX metadata records (`training.verified`), None
    when it trained on its primitives alone or its metadata cannot be read."""
    return _metadata_record(onnx, "verified")


def verified_plan(
    active: Mapping[str, Any] | None, payload: object, seed: int
) -> VerifiedConfig | None:
    """How a retrain uses verified grasps: as the active version did (its recorded config),
    unless the job's payload says `"verified": false` (not at all), `true` (the active
    version's config, else the defaults) or an object of `VerifiedConfig` fields over that;
    the job's seed either way. `ValueError` for a bad payload."""
    from training.verified import VerifiedConfig, check_verified_config, verified_config_from

    base = verified_config_from(dict(active)) if active is not None else None
    if payload is None:
        chosen = base
    elif payload is False:
        chosen = None
    elif payload is True:
        chosen = base or VerifiedConfig()
    elif isinstance(payload, Mapping):
        chosen = replace(
            base or VerifiedConfig(), **config_overrides(VerifiedConfig, payload, "verified")
        )
    else:
        raise ValueError(f"payload verified must be true, false or an object, got {payload!r}")
    return None if chosen is None else check_verified_config(replace(chosen, seed=seed))
