"""The farm's queues on kombu's Redis transport, without importing Celery: their names
(one per stage, and the combined jobs'), and the Redis lists kombu keeps each in (one
per priority step). The ledger routes with these; the broker publishes and counts.
"""

from __future__ import annotations

#: kombu's Redis transport: one list per priority step, the lowest served first.
PRIORITY_STEPS = (0, 3, 6, 9)
_PRIORITY_SEP = "\x06\x16"


def queue_key(queue: str, priority: int) -> str:
    """The Redis list kombu keeps ``queue``'s messages of ``priority`` in (its
    ``_q_for_pri``: the queue's own name for step 0, ``<queue>\\x06\\x16<step>`` else)."""
    step = max(s for s in PRIORITY_STEPS if s <= max(0, priority))
    return f"{queue}{_PRIORITY_SEP}{step}" if step else queue


def dropped_key(prefix: str) -> str:
    """The ledger's hash of the broker entries workers dropped as corrupt, by reason
    (:mod:`farm.broker.transport`): ``<prefix>:broker:dropped``."""
    return f"{prefix}:broker:dropped"


def queue_keys(queue: str) -> list[str]:
    """Every list of ``queue``, in the order a worker takes from them."""
    return [queue_key(queue, p) for p in PRIORITY_STEPS]


#: The farm's stages with a queue of their own: ``<queue>.simulate`` (cloth, on CPU
#: workers) and ``<queue>.render`` (Cycles, on GPU workers); a combined job (both in
#: one process) goes to ``<queue>`` itself.
STAGES = ("simulate", "render")


def stage_queue(queue: str, stage: str) -> str:
    """The queue of one stage's jobs (``all``: the combined jobs' queue itself)."""
    if stage == "all":
        return queue
    if stage not in STAGES:
        raise ValueError(f"stage must be all or one of {STAGES}, got {stage!r}")
    return f"{queue}.{stage}"


def farm_queues(queue: str) -> list[str]:
    """Every queue the farm publishes to: the combined jobs' and each stage's."""
    return [queue, *(stage_queue(queue, s) for s in STAGES)]


def worker_queues(queue: str, stages: str) -> list[str]:
    """What a ``farm worker --stages STAGES`` consumes: ``all`` takes every queue (a
    one-machine farm runs both stages and combined jobs); ``render`` takes the render
    jobs and the combined jobs (both need the GPU a render worker has, so a run
    submitted without split stages still runs on a farm of render workers);
    ``simulate`` takes only simulations (CPU work)."""
    if stages == "all":
        return farm_queues(queue)
    if stages == "render":
        return [stage_queue(queue, "render"), queue]
    return [stage_queue(queue, stages)]


def serves(stages: str, job_stage: str) -> bool:
    """Whether a ``farm worker --stages STAGES`` runs a job of ``job_stage`` (``all``,
    ``simulate`` or ``render``): the jobs of the queues :func:`worker_queues` gives it."""
    if stages == "all":
        return True
    if stages == "render":
        return job_stage in ("render", "all")
    return job_stage == stages
