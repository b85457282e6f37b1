"""The REST API (FastAPI, /api/v1): it only enqueues, reads and reports; workers do the work."""
