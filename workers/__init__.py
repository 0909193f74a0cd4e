"""Long jobs on a durable queue: ingest, alignment, route batches, exports, feature selection."""
