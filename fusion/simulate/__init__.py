"""The simulator: truth trajectories (``dynamics``), the sensor models (``sensor_models``, with the
profiles of ``fusion.sensors``) and the scenarios that combine them (``scenarios``; the orbit as a
generator of blocks in ``orbit``, which the live stream also iterates) into
``fusion.types.Measurements`` with ``truth`` filled.

    from fusion.simulate import simulate
    meas = simulate("orbit", duration_s=600.0, seed=1)

Writing the result to a log is ``logs.writer``'s job; nothing here touches files.
"""
from fusion.simulate.scenarios import (DEFAULT_START_T_NS, SCENARIOS, ScenarioConfig, run_scenario,
                                       scenario_config, scenario_metadata, simulate)

__all__ = ["simulate", "scenario_metadata", "scenario_config", "run_scenario", "ScenarioConfig",
           "SCENARIOS", "DEFAULT_START_T_NS"]
