"""The wiring between processes: Redis URLs and clients (:mod:`~farm.broker.connection`),
the embedded Redis of a one-machine run (:mod:`~farm.broker.embedded_redis`) and the
Celery app with job publishing (:mod:`~farm.broker.celery_app`). The broker and the
ledger are one Redis; the ledger itself is :mod:`farm.scheduler.ledger`."""
