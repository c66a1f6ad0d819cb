"""Simulated hemorrhage patients (VPG draws and cohort-generator subjects) driving the service in closed loop."""

from clients.simulated_patient.driver import DriveConfig, PatientRun, StepRecord, drive_patients
from clients.simulated_patient.patients import PATIENT_KINDS, SimulatedPatient, make_patients, provenance

__all__ = [
    "PATIENT_KINDS",
    "DriveConfig",
    "PatientRun",
    "SimulatedPatient",
    "StepRecord",
    "drive_patients",
    "make_patients",
    "provenance",
]
