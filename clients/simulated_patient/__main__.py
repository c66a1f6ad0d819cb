"""``python -m clients.simulated_patient``: simulated patients in closed loop against the service."""

from clients.simulated_patient.cli import app

if __name__ == "__main__":
    app()
