"""Closed-loop simulation: scenario patients, the engine and the paper's closed-loop report.

``make_scenario_patient`` gives a patient with its scenario's bleed schedule and no controller (the
load-test client drives it step by step); ``run_closed_loop`` couples a patient to a controller and the
fine-tuning schedule and returns a ``ClosedLoopRun``; ``models.simulation.report`` runs the scenarios
and draws the Fig. 8 analogue.
"""

from models.simulation.engine import (
    ClosedLoopRun,
    FineTuneEvent,
    FineTuneSettings,
    derive_seed,
    run_closed_loop,
)
from models.simulation.patients import (
    DEFAULT_SENSOR_NOISE_SD_MMHG,
    CohortScenarioPatient,
    ScenarioPatient,
    VPGScenarioPatient,
    make_scenario_patient,
)
from models.simulation.scenarios import (
    CONTROL_START_MIN,
    DT_MIN,
    FINE_TUNE_TIMES_MIN,
    FINE_TUNE_WINDOW_MIN,
    HemorrhageEvent,
    Scenario,
    get_scenario,
    paper_scenarios,
)

__all__ = [
    "CONTROL_START_MIN",
    "DEFAULT_SENSOR_NOISE_SD_MMHG",
    "DT_MIN",
    "FINE_TUNE_TIMES_MIN",
    "FINE_TUNE_WINDOW_MIN",
    "ClosedLoopRun",
    "CohortScenarioPatient",
    "FineTuneEvent",
    "FineTuneSettings",
    "HemorrhageEvent",
    "Scenario",
    "ScenarioPatient",
    "VPGScenarioPatient",
    "derive_seed",
    "get_scenario",
    "make_scenario_patient",
    "paper_scenarios",
    "run_closed_loop",
]
