"""The API process's configuration: one pydantic-settings class, environment prefix `HGG_`.

    HGG_DATABASE_URL=postgresql://postgres@127.0.0.1:5432/hgg HGG_PORT=8080 python -m service
"""

from __future__ import annotations

import ipaddress
import logging

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from db.engine import (
    DEFAULT_DATABASE_URL,
    SQLITE_BUSY_TIMEOUT_S,
    DatabaseURLError,
    normalize_url,
)
from grasp.meshes import MAX_MESH_FACES

LOG_LEVELS = ("critical", "error", "warning", "info", "debug")


class Settings(BaseSettings):
    """Every knob of `python -m service`; each field is also `HGG_<NAME>` in the environment."""

    model_config = SettingsConfigDict(env_prefix="HGG_", extra="ignore", frozen=True)

    database_url: str = Field(
        default=DEFAULT_DATABASE_URL,
        description="SQLite file or PostgreSQL URL; postgres:// and postgresql:// are "
        "normalised to the psycopg 3 driver",
    )
    host: str = Field(
        default="127.0.0.1", description="interface to bind; a non-loopback one needs tokens"
    )
    port: int = Field(default=8000, ge=1, le=65535)
    max_upload_bytes: int = Field(
        default=32 * 1024 * 1024,
        ge=1024,
        description="largest request body accepted (mesh uploads, primitive lists); 413 above",
    )
    sqlite_busy_timeout_s: float = Field(
        default=SQLITE_BUSY_TIMEOUT_S,
        gt=0.0,
        le=600.0,
        description="how long a request's write waits for a lock before it is a 503: SQLite's "
        "busy timeout, and on Postgres the API's lock_timeout and its "
        "idle_in_transaction_session_timeout (a transaction left idle this long, its process "
        "stopped inside it, is ended by the server); the pool and the trainer read the same "
        "variable for their SQLite writes, the trainer for its Postgres lock_timeout too",
    )
    max_mesh_faces: int = Field(
        default=MAX_MESH_FACES,
        ge=4,
        le=1_000_000,
        description="mesh uploads with more triangles are refused (422, before any work): "
        "preparing a mesh grows faster than linearly with its faces (grasp.meshes)",
    )
    max_grasps: int = Field(
        default=1024, ge=1, le=1024, description="largest n of one sample request (1..1024)"
    )
    max_pending_validations: int = Field(
        default=5000,
        ge=1,
        description="grasps of one object waiting or running for the sim pool; a validating "
        "request that would queue more is a 429 (about 2-3 minutes of a 2-process pool's "
        "trials at 26-52 a second: one cell cannot bury every other's validations)",
    )
    shutdown_grace_s: int = Field(
        default=10,
        ge=0,
        le=600,
        description="after SIGTERM, how long requests in progress may take before their "
        "connections are closed (a client holding a body back kept the service from "
        "stopping for ever)",
    )
    rate_limit_per_s: float = Field(
        default=0.0,
        ge=0.0,
        le=1_000_000.0,
        description="requests a second one token may make to this API process, in the long "
        "run (a token bucket; 0: no limit); over it a 429 rate-limited with Retry-After. "
        "Open mode has no tokens and no limit. Each API process counts its own",
    )
    rate_limit_burst: int | None = Field(
        default=None,
        ge=1,
        le=1_000_000,
        description="requests one token may make at once before rate_limit_per_s applies; "
        "unset: one second's worth (at least 1)",
    )
    oversample: float = Field(
        default=1.5,
        ge=1.0,
        le=64.0,
        description="decode this many times n in the first round, since the clearance "
        "filter drops some",
    )
    anchored_oversample: float = Field(
        default=1.1,
        ge=1.0,
        le=64.0,
        description="the same for latents drawn around the primitives' anchors, which "
        "nearly all clear the table (0.96-1.0 on the demo objects)",
    )
    rank_oversample: float = Field(
        default=8.0,
        ge=1.0,
        le=64.0,
        description="with an evaluator, candidates scored per grasp returned: the ranking "
        "keeps the best n of about this many times n (8: measured on the demo objects, "
        "4 served fewer successes, 16 less coverage)",
    )
    rank_min_distance_m: float = Field(
        default=0.01,
        gt=0.0,
        le=0.2,
        description="ranked answers: grasps closer than this (and within rank_min_angle_deg) "
        "are near-copies, passed over while distinct ones remain",
    )
    rank_min_angle_deg: float = Field(
        default=15.0, gt=0.0, le=180.0, description="see rank_min_distance_m"
    )
    anchor_share: float = Field(
        default=1.0,
        ge=0.0,
        le=1.0,
        description="share of the latents drawn around the primitives' latent anchors rather "
        "than from N(0, I) (on stable poses with anchors; 0: the prior only, as in the paper)",
    )
    anchor_sigma: float | None = Field(
        default=None,
        gt=0.0,
        le=3.0,
        description="standard deviation (latent units) of the draws around an anchor; unset: "
        "each decoder's own, the step whose draws lie about 4 mm from the primitives",
    )
    rank_spread_min_score: float = Field(
        default=0.8,
        ge=0.0,
        le=1.0,
        description="ranked answers on a stable pose with anchors: visit the grasp types "
        "(anchors) in a random order and take each one's best candidate scoring at least "
        "this first, so successive requests cover the object (0.8: measured on the pulley)",
    )
    rank_distinct_min_score: float | None = Field(
        default=0.9,
        ge=0.0,
        le=1.0,
        description="ranked answers: near-copies of grasps scoring at least this fill an "
        "answer before distinct candidates scoring less are taken; unset: distinct grasps "
        "first, whatever their score",
    )
    rank_spread: bool = Field(
        default=True, description="false: ranked answers are the best n only, no spreading"
    )
    max_sample_rounds: int = Field(
        default=4, ge=1, le=64, description="decode rounds before returning fewer grasps than asked"
    )
    model_refresh_s: float = Field(
        default=1.0,
        gt=0.0,
        le=3600.0,
        description="how often (s) the registry looks for newly active models",
    )
    bootstrap_demo: bool = Field(
        default=True,
        description="on an empty database, register the demo objects, primitives, models",
    )
    log_level: str = Field(default="info", description=", ".join(LOG_LEVELS))
    access_log: bool = Field(
        default=False,
        description="log every request (uvicorn's access log); /metrics counts them anyway",
    )

    @field_validator("database_url", mode="before")
    @classmethod
    def _normalise_url(cls, value: object) -> str:
        text = DEFAULT_DATABASE_URL if value is None or value == "" else str(value)
        try:
            return normalize_url(text).render_as_string(hide_password=False)
        except DatabaseURLError as exc:
            raise ValueError(str(exc)) from None

    @field_validator("host", mode="before")
    @classmethod
    def _normalise_host(cls, value: object) -> str:
        text = str(value).strip()
        if text.startswith("[") and text.endswith("]"):  # "[::1]" as in a URL
            text = text[1:-1]
        if not text:
            raise ValueError("host is empty")
        return text.lower()

    @field_validator("log_level", mode="before")
    @classmethod
    def _normalise_level(cls, value: object) -> str:
        text = str(value).strip().lower()
        if text not in LOG_LEVELS:
            raise ValueError(f"log level must be one of {', '.join(LOG_LEVELS)}, got {value!r}")
        return text

    @property
    def loopback(self) -> bool:
        """Whether `host` only accepts connections from this machine."""
        return is_loopback(self.host)

    @property
    def log_level_number(self) -> int:
        return logging.getLevelNamesMapping()[self.log_level.upper()]


def is_loopback(host: str) -> bool:
    """`localhost`, 127.0.0.0/8 and ::1 are loopback; `0.0.0.0`, `::` and names are not."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False
