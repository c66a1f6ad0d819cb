"""What operators' tools read: Prometheus metrics (metrics.py) and one JSON log event per request (logs.py)."""
