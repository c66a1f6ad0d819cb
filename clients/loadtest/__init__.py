"""The simulated-patient load test (``python -m clients.loadtest --help``)."""
