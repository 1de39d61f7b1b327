"""The synthetic world: scenario files -> deterministic scenes with nuScenes-like LiDAR, cameras, ego/CAN and
ground truth. `from mmbev.sim import World, load_scenario, list_scenarios`."""
from mmbev.sim.scenario import Scenario, ScenarioError, list_scenarios, load_scenario
from mmbev.sim.world import EGO, START_NS, World

__all__ = ["World", "Scenario", "ScenarioError", "load_scenario", "list_scenarios", "EGO", "START_NS"]
