"""Curiosity's service: configuration, storage, the domain layer and its REST and gRPC transports.

Never imports torch or `workers`: training runs elsewhere and is enqueued by task name.
"""
