"""Storage: engines and sessions (db), the ORM rows (tables), the blob store
(blobs), orphan sweep."""
