"""``python -m clients.loadtest``: the bounded simulated-patient load test."""

from clients.loadtest.cli import run

if __name__ == "__main__":
    run()
