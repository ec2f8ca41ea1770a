"""Interaction records: the schema and its checks (schema), image validation and the one decoder
(images), storing exactly once and whole (ingest), the store processes both transports share
(group_commit), the gRPC form of a record (wire), and reading them back (queries)."""
