"""Planning runs into jobs, and the Redis ledger that tracks every job.

- :mod:`farm.scheduler.plan`    jobs of a dataset root; the 48-frame follow-up rule
- :mod:`farm.scheduler.ledger`  job records, states, leases, attempts, events (Lua)
- :mod:`farm.scheduler.submit`  plan a run and enqueue what the ledger lacks
- :mod:`farm.scheduler.maintenance`  expired leases back to the queue; queue reconciliation
- :mod:`farm.scheduler.connection`  one handle on the ledger (and broker) for every process
"""
