"""Curiosity's service: configuration, storage, interactions, jobs, serving, and the REST and gRPC
transports over them.

Never imports torch, `workers`, `robot` or `cli` (tests/test_layout.py checks): training runs in
workers and is enqueued by task name."""
