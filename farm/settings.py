"""Farm-wide operating settings, read from ``FARM_*`` environment variables.

These are the knobs of the machinery (leases, caps, queue names), not of the method:
the method's numbers live in :mod:`farm.contract` and travel inside each job spec. They
are environment variables so that a worker started by systemd, Kubernetes or the local
farm gets the same values as the process that planned the run, without a config file
on every host. The command line passes them on to the worker processes it starts.
"""

from __future__ import annotations

from pydantic import Field, SecretStr, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


class FarmSettings(BaseSettings):
    """How the farm runs. Every field can be set as ``FARM_<NAME>`` (upper case)."""

    model_config = SettingsConfigDict(env_prefix="FARM_", extra="ignore", frozen=True)

    redis_url: str | None = Field(
        None, description="Ledger and broker. None in local mode (an embedded Redis is started)."
    )
    key_prefix: str = Field("bg", pattern=r"^[A-Za-z0-9_.-]{1,32}$", description="Ledger keys.")
    queue: str = Field("blanketgen", pattern=r"^[A-Za-z0-9_.-]{1,64}$", description="Celery queue.")
    lease_s: float = Field(
        60.0, gt=0, description="A job whose owner has not renewed it for this long is lost."
    )
    heartbeat_s: float | None = Field(
        None, gt=0, description="Lease renewal interval; default a quarter of the lease."
    )
    record_patience_s: float = Field(
        3600.0,
        gt=0,
        description=(
            "How long a worker holding finished work (a render to promote, a completion"
            " to record) keeps retrying an unreachable ledger before it gives the work up"
            " (at least a lease). An outage is an infrastructure fault: the render is"
            " kept and recorded when the ledger is back, if the attempt still owns the"
            " job; past this, the job's lease expires and it is rendered again, counted as"
            " lost, never as a content failure."
        ),
    )
    attempt_cap: int = Field(
        3, ge=1, description="Content failures (simulation, render, internal) before giving up."
    )
    lost_cap: int = Field(
        5, ge=1, description="Infrastructure losses before a job is failed as lost_too_often."
    )
    job_timeout_s: float = Field(
        6 * 3600.0, gt=0, description="Wall-clock limit of one Blender process."
    )
    visibility_timeout_s: float = Field(
        12 * 3600.0,
        gt=0,
        description="Celery/kombu redelivery of unacknowledged messages; longer than any job.",
    )
    reaper_interval_s: float = Field(5.0, gt=0, description="How often expired leases are reaped.")
    reconcile_interval_s: float = Field(
        60.0, gt=0, description="How often queued jobs missing from the broker are re-published."
    )
    reconcile_grace_s: float = Field(
        10.0,
        ge=0,
        description="Queued jobs younger than this are not re-published (publish in flight).",
    )
    event_stream_maxlen: int = Field(
        2_000_000, ge=1000, description="Approximate cap on each run's event history."
    )
    shutdown_grace_s: float = Field(
        60.0,
        gt=0,
        description="How long a stopping worker may take to hand its job back before it is"
        " killed (keep the orchestrator's grace period longer).",
    )
    retry_backoff_s: float = Field(
        15.0,
        ge=0,
        description="Back-off before a failed job's first retry; doubled each retry, with"
        " jitter (0: retry at once). A fault that fails every job fast (a full disk, a broken"
        " store) then spreads its retries out instead of burning through the attempts.",
    )
    retry_backoff_max_s: float = Field(
        600.0, ge=0, description="The longest back-off between two attempts of one job."
    )
    min_free_mb: float = Field(
        256.0,
        ge=0,
        description="A worker whose work dir or local output root has less free space than"
        " this (or is read-only) pauses: it claims no job until space is back.",
    )
    disk_check_interval_s: float = Field(
        10.0, gt=0, description="How often a paused worker looks at its disks again."
    )
    device_failures_to_quarantine: int = Field(
        3,
        ge=1,
        description="Device failures in a row after which a worker quarantines itself: it"
        " claims nothing more and hands jobs back without using up their caps.",
    )
    device_probe: bool = Field(
        True,
        description="Probe the render device with a tiny Cycles render when a worker starts"
        " (a worker whose device fails it exits with the reason).",
    )
    worker_expire_s: float = Field(
        120.0,
        gt=0,
        description="A worker not heard from for this long leaves the registry (killed).",
    )
    consumer_stuck_s: float = Field(
        90.0,
        gt=0,
        description="An idle worker that has taken no message for this long while the queue"
        " holds some has a stuck consumer: its Celery process is restarted.",
    )
    heartbeat_file: str | None = Field(
        None,
        description="Rewritten by `farm worker` at each beat of its loop, `ok` or `degraded`"
        " (Redis unreachable) first: its age is liveness, its state readiness"
        " (docker/farm-healthcheck.sh).",
    )
    keep_work_dirs: bool = Field(
        False, description="Keep each attempt's Blender work dir (renders, logs) for debugging."
    )
    # An s3:// output root (farm.storage.roots). Credentials left unset come from botocore's
    # usual chain: AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY, AWS_SHARED_CREDENTIALS_FILE,
    # AWS_PROFILE, an instance role.
    s3_endpoint: str | None = Field(
        None, description="S3-compatible endpoint URL (None: AWS S3 itself)."
    )
    s3_region: str | None = Field(
        None, description="Region of the bucket (None: AWS_DEFAULT_REGION, else us-east-1)."
    )
    s3_access_key_id: str | None = Field(None, description="Access key (None: botocore's chain).")
    s3_secret_access_key: SecretStr | None = Field(
        None, description="Secret key (None: botocore's chain)."
    )
    s3_upload_timeout_s: float = Field(
        900.0,
        gt=0,
        description="Longest one video's (or one log's) upload may take before the attempt"
        " fails as a storage fault: a store that stops answering is never waited on forever.",
    )

    @model_validator(mode="after")
    def _check_times(self) -> FarmSettings:
        if self.job_timeout_s >= self.visibility_timeout_s:
            raise ValueError(
                f"job_timeout_s ({self.job_timeout_s}) must be shorter than visibility_timeout_s"
                f" ({self.visibility_timeout_s}): kombu would hand a running job to a second worker"
            )
        if self.heartbeat_s is not None and self.heartbeat_s >= self.lease_s:
            raise ValueError(
                f"heartbeat_s ({self.heartbeat_s}) must be shorter than lease_s ({self.lease_s})"
            )
        return self

    @property
    def heartbeat_interval_s(self) -> float:
        return self.heartbeat_s if self.heartbeat_s is not None else self.lease_s / 4.0

    def as_env(self) -> dict[str, str]:
        """The settings as ``FARM_*`` variables, to hand to worker subprocesses."""
        env: dict[str, str] = {}
        for name, value in self.model_dump().items():
            if value is None:
                continue
            if isinstance(value, SecretStr):
                value = value.get_secret_value()  # a worker needs the secret, not its mask
            env[f"FARM_{name.upper()}"] = (
                str(value).lower() if isinstance(value, bool) else str(value)
            )
        return env


class WorkerSettings(BaseSettings):
    """One worker's identity and device, as ``farm worker`` hands them to its Celery
    process (``FARM_WORKER_<NAME>``)."""

    model_config = SettingsConfigDict(env_prefix="FARM_WORKER_", extra="ignore", frozen=True)

    name: str = Field(..., min_length=1, max_length=200)
    device: str = Field("cpu", pattern=r"^(cpu|cuda|optix)$")
    gpu: int | None = Field(None, ge=0)
    threads: int = Field(0, ge=0)
    work_root: str | None = Field(
        None, description="Node-local scratch for Blender's work dirs; None: under the output."
    )
    stages: str = Field(
        "all",
        pattern=r"^(all|simulate|render)$",
        description="Which jobs it takes: simulations, renders, or all (and combined jobs).",
    )
    blender_session: bool = Field(
        False,
        description="Run render-stage jobs one after another in one long-lived Blender"
        " process per slot (farm.worker.blender_session) instead of a process each.",
    )

    def as_env(self) -> dict[str, str]:
        return {
            f"FARM_WORKER_{k.upper()}": str(v)
            for k, v in self.model_dump().items()
            if v is not None
        }
