"""Long jobs on a durable queue: scene ingest, alignment search, route batches, exports, feature selection."""
